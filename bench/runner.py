"""Run a suite's cells: locally (one process or a pool) or on Dask; write each result as it finishes.

Every cell gets the same data as every other cell of its sweep point: the dataset's split,
measurements drawn with the cell's seed (noise and dropouts), the same test scenarios, and the
same metric code (:mod:`dsebench.bench.metrics`).

Fit once, score in many worlds: cells that differ only in their world (mismatch, events) share
one fit (:meth:`dsebench.bench.suite.Cell.fit_key`); the runner fits it once, saves it in
``OUT/fits/<store key>/`` (:func:`fit_store_key`: a later run that adds a world, or whose code
changed only where the fit does not import, loads it) and scores it in each
world: the test scenarios simulated on the perturbed grids of that mismatch
(:mod:`dsebench.grid_models.worlds`, built once before the cells run), and what the estimator is told of
each scenario's events (an :class:`dsebench.estimators.events.EventInfo` at the cell's level, never the
true scenario). A fit sees the training and validation data of the design model and no events.

A cell's result is written to ``OUT/cells/<key>.json`` the moment its group finishes
(atomically); a run that is stopped and started again does only the cells that are missing. Keys
hash the source code, not the commit, so a commit that changes only docs, tests or leaderboards
keeps every finished cell. A cell that raises is recorded with its error and the sweep goes on.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import shutil
import time
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

from dsebench.estimators.base import DEFAULT_PRECISION
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import DEFAULT_CHANNELS
from dsebench.grid_models.storage import atomic_write, progress_bar, save_npz

from .environment import code_version, environment
from .suite import Cell, Suite, build_estimator, layout_buses

_CACHE: dict = {}


def dataset_for(suite_dataset: dict):
    """Build (or reuse from the cache) the suite's dataset."""
    from dsebench.grid_models.dataset import build_dataset, preset_spec

    spec = preset_spec(suite_dataset.get("preset", "paper"), n_scenarios=suite_dataset.get("scenarios"),
                       seed=suite_dataset.get("seed"))
    key = repr(spec)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = build_dataset(spec, preset=suite_dataset.get("preset", "paper"), progress=False)
    return _CACHE[key]


def world_test_data(ds, mismatch: float, seed: int, test_idx, buses, pmu, *, f_nominal_hz: float = 60.0,
                    progress=False, simulator: str = "dsebench", channels: str = DEFAULT_CHANNELS):
    """The test trajectories X of the world (``simulator``, ``mismatch``), the PMU measurements Z
    of them, the world (None for the dataset itself) and which test scenarios it holds (``ok``:
    False where the world's simulator did not finish a scenario; those rows are left to the caller
    to drop, and their measurements are those of the dataset's row).

    The measurements are drawn over the whole dataset with the test rows replaced by the world's,
    so that at mismatch 0 every scenario gets exactly the noise it always had, and in any world
    the noise of a scenario does not depend on which world it is. ``channels`` ``"vtfi"``: the
    current channels follow (:func:`with_currents`), each test row's on the grid it ran on."""
    X_test, world, ok = _world_rows(ds, simulator, mismatch, seed, test_idx, progress)
    Z = measured_with(ds, [(np.asarray(test_idx)[ok], X_test[ok])], buses, pmu, seed, f_nominal_hz)
    if channels == "vtfi":
        replaced = []
        if world is not None:
            pos = {int(i): j for j, i in enumerate(world.index)}
            replaced = [(np.asarray(test_idx)[ok], world, [pos[int(i)] for i in np.asarray(test_idx)[ok]])]
        Z = with_currents(ds, Z, buses, pmu, seed, replaced)
    return X_test, Z[test_idx], world, ok


def measured_with(ds, replaced, buses, pmu, seed: int, f_nominal_hz: float) -> np.ndarray:
    """PMU measurements of every scenario of ``ds``, with the rows of each (rows, X) of ``replaced``
    taken from X (a world's trajectories) instead of the dataset. The noise is drawn over the whole
    dataset, so a scenario gets the noise it always has whichever grid it ran on."""
    from dsebench.grid_models.pmu import measure, pmu_columns

    cols = pmu_columns(ds.variable_names, buses)
    sub = np.asarray(ds.X)[:, :, cols]  # only the PMU channels of every scenario (a copy): the noise draws' shape
    for rows, X in replaced:
        sub[rows] = X[:, :, cols]
    Z, _ = measure(sub, [ds.variable_names[c] for c in cols], buses, pmu, seed=seed, dataset_rate=ds.rate,
                   f_nominal_hz=f_nominal_hz)
    return Z


def with_currents(ds, Z, buses, pmu, seed: int, replaced=()) -> np.ndarray:
    """``Z`` (n, T', 3k), the V, theta, f channels of every scenario of ``ds`` (:func:`measured_with`),
    with the ``vtfi`` current channels appended (n, T', 3k + 2c): the current phasor of every branch
    terminal at each PMU bus (:mod:`dsebench.grid_models.currents`), computed from the same
    trajectories' bus voltages on the design model, or, for the rows of each ``(rows, world,
    world rows)`` of ``replaced``, on the world's grid of each row; their errors drawn over the whole
    dataset from their own streams (the voltage channels are unchanged), a PMU's lost frames losing
    its currents too."""
    from dsebench.grid_models.currents import dataset_currents, lost_terminals, measure_terminal_currents

    key = ("currents", ds.manifest["content_hash"], tuple(int(b) for b in buses))
    if key not in _CURRENTS:
        _CURRENTS.clear()
        _CURRENTS[key] = dataset_currents(ds, buses)
    i_all, rows = _CURRENTS[key]
    if replaced:
        i_all = i_all.copy()
        for rows_idx, world, picks in replaced:
            i_all[np.asarray(rows_idx, dtype=int)] = dataset_currents(ds, buses, index=picks, world=world)[0]
    z_i, _ = measure_terminal_currents(i_all, pmu, seed=seed, dataset_rate=ds.rate,
                                       lost=lost_terminals(Z, buses, rows))
    return np.concatenate([Z, z_i], axis=2)


