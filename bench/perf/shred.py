"""Benchmark: SHRED and SDN accuracy on the paper's dataset, training time, streaming latency.

    python bench/perf/shred.py                      # every case below, SHRED and SDN
    python bench/perf/shred.py --only A5,A8 --estimators shred --epochs 30
    python bench/perf/shred.py --latency-only
    python bench/perf/shred.py --only A1,A8 --estimators shred --epochs 600 --patience 10 --no-latency \
        --curves bench/perf/results/curves        # converged fits, their learning curves kept

Trains on the train split (early stopping on val) of the 680-scenario dataset (built or
reused from the cache), scores the test split with dsebench.bench.metrics, and prints mean l2,rel [%]
beside the paper's figure, the Delta-x variant, fit time, and the per-step latency of the
streaming step on one CPU core (p50/p99 of the quietest of five runs). Results also go to
a CSV (``--out``).
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd

PAPER = {"A1": 1.352, "A2": 1.780, "A3": 1.656, "A4": 1.640, "A5": 1.749, "A6": 2.113, "A7": 3.401, "A8": 3.790,
         "B1": 1.546, "B2": 1.421, "B3": 1.434, "B4": 1.747, "B5": 1.622, "B6": 2.106, "B7": 2.204, "B8": 2.133,
         "B9": 1.972, "B1+noise": 1.539, "B2+noise": 1.541, "B3+noise": 1.844}
CASES = list(PAPER)


def _data(case, seed=0):
    from dsebench.grid_models.dataset import build_dataset, preset_spec
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names
    from dsebench.estimators.base import Problem, Trajectories

    ds = build_dataset(preset_spec("paper"), progress=False)
    layout_name, _, noise = case.partition("+")
    alpha = 0.15 if noise else 0.0
    buses = resolve_layout(layout_name, load_case("ieee39"))
    Z, _ = ds.measurements(buses, PMUModel(alpha=alpha), seed=seed)
    X = np.asarray(ds.X, dtype=np.float64)
    names = ds.variable_names
    problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(names), tuple(ds.variables["unit"]),
                      1.0 / ds.rate, noise_alpha=alpha)
    parts = {s: ds.split_index(s) for s in ("train", "val", "test")}
    return problem, {s: Trajectories(Z[i], X[i]) for s, i in parts.items()}, list(ds.variables["kind"])


def run_case(case, estimator, params, seed, curves=None, chunk=0):
    import torch

    from dsebench.bench.metrics import summary
    from dsebench.estimators.registry import make_estimator

    torch.set_num_threads(int(params.pop("threads", 1)))
    problem, data, kinds = _data(case, seed)
    est = make_estimator(estimator, **params)
    t0 = time.perf_counter()
    if chunk and est.resumable():  # in stages (bit for bit one fit), printing the progress after each
        est.start_training(problem, data["train"], data["val"], seed=seed)
        for until in range(chunk, int(est.epochs) + chunk, chunk):
            best = est.train_more(min(until, int(est.epochs)))
            tr = est._training
            print(f"  {case} {estimator}: epoch {tr.epoch}, best validation l2rel {best:.4f} %, "
                  f"{tr.cpu_s / 60:.1f} CPU min", flush=True)
            if est.training_stopped():
                break
        est.finish_training()
    else:
        est.fit(problem, data["train"], data["val"], seed=seed)
    fit_s = time.perf_counter() - t0
    X_hat = est.estimate_many(data["test"].Z)
    m = summary(data["test"].X, X_hat, problem.variables, kinds)
    if curves:
        os.makedirs(curves, exist_ok=True)
        est.learning_curve().to_frame().to_csv(os.path.join(curves, f"{estimator}-{case}.csv"), index=False)
    info = est.fit_info()
    return {"case": case, "estimator": estimator, "pmus": len(problem.layout), "l2rel": m["l2rel"],
            "l2rel_dx": m["l2rel_dx"], "paper": PAPER.get(case, np.nan), "fit_s": fit_s,
            "fit_cpu_min": info["fit_cpu_s"] / 60, "epochs": len(est.history_), "selected_epoch": info["selected_epoch"],
            "stopped_early": info["stopped_early"], "budget_bound": info["budget_bound"],
            "val_l2rel_best": float(np.nanmin(est.learning_curve().val_error)),
            "rank": est.rank_, **{k: v for k, v in m.items() if k.startswith("l2rel_")}}


def latency(case="A5", steps=3000, repeats=5):
    """p50 and p99 [ms] of one streaming step, for each of ``repeats`` runs of ``steps`` steps, and
    the p50 of the torch module's forward pass on one window.

    Repeated because a shared virtual machine's host adds slow phases: the quietest run is the
    figure of the code, the spread says how noisy the machine was."""
    import torch

    torch.set_num_threads(1)
    problem, data, _ = _data(case)
    # one core for everything the step runs (torch, numba, the BLAS it calls), as the target says
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if cores:
        os.sched_setaffinity(0, {min(cores)})
    try:
        return _time_steps(problem, data, steps, repeats)
    finally:
        if cores:
            os.sched_setaffinity(0, cores)  # the training workers forked later get every core


def _time_steps(problem, data, steps, repeats):
    from dsebench.estimators.shred import SHRED

    small = type(data["train"])(data["train"].Z[:40], data["train"].X[:40])
    est = SHRED(epochs=1, window_fraction=0.05).fit(problem, small, None)
    z = data["test"].Z[0]
    state = est.init_state()
    for t in range(50):
        state, _ = est.step(state, z[t % len(z)])
    runs = []
    for _ in range(repeats):
        times = np.empty(steps)
        for k in range(steps):
            t0 = time.perf_counter()
            state, _ = est.step(state, z[k % len(z)])
            times[k] = time.perf_counter() - t0
        runs.append((np.percentile(times, 50) * 1e3, np.percentile(times, 99) * 1e3))
    return runs, _torch_window_ms(est, state["window"], steps)


def _torch_window_ms(est, window, steps):
    """p50 [ms] of the same window through the torch module (what the step ran before the numba
    kernel), for the ratio."""
    import torch

    x = torch.from_numpy(window)[None]
    times = np.empty(steps)
    with torch.inference_mode():
        for k in range(steps):
            t0 = time.perf_counter()
            est.net_(x)
            times[k] = time.perf_counter() - t0
    return float(np.percentile(times, 50) * 1e3)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(CASES), help="comma-separated cases (layout, or layout+noise)")
    ap.add_argument("--estimators", default="shred,sdn")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--window-fraction", type=float, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per training")
    ap.add_argument("-j", "--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 1))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/perf/results/shred_accuracy.csv")
    ap.add_argument("--patience", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--curves", default=None, help="a folder for each fit's learning curve (CSV)")
    ap.add_argument("--progress", type=int, default=0, metavar="N",
                    help="train in stages of N epochs and print the progress after each (the same fit)")
    ap.add_argument("--latency-only", action="store_true")
    ap.add_argument("--no-latency", action="store_true", help="skip the streaming-latency measurement")
    args = ap.parse_args()

    if not args.no_latency:
        _print_latency()
    if args.latency_only:
        return
    params = {"threads": args.threads}
    for name in ("epochs", "window_fraction", "patience", "batch_size", "lr"):
        if getattr(args, name):
            params[name] = getattr(args, name)
    jobs = [(c, e, dict(params), args.seed, args.curves, args.progress) for c in args.only.split(",")
            for e in args.estimators.split(",")]
    _data(jobs[0][0])  # build the dataset once before the workers start
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(run_case, *zip(*jobs)):
            rows.append(row)
            print(f"{row['case']:10s} {row['estimator']:6s} l2rel {row['l2rel']:6.3f} % (paper {row['paper']:.3f}) "
                  f"dx {row['l2rel_dx']:7.2f} %  fit {row['fit_s']:6.1f} s ({row['fit_cpu_min']:.1f} CPU min)  "
                  f"epochs {row['epochs']} ({'early stopping' if row['stopped_early'] else 'cap'}"
                  f"{', budget-bound' if row['budget_bound'] else ''}; kept {row['selected_epoch'] + 1})", flush=True)
    df = pd.DataFrame(rows)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    df.to_csv(args.out, index=False)
    print(df[["case", "estimator", "pmus", "l2rel", "paper", "l2rel_dx", "fit_s", "fit_cpu_min", "epochs",
              "stopped_early"]].to_string(index=False))


def _print_latency():
    runs, torch_ms = latency()
    p50, p99 = min(runs)
    print(f"SHRED streaming step (A5, L=35, one CPU core): p50 {p50:.3f} ms, p99 {p99:.3f} ms in the quietest "
          f"of {len(runs)} runs (p50 of each: {', '.join(f'{r[0]:.3f}' for r in runs)}) "
          f"(target 0.25 ms; the paper: 1.3 ms on an NVIDIA T600)")
    print(f"  the same window through the torch module: p50 {torch_ms:.3f} ms, {torch_ms / p50:.1f}x the step")


if __name__ == "__main__":
    main()
