"""Suites: TOML files that say what to run, validated on load, expanded into cells.

A suite::

    name = "smoke"                       # optional; defaults to the file name
    description = "..."
    [dataset]
    preset = "small"                     # a grid_models.dataset preset; optional overrides:
    scenarios = 40                       #   n_scenarios, seed
    seed = 0
    [evaluation]
    test_scenarios = 4                   # score at most this many test scenarios (0: all)
    latency_steps = 100                  # streaming steps timed per cell
    [[estimators]]
    name = "shred"                       # a registered estimator
    label = "SHRED"                      # optional, the leaderboard row name
    params = { epochs = 3 }              # its hyperparameters
    [[estimators]]
    name = "ensemble"
    label = "SHRED mean B1-B3"
    layouts = ["B1", "B2", "B3"]         # an ensemble over PMU clusters: its own layout axis
    params = { members = [{ name = "shred", params = { epochs = 3 } }] }   # one member spec, repeated
    [sweep]                              # the axes; the runner takes their product
    layout = ["A5", "A8", "16,39"]       # layout names or explicit bus lists
    noise = [0.0, 0.15]                  # PMU noise level alpha
    dropout = [0.0]                      # PMU frame-loss probability
    model_error = [0.0]                  # Kalman filters' model mismatch (fraction)
    topology_known = [true]              # Kalman filters told the topology
    seeds = [0]

Axes an estimator does not use (model error and topology for learned estimators) collapse to
their first value for it, so the same computation is never repeated under two names.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from grid_models.errors import DsebenchError

SUITES_DIR = Path(__file__).resolve().parent / "suites"

TOP_KEYS = {"name", "description", "dataset", "evaluation", "estimators", "sweep"}
DATASET_KEYS = {"preset", "scenarios", "seed"}
EVAL_KEYS = {"test_scenarios", "latency_steps"}
ESTIMATOR_KEYS = {"name", "label", "params", "layouts"}
SWEEP_KEYS = {"layout", "noise", "dropout", "model_error", "topology_known", "seeds"}
SWEEP_DEFAULTS = {"noise": [0.0], "dropout": [0.0], "model_error": [0.0], "topology_known": [True], "seeds": [0]}


class SuiteError(DsebenchError):
    """A suite file is invalid; the message names the file and the key."""


@dataclass(frozen=True)
class EstimatorSpec:
    name: str
    label: str
    params: dict
    layouts: tuple | None = None  # an ensemble over these layouts (its own layout axis value)

    def key(self) -> str:
        return json.dumps({"name": self.name, "params": self.params, "layouts": self.layouts}, sort_keys=True)


@dataclass(frozen=True, eq=False)
class Cell:
    """One run: an estimator on one point of the sweep."""

    suite: str
    estimator: EstimatorSpec
    layout: str
    noise: float
    dropout: float
    model_error: float
    topology_known: bool
    seed: int

    def identity(self) -> dict:
        return {"suite": self.suite, "estimator": self.estimator.label, "estimator_name": self.estimator.name,
                "params": json.dumps(self.estimator.params, sort_keys=True), "layout": self.layout,
                "noise": self.noise, "dropout": self.dropout, "model_error": self.model_error,
                "topology_known": self.topology_known, "seed": self.seed}

    def key(self, dataset_hash: str, code_version: str) -> str:
        payload = json.dumps({"estimator": self.estimator.key(), "dataset": dataset_hash, "layout": self.layout,
                              "noise": self.noise, "dropout": self.dropout, "model_error": self.model_error,
                              "topology_known": self.topology_known, "seed": self.seed, "code": code_version},
                             sort_keys=True)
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
        from estimators.registry import get_estimator_class

        def needs_grid(name, params):
            if name == "ensemble":
                return any(needs_grid(m["name"], m.get("params", {})) for m in params.get("members", []))
            needs = get_estimator_class(name).needs
            return isinstance(needs, frozenset) and "grid_model" in needs

        out, seen = [], set()
        for est in self.estimators:
            uses_model = needs_grid(est.name, est.params)
            layouts = ["+".join(est.layouts)] if est.layouts else self.sweep["layout"]
            for layout, noise, dropout, me, topo, seed in itertools.product(
                    layouts, self.sweep["noise"], self.sweep["dropout"], self.sweep["model_error"],
                    self.sweep["topology_known"], self.sweep["seeds"]):
                if not uses_model:
                    me, topo = self.sweep["model_error"][0], self.sweep["topology_known"][0]
                cell = Cell(self.name, est, str(layout), float(noise), float(dropout), float(me), bool(topo), int(seed))
                ident = json.dumps(cell.identity(), sort_keys=True)
                if ident not in seen:
                    seen.add(ident)
                    out.append(cell)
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
    for v in value:
        ok = isinstance(v, kind) and not (kind in (int, float) and isinstance(v, bool))
        if kind is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        if not ok:
            _fail(path, key, f"entry {v!r} is not a {kind.__name__}")
    return list(value)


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
    from grid_models.dataset import PRESETS

    if ds.get("preset", "paper") not in PRESETS:
        _fail(path, "dataset.preset", f"unknown preset {ds.get('preset')!r} (presets: {', '.join(PRESETS)})")
    for k in ("scenarios", "seed"):
        if k in ds and (not isinstance(ds[k], int) or isinstance(ds[k], bool) or ds[k] < 0):
            _fail(path, f"dataset.{k}", "must be a non-negative integer")
    ev = data.get("evaluation", {})
    _check_keys(path, "evaluation", ev, EVAL_KEYS)
    for k in EVAL_KEYS:
        if k in ev and (not isinstance(ev[k], int) or ev[k] < 0):
            _fail(path, f"evaluation.{k}", "must be a non-negative integer")

    from estimators.registry import available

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
        _check_params_table(path, where, e["name"], params, known)
        layouts = e.get("layouts")
        if layouts is not None:
            layouts = tuple(_list_of(path, f"{where}.layouts", layouts, str))
        label = e.get("label", e["name"])
        if label in labels:
            _fail(path, f"{where}.label", f"label {label!r} is used twice")
        labels.add(label)
        specs.append(EstimatorSpec(e["name"], label, params, layouts))

    sw = data["sweep"]
    _check_keys(path, "sweep", sw, SWEEP_KEYS)
    if "layout" not in sw:
        _fail(path, "sweep.layout", "missing")
    sweep = {"layout": _list_of(path, "sweep.layout", sw["layout"], str)}
    for k, default in SWEEP_DEFAULTS.items():
        kind = {"noise": float, "dropout": float, "model_error": float, "topology_known": bool, "seeds": int}[k]
        sweep[k] = _list_of(path, f"sweep.{k}", sw.get(k, default), kind)
    for a in sweep["noise"]:
        if a < 0:
            _fail(path, "sweep.noise", f"noise level {a} must be >= 0")
    for p in sweep["dropout"]:
        if not 0 <= p < 1:
            _fail(path, "sweep.dropout", f"dropout {p} must lie in [0, 1)")
    for me in sweep["model_error"]:
        if not 0 <= me < 1:
            _fail(path, "sweep.model_error", f"model error {me} must lie in [0, 1)")
    from grid_models.io import load_case

    case = load_case("ieee39")
    _check_layouts(path, sweep["layout"], specs, case)
    suite = Suite(data.get("name", path.stem), path, data.get("description", ""), ds, ev, specs, sweep)
    _check_estimator_params(path, suite, case)
    return suite


def _check_layouts(path, layouts, specs, case):
    from grid_models.layouts import resolve_layout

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


def _check_params_table(path, where, name, params, known):
    """The estimator is known and every key of its ``params`` table is one of its
    hyperparameters; an ensemble's member tables likewise."""
    from estimators.registry import get_estimator_class

    if name not in known:
        _fail(path, f"{where}.name", f"unknown estimator {name!r} (known: {', '.join(sorted(known))})")
    if not isinstance(params, dict):
        _fail(path, f"{where}.params", "must be a table")
    allowed = get_estimator_class(name)._param_names()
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
            _check_params_table(path, member, m["name"], m.get("params", {}), known)


def _check_estimator_params(path, suite, case):
    """Build each estimator as its first cell will and check its hyperparameters' values, so that
    a wrong value fails now, naming the key, and not in every cell once the dataset is built."""
    from estimators.base import InvalidParameter

    from .runner import build_estimator

    cells = suite.cells()
    for i, spec in enumerate(suite.estimators):
        cell = next((c for c in cells if c.estimator is spec), None)
        if cell is None:
            continue
        try:
            build_estimator(cell, case).check_params()
        except InvalidParameter as exc:  # a single member table serves all members: its copies fail at [0]
            _fail(path, f"estimators[{i}].params.{exc.param}", str(exc))
        except (ValueError, TypeError, DsebenchError) as exc:
            _fail(path, f"estimators[{i}].params", str(exc))
