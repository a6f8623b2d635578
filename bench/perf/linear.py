"""Benchmark: the linear baseline's fit time and streaming step on one core, with its accuracy.

    python bench/perf/linear.py                  # A1, A5, A8 and B1+noise
    python bench/perf/linear.py --only A1,A8

Targets (issue 14): fit under 10 s and a step under 0.05 ms on one CPU core. Fits ``linear``
with the suites' parameters (eta chosen on validation from 0.99 ... 1.0, the ridge strength from
its default grid) on the paper dataset's train split, scores the first 20 test scenarios with
dsebench.bench.metrics, and times ``step`` (p50/p99 of the quietest of five runs of 400 steps). Prints
each figure against its target as a ratio.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: the figure the target names
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from shred import PAPER, _data  # noqa: E402  (the same data as the SHRED benchmark)

FIT_TARGET_S, STEP_TARGET_MS = 10.0, 0.05
PARAMS = {"energy": [0.99, 0.999, 0.9999, 1.0]}


def run_case(case):
    from dsebench.bench.metrics import summary
    from dsebench.estimators.baselines import Linear

    problem, data, kinds = _data(case)
    est = Linear(**PARAMS)
    t0 = time.perf_counter()
    est.fit(problem, data["train"], data["val"], seed=0)
    fit_s = time.perf_counter() - t0
    test = data["test"]
    X_hat = est.estimate_many(test.Z[:20])
    m = summary(test.X[:20], X_hat, problem.variables, kinds)
    z = test.Z[0]
    runs = []
    for _ in range(5):
        state, times = est.init_state(), []
        for t in range(min(400, len(z))):
            t1 = time.perf_counter()
            state, _ = est.step(state, z[t])
            times.append(time.perf_counter() - t1)
        runs.append(np.array(times[1:]) * 1e3)
    quiet = min(runs, key=np.median)
    return {"case": case, "k": len(problem.layout), "features": est.coef_.shape[0], "alpha": est.alpha_,
            "eta": est.energy_, "rank": est.rank_, "l2rel": m["l2rel"], "paper_shred": PAPER.get(case, np.nan),
            "fit_s": fit_s, "step_p50_ms": float(np.percentile(quiet, 50)),
            "step_p99_ms": float(np.percentile(quiet, 99))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="A1,A5,A8,B1+noise", help="comma-separated cases (A1..A8, B1..B9, B1+noise)")
    args = ap.parse_args(argv)
    rows = [run_case(c) for c in args.only.split(",")]
    print(f"{'case':<10}{'k':>4}{'feat':>6}{'alpha':>8}{'eta':>8}{'rank':>5}{'l2rel %':>9}{'paper SHRED':>12}"
          f"{'fit [s]':>9}{'/ 10 s':>8}{'step p50 [ms]':>15}{'/ 0.05':>8}{'p99':>8}")
    for r in rows:
        print(f"{r['case']:<10}{r['k']:>4}{r['features']:>6}{r['alpha']:>8.0e}{r['eta']:>8g}{r['rank']:>5}"
              f"{r['l2rel']:>9.3f}{r['paper_shred']:>12.3f}{r['fit_s']:>9.2f}{r['fit_s'] / FIT_TARGET_S:>8.2f}"
              f"{r['step_p50_ms']:>15.4f}{r['step_p50_ms'] / STEP_TARGET_MS:>8.2f}{r['step_p99_ms']:>8.4f}")


if __name__ == "__main__":
    main()