_CURRENTS: dict = {}  # the design currents of one dataset and layout (a cell's, then its group's)
_WORLDS: dict = {}


def _world(ds, simulator: str, mismatch: float, seed: int, progress=False, n_jobs=None):
    """The world object (kept for the process): a mismatch world, the andes world, or None (the dataset)."""
    if simulator == "dsebench" and not mismatch:
        return None
    key = (ds.manifest["content_hash"], simulator, float(mismatch), int(seed))
    if key not in _WORLDS:
        _WORLDS.clear()
        if simulator == "andes":
            from dsebench.grid_models.andes_world import build_andes_world

            _WORLDS[key] = build_andes_world(ds, split="test", n_jobs=n_jobs, progress=progress)
        elif simulator == "dsebench":
            from dsebench.grid_models.worlds import build_world

            _WORLDS[key] = build_world(ds, float(mismatch), seed=int(seed), split="test", n_jobs=n_jobs,
                                       progress=progress)
        else:
            raise DsebenchError(f"unknown simulator {simulator!r}")
    return _WORLDS[key]


def _world_rows(ds, simulator, mismatch, seed, test_idx, progress=False):
    """(X (n, T, n_vars) float64 of the test scenarios in the world, the world, ok (n,) bool)."""
    world = _world(ds, simulator, mismatch, seed, progress)
    if world is None:
        return np.asarray(ds.X[test_idx], dtype=np.float64), None, np.ones(len(test_idx), bool)
    pos = {int(i): j for j, i in enumerate(world.index)}
    missing = [int(i) for i in test_idx if int(i) not in pos]
    if missing:
        raise DsebenchError(f"the {simulator} world at {world.path} lacks test scenarios {missing[:5]}")
    rows = [pos[int(i)] for i in test_idx]
    failed = getattr(world, "failed", None)
    ok = ~np.asarray(failed)[rows] if failed is not None else np.ones(len(rows), bool)
    return np.asarray(world.X[rows], dtype=np.float64), world, ok


def run_group(cells, suite_dataset: dict, evaluation: dict, out_dir: str, env: dict | None = None) -> list[dict]:
    """Fit once (or load the saved fit) and score in the world of every cell of ``cells``, which
    share one fit key. Never raises: errors become each row's status. ``env``: the run's
    environment, taken once when the run starts (a worker that took its own later would record a
    commit made during the run, not the one whose code it imported)."""
    env = env if env is not None else environment()
    import warnings

    from scipy.linalg import LinAlgWarning

    rows = []
    state: dict = {}
    for cell in cells:
        t_start = time.perf_counter()
        row = dict(cell.identity())
        try:
            with warnings.catch_warnings():
                # filterpy inverts near-singular innovation covariances of weakly observable layouts;
                # the filter's own divergence accounting judges the result, the warning only floods the log
                warnings.simplefilter("ignore", LinAlgWarning)
                result = _run(cell, suite_dataset, evaluation, Path(out_dir), state)
            row.update(result)
            row["status"] = "skipped" if result.get("status_detail", "").startswith("skipped") else "ok"
            row["error"] = ""
        except Exception as exc:  # a failing cell is recorded, the sweep goes on
            row["status"] = "error"
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["traceback"] = traceback.format_exc(limit=6)
        row["cell_seconds"] = time.perf_counter() - t_start
        row.update({f"env_{k}": v for k, v in env.items()})
        rows.append(row)
    return rows


def _fitted(cell, suite_dataset, evaluation, out_dir: Path, state: dict):
    """The fitted estimator of the cell's fit key: kept from the group's previous cell, loaded from
    ``OUT/fits/KEY`` where a run saved it, or fitted now (and saved)."""
    ds = dataset_for(suite_dataset)
    fit_key = cell.fit_key(ds.manifest["content_hash"], code_version())
    if state.get("key") == fit_key:
        if "error" in state:  # the group's fit failed: each of its cells reports that error
            raise state["error"]
        return state
    try:
        return _fit_now(cell, ds, fit_key, evaluation, out_dir, state)
    except Exception as exc:
        state.clear()
        state.update(key=fit_key, error=exc)
        raise


def _fit_now(cell, ds, fit_key, evaluation, out_dir, state):
    from dsebench.estimators.base import Problem, Trajectories
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.pmu import PMUModel

    case = load_case(ds.manifest["spec"]["case"])
    buses = layout_buses(cell.layout, case)
    est = build_estimator(cell, case)
    grid = GridModel(case) if "grid_model" in est.needs else None
    problem = Problem(tuple(buses), tuple(problem_channels(case, buses, cell.channels)), tuple(ds.variable_names),
                      tuple(ds.variables["unit"]), 1.0 / ds.rate, cell.noise, cell.dropout, grid,
                      cell.noise_model or None)
    pmu = PMUModel(alpha=cell.noise, dropout=cell.dropout, error_model=cell.noise_model or None)
    state.clear()
    state.update(key=fit_key, ds=ds, case=case, buses=buses, problem=problem, pmu=pmu, est=est, fit_s=np.nan,
                 skip=est.skip_reason(problem))
    if state["skip"]:
        return state
    Z, X = training_data(ds, buses, pmu, cell.seed, float(case.frequency_hz), cell.estimator.train_mismatch,
                         cell.channels)

    def part(name):  # no events: a fit must not depend on the world it will be scored in
        idx = ds.split_index(name)
        return Trajectories(Z[idx], X[idx], None)

    train, val = part("train"), part("val")
    store = fit_store_key(cell, est, problem, train, val)
    state["store"] = store
    fit_dir = out_dir / "fits" / store
    if (fit_dir / "estimator.json").exists():
        try:
            state["est"] = type(est).load(fit_dir, grid)  # (a class from a file is found by its own class)
            saved = json.loads((fit_dir / "fit.json").read_text())
            state["fit_s"], state["fit_code"] = saved["fit_s"], saved.get("code_version", "")
            return state
        except Exception:  # an unreadable saved fit is refitted
            shutil.rmtree(fit_dir, ignore_errors=True)
    t0 = time.perf_counter()
    est.fit(problem, train, val, seed=cell.seed)
    state["fit_s"], state["fit_code"] = time.perf_counter() - t0, code_version()
    _save_fit(est, fit_dir, state["fit_s"])
    return state


