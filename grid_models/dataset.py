"""The fault-scenario dataset: drawing, batched simulation, storage, caching and loading.

The paper's dataset (preset ``paper``): 680 simulations over 15 network configurations (the
intact network and 14 single-line outages that keep it connected and solvable), a
three-phase fault on a line at a random point, cleared after 20 to 200 ms, 10 s each, the
fault at 1 s. Scenarios are drawn by a seeded generator: candidate k depends only on
(seed, k). Unstable candidates are flagged and, by default, skipped, so the dataset holds
the first ``n_scenarios`` stable candidates. The split is 80/10/10 by scenario.

On disk (a directory; readable without dsebench):

- ``X.npy``: float32, (n_scenarios, T, n_vars): the full state at every frame;
- ``t.npy``: float64, (T,): sample times in s;
- ``variables.csv``: name, kind, bus, generator, unit of each of the n_vars columns;
- ``scenarios.csv``: one row per scenario (configuration, faulted line, location,
  clearing time, trip, stable, candidate seed, split, ...);
- ``manifest.json``: the arguments, shapes, units, generator version, the sha256 of every
  file and a content hash; written last, so its presence means the dataset is complete.

Finished batches of candidates are kept in ``chunks/`` until the dataset is assembled, so
an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from dsebench import numerics

from .dynamics import Fault, GridModel
from .errors import DsebenchError
from .io.loader import load_case, resolve_case
from .pmu import PMUModel, measure
from .powerflow import PowerFlowError
from .simulate import Scenario, simulate, variable_table
from .storage import (Chunks, StoreCorrupt, atomic_write, build_lock, progress_bar, read_verified, save_npy,
                      sha256_file)

#: Bump when the simulator or the drawing of scenarios changes what a build produces.
GENERATOR_VERSION = "1"
FORMAT = "dsebench-dataset/1"


@dataclass(frozen=True)
class DatasetSpec:
    """Everything that determines a dataset's content."""

    case: str = "ieee39"
    n_scenarios: int = 680
    n_configurations: int = 15
    seed: int = 0
    duration: float = 10.0
    t_fault: float = 1.0
    clear_min: float = 0.02
    clear_max: float = 0.20
    location_min: float = 0.05
    location_max: float = 0.95
    trip_probability: float = 0.5
    fault_impedance: float = 1e-5
    rate: float = 50.0
    dt: float = 0.005
    pmu_tf: float = 0.05
    replace_unstable: bool = True
    split: tuple = (0.8, 0.1, 0.1)

    def validate(self) -> "DatasetSpec":
        if self.n_scenarios < 3:
            raise DsebenchError("a dataset needs at least 3 scenarios (one per split)")
        if self.n_configurations < 1:
            raise DsebenchError("n_configurations must be >= 1")
        if not 0 < self.clear_min < self.clear_max:
            raise DsebenchError("clearing times need 0 < clear_min < clear_max")
        if not self.t_fault + self.clear_max < self.duration:
            raise DsebenchError("the fault must be cleared before the end of the simulation")
        if abs(sum(self.split) - 1.0) > 1e-9 or min(self.split) <= 0:
            raise DsebenchError(f"split {self.split} must be three positive fractions summing to 1")
        return self


PRESETS = {
    "paper": DatasetSpec(),
    # tests and CI: the same code path, a few dozen scenarios, a few seconds to build
    "small": DatasetSpec(n_scenarios=40, n_configurations=4, duration=5.0),
    # the NPCC 140-bus, 48-machine system with the paper set's drawing (runs of 10 s, 15 configurations,
    # line faults cleared in 20-200 ms) and half its runs: 340 build in about a minute on 2 cores
    # (680 in 100 s), and every fit's SVD and every cell's loading scale with the runs (624 variables)
    "npcc": DatasetSpec(case="npcc", n_scenarios=340),
}


def case_fingerprint(case: str) -> str:
    """sha256 over the case's network and dynamic data files."""
    net, dyr = resolve_case(case)
    h = hashlib.sha256()
    for p in (net, dyr):
        if p is not None:
            h.update(Path(p).read_bytes())
    return h.hexdigest()


