"""Mismatch worlds: the grid is not the model.

A dataset's trajectories come from the nominal case, the very model every estimator is given.
A *world* re-simulates the scenarios of one split on grids whose parameters differ from the
nominal case: for each scenario its own grid, drawn by :func:`dsebench.grid_models.perturb.world_grid`
at a mismatch level m (machine inertia, damping, reactances and time constants, exciter and
governor gains and time constants, load powers and composition). The estimators still see only
the nominal case; the test trajectories are the true grid's.

``build_world(ds, m, seed=s, split="test")`` draws, for the scenario with dataset id k, the grid
of ``SeedSequence([s, 0x6121D, k, attempt])`` and simulates that scenario (same configuration,
fault, clearing, duration, rate, step and PMU filter as the dataset) on it. A draw whose power
flow or operating point fails, or whose scenario loses synchronism or blows up where the nominal
one did not, is redrawn with the next ``attempt`` and counted (at most 20 attempts). m = 0
simulates nothing: ``X`` is the dataset's rows bit for bit and every factor is 1.

The training and validation splits' worlds (a learned estimator's randomised designs,
``train_mismatch``) draw from ``SeedSequence([s, 0x7124A, k, attempt])`` instead: a second tag,
so that no training grid can share its entropy with a test world's, whatever the seeds
(:func:`world_entropy`).

On disk, ``<dataset>/worlds/<split>-m<m:g>-s<seed>/`` (readable without dsebench):

- ``X.npy``: float32 (n, T, n_vars), the dataset's variable order, rows in ``index`` order;
- ``grid_params.json``: the scenario ids, the number of draws of each, every drawn factor and
  load share (enough to rebuild each grid with :func:`dsebench.grid_models.perturb.apply_factors`) and
  the redrawn attempts with their reasons;
- ``manifest.json``: arguments, the dataset's content hash, shapes, the sha256 of every file and
  the world hash; written last, so its presence means the world is complete.

Finished scenarios are kept in ``chunks/`` until the world is assembled, so an interrupted build
resumes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .case import GridCase
from .dataset import Dataset, case_fingerprint
from .errors import DsebenchError
from .io.loader import load_case
from .perturb import apply_factors, check_mismatch, draw_factors, grid_model_for, world_grid
from .simulate import Scenario, simulate, variable_table
from .storage import (StoreCorrupt, atomic_write, build_lock, built_manifest, keyed_chunks, progress_bar,
                      read_verified, run_pool, save_npy, sha256_file)

FORMAT = "dsebench-world/1"
#: Bump when the drawing of grids or the simulation of a world changes what a build produces.
WORLD_VERSION = "1"
#: The second word of every world's SeedSequence entropy [seed, SEED_TAG, scenario id, attempt].
SEED_TAG = 0x6121D
#: the same word for the worlds of the training and validation splits (randomised designs)
TRAIN_SEED_TAG = 0x7124A
MAX_ATTEMPTS = 20


class WorldCorrupt(StoreCorrupt):
    """A world file is missing or does not match the hash in its manifest."""


@dataclass
class World:
    """The true-grid trajectories of one split: ``X`` (n, T, n_vars) float32, row i for dataset scenario ``index[i]``.

    ``factors[i]`` is the grid of row i (as :func:`dsebench.grid_models.perturb.world_grid` returns it);
    ``attempts[i]`` how many draws it took (1: the first was kept); ``n_redrawn`` the draws
    skipped over all rows; ``redraws`` each skipped draw with its reason.
    """

    path: Path
    X: np.ndarray
    index: np.ndarray
    factors: list
    attempts: np.ndarray
    mismatch: float
    seed: int
    split: str
    manifest: dict
    redraws: list = field(default_factory=list)
    _case: GridCase | None = field(default=None, repr=False)

    @property
    def n_redrawn(self) -> int:
        return int(np.sum(self.attempts - 1))

    @property
    def world_hash(self) -> str:
        return self.manifest["world_hash"]

    @property
    def variable_names(self) -> list[str]:
        return list(self.manifest["variables"])

    def nominal_case(self) -> GridCase:
        if self._case is None:
            self._case = load_case(self.manifest["case"])
        return self._case

    def grid_case(self, i: int) -> GridCase:
        """The perturbed GridCase of row i (dataset scenario ``index[i]``), rebuilt from the stored factors."""
        return apply_factors(self.nominal_case(), self.factors[i])

    def grid_model(self, i: int):
        """The GridModel of row i's true grid (per-bus ZIP loads included)."""
        return grid_model_for(self.grid_case(i), self.factors[i])

    def resimulate(self, i: int, ds: Dataset) -> np.ndarray:
        """Simulate row i again on its rebuilt grid: (T, n_vars) float32, equal to ``X[i]`` (an audit)."""
        scenario = ds.scenario_list()[int(self.index[i])]
        return simulate_on(self.grid_case(i), self.factors[i], scenario, self.manifest["simulation"])


