"""Suites: TOML files that say what to run, validated on load, expanded into cells.

A suite::

    name = "smoke"                       # optional; defaults to the file name
    description = "..."
    [dataset]
    preset = "small"                     # a dsebench.grid_models.dataset preset; optional overrides:
    scenarios = 40                       #   n_scenarios, seed
    seed = 0
    [evaluation]
    test_scenarios = 4                   # score at most this many test scenarios (0: all)
    latency_steps = 100                  # streaming steps timed per cell
    [[estimators]]
    name = "shred"                       # a registered estimator
    label = "SHRED"                      # optional, the leaderboard row name
    params = { epochs = 3 }              # its hyperparameters
    train_mismatch = 0.05                # optional: trained on randomised designs (the training and
                                         #   validation scenarios re-simulated on grids drawn at this
                                         #   mismatch, seeds apart from every test world's); default 0
    layout_seeds = { A1 = [0, 1, 2] }    # optional: these seeds at these layouts, not sweep.seeds
    [[estimators]]
    name = "ensemble"
    label = "SHRED mean B1-B3"
    layouts = ["B1", "B2", "B3"]         # an ensemble over PMU clusters: its own layout axis
    params = { members = [{ name = "shred", params = { epochs = 3 } }] }   # one member spec, repeated
    breaker_delay = 0                    # frames by which breaker telemetry arrives late (events = "breakers")
    [sweep]                              # the axes; the runner takes their product
    layout = ["A5", "A8", "16,39"]       # layout names or explicit bus lists
    noise = [0.0, 0.15, "c37.118"]       # PMU noise level alpha, or a named PMU error model
    dropout = [0.0]                      # PMU frame-loss probability
    channels = ["vtf", "vtfi"]           # what each PMU reports: V, theta, f (the default), or those and
                                         #   the current phasor of every branch terminal at its bus
    mismatch = [0.0, 0.05]               # the world: test trajectories from a grid that differs from the
                                         #   design model by up to this fraction (0: the design model itself)
    events = ["oracle", "breakers"]      # what estimators are told of events: oracle, breakers, none
    simulator = ["dsebench", "andes"]    # which simulator made the test data: dsebench's own, or ANDES
                                         #   (the optional extra dsebench[andes]) on the design case;
                                         #   "andes" pairs with mismatch 0 only
    seeds = [0]

A fit depends on the estimator, its parameters, the layout, channels, noise, dropout, seed and
the training data; ``simulator``, ``mismatch`` and ``events`` are the world it is scored in. The runner fits each
estimator once per fit point and scores it in every world of the sweep (see
:mod:`dsebench.bench.runner`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import DEFAULT_CHANNELS, check_channels, parse_noise

SUITES_DIR = Path(__file__).resolve().parent / "suites"

TOP_KEYS = {"name", "description", "dataset", "evaluation", "estimators", "sweep"}
DATASET_KEYS = {"preset", "scenarios", "seed"}
EVAL_KEYS = {"test_scenarios", "latency_steps", "breaker_delay"}
ESTIMATOR_KEYS = {"name", "label", "params", "layouts", "train_mismatch", "layout_seeds"}
SWEEP_KEYS = {"layout", "channels", "noise", "dropout", "mismatch", "events", "simulator", "seeds"}
SWEEP_DEFAULTS = {"channels": [DEFAULT_CHANNELS], "noise": [0.0], "dropout": [0.0], "mismatch": [0.0],
                  "events": ["oracle"], "simulator": ["dsebench"], "seeds": [0]}
#: the simulators a world's test trajectories may come from (docs/protocol.md)
SIMULATORS = ("dsebench", "andes")
#: axes of earlier versions, and what replaced them
RETIRED_KEYS = {"model_error": "mismatch (the grid that makes the test data differs from the design model, "
                               "for every estimator)",
                "topology_known": 'events ("oracle" for true, "none" for false, or "breakers")'}
#: what a row's label gets for its channel set: none for V, theta, f; " +I" with the current channels
CHANNEL_MARKS = {DEFAULT_CHANNELS: "", "vtfi": " +I"}
#: the axes that say in which world a fitted estimator is scored (not what it is fitted on)
WORLD_AXES = ("simulator", "mismatch", "events")


class SuiteError(DsebenchError):
    """A suite file is invalid; the message names the file and the key."""


@dataclass(frozen=True)
class EstimatorSpec:
    name: str  # as the suite writes it: a registered name or a target ("my_est.py:MyEstimator")
    label: str
    params: dict  # targets inside (members, a search's estimator) made absolute
    layouts: tuple | None = None  # an ensemble over these layouts (its own layout axis value)
    target: str = ""  # a file target made absolute (what the runner loads), else ""
    sources: tuple = ()  # sha256 of every estimator file the spec names: an edited file is a new fit
    #: randomised designs: the training and validation scenarios re-simulated on grids drawn at this
    #: mismatch (the worlds' law, their own seeds); 0: the design model's own trajectories
    train_mismatch: float = 0.0
    #: ((layout, (seed, ...)), ...): the seeds this estimator runs at those layouts, in place of the
    #: sweep's (more seeds where the evidence needs them); not in the key: a cell's seed is its own
    layout_seeds: tuple = ()

    def key(self) -> str:
        return json.dumps({"name": self.name, "params": self.params, "layouts": self.layouts,
                           **({"sources": list(self.sources)} if self.sources else {}),
                           **({"train_mismatch": repr(float(self.train_mismatch))} if self.train_mismatch else {})},
                          sort_keys=True)


@dataclass(frozen=True, eq=False)
class Cell:
    """One run: an estimator on one point of the sweep, scored in one world (simulator, mismatch, events)."""

    suite: str
    estimator: EstimatorSpec
    layout: str
    noise: float
    dropout: float
    mismatch: float
    events: str
    seed: int
    noise_model: str = ""  # a named PMU error model ("c37.118") on top of alpha, or ""
    simulator: str = "dsebench"  # the simulator of the test trajectories: dsebench's own, or "andes"
    channels: str = DEFAULT_CHANNELS  # what each PMU reports (grid_models.pmu.CHANNEL_SETS)

    def identity(self) -> dict:
        # a row per channel set: the board ranks "DAE" and "DAE +I" (with the current channels) side by side
        label = self.estimator.label + CHANNEL_MARKS.get(self.channels, f" [{self.channels}]")
        return {"suite": self.suite, "estimator": label, "estimator_name": self.estimator.name,
                "params": json.dumps(self.estimator.params, sort_keys=True), "layout": self.layout,
                "channels": self.channels, "noise": self.noise, "noise_model": self.noise_model, "dropout": self.dropout,
                "simulator": self.simulator, "mismatch": self.mismatch, "events": self.events, "seed": self.seed,
                "train_mismatch": self.estimator.train_mismatch}

    def fit_key(self, dataset_hash: str, code_version: str) -> str:
        """What the fitted estimator depends on: everything but the world."""
        payload = {"estimator": self.estimator.key(), "dataset": dataset_hash, "layout": self.layout,
                   "noise": self.noise, "noise_model": self.noise_model, "dropout": self.dropout,
                   "seed": self.seed, "code": code_version}
        if self.channels != DEFAULT_CHANNELS:  # (V, theta, f cells keep the payload they had before this axis)
            payload["channels"] = self.channels
        payload = json.dumps(payload, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:20]

    def key(self, dataset_hash: str, code_version: str, evaluation: dict | None = None) -> str:
        """The cell: its fit, the world it is scored in and how it is scored."""
        world = {"mismatch": self.mismatch, "events": self.events}
        if self.simulator != "dsebench":  # (dsebench's own worlds keep the keys they had before this axis)
            world["simulator"] = self.simulator
        payload = json.dumps({"fit": self.fit_key(dataset_hash, code_version), **world,
                              "evaluation": evaluation or {}}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:20]


@dataclass
class Suite:
    name: str
    path: Path
    description: str
    dataset: dict
    evaluation: dict
    estimators: list
    sweep: dict = field(default_factory=dict)

    def cells(self) -> list[Cell]:
        out = []
        for est in self.estimators:
            layouts = ["+".join(est.layouts)] if est.layouts else self.sweep["layout"]
            seeds_at = dict(est.layout_seeds)
            points = ((lay, chans, noise, dropout, seed, *world) for lay in layouts
                      for chans, noise, dropout, seed, *world in itertools.product(
                          self.sweep.get("channels", [DEFAULT_CHANNELS]), self.sweep["noise"], self.sweep["dropout"],
                          seeds_at.get(lay, self.sweep["seeds"]), self.sweep.get("simulator", ["dsebench"]),
                          self.sweep["mismatch"], self.sweep["events"]))
            for layout, chans, noise, dropout, seed, simulator, mismatch, events in points:
                if simulator != "dsebench" and mismatch:
                    continue  # another simulator re-simulates the design case itself (docs/protocol.md)
                alpha, model = parse_noise(noise)
                out.append(Cell(self.name, est, str(layout), alpha, float(dropout), float(mismatch), str(events),
                                int(seed), model or "", str(simulator), str(chans)))
        return out


def _fail(path, key, msg):
    raise SuiteError(f"{path}: key '{key}': {msg}")


def _check_keys(path, where, table, allowed):
    if not isinstance(table, dict):
        _fail(path, where, "must be a table")
    for k in table:
        if k not in allowed:
            _fail(path, f"{where}.{k}" if where else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _list_of(path, key, value, kind):
    if not isinstance(value, list) or not value:
        _fail(path, key, "must be a non-empty list")
    kinds = kind if isinstance(kind, tuple) else (kind,)
    for v in value:
        ok = any(_is(v, k) for k in kinds)
        if not ok:
            _fail(path, key, f"entry {v!r} is not a {' or '.join(k.__name__ for k in kinds)}")
    return list(value)


def _is(v, kind):
    if kind is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind is int:
        return isinstance(v, int) and not isinstance(v, bool)
    return isinstance(v, kind)


def shipped_suites() -> dict[str, Path]:
    return {p.stem: p for p in sorted(SUITES_DIR.glob("*.toml"))}


def resolve_suite_path(spec: str) -> Path:
    shipped = shipped_suites()
    if spec in shipped:
        return shipped[spec]
    p = Path(spec)
    if p.exists():
        return p
    raise DsebenchError(f"suite {spec!r} not found: not a shipped suite ({', '.join(shipped)}) nor a file")


def load_suite(spec: str) -> Suite:
    path = resolve_suite_path(spec)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SuiteError(f"{path}: not valid TOML: {exc}") from None
    _check_keys(path, "", data, TOP_KEYS)
    for need in ("dataset", "estimators", "sweep"):
        if need not in data:
            _fail(path, need, "missing")
    ds = data["dataset"]
    _check_keys(path, "dataset", ds, DATASET_KEYS)
    from dsebench.grid_models.dataset import PRESETS

    if ds.get("preset", "paper") not in PRESETS:
        _fail(path, "dataset.preset", f"unknown preset {ds.get('preset')!r} (presets: {', '.join(PRESETS)})")
    for k in ("scenarios", "seed"):
        if k in ds and (not isinstance(ds[k], int) or isinstance(ds[k], bool) or ds[k] < 0):
            _fail(path, f"dataset.{k}", "must be a non-negative integer")
    ev = data.get("evaluation", {})
    _check_keys(path, "evaluation", ev, EVAL_KEYS)
    for k in EVAL_KEYS:
        if k in ev and (not isinstance(ev[k], int) or isinstance(ev[k], bool) or ev[k] < 0):
            _fail(path, f"evaluation.{k}", "must be a non-negative integer")

    from dsebench.estimators.registry import available

    known = available()
    ests = data["estimators"]
    if not isinstance(ests, list) or not ests:
        _fail(path, "estimators", "must be a non-empty array of tables ([[estimators]])")
    specs, labels = [], set()
    for i, e in enumerate(ests):
        where = f"estimators[{i}]"
        _check_keys(path, where, e, ESTIMATOR_KEYS)
        if "name" not in e:
            _fail(path, f"{where}.name", "missing")
        params = e.get("params", {})
        sources: list = []
        target = _check_params_table(path, where, e, params, known, sources)
        layouts = e.get("layouts")
        if layouts is not None:
            layouts = tuple(_list_of(path, f"{where}.layouts", layouts, str))
        label = e.get("label", e["name"])
        tm = e.get("train_mismatch", 0.0)
        if not isinstance(tm, (int, float)) or isinstance(tm, bool) or not 0 <= tm < 1:
            _fail(path, f"{where}.train_mismatch", f"train_mismatch {tm!r} must be a fraction in [0, 1) (the "
                  "mismatch of the randomised designs the estimator is trained on; 0: the design model)")
        seeds_at = e.get("layout_seeds", {})
        if not isinstance(seeds_at, dict):
            _fail(path, f"{where}.layout_seeds", "must be a table of layout = [seeds], e.g. { A1 = [0, 1, 2] }")
        layout_seeds = tuple((str(lay), tuple(_list_of(path, f"{where}.layout_seeds.{lay}", v, int)))
                             for lay, v in seeds_at.items())
        for lay, seeds in layout_seeds:
            if len(set(seeds)) != len(seeds) or min(seeds) < 0:
                _fail(path, f"{where}.layout_seeds.{lay}", f"seeds {list(seeds)} must be distinct integers >= 0")
        if label in labels:
            _fail(path, f"{where}.label", f"label {label!r} is used twice")
        labels.add(label)
        specs.append(EstimatorSpec(e["name"], label, params, layouts, target if target != e["name"] else "",
                                   tuple(sources), float(tm), layout_seeds))

    sw = data["sweep"]
    for k, why in RETIRED_KEYS.items():
        if isinstance(sw, dict) and k in sw:
            _fail(path, f"sweep.{k}", f"this axis was retired; use {why}")
    _check_keys(path, "sweep", sw, SWEEP_KEYS)
    if "layout" not in sw:
        _fail(path, "sweep.layout", "missing")
    sweep = {"layout": _list_of(path, "sweep.layout", sw["layout"], str)}
    for k, default in SWEEP_DEFAULTS.items():
        kind = {"channels": str, "noise": (float, str), "dropout": float, "mismatch": float, "events": str, "simulator": str,
                "seeds": int}[k]
        sweep[k] = _list_of(path, f"sweep.{k}", sw.get(k, default), kind)
    for i, a in enumerate(sweep["noise"]):
        try:
            parse_noise(a)
        except DsebenchError as exc:
            _fail(path, f"sweep.noise[{i}]", str(exc))
    for i, c in enumerate(sweep["channels"]):
        try:
            check_channels(c, f"sweep.channels[{i}]")
        except DsebenchError as exc:
            _fail(path, f"sweep.channels[{i}]", str(exc).split(": ", 1)[1])
    for p in sweep["dropout"]:
        if not 0 <= p < 1:
            _fail(path, "sweep.dropout", f"dropout {p} must lie in [0, 1)")
    for i, m in enumerate(sweep["mismatch"]):
        if not 0 <= m < 1:
            _fail(path, f"sweep.mismatch[{i}]", f"mismatch {m} must be a fraction in [0, 1)")
    for i, sim in enumerate(sweep["simulator"]):
        if sim not in SIMULATORS:
            _fail(path, f"sweep.simulator[{i}]", f"unknown simulator {sim!r} (allowed: {', '.join(SIMULATORS)})")
    if any(s != "dsebench" for s in sweep["simulator"]) and 0.0 not in [float(m) for m in sweep["mismatch"]]:
        _fail(path, "sweep.simulator", "another simulator re-simulates the design case (mismatch 0), and "
              "sweep.mismatch does not list 0")
    from dsebench.estimators.events import LEVELS

    for i, e in enumerate(sweep["events"]):
        if e not in LEVELS:
            _fail(path, f"sweep.events[{i}]", f"unknown events level {e!r} (allowed: {', '.join(LEVELS)})")
    for k, values in sweep.items():
        if len(set(map(repr, values))) != len(values):
            _fail(path, f"sweep.{k}", "lists a value twice")
    for i, spec in enumerate(specs):  # more seeds at a layout the entry runs
        runs = ["+".join(spec.layouts)] if spec.layouts else sweep["layout"]
        for lay, _ in spec.layout_seeds:
            if lay not in runs:
                _fail(path, f"estimators[{i}].layout_seeds.{lay}", f"layout {lay!r} is not one this estimator runs "
                      f"(sweep.layout: {', '.join(runs)})")
    delay = ev.get("breaker_delay", 0)
    if not isinstance(delay, int) or isinstance(delay, bool) or delay < 0:
        _fail(path, "evaluation.breaker_delay", f"breaker delay {delay!r} must be a whole number of frames >= 0")
    from dsebench.grid_models.dataset import preset_spec
    from dsebench.grid_models.io import load_case

    try:  # the layouts and the estimators' parameters are checked against the dataset's own case
        case = load_case(preset_spec(ds.get("preset", "paper")).case)
    except DsebenchError as exc:
        _fail(path, "dataset.preset", str(exc))
    _check_layouts(path, sweep["layout"], specs, case)
    suite = Suite(data.get("name", path.stem), path, data.get("description", ""), ds, ev, specs, sweep)
    _check_estimator_params(path, suite, case)
    return suite


def _check_layouts(path, layouts, specs, case):
    from dsebench.grid_models.layouts import resolve_layout

    for i, lay in enumerate(layouts):
        try:
            resolve_layout(lay, case)
        except DsebenchError as exc:
            _fail(path, f"sweep.layout[{i}]", str(exc))
    for i, s in enumerate(specs):
        for lay in s.layouts or ():
            try:
                resolve_layout(lay, case)
            except DsebenchError as exc:
                _fail(path, f"estimators[{i}].layouts", str(exc))


def _check_params_table(path, where, table, params, known, sources) -> str:
    """The estimator of ``table`` is known (a registered name, or a target that loads an
    Estimator subclass) and every key of its ``params`` table is one of its hyperparameters; an
    ensemble's member tables and a search's estimator likewise. Targets inside ``params`` are made
    absolute in place, and each estimator file's hash added to ``sources``. Returns the resolved name."""
    from dsebench.estimators.registry import get_estimator_class, is_file_target, resolve_target

    name = table["name"]
    if not isinstance(name, str):
        _fail(path, f"{where}.name", f"must be a string, not {name!r}")
    if name not in known and ":" not in name:
        _fail(path, f"{where}.name", f"unknown estimator {name!r} (known: {', '.join(sorted(known))}; or a class "
                                     "as 'path/to/file.py:ClassName', relative to the suite file, or 'module:ClassName')")
    target = name if name in known else resolve_target(name, path.parent)
    try:
        cls = get_estimator_class(target, as_written=name)
    except DsebenchError as exc:
        _fail(path, f"{where}.name", str(exc))
    if is_file_target(target):
        sources.append(hashlib.sha256(Path(target.rpartition(":")[0]).read_bytes()).hexdigest())
    if not isinstance(params, dict):
        _fail(path, f"{where}.params", "must be a table")
    allowed = cls._param_names()
    for k in params:
        if k not in allowed:
            _fail(path, f"{where}.params.{k}", f"{name} has no hyperparameter {k!r} (it has: {', '.join(allowed)})")
    if name == "ensemble":
        members = params.get("members")
        if not isinstance(members, list) or not members:
            _fail(path, f"{where}.params.members", "must be a non-empty array of tables {name, params}")
        for j, m in enumerate(members):
            member = f"{where}.params.members[{j}]"
            _check_keys(path, member, m, {"name", "params"})
            if "name" not in m:
                _fail(path, f"{member}.name", "missing")
            m["name"] = _check_params_table(path, member, m, m.get("params", {}), known, sources)
    if name == "tuned":
        _check_inner(path, f"{where}.params.estimator", params.get("estimator"), "a search", ("tuned", "ensemble"),
                     known, sources, "must be a table {name, params}: the estimator whose hyperparameters are searched")
    if name == "residual":
        for part in ("base", "correction"):
            if params.get(part) is not None:
                _check_inner(path, f"{where}.params.{part}", params[part], "a residual",
                             ("tuned", "ensemble", "residual"), known, sources, "must be a table {name, params}")
    return target