def spec_key(spec: DatasetSpec) -> str:
    # the float64 code path too (dsebench/numerics.py): an AVX-512 path computes other last bits, so a
    # process that took it (numpy imported before dsebench, DSEBENCH_NUMERICS=native) builds its own entry
    payload = json.dumps({"spec": asdict(spec), "case": case_fingerprint(spec.case),
                          "generator": GENERATOR_VERSION, "numerics": numerics.label()}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def default_dir(spec: DatasetSpec, preset: str | None = None) -> Path:
    root = Path(os.environ.get("DSEBENCH_DATA", Path.home() / ".cache" / "dsebench" / "datasets"))
    return root / f"{preset or 'custom'}-{spec_key(spec)[:12]}"


# ---- drawing --------------------------------------------------------------------------------
def eligible_outages(model: GridModel) -> list[str]:
    """Lines (not transformers) whose outage keeps the network connected and its power flow solvable."""
    out = []
    for name, br in zip(model.branch_names, model.case.branches):
        if br.transformer or not br.in_service:
            continue
        try:
            model.operating_point((name,))
        except (PowerFlowError, DsebenchError):
            continue
        out.append(name)
    return out


def choose_configurations(model: GridModel, spec: DatasetSpec) -> list[tuple]:
    """The intact network plus n_configurations - 1 distinct single-line outages, drawn with the seed."""
    lines = eligible_outages(model)
    k = spec.n_configurations - 1
    if k > len(lines):
        raise DsebenchError(f"only {len(lines)} single-line outages keep the network solvable; "
                            f"{spec.n_configurations} configurations asked for")
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0xC0F1]))
    picked = sorted(rng.choice(len(lines), size=k, replace=False)) if k else []
    return [()] + [(lines[i],) for i in picked]


def _connected_without(model: GridModel, outages: set) -> bool:
    from scipy.sparse.csgraph import connected_components

    from .network import make_ybus

    y = make_ybus(model._branch_case(frozenset(outages)))
    return connected_components(y != 0, directed=False)[0] == 1