def simulate_on(case: GridCase, factors: dict, scenario: Scenario, sim: dict):
    """One scenario on a perturbed grid: (T, n_vars) float32 (plus stable, finite with ``_flags``)."""
    return _simulate_flags(case, factors, scenario, sim)[0]


def _simulate_flags(case, factors, scenario, sim):
    model = grid_model_for(case, factors)
    with np.errstate(all="ignore"):
        res = simulate(model, [scenario], duration=sim["duration"], rate=sim["rate"], dt=sim["dt"],
                       pmu_tf=sim["pmu_tf"])
        X = res.full_state()[0].astype(np.float32)
    return X, bool(res.stable[0]), bool(res.finite[0]) and bool(np.isfinite(X).all())


# ---- one scenario (runs in a worker) ------------------------------------------------------
_CASES: dict = {}


def _nominal(name: str) -> GridCase:
    if name not in _CASES:
        _CASES[name] = load_case(name)
    return _CASES[name]


def world_entropy(seed: int, split: str, sid: int, attempt: int) -> list[int]:
    """The SeedSequence entropy of the grid drawn for dataset scenario ``sid`` of ``split``."""
    return [int(seed), SEED_TAG if split == "test" else TRAIN_SEED_TAG, int(sid), int(attempt)]


def _world_scenario(case_name: str, mismatch: float, seed: int, sid: int, scenario: Scenario, sim: dict,
                    require_stable: bool, split: str = "test"):
    """Draw grids for scenario ``sid`` until one simulates acceptably; (sid, X, factors, attempts, redraws, s)."""
    t0 = time.perf_counter()
    nominal = _nominal(case_name)
    redraws = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            case, factors = world_grid(nominal, mismatch, world_entropy(seed, split, sid, attempt))
            X, stable, finite = _simulate_flags(case, factors, scenario, sim)
        except (DsebenchError, np.linalg.LinAlgError) as exc:
            reason = f"{type(exc).__name__}: {exc}"
        else:
            if not require_stable or (stable and finite):
                return sid, X, factors, attempt + 1, redraws, time.perf_counter() - t0
            reason = "loss of synchronism" if finite else "numerical blow-up (non-finite)"
        redraws.append({"scenario": sid, "attempt": attempt, "reason": reason})
    raise DsebenchError(f"scenario {sid}: no acceptable grid in {MAX_ATTEMPTS} draws at mismatch {mismatch:g}, "
                        f"seed {seed} (last: {redraws[-1]['reason']}); lower the mismatch")


# ---- building -----------------------------------------------------------------------------
def world_dir(ds: Dataset, mismatch: float, seed: int = 0, split: str = "test") -> Path:
    return Path(ds.path) / "worlds" / f"{split}-m{float(mismatch):g}-s{seed}"