def problem_channels(case, buses, channels: str = DEFAULT_CHANNELS) -> list[str]:
    """The names of the PMU channels of ``buses`` in the channel set ``channels``: V, theta, f of
    each bus in order, then (``"vtfi"``) the Ire, Iim of each branch terminal at each bus
    (:func:`dsebench.grid_models.currents.branches_at`'s order)."""
    from dsebench.grid_models.pmu import channel_names, check_channels

    names = channel_names(buses)
    if check_channels(channels) == "vtfi":
        from dsebench.grid_models.currents import branches_at, current_channel_names
        from dsebench.grid_models.dynamics import GridModel

        names += current_channel_names(branches_at(GridModel(case), buses))
    return names


def fit_store_key(cell: Cell, est, problem, train, val) -> str:
    """Where a fit is saved, ``OUT/fits/KEY``: a hash of what the fit depends on, and of nothing else,
    so that a saved fit outlives changes to code it does not run (a filter's, the scoring's).

    It covers the estimator's name and hyperparameters (the cell's ``fit_key`` payload without the
    code version); the source its classes import (:func:`import_closure` of the estimator's class
    and of every estimator among its hyperparameters): their files under ``estimators/`` (and a
    plugin's own file), and under ``grid_models/`` too, with the case data and the model kernel,
    where the estimator is given the grid model; the problem (layout, channels, variables, frame
    step, PMU errors); and the bytes of its training and validation data, so that any change to how
    the data are simulated or measured gives a new key."""
    from dsebench.estimators.base import GRID_MODEL

    from .environment import CASE_DATA, ROOT, _model_kernel, files_hash

    files = _estimator_files(est)
    if files is None:  # a class with no file to read (defined interactively): the whole source tree
        h = hashlib.sha256(json.dumps([cell.fit_key("", code_version()), "no source"]).encode())
        _hash_data(h, train, val)
        return h.hexdigest()[:20]
    given_grid = GRID_MODEL in est.needs
    if given_grid:
        files += [f for f in (ROOT / CASE_DATA).rglob("*") if f.is_file() and "__pycache__" not in f.parts]
    else:  # not given the grid: its fit sees the grid only through the data, hashed below
        files = [f for f in files if not f.is_relative_to(ROOT / "grid_models")]
    h = hashlib.sha256()
    h.update(json.dumps({"estimator": cell.estimator.key(), "layout": cell.layout, "noise": cell.noise,
                         "noise_model": cell.noise_model, "dropout": cell.dropout, "seed": cell.seed,
                         "problem": [problem.layout, problem.channels, problem.variables, problem.units,
                                     problem.dt, problem.noise_alpha, problem.dropout, problem.noise_model],
                         "code": files_hash(files), "kernel": _model_kernel() if given_grid else ""},
                        sort_keys=True, default=str).encode())
    _hash_data(h, train, val)
    return h.hexdigest()[:20]


def _hash_data(h, train, val) -> None:
    """Feed ``h`` the dtype, shape and bytes of the training and validation arrays (Z, X)."""
    for part in (train, val):
        for a in (part.Z, part.X):
            a = np.ascontiguousarray(a)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(memoryview(a).cast("B"))


def _estimator_files(est) -> list | None:
    """The source files the classes of ``est`` import (:func:`import_closure` of each class's file and
    of every estimator among its hyperparameters), or None where a class has no file to read."""
    from .environment import import_closure

    sources = [_source_file(c) for c in _estimator_classes(est)]
    return None if None in sources else import_closure(sources)


_CELL_CODE: dict = {}


def cell_code_version(cell: Cell, case) -> str:
    """What invalidates a finished cell (``OUT/cells/KEY.json``), and nothing else, so that it outlives
    changes to code it does not run: another estimator's, the boards' rendering.

    It is the package version and a hash of: the code every cell runs whatever its estimator
    (:func:`~dsebench.bench.environment.scoring_files`: the runner's import closure, which holds the
    suite, the metrics, the PMU model, the simulator and its worlds, the estimator base class, and the
    case data); the source the estimator's classes import (:func:`_estimator_files`, grid_models/
    included where they import it); and the model kernel. Where the estimator cannot be built or a
    class has no file to read, the whole source tree (:func:`code_version`)."""
    from .environment import _model_kernel, files_hash, package_version, scoring_files

    spec = cell.estimator.key()
    if spec not in _CELL_CODE:
        try:
            files = _estimator_files(build_estimator(cell, case))
        except Exception:  # the cell will report why it cannot be built; key it by the whole tree
            files = None
        if files is None:
            _CELL_CODE[spec] = code_version()
        else:
            kernel = _model_kernel()
            _CELL_CODE[spec] = (f"{package_version()}+cell.{files_hash(set(files) | set(scoring_files()))[:16]}"
                                + ("" if kernel == "numba" else f".{kernel}-model"))
    return _CELL_CODE[spec]


def _source_file(cls) -> str | None:
    try:
        return inspect.getsourcefile(cls)
    except (TypeError, OSError):
        return None


def _estimator_classes(est):
    """The classes of ``est`` and of every estimator among its hyperparameters (a search's
    estimator, an ensemble's members), at any depth."""
    from dsebench.estimators.base import Estimator

    yield type(est)
    for v in est.get_params().values():
        for item in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(item, Estimator):
                yield from _estimator_classes(item)