def _check_inner(path, where, inner, what, refused, known, sources, not_a_table) -> None:
    """An estimator table inside another's params (a search's estimator, a residual's parts):
    {name, params}, a name that is not one of ``refused``, its params checked (the name resolved
    in place)."""
    if not isinstance(inner, dict):
        _fail(path, where, not_a_table)
    _check_keys(path, where, inner, {"name", "params"})
    if "name" not in inner:
        _fail(path, f"{where}.name", "missing")
    if inner["name"] in refused:
        _fail(path, f"{where}.name", f"{what} over {inner['name']!r} is not supported")
    inner["name"] = _check_params_table(path, where, inner, inner.get("params", {}), known, sources)


def _check_estimator_params(path, suite, case):
    """Build each estimator as its first cell will and check its hyperparameters' values, so that
    a wrong value fails now, naming the key, and not in every cell once the dataset is built."""
    from dsebench.estimators.base import TRAINING_DATA, InvalidParameter

    cells = suite.cells()
    for i, spec in enumerate(suite.estimators):
        cell = next((c for c in cells if c.estimator is spec), None)
        if cell is None:
            continue
        try:
            est = build_estimator(cell, case)
            est.check_params()
        except InvalidParameter as exc:  # a single member table serves all members: its copies fail at [0]
            _fail(path, f"estimators[{i}].params.{exc.param}", str(exc))
        except (ValueError, TypeError, DsebenchError) as exc:
            _fail(path, f"estimators[{i}].params", str(exc))
        if spec.train_mismatch and TRAINING_DATA not in est.needs:
            _fail(path, f"estimators[{i}].train_mismatch", f"{spec.label!r} is fitted on no training data, so "
                  "randomised training designs do not apply to it (a learned estimator's option)")