def draw_candidate(model: GridModel, configs: list[tuple], spec: DatasetSpec, k: int):
    """Candidate scenario k: depends only on (seed, k). Returns (Scenario, table row)."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, k]))
    c = int(rng.integers(len(configs)))
    outages = configs[c]
    lines = [n for n, b in zip(model.branch_names, model.case.branches)
             if not b.transformer and b.in_service and n not in outages]
    line = lines[int(rng.integers(len(lines)))]
    location = float(rng.uniform(spec.location_min, spec.location_max))
    clear = float(rng.uniform(spec.clear_min, spec.clear_max))
    trip = bool(rng.random() < spec.trip_probability)
    if trip and not _connected_without(model, set(outages) | {line}):
        trip = False  # opening this line would island part of the grid: clear by removing the fault
    row = {"candidate": k, "configuration": c, "outage": outages[0] if outages else "",
           "fault_line": line, "location": location, "t_fault": spec.t_fault, "clear_s": clear, "trip": trip,
           "seed": f"{spec.seed}:{k}"}
    return scenario_from_row(row, spec.fault_impedance), row


def scenario_from_row(row, z_pu) -> Scenario:
    """The Scenario that a row of ``scenarios.csv`` describes (configurations have at most one outage)."""
    return Scenario(outages=(row["outage"],) if row["outage"] else (),
                    fault=Fault(branch=row["fault_line"], location=float(row["location"]), z_pu=z_pu),
                    t_fault=float(row["t_fault"]), t_clear=float(row["t_fault"]) + float(row["clear_s"]),
                    trip=bool(row["trip"]))


# ---- building ---------------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(case: str):
    _WORKER["model"] = GridModel(load_case(case))


def _simulate_chunk(spec: DatasetSpec, configs, start: int, stop: int):
    model = _WORKER.get("model") or GridModel(load_case(spec.case))
    drawn = [draw_candidate(model, configs, spec, k) for k in range(start, stop)]
    res = simulate(model, [s for s, _ in drawn], duration=spec.duration, rate=spec.rate, dt=spec.dt,
                   pmu_tf=spec.pmu_tf)
    rows = [dict(r, stable=bool(st), t_unstable=float(tu)) for (_, r), st, tu in
            zip(drawn, res.stable, res.t_unstable)]
    return start, stop, res.full_state().astype(np.float32), res.t, rows


def build_dataset(spec: DatasetSpec, out_dir=None, *, preset: str | None = None, n_jobs: int | None = None,
                  chunk_size: int = 96, progress: bool = True) -> "Dataset":
    """Build (or reuse) the dataset of ``spec`` in ``out_dir``; return it loaded.

    One process at a time builds a dataset (:func:`.storage.build_lock`): another that needs it
    waits, then loads what the first built."""
    spec.validate()
    out = Path(out_dir) if out_dir is not None else default_dir(spec, preset)
    with build_lock(out):
        return _build_dataset(spec, out, n_jobs, chunk_size, progress)


def _build_dataset(spec: DatasetSpec, out: Path, n_jobs, chunk_size: int, progress: bool) -> "Dataset":
    key = spec_key(spec)
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError:
            manifest = {}
        if manifest.get("key") == key:
            try:
                return load_dataset(out)
            except DatasetCorrupt:
                pass  # fall through: rebuild what is broken
        elif manifest.get("key"):
            raise DsebenchError(f"{out} holds a dataset built with other arguments; use another --out "
                                "or delete that directory")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    model = GridModel(load_case(spec.case))
    configs = choose_configurations(model, spec)
    chunks = Chunks(out)
    n_jobs = n_jobs or min(os.cpu_count() or 1, 8)

    done: dict[int, tuple] = {}
    bar = _progress(spec.n_scenarios, progress)

    def n_kept():
        rows = [r for s in sorted(done) for r in done[s][3]]
        return sum(r["stable"] for r in rows) if spec.replace_unstable else len(rows)

    next_start = 0
    pool = ProcessPoolExecutor(max_workers=n_jobs, initializer=_worker_init, initargs=(spec.case,)) \
        if n_jobs > 1 else None
    try:
        while True:
            missing = spec.n_scenarios - n_kept()
            if missing <= 0:
                break
            rate = max(0.5, n_kept() / max(1, sum(len(v[3]) for v in done.values()))) if done else 0.9
            want = int(np.ceil(missing / rate * 1.05)) if done else spec.n_scenarios
            ranges = []
            while want > 0:
                stop = next_start + min(chunk_size, max(want, 8))
                ranges.append((next_start, stop))
                want -= stop - next_start
                next_start = stop
            todo = []
            for start, stop in ranges:
                cached = chunks.load(start, stop)
                if cached is not None:
                    done[start] = (start, stop, cached[0], cached[2], cached[1])
                    bar.update(_kept(cached[2], spec))
                else:
                    todo.append((start, stop))
            if pool is None:
                results = (_simulate_chunk(spec, configs, a, b) for a, b in todo)
            else:
                results = pool.map(_simulate_chunk, [spec] * len(todo), [configs] * len(todo),
                                   [a for a, _ in todo], [b for _, b in todo])
            for start, stop, X, t, rows in results:
                chunks.save(start, stop, X, t, rows)
                done[start] = (start, stop, X, rows, t)
                bar.update(_kept(rows, spec))
            if next_start > 20 * spec.n_scenarios:
                raise DsebenchError("too many unstable scenarios: fewer than 1 in 20 candidates is stable")
    finally:
        if pool is not None:
            pool.shutdown()
        bar.close()

    keep_X, keep_rows, t = [], [], None
    for start in sorted(done):
        _, _, X, rows, t = done[start]
        for j, r in enumerate(rows):
            if len(keep_rows) < spec.n_scenarios and (r["stable"] or not spec.replace_unstable):
                keep_X.append(X[j])
                keep_rows.append(r)
    n_candidates = keep_rows[-1]["candidate"] + 1
    X = np.stack(keep_X)
    scen = pd.DataFrame(keep_rows)
    scen.insert(0, "scenario", np.arange(len(scen)))
    scen["configuration_name"] = [("out " + o) if o else "intact" for o in scen["outage"]]
    scen["split"] = _split(len(scen), spec)
    variables = pd.DataFrame(variable_table(model))
    _write_dataset(out, spec, key, X, np.asarray(t), variables, scen, configs,
                   n_candidates=n_candidates, build_s=time.perf_counter() - t_start)
    shutil.rmtree(chunks.dir, ignore_errors=True)
    return load_dataset(out)


def _kept(rows, spec):
    return sum(1 for r in rows if r["stable"] or not spec.replace_unstable)


def _split(n: int, spec: DatasetSpec) -> list[str]:
    """80/10/10 by scenario, shuffled with the seed; every split gets at least one scenario."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x5B117]))
    order = rng.permutation(n)
    n_val = max(1, int(round(spec.split[1] * n)))
    n_test = max(1, int(round(spec.split[2] * n)))
    labels = np.array(["train"] * n, dtype=object)
    labels[order[n - n_val - n_test: n - n_test]] = "val"
    labels[order[n - n_test:]] = "test"
    return list(labels)


class _Bar:
    """Counts kept scenarios up to the total (chunks may hold more candidates than needed)."""

    def __init__(self, total, bar):
        self.left, self.bar = total, bar

    def update(self, n):
        n = min(n, self.left)
        self.left -= n
        self.bar.update(n)

    def close(self):
        self.bar.close()