def training_data(ds, buses, pmu, seed: int, f_nominal_hz: float, train_mismatch: float = 0.0,
                  channels: str = DEFAULT_CHANNELS):
    """(Z, X) of every scenario, from which a fit takes its training and validation rows.

    ``train_mismatch`` 0: the dataset's own trajectories (the design model). Above 0 (randomised
    designs): the training and validation scenarios' rows come from the worlds of those splits at
    that mismatch, each scenario on its own drawn grid (:func:`dsebench.grid_models.worlds.world_entropy`:
    their seeds never meet a test world's); the test rows stay the dataset's, and no fit uses them.
    The measurements are drawn as :func:`world_test_data` draws them (:func:`measured_with`, and
    :func:`with_currents` for ``channels`` ``"vtfi"``)."""
    if not train_mismatch:
        Z, _ = ds.measurements(buses, pmu, seed=seed, f_nominal_hz=f_nominal_hz)
        if channels == "vtfi":
            Z = with_currents(ds, Z, buses, pmu, seed)
        return Z, np.asarray(ds.X, dtype=np.float64)
    from dsebench.grid_models.worlds import build_world

    worlds = [build_world(ds, float(train_mismatch), seed=int(seed), split=split) for split in ("train", "val")]
    X = np.array(ds.X, dtype=np.float64)
    for w in worlds:
        X[w.index] = w.X
    Z = measured_with(ds, [(w.index, w.X) for w in worlds], buses, pmu, seed, f_nominal_hz)
    if channels == "vtfi":
        Z = with_currents(ds, Z, buses, pmu, seed, [(w.index, w, None) for w in worlds])
    return Z, X


def _save_fit(est, fit_dir: Path, fit_s: float) -> None:
    """Save the fitted estimator whole or not at all (a temporary directory, then renamed)."""
    tmp = fit_dir.with_name(fit_dir.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        est.save(tmp)
        (tmp / "fit.json").write_text(json.dumps({"fit_s": fit_s, "code_version": code_version()}))
        shutil.rmtree(fit_dir, ignore_errors=True)
        os.replace(tmp, fit_dir)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # not saved: a later run fits again


def _delay(evaluation) -> int:
    return int(evaluation.get("breaker_delay", 0))


def _run(cell: Cell, suite_dataset, evaluation, out_dir: Path, state: dict) -> dict:
    from dsebench.bench.metrics import noise_floor, recovery, summary
    from dsebench.estimators.base import Trajectories
    from dsebench.estimators.events import EventInfo

    st = _fitted(cell, suite_dataset, evaluation, out_dir, state)
    if st["skip"]:
        return {"status_detail": f"skipped: {st['skip']}"}
    ds, est, problem = st["ds"], st["est"], st["problem"]
    write_curve(out_dir, st["key"], est)
    scen = ds.scenario_list()
    test_idx = ds.split_index("test")
    cap = int(evaluation.get("test_scenarios", 0))
    if cap:
        test_idx = test_idx[:cap]
    X_test, Z_test, world, ok = world_test_data(ds, cell.mismatch, cell.seed, test_idx, st["buses"], st["pmu"],
                                                f_nominal_hz=float(st["case"].frequency_hz),
                                                simulator=cell.simulator, channels=cell.channels)
    n_world_failed = int((~ok).sum())  # scenarios the world's simulator did not finish: counted, not scored
    test_idx, X_test, Z_test = np.asarray(test_idx)[ok], X_test[ok], Z_test[ok]
    if not len(test_idx):
        raise DsebenchError(f"the {cell.simulator} world finished none of the {n_world_failed} test scenarios")
    told = [EventInfo.from_scenario(scen[i], cell.events, delay_frames=_delay(evaluation), dt=problem.dt)
            for i in test_idx]
    test = Trajectories(Z_test, X_test, told)
    t0 = time.perf_counter()
    run = est.run_streams(test.Z, test.events)  # the estimates, with each stream's failures
    X_hat = run.X
    est_s = time.perf_counter() - t0
    kinds = list(ds.variables["kind"])
    # variables the world's simulator has no counterpart for are scored as missing: left out, counted
    mapped = _mapped(world, problem.variables)
    metrics = summary(test.X[:, :, mapped], X_hat[:, :, mapped], [problem.variables[j] for j in mapped],
                      [kinds[j] for j in mapped], measured=problem.channels)
    clear_frame = np.array([int(np.floor(scen[i].t_clear / problem.dt + 1e-9)) + 1 for i in test_idx])
    rec = recovery(test.X[:, :, mapped], X_hat[:, :, mapped], np.minimum(clear_frame, X_hat.shape[1] - 1),
                   problem.dt, floor=noise_floor([kinds[j] for j in mapped], cell.noise_model or None,
                                                 float(st["case"].frequency_hz)))
    fails = [f for stream in run.failures for f in stream]
    diverged = sum(1 for f in fails if f.get("kind") == "diverged")
    p50, p99 = step_latency(est, test, int(evaluation.get("latency_steps", 100)))
    samples = out_dir / "samples"
    samples.mkdir(parents=True, exist_ok=True)
    key = cell.key(ds.manifest["content_hash"], cell_code_version(cell, st["case"]), evaluation)
    table, sums, by_phase = scenario_scores(test.X[:, :, mapped], X_hat[:, :, mapped], [kinds[j] for j in mapped],
                                            [scen[i] for i in test_idx], test_idx, problem.dt)
    write_scenario_scores(out_dir, key, cell.identity(), table, sums, rec["per_scenario"], run.failures)
    atomic_write(samples / f"{key}.npz", lambda p: save_npz(p, x_hat=X_hat[0].astype(np.float32),
                                                          x_true=test.X[0].astype(np.float32),
                                                          z=test.Z[0].astype(np.float32)))
    n_test = len(test_idx)
    n_lost = int(rec["lost_track"])
    return {**metrics, "fit_s": st["fit_s"], "estimate_s": est_s, "latency_p50_ms": p50, "latency_p99_ms": p99,
            "n_test_scenarios": n_test, "n_vars": len(mapped), "diverged": diverged, "diverged_share": diverged / n_test,
            "lost_track": n_lost, "lost_track_share": n_lost / n_test,
            "failed": diverged + n_lost, "failed_share": (diverged + n_lost) / n_test,
            "recover_median_s": rec["recover_median_s"], "recover_p90_s": rec["recover_p90_s"],
            "recovered_share": rec["recovered_share"], "world_hash": world.world_hash if world is not None else "",
            "world_redrawn": int(world.n_redrawn) if world is not None else 0,
            "world_failed": n_world_failed, "world_unmapped": len(problem.variables) - len(mapped),
            "train_precision": DEFAULT_PRECISION, **est.layout_diagnostics(), **est.fit_info(),
            "uses_grid_model": "grid_model" in est.needs,
            "n_pmus": len(st["buses"]), "dataset_hash": ds.manifest["content_hash"], "code_version": code_version(),
            "cell_code_version": cell_code_version(cell, st["case"]), "fit_key": cell.fit_key(ds.manifest["content_hash"], code_version()), "key": key,
            "fit_store_key": st["store"], "fit_code_version": st["fit_code"],
            "test_scenario_ids": json.dumps([int(i) for i in test_idx]), **by_phase, "status_detail": ""}


CURVES = "curves"  # OUT/curves/FIT_KEY.csv: the learning curve of a fit that trains in epochs


def write_curve(out_dir: Path, fit_key: str, est) -> None:
    """Keep the fit's learning curve (once per fit, whichever of its cells runs first)."""
    path = Path(out_dir) / CURVES / f"{fit_key}.csv"
    if path.exists():
        return
    # an ensemble keeps one curve per member (column "member"); any other fit has one, or none
    curves = est.member_curves() if hasattr(est, "member_curves") else [(None, est.learning_curve())]
    frames = [c.to_frame().assign(member=i if i is not None else pd.NA) for i, c in curves if c is not None]
    if not frames:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: pd.concat(frames, ignore_index=True).to_csv(p, index=False))