def layout_buses(layout: str, case) -> list[int]:
    from dsebench.grid_models.layouts import resolve_layout

    if "+" in layout:  # an ensemble over clusters: the union of its members' layouts
        buses: list[int] = []
        for part in layout.split("+"):
            buses += [b for b in resolve_layout(part, case) if b not in buses]
        return buses
    return resolve_layout(layout, case)


def build_estimator(cell: Cell, case):
    from dsebench.estimators.registry import make_estimator

    spec = cell.estimator
    params = dict(spec.params)
    if spec.name == "ensemble":
        members = params.pop("members", [])
        if not members:
            raise DsebenchError(f"ensemble {spec.label!r}: params.members is empty")
        n = len(spec.layouts) if spec.layouts else len(members)
        if len(members) == 1:
            members = members * n
        built = [make_estimator(m["name"], **m.get("params", {})) for m in members]
        layouts = [layout_buses(lay, case) for lay in spec.layouts] if spec.layouts else None
        return make_estimator("ensemble", members=built, layouts=layouts, **params)
    if spec.name == "tuned":
        inner = params.pop("estimator", None)
        if not isinstance(inner, dict) or "name" not in inner:
            raise DsebenchError(f"tuned {spec.label!r}: params.estimator must be a table {{name, params}}")
        return make_estimator("tuned", estimator=make_estimator(inner["name"], **inner.get("params", {})), **params)
    if spec.name == "residual":
        for part in ("base", "correction"):
            inner = params.get(part)
            if inner is None:
                continue
            if not isinstance(inner, dict) or "name" not in inner:
                raise DsebenchError(f"residual {spec.label!r}: params.{part} must be a table {{name, params}}")
            params[part] = make_estimator(inner["name"], **inner.get("params", {}))
    return make_estimator(spec.target or spec.name, **params)