def _progress(total, enabled):
    return _Bar(total, progress_bar(total, enabled, unit="scenario", desc="simulating", leave=False))


UNITS = {"V": "p.u.", "theta": "deg", "f": "p.u. of nominal frequency", "omega": "p.u.", "delta": "deg",
         "psi1d": "p.u.", "psi1q": "p.u.", "psi2q": "p.u.", "psifd": "p.u."}


def _write_dataset(out: Path, spec, key, X, t, variables, scen, configs, *, n_candidates, build_s):
    files = {}
    for name, writer in (
        ("X.npy", lambda p: save_npy(p, X)),
        ("t.npy", lambda p: save_npy(p, t)),
        ("variables.csv", lambda p: variables.to_csv(p, index=False)),
        ("scenarios.csv", lambda p: scen.to_csv(p, index=False)),
    ):
        atomic_write(out / name, writer)
        files[name] = sha256_file(out / name)
    content = hashlib.sha256("".join(files[k] for k in sorted(files)).encode()).hexdigest()
    manifest = {
        "format": FORMAT,
        "generator_version": GENERATOR_VERSION,
        "key": key,
        "content_hash": content,
        "spec": asdict(spec),
        "case_sha256": case_fingerprint(spec.case),
        **numerics.describe(),
        "shape": {"X": list(X.shape), "t": list(t.shape)},
        "dtype": "float32",
        "axes": ["scenario", "time", "variable"],
        "rate_hz": spec.rate,
        "units": UNITS,
        "angle_reference": "synchronous frame at nominal frequency; 0 = the slack bus's power-flow angle",
        "configurations": [list(c) for c in configs],
        "n_candidates": n_candidates,
        "n_unstable_skipped": int(n_candidates - len(scen)) if spec.replace_unstable else 0,
        "split_counts": scen["split"].value_counts().to_dict(),
        "files": files,
        "build_seconds": round(build_s, 2),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write(out / "manifest.json", lambda p: Path(p).write_text(json.dumps(manifest, indent=2)))


# ---- loading --------------------------------------------------------------------------------
class DatasetCorrupt(StoreCorrupt):
    """A dataset file is missing or does not match the hash in its manifest."""


@dataclass
class Dataset:
    """A loaded dataset: ``X`` (n, T, n_vars) float32, ``t`` (T,), the variable and scenario tables."""

    path: Path
    X: np.ndarray
    t: np.ndarray
    variables: pd.DataFrame
    scenarios: pd.DataFrame
    manifest: dict

    @property
    def variable_names(self) -> list[str]:
        return list(self.variables["name"])

    @property
    def rate(self) -> float:
        return float(self.manifest["rate_hz"])

    def scenario_list(self) -> list[Scenario]:
        """Every scenario as the simulator's Scenario (events and topology), in the order of ``X``."""
        z = self.manifest["spec"]["fault_impedance"]
        return [scenario_from_row(r, z) for r in self.scenarios.to_dict("records")]

    def split_index(self, name: str) -> np.ndarray:
        if name not in ("train", "val", "test"):
            raise DsebenchError(f"unknown split {name!r} (train, val, test)")
        return np.flatnonzero(self.scenarios["split"].to_numpy() == name)

    def measurements(self, buses, pmu: PMUModel = PMUModel(), *, seed: int = 0, index=None,
                     f_nominal_hz: float = 60.0):
        """PMU measurements (n, T', 3k) and noise std (n, 3k) for the scenarios in ``index`` (default all)."""
        X = self.X if index is None else self.X[index]
        return measure(X, self.variable_names, buses, pmu, seed=seed, dataset_rate=self.rate,
                       f_nominal_hz=f_nominal_hz)


def load_dataset(path, verify: bool = True) -> Dataset:
    """Load a dataset directory; with ``verify`` every file's sha256 is checked against the manifest."""
    path = Path(path)
    manifest, X = read_verified(path, FORMAT, DatasetCorrupt, verify=verify)
    return Dataset(path, X, np.load(path / "t.npy"), pd.read_csv(path / "variables.csv", keep_default_na=False),
                   pd.read_csv(path / "scenarios.csv", keep_default_na=False), manifest)


def preset_spec(name: str, **overrides) -> DatasetSpec:
    if name not in PRESETS:
        raise DsebenchError(f"unknown dataset preset {name!r} ({', '.join(PRESETS)})")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