def read_curves(results_dir, df: pd.DataFrame) -> pd.DataFrame | None:
    """The learning curves of the fits behind the cells of ``df`` (by ``fit_key``), with each fit's
    estimator label, layout and noise; None where there are none."""
    d = Path(results_dir) / CURVES
    if not d.is_dir() or "fit_key" not in df.columns:
        return None
    parts = []
    for key, rows in df[df["fit_key"].notna()].groupby("fit_key", sort=False):
        path = d / f"{key}.csv"
        if path.exists():
            r = rows.iloc[0]
            parts.append(pd.read_csv(path).assign(fit_key=key, estimator=r["estimator"], layout=r["layout"],
                                                  noise=r.get("noise"), noise_model=r.get("noise_model"),
                                                  seed=r.get("seed")))
    return pd.concat(parts, ignore_index=True) if parts else None


SCORES = "scores"  # OUT/scores/KEY.parquet (the long per-scenario table) and KEY.npz (its pooled sums)


def scenario_scores(X, X_hat, kinds, scenarios, ids, dt) -> tuple:
    """(long per-scenario table, per-scenario sums over all frames, the pooled scores of each phase)
    of one estimate: the table has one row per (scenario, span: all frames and each phase of
    :data:`~dsebench.bench.metrics.PHASES`); the phases come from each scenario's own fault and
    clearing times. The pooled phase scores go into the cell's row (``phase_l2rel_fault_on``, ...)."""
    from dsebench.bench.metrics import PHASES, phase_frames, phase_masks, pooled, scenario_sums, scenario_table

    T = np.asarray(X).shape[1]
    bounds = phase_frames([sc.t_fault if sc.fault is not None else None for sc in scenarios],
                          [sc.t_clear for sc in scenarios], dt, T)
    table = scenario_table(X, X_hat, kinds, bounds, ids)
    masks = phase_masks(bounds, T)
    by_phase = {}
    for ph in PHASES:
        sc = pooled(scenario_sums(X, X_hat, masks[ph]), kinds, phase=True)
        by_phase[f"phase_l2rel_{ph}"] = sc["l2rel"]
        by_phase[f"phase_l2rel_dx_{ph}"] = sc["l2rel_dx"] if ph != "pre_fault" else float("nan")
    sums = scenario_sums(X, X_hat)
    sums = {"ids": np.asarray(ids, dtype=int), "kinds": np.asarray(kinds), **{k: sums[k] for k in ("e2", "x2", "dx2", "n")}}
    return table, sums, by_phase


def write_scenario_scores(out_dir: Path, key: str, identity: dict, table, sums, per_scenario=None,
                          failures=None) -> None:
    """Keep a cell's per-scenario scores beside its row: ``OUT/scores/KEY.parquet`` (the long table,
    labelled with the cell's identity and key, the failure rules' verdicts on its "all" rows) and
    ``OUT/scores/KEY.npz`` (the sums the pooled scores and their intervals are recomputed from)."""
    table = table.copy()
    for k, v in identity.items():
        table[k] = v
    table["key"] = key
    all_rows = table["phase"] == "all"
    if per_scenario is not None:
        for name in ("lost_track", "time_to_recover_s", "ratio"):
            table.loc[all_rows, name] = np.asarray(per_scenario[name], dtype=float)
    if failures is not None:
        table.loc[all_rows, "diverged"] = [float(any(f.get("kind") == "diverged" for f in fs)) for fs in failures]
    d = Path(out_dir) / SCORES
    d.mkdir(parents=True, exist_ok=True)
    atomic_write(d / f"{key}.npz", lambda p: save_npz(p, **sums))
    atomic_write(d / f"{key}.parquet", lambda p: table.to_parquet(p, index=False))


