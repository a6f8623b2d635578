"""Run a suite's cells: locally (one process or a pool) or on Dask; write each result as it finishes.

Every cell gets the same data as every other cell of its sweep point: the dataset's split,
measurements drawn with the cell's seed (noise and dropouts), the same test scenarios, and the
same metric code (:mod:`bench.metrics`). A cell's result is written to
``OUT/cells/<key>.json`` the moment it finishes (atomically); a run that is stopped and started
again with ``resume`` does only the cells that are missing. A cell that raises is recorded with
its error and the sweep goes on.
"""

from __future__ import annotations

import json
import time
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

from grid_models.atomic import atomic_write, save_npz
from grid_models.errors import DsebenchError
from grid_models.progress import progress_bar

from .environment import code_version, environment
from .suite import Cell, Suite

_CACHE: dict = {}


def dataset_for(suite_dataset: dict):
    """Build (or reuse from the cache) the suite's dataset."""
    from grid_models.dataset import build_dataset, preset_spec

    spec = preset_spec(suite_dataset.get("preset", "paper"), n_scenarios=suite_dataset.get("scenarios"),
                       seed=suite_dataset.get("seed"))
    key = repr(spec)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = build_dataset(spec, preset=suite_dataset.get("preset", "paper"), progress=False)
    return _CACHE[key]


def layout_buses(layout: str, case) -> list[int]:
    from grid_models.layouts import resolve_layout

    if "+" in layout:  # an ensemble over clusters: the union of its members' layouts
        buses: list[int] = []
        for part in layout.split("+"):
            buses += [b for b in resolve_layout(part, case) if b not in buses]
        return buses
    return resolve_layout(layout, case)


def build_estimator(cell: Cell, case):
    from estimators.registry import get_estimator_class, make_estimator

    spec = cell.estimator
    params = dict(spec.params)
    if spec.name == "ensemble":
        members = params.pop("members", [])
        if not members:
            raise DsebenchError(f"ensemble {spec.label!r}: params.members is empty")
        n = len(spec.layouts) if spec.layouts else len(members)
        if len(members) == 1:
            members = members * n
        built = [make_estimator(m["name"], **_axis_params(get_estimator_class(m["name"]), m.get("params", {}),
                                                          cell)) for m in members]
        layouts = [layout_buses(lay, case) for lay in spec.layouts] if spec.layouts else None
        return make_estimator("ensemble", members=built, layouts=layouts, **params)
    return make_estimator(spec.name, **_axis_params(get_estimator_class(spec.name), params, cell))


def _axis_params(cls, params, cell):
    """The cell's Kalman axes go to the estimators that take them."""
    names = cls._param_names()
    out = dict(params)
    if "model_error" in names:
        out.setdefault("model_error", cell.model_error)
        out.setdefault("model_seed", cell.seed)
    if "topology_known" in names:
        out.setdefault("topology_known", cell.topology_known)
    return out


def run_cell(cell: Cell, suite_dataset: dict, evaluation: dict, out_dir: str) -> dict:
    """Fit, estimate, score one cell; never raises (errors become the row's status)."""
    import warnings

    from scipy.linalg import LinAlgWarning

    t_start = time.perf_counter()
    row = dict(cell.identity())
    try:
        with warnings.catch_warnings():
            # filterpy inverts near-singular innovation covariances of weakly observable layouts;
            # the filter's own divergence accounting judges the result, the warning only floods the log
            warnings.simplefilter("ignore", LinAlgWarning)
            result = _run(cell, suite_dataset, evaluation, Path(out_dir))
        row.update(result)
        row["status"] = "skipped" if result.get("status_detail", "").startswith("skipped") else "ok"
        row["error"] = ""
    except Exception as exc:  # a failing cell is recorded, the sweep goes on
        row["status"] = "error"
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=6)
    row["cell_seconds"] = time.perf_counter() - t_start
    row.update({f"env_{k}": v for k, v in environment().items()})
    return row