def world_key(ds: Dataset, mismatch: float, seed: int, split: str) -> str:
    payload = {"format": FORMAT, "version": WORLD_VERSION, "dataset": ds.manifest["content_hash"],
               "case": case_fingerprint(ds.manifest["spec"]["case"]), "mismatch": repr(float(mismatch)),
               "seed": int(seed), "split": split}
    if split != "test":  # the second tag's law (test worlds keep their keys: their builds stay valid)
        payload["seed_tag"] = TRAIN_SEED_TAG
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def build_world(ds: Dataset, mismatch: float, *, seed: int = 0, split: str = "test", n_jobs: int | None = None,
                progress: bool = False) -> World:
    """Build (or reuse) the mismatch world of ``split`` at level ``mismatch`` under ``ds.path/worlds``; return it.

    One process at a time builds a world (:func:`.storage.build_lock`): another that needs it waits,
    then loads what the first built."""
    m = check_mismatch(mismatch)
    with build_lock(world_dir(ds, m, int(seed), split)):
        return _build_world(ds, m, int(seed), split, n_jobs, progress)


def _build_world(ds: Dataset, m: float, seed: int, split: str, n_jobs, progress) -> World:
    index = ds.split_index(split)
    out = world_dir(ds, m, seed, split)
    key = world_key(ds, m, seed, split)
    old = built_manifest(out)
    if old.get("key") == key:
        try:
            return load_world(out)
        except WorldCorrupt:
            pass  # rebuild what is broken
    elif old.get("mismatch") is not None and float(old["mismatch"]) != m:
        raise DsebenchError(f"{out} holds the world of mismatch {old['mismatch']}, not {m!r} (the directory "
                            "name keeps 6 significant digits); use a mismatch that differs there")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    spec = ds.manifest["spec"]
    case_name = spec["case"]
    sim = {k: spec[k] for k in ("duration", "rate", "dt", "pmu_tf")}
    nominal = _nominal(case_name)
    from .dynamics import GridModel

    names = [r["name"] for r in variable_table(GridModel(nominal))]
    if names != ds.variable_names:
        raise DsebenchError(f"{ds.path}: the dataset's variables differ from the simulator's for case {case_name}")
    ids = [int(k) for k in index]
    sim_s: list[float] = []

    if m == 0.0:
        X = np.asarray(ds.X[index])
        ones = draw_factors(nominal, 0.0, [seed, SEED_TAG])
        factors = [json.loads(json.dumps(ones)) for _ in ids]
        attempts = [1] * len(ids)
        redraws: list = []
    else:
        results = _simulate_world(ds, out, key, m, seed, ids, case_name, sim, n_jobs, progress, split)
        X = np.stack([results[k][0] for k in ids])
        factors = [results[k][1] for k in ids]
        attempts = [results[k][2] for k in ids]
        redraws = [r for k in ids for r in results[k][3]]
        sim_s = [results[k][4] for k in ids if results[k][4] is not None]

    _write_world(out, ds, key, m, seed, split, ids, X, factors, attempts, redraws, names, sim,
                 build_s=time.perf_counter() - t_start, sim_s=sim_s)
    shutil.rmtree(out / "chunks", ignore_errors=True)
    return load_world(out)


def _simulate_world(ds, out, key, m, seed, ids, case_name, sim, n_jobs, progress, split="test"):
    """{scenario id: (X row, factors, attempts, redraws, seconds or None when resumed)}, chunks kept on disk."""
    chunks = keyed_chunks(out, key)
    scenarios = ds.scenario_list()
    stable = ds.scenarios["stable"].to_numpy().astype(bool) if "stable" in ds.scenarios else np.ones(len(scenarios),
                                                                                                     bool)
    results: dict = {}
    todo = []
    for k in ids:
        cached = chunks.load(k, k + 1)
        if cached is not None:
            row = cached[2][0]
            results[k] = (cached[0][0], row["factors"], row["attempts"], row["redraws"], None)
        else:
            todo.append(k)
    bar = progress_bar(len(ids), progress, unit="scenario", desc=f"world m={m:g}", leave=False)
    bar.update(len(ids) - len(todo))

    def done(res):
        k, X, factors, attempts, redraws, secs = res
        chunks.save(k, k + 1, X[None], ds.t, [{"scenario": k, "factors": factors, "attempts": attempts,
                                               "redraws": redraws}])
        results[k] = (X, factors, attempts, redraws, secs)
        bar.update(1)

    args = [(case_name, m, seed, k, scenarios[k], sim, bool(stable[k]), split) for k in todo]
    n_jobs = n_jobs or min(os.cpu_count() or 1, 8)
    try:
        if n_jobs <= 1 or len(todo) <= 1:
            for a in args:
                done(_world_scenario(*a))
        else:
            with ProcessPoolExecutor(max_workers=min(n_jobs, len(todo))) as pool:
                run_pool(pool, _world_scenario, args, done)
    finally:
        bar.close()
    return results