def read_scenario_sums(out_dir, key: str) -> dict | None:
    """The per-scenario sums a cell kept (``ids``, ``kinds``, ``e2``, ``x2``, ``dx2``, ``n``), or None."""
    path = Path(out_dir) / SCORES / f"{key}.npz"
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _mapped(world, variables) -> list[int]:
    """The columns of ``variables`` the world has values for (all but its ``unmapped``)."""
    gone = set(getattr(world, "unmapped", None) or ())
    return [j for j, v in enumerate(variables) if v not in gone]


def step_latency(est, test, steps):
    """p50/p99 of one streaming step (ms), on the first test scenario."""
    if steps <= 0:
        return np.nan, np.nan
    z = test.Z[0]
    state = est.init_state(test.events[0])
    times = []
    for t in range(min(steps + 1, len(z))):
        t0 = time.perf_counter()
        state, _ = est.step(state, z[t])
        times.append(time.perf_counter() - t0)
    times = np.array(times[1:] or times) * 1e3
    return float(np.percentile(times, 50)), float(np.percentile(times, 99))


# ---- the sweep --------------------------------------------------------------------------------
SELECT_KEYS = ("estimator", "layout", "channels", "noise", "noise_model", "dropout", "simulator", "mismatch", "events", "seed")


def select(cells, only: str | None):
    """``only``: "estimator=ukf,layout=A5" (a key may repeat: estimator=ukf,estimator=ekf)."""
    if not only:
        return cells
    wanted: dict[str, set] = {}
    for part in only.split(","):
        if "=" not in part:
            raise DsebenchError(f"--only {only!r}: give key=value pairs, e.g. estimator=ukf,layout=A5")
        k, v = (s.strip() for s in part.split("=", 1))
        if k not in SELECT_KEYS:
            raise DsebenchError(f"--only: unknown key {k!r} ({', '.join(SELECT_KEYS)})")
        wanted.setdefault(k, set()).add(v)

    def match(c):
        ident = c.identity()
        for k, vs in wanted.items():
            val = ident[k] if k != "estimator" else None
            if k == "estimator":
                if c.estimator.label not in vs and c.estimator.name not in vs:
                    return False
            elif str(val) not in vs and not (isinstance(val, float) and any(_float_eq(val, v) for v in vs)):
                return False
        return True

    out = [c for c in cells if match(c)]
    if not out:
        raise DsebenchError(f"--only {only!r} selects no cell")
    return out


def _float_eq(a, b):
    try:
        return abs(float(b) - a) < 1e-12
    except ValueError:
        return False


def run_suite(suite: Suite, out_dir, *, only=None, jobs: int = 1, executor: str = "local", scheduler=None,
              resume: bool = False, progress: bool = True) -> pd.DataFrame:
    """Run the suite's missing cells; fit each fit point once and score it in all its worlds."""
    out = Path(out_dir)
    cells_dir = out / "cells"
    cells = select(suite.cells(), only)
    ds = dataset_for(suite.dataset)
    from dsebench.grid_models.io import load_case

    case = load_case(ds.manifest["spec"]["case"])
    keys = {c: c.key(ds.manifest["content_hash"], cell_code_version(c, case), suite.evaluation) for c in cells}
    # cells are keyed by their content (estimator, data, axes, world, seed, and the source they run:
    # cell_code_version): a cell already in OUT is exactly this computation, so a second run (or one
    # after an interruption, or after a commit that changed only docs, tests or code the cell does
    # not run) only does what is missing
    done = {p.stem for p in cells_dir.glob("*.json")} if cells_dir.exists() else set()
    cells_dir.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells if keys[c] not in done]
    _build_worlds(ds, todo, jobs, progress)
    groups: dict[str, list] = {}
    for c in todo:  # one job per fit: the fit, then every world it is scored in
        groups.setdefault(c.fit_key(ds.manifest["content_hash"], code_version()), []).append(c)
    bar = _bar(len(cells), len(cells) - len(todo), progress)

    def store(rows, group):
        for row, cell in zip(rows, group):
            atomic_write(cells_dir / f"{keys[cell]}.json", lambda p: Path(p).write_text(json.dumps(_plain(row))))
            bar.update(1)

    env = environment()  # now, in this process: the commit and state whose code the run imported
    args = (suite.dataset, suite.evaluation, str(out), env)
    work = list(groups.values())
    try:
        if executor == "dask":
            _run_dask(work, args, store, jobs, scheduler)
        elif jobs > 1:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=jobs, initializer=_share_cores, initargs=(jobs,)) as pool:
                futures = {pool.submit(run_group, g, *args): g for g in work}
                for fut in as_completed(futures):
                    store(fut.result(), futures[fut])
        elif executor == "local":
            for g in work:
                store(run_group(g, *args), g)
        else:
            raise DsebenchError(f"unknown executor {executor!r} (local, dask)")
    finally:
        bar.close()
    floor_keys = write_floors(suite, cells, ds, cells_dir, env)
    return collect(out, suite, keys=set(keys.values()) | floor_keys)


# ---- floors -------------------------------------------------------------------------------------
FLOOR_NAME = "svd_floor"