def _run(cell: Cell, suite_dataset, evaluation, out_dir: Path) -> dict:
    from bench.metrics import summary
    from estimators.base import Problem, Trajectories
    from grid_models.dynamics import GridModel
    from grid_models.io import load_case
    from grid_models.pmu import PMUModel, channel_names

    ds = dataset_for(suite_dataset)
    case = load_case(ds.manifest["spec"]["case"])
    buses = layout_buses(cell.layout, case)
    Z, _ = ds.measurements(buses, PMUModel(alpha=cell.noise, dropout=cell.dropout), seed=cell.seed)
    X = np.asarray(ds.X, dtype=np.float64)
    scen = ds.scenario_list()
    est = build_estimator(cell, case)
    grid = GridModel(case) if "grid_model" in est.needs else None
    problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(ds.variable_names),
                      tuple(ds.variables["unit"]), 1.0 / ds.rate, cell.noise, cell.dropout, grid)
    why = est.skip_reason(problem)
    if why:
        return {"status_detail": f"skipped: {why}"}

    def part(name, cap=0):
        idx = ds.split_index(name)
        if cap:
            idx = idx[:cap]
        return idx, Trajectories(Z[idx], X[idx], [scen[i] for i in idx])

    _, train = part("train")
    _, val = part("val")
    test_idx, test = part("test", int(evaluation.get("test_scenarios", 0)))
    t0 = time.perf_counter()
    est.fit(problem, train, val, seed=cell.seed)
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    X_hat = est.estimate_many(test.Z, test.scenarios)
    est_s = time.perf_counter() - t0
    kinds = list(ds.variables["kind"])
    metrics = summary(test.X, X_hat, problem.variables, kinds)
    fails = est.failures()
    diverged = sum(1 for f in fails if f.get("kind") == "diverged")
    observ = sum(1 for f in fails if f.get("kind") == "observability")
    p50, p99 = _latency(est, test, int(evaluation.get("latency_steps", 100)))
    samples = out_dir / "samples"
    samples.mkdir(parents=True, exist_ok=True)
    key = cell.key(ds.manifest["content_hash"], code_version())
    atomic_write(samples / f"{key}.npz", lambda p: save_npz(p, x_hat=X_hat[0].astype(np.float32),
                                                          x_true=test.X[0].astype(np.float32),
                                                          z=test.Z[0].astype(np.float32)))
    n_test = len(test_idx)
    return {**metrics, "fit_s": fit_s, "estimate_s": est_s, "latency_p50_ms": p50, "latency_p99_ms": p99,
            "n_test_scenarios": n_test, "diverged": diverged, "diverged_share": diverged / n_test,
            "observability_failures": observ, "observability_share": observ / n_test,
            "n_pmus": len(buses), "dataset_hash": ds.manifest["content_hash"], "code_version": code_version(),
            "key": key, "test_scenario_ids": json.dumps([int(i) for i in test_idx]), "status_detail": ""}


def _latency(est, test, steps):
    """p50/p99 of one streaming step (ms), on the first test scenario."""
    if steps <= 0:
        return np.nan, np.nan
    z = test.Z[0]
    state = est.init_state(test.scenarios[0])
    times = []
    for t in range(min(steps + 1, len(z))):
        t0 = time.perf_counter()
        state, _ = est.step(state, z[t])
        times.append(time.perf_counter() - t0)
    times = np.array(times[1:] or times) * 1e3
    return float(np.percentile(times, 50)), float(np.percentile(times, 99))


# ---- the sweep --------------------------------------------------------------------------------
def select(cells, only: str | None):
    """``only``: "estimator=ukf,layout=A5" (a key may repeat: estimator=ukf,estimator=ekf)."""
    if not only:
        return cells
    wanted: dict[str, set] = {}
    for part in only.split(","):
        if "=" not in part:
            raise DsebenchError(f"--only {only!r}: give key=value pairs, e.g. estimator=ukf,layout=A5")
        k, v = (s.strip() for s in part.split("=", 1))
        if k not in ("estimator", "layout", "noise", "dropout", "model_error", "topology_known", "seed"):
            raise DsebenchError(f"--only: unknown key {k!r} (estimator, layout, noise, dropout, model_error, "
                                "topology_known, seed)")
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
    out = Path(out_dir)
    cells_dir = out / "cells"
    cells = select(suite.cells(), only)
    ds = dataset_for(suite.dataset)
    keys = {c: c.key(ds.manifest["content_hash"], code_version()) for c in cells}  # cells hash by identity
    # cells are keyed by their content (estimator, data, axes, seed, code): a cell already in OUT is
    # exactly this computation, so a second run (or one after an interruption) only does what is missing
    done = {p.stem for p in cells_dir.glob("*.json")} if cells_dir.exists() else set()
    cells_dir.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells if keys[c] not in done]
    bar = _bar(len(cells), len(cells) - len(todo), progress)

    def store(row, cell):
        atomic_write(cells_dir / f"{keys[cell]}.json", lambda p: Path(p).write_text(json.dumps(_plain(row))))
        bar.update(1)

    args = (suite.dataset, suite.evaluation, str(out))
    try:
        if executor == "dask":
            _run_dask(todo, args, store, jobs, scheduler)
        elif jobs > 1:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=jobs, initializer=_share_cores, initargs=(jobs,)) as pool:
                futures = {pool.submit(run_cell, c, *args): c for c in todo}
                for fut in as_completed(futures):
                    store(fut.result(), futures[fut])
        elif executor == "local":
            for c in todo:
                store(run_cell(c, *args), c)
        else:
            raise DsebenchError(f"unknown executor {executor!r} (local, dask)")
    finally:
        bar.close()
    return collect(out, suite, keys=set(keys.values()))


def _share_cores(jobs: int) -> None:
    """Each of ``jobs`` workers gets its share of the cores for torch (no oversubscription)."""
    import os

    import torch

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // jobs))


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
        futures = {client.submit(run_cell, c, *args, pure=False): c for c in todo}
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
    df = df.sort_values(["_order", "layout", "noise", "dropout", "model_error", "topology_known", "seed"]) \
        .drop(columns="_order").reset_index(drop=True)
    atomic_write(out / "results.csv", lambda p: df.to_csv(p, index=False))
    atomic_write(out / "results.parquet", lambda p: df.to_parquet(p, index=False))
    return df