def _write_world(out, ds, key, m, seed, split, ids, X, factors, attempts, redraws, names, sim, *, build_s, sim_s):
    X = np.ascontiguousarray(X, dtype=np.float32)
    params = {"format": FORMAT, "mismatch": m, "seed": seed, "split": split, "case": ds.manifest["spec"]["case"],
              "seed_sequence": ["seed", SEED_TAG if split == "test" else TRAIN_SEED_TAG, "scenario", "attempt"],
              "scenarios": [{"scenario": k, "attempts": a, "factors": f} for k, a, f in zip(ids, attempts, factors)],
              "redraws": redraws}
    files = {}
    for name, writer in (("X.npy", lambda p: save_npy(p, X)),
                         ("grid_params.json", lambda p: Path(p).write_text(json.dumps(params, indent=1)))):
        atomic_write(out / name, writer)
        files[name] = sha256_file(out / name)
    world_hash = hashlib.sha256((key + "".join(files[k] for k in sorted(files))).encode()).hexdigest()
    manifest = {
        "format": FORMAT,
        "world_version": WORLD_VERSION,
        "key": key,
        "world_hash": world_hash,
        "mismatch": m,
        "seed": seed,
        "split": split,
        **world_provenance(ds, X, names, sim),
        "n_scenarios": len(ids),
        "n_attempts": int(sum(attempts)),
        "n_redrawn": int(sum(a - 1 for a in attempts)),
        "files": files,
        "build_seconds": round(build_s, 2),
        "seconds_per_scenario_median": round(float(np.median(sim_s)), 3) if sim_s else None,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write(out / "manifest.json", lambda p: Path(p).write_text(json.dumps(manifest, indent=2)))


def world_provenance(ds: Dataset, X: np.ndarray, names: list, sim: dict) -> dict:
    """The manifest entries every world shares: its case and dataset, how it was simulated, its array."""
    case = ds.manifest["spec"]["case"]
    return {"case": case, "case_sha256": case_fingerprint(case),
            "dataset": {"path": str(ds.path), "key": ds.manifest.get("key"), "content_hash": ds.manifest["content_hash"]},
            "simulation": sim, "shape": {"X": list(X.shape)}, "dtype": "float32",
            "axes": ["scenario", "time", "variable"], "variables": names}


# ---- loading ------------------------------------------------------------------------------
def load_world(path, verify: bool = True) -> World:
    """Load a world directory; with ``verify`` every file's sha256 is checked against the manifest."""
    path = Path(path)
    manifest, X = read_verified(path, FORMAT, WorldCorrupt, verify=verify, kind="world")
    params = json.loads((path / "grid_params.json").read_text())
    rows = params["scenarios"]
    return World(path=path, X=X, index=np.array([r["scenario"] for r in rows], dtype=int),
                 factors=[r["factors"] for r in rows], attempts=np.array([r["attempts"] for r in rows], dtype=int),
                 mismatch=float(manifest["mismatch"]), seed=int(manifest["seed"]), split=manifest["split"],
                 manifest=manifest, redraws=params.get("redraws", []))