def suite_energies(suite: Suite, case=None) -> list[float]:
    """Every SVD energy eta an estimator of the suite uses (its own, a member's, a search's grid)."""
    from dsebench.grid_models.io import load_case

    case = case if case is not None else load_case("ieee39")
    found: set[float] = set()

    def walk(est):
        params = est.get_params()
        if "energy" in params:
            found.update(float(v) for v in (params["energy"] if isinstance(params["energy"], (list, tuple))
                                            else [params["energy"]]))
        for v in params.values():
            for m in (v if isinstance(v, (list, tuple)) else [v]):
                if hasattr(m, "get_params"):
                    walk(m)
        if isinstance(params.get("grid"), dict) and "energy" in params["grid"]:
            found.update(float(v) for v in params["grid"]["energy"])

    firsts = {}
    for c in suite.cells():  # one cell per estimator spec (specs hold dicts: keyed by identity)
        firsts.setdefault(id(c.estimator), c)
    for cell in firsts.values():
        walk(build_estimator(cell, case))
    return sorted(found)


#: the row that scores dsebench's own trajectory in another simulator's world: the sim-to-sim gap
SIM_GAP_NAME = "sim_gap"
SIM_GAP_LABEL = "dsebench's own trajectory (sim-to-sim gap)"


def sim_gap_arrays(ds, world, ids):
    """(the world's truth, dsebench's own trajectories, the variables the world has) of the dataset
    scenarios ``ids``: the two sides of the sim-to-sim gap, over those variables."""
    mapped = _mapped(world, list(ds.variable_names))
    pos = {int(i): j for j, i in enumerate(world.index)}
    truth = np.asarray(world.X[[pos[int(i)] for i in ids]], dtype=np.float64)[:, :, mapped]
    own = np.asarray(ds.X[np.asarray(ids)], dtype=np.float64)[:, :, mapped]
    return truth, own, mapped


def sim_gap(ds, world, ids) -> dict:
    """The sim-to-sim gap: dsebench's own trajectories of the dataset scenarios ``ids`` scored as an
    estimate of ``world``'s (another simulator's), over the variables the world has."""
    from .metrics import summary

    names, kinds = list(ds.variable_names), list(ds.variables["kind"])
    truth, own, mapped = sim_gap_arrays(ds, world, ids)
    return summary(truth, own, [names[j] for j in mapped], [kinds[j] for j in mapped])


def write_floors(suite: Suite, cells, ds, cells_dir: Path, env: dict | None = None) -> set[str]:
    """The SVD floor of every eta the suite uses, in every world and at every sweep point of the
    cells run (its value depends only on the world's test states; it is repeated so that every
    table holds it). Written beside the cells as ``floor-<key>.json``; returns their keys.

    In a world made by another simulator, also the sim-to-sim gap: dsebench's own trajectory of
    each test scenario scored as if it were an estimate of that world's truth (``gap-<key>.json``).
    It is what an estimator would score that reproduced dsebench's simulation exactly: a reference
    for reading that world, not a floor."""
    from .metrics import summary, svd_projection

    energies = suite_energies(suite)
    points = {(c.layout, c.noise, c.noise_model, c.dropout, c.simulator, c.mismatch, c.events, c.seed)
              for c in cells}
    cap = int(suite.evaluation.get("test_scenarios", 0))
    test_idx = ds.split_index("test")
    test_idx = test_idx[:cap] if cap else test_idx
    X_train = np.asarray(ds.X[ds.split_index("train")], dtype=np.float64) if energies else None
    kinds = list(ds.variables["kind"])
    names = list(ds.variable_names)
    version = code_version()
    from dsebench.grid_models.io import load_case

    case = load_case(ds.manifest["spec"]["case"])
    scores: dict = {}
    written = set()
    env_cols = {f"env_{k}": v for k, v in (env if env is not None else environment()).items()}

    scen = ds.scenario_list()
    dt = 1.0 / ds.rate

    def emit(prefix, label, name, params, point, scored, n_scored, detail):
        score, per_scenario = scored
        layout, noise, noise_model, dropout, simulator, mismatch, events, seed = point
        row = {"suite": suite.name, "estimator": label, "estimator_name": name, "params": json.dumps(params),
               "layout": layout, "noise": noise, "noise_model": noise_model, "dropout": dropout,
               "simulator": simulator, "mismatch": mismatch, "events": events, "seed": seed, **score,
               "n_test_scenarios": n_scored, "world_failed": len(test_idx) - n_scored,
               "n_pmus": len(layout_buses(layout, case)), "uses_grid_model": False,
               "diverged": 0, "diverged_share": 0.0, "lost_track": 0, "lost_track_share": 0.0,
               "failed": 0, "failed_share": 0.0, "dataset_hash": ds.manifest["content_hash"],
               "code_version": version, "status": "ok", "error": "", "status_detail": detail, **env_cols}
        world = [simulator] if simulator != "dsebench" else []  # dsebench's worlds keep their keys
        key = prefix + hashlib.sha256(json.dumps([label, layout, noise, noise_model, dropout, mismatch, events,
                                                  seed, row["dataset_hash"], version, cap, *world]).encode()
                                      ).hexdigest()[:20]
        row["key"] = key
        table, sums, by_phase = per_scenario
        row.update(by_phase)
        identity = {k: row[k] for k in ("suite", "estimator", "estimator_name", "params", "layout", "noise",
                                        "noise_model", "dropout", "simulator", "mismatch", "events", "seed")}
        write_scenario_scores(cells_dir.parent, key, identity, table, sums)
        atomic_write(cells_dir / f"{key}.json", lambda p, row=row: Path(p).write_text(json.dumps(_plain(row))))
        written.add(key)

    def scored(truth, estimate, ids, variables):
        """(pooled summary, per-scenario scores) of an estimate of the world's truth over ``variables``."""
        ks = [kinds[j] for j in variables]
        return (summary(truth, estimate, [names[j] for j in variables], ks),
                scenario_scores(truth, estimate, ks, [scen[i] for i in ids], ids, dt))

    for point in sorted(points, key=repr):
        simulator, mismatch, seed = point[4], point[5], point[7]
        X_test, _, ok = _world_rows(ds, simulator, mismatch, seed, test_idx)
        X_test = X_test[ok]
        mapped = _mapped(_world(ds, simulator, mismatch, seed), names)
        cols = (lambda X: X) if len(mapped) == len(names) else (lambda X: X[:, :, mapped])  # no copy when whole
        ids = np.asarray(test_idx)[ok]
        for eta in energies:
            if (simulator, mismatch, seed, eta) not in scores:
                X_proj, rank = svd_projection(cols(X_train), cols(X_test), eta)
                pool, per = scored(cols(X_test), X_proj, ids, mapped)
                scores[(simulator, mismatch, seed, eta)] = ({**pool, "svd_rank": rank}, per)
            emit("floor-", f"SVD floor (η = {eta:g})", FLOOR_NAME, {"energy": eta}, point,
                 scores[(simulator, mismatch, seed, eta)], len(X_test), "floor")
        if simulator != "dsebench":
            if (simulator, seed) not in scores:
                truth, own, gap_vars = sim_gap_arrays(ds, _world(ds, simulator, mismatch, seed), ids)
                scores[(simulator, seed)] = scored(truth, own, ids, gap_vars)
            emit("gap-", SIM_GAP_LABEL, SIM_GAP_NAME, {}, point, scores[(simulator, seed)], len(X_test),
                 "reference: the sim-to-sim gap")
    return written


def _build_worlds(ds, cells, jobs, progress):
    """Simulate the test scenarios of every world the cells need (mismatch worlds, the andes world),
    once, before the cells run (in parallel over scenarios; the cells then load them from the
    dataset's directory)."""
    for sim, m, seed in sorted({(c.simulator, c.mismatch, 0 if c.simulator != "dsebench" else c.seed)
                                for c in cells if c.mismatch or c.simulator != "dsebench"}):
        _world(ds, sim, m, seed, progress=progress, n_jobs=max(1, jobs))
    # randomised training designs: the training and validation splits' worlds, likewise once
    from dsebench.grid_models.worlds import build_world

    for m, seed in sorted({(c.estimator.train_mismatch, c.seed) for c in cells if c.estimator.train_mismatch}):
        for split in ("train", "val"):
            build_world(ds, float(m), seed=int(seed), split=split, n_jobs=max(1, jobs), progress=progress)


def _share_cores(jobs: int) -> None:
    """Each of ``jobs`` workers gets its share of the cores for torch and for numpy's BLAS (no
    oversubscription).

    The BLAS pool is limited here, in the worker, through threadpoolctl: numpy (and its OpenBLAS,
    which sizes its pool when it loads) is already imported by the time ``dsebench run`` reads
    ``-j``, so the ``OPENBLAS_NUM_THREADS`` it sets reaches only processes started afresh (Dask's),
    not these forked workers. Without it, ``-j 2`` on 2 cores ran four busy threads on the two
    cores (load average 4 in the realistic rerun of 2026-12-24)."""
    import os

    import torch
    from threadpoolctl import threadpool_limits

    share = max(1, (os.cpu_count() or 1) // jobs)
    torch.set_num_threads(share)
    threadpool_limits(limits=share, user_api="blas")  # kept for the worker's life (not a with-block)


def _run_dask(todo, args, store, jobs, scheduler):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise DsebenchError("--executor dask needs dask.distributed: pip install 'dask[distributed]'") from None
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=max(1, jobs), threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = {client.submit(run_group, g, *args, pure=False): g for g in todo}
        for fut in as_completed(list(futures)):
            store(fut.result(), futures[fut])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _plain(row):
    out = {}
    for k, v in row.items():
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        out[k] = v
    return out


def _bar(total, initial, enabled):
    return progress_bar(total, enabled, initial=initial, unit="cell", desc="cells")


def collect(out_dir, suite: Suite | None = None, keys=None) -> pd.DataFrame:
    """Assemble the tidy results table from the cell files; write results.parquet and results.csv."""
    out = Path(out_dir)
    rows = []
    for p in sorted((out / "cells").glob("*.json")):
        if keys is not None and p.stem not in keys:
            continue
        rows.append(json.loads(p.read_text()))
    if not rows:
        raise DsebenchError(f"{out}: no cell results")
    df = pd.DataFrame(rows)
    order = {c.identity()["estimator"]: i for i, c in enumerate(suite.cells())} if suite else {}
    df["_order"] = df["estimator"].map(order).fillna(len(order))
    for k in ("noise_model", "events"):  # results of earlier versions lack the new axes
        if k not in df.columns:
            df[k] = "" if k == "noise_model" else "oracle"
    if "mismatch" not in df.columns:
        df["mismatch"] = 0.0
    if "simulator" not in df.columns:
        df["simulator"] = "dsebench"
    df["simulator"] = df["simulator"].fillna("dsebench")
    df["noise_model"] = df["noise_model"].fillna("")
    df = df.sort_values(["_order", "layout", "noise", "noise_model", "dropout", "simulator", "mismatch", "events",
                         "seed"]) \
        .drop(columns="_order").reset_index(drop=True)
    atomic_write(out / "results.csv", lambda p: df.to_csv(p, index=False))
    atomic_write(out / "results.parquet", lambda p: df.to_parquet(p, index=False))
    collect_scores(out, set(df["key"].dropna()))
    return df


def collect_scores(out_dir, keys) -> pd.DataFrame | None:
    """The long per-scenario table of the cells ``keys``: ``OUT/scores.parquet`` and ``scores.csv``
    (None, and nothing written, where no cell kept one: results of earlier versions)."""
    out = Path(out_dir)
    parts = [pd.read_parquet(p) for p in sorted((out / SCORES).glob("*.parquet")) if p.stem in keys] \
        if (out / SCORES).exists() else []
    if not parts:
        return None
    table = pd.concat(parts, ignore_index=True)
    atomic_write(out / "scores.csv", lambda p: table.to_csv(p, index=False))
    atomic_write(out / "scores.parquet", lambda p: table.to_parquet(p, index=False))
    return table
