"""Benchmark: per-step latency of the EKF and UKF on the full model of a case, one CPU core.

    python bench/perf/kalman.py [--case ieee39|npcc|PATH] [--layout A5] [--frames 150] [--profile]

Prints p50/p99 per PMU frame (20 ms) of: our EKF and UKF (batched model calls), and as the
baseline the straightforward filterpy loop: filterpy's UnscentedKalmanFilter calling the
same process and measurement functions once per sigma point (and an EKF whose Jacobians are
built one state at a time). Runs on one core: BLAS threads are pinned to 1 before numpy loads. ``--profile`` prints where
the time of our filters' steps goes (cProfile, by own time).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter  # noqa: E402


def _problem(layout_name, alpha=0.05, case_name="ieee39"):
    from dsebench.estimators.base import Problem, Trajectories
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names, measure
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    case = load_case(case_name)
    model = GridModel(case)
    layout = resolve_layout(layout_name, case)
    # ieee39: line 16-17; another case: its first line in service
    line = "16-17" if case_name == "ieee39" else next(
        n for n, b in zip(model.branch_names, case.branches) if b.in_service and not b.transformer)
    scen = Scenario(fault=Fault(branch=line, location=0.4), t_fault=1.0, t_clear=1.1, trip=True)
    res = simulate(model, [scen], duration=4.0)
    vt = variable_table(model)
    names = [v["name"] for v in vt]
    Z, _ = measure(res.full_state(), names, layout, PMUModel(alpha=alpha), seed=0)
    problem = Problem(tuple(layout), tuple(channel_names(layout)), tuple(names), tuple(v["unit"] for v in vt),
                      0.02, noise_alpha=alpha, grid=model)
    return problem, Trajectories(Z, res.full_state(), [scen]), scen


def _time_steps(est, Z, scen, frames):
    state = est.init_state(scen)
    times = []
    for t in range(min(frames, len(Z))):
        t0 = time.perf_counter()
        state, _ = est.step(state, Z[t])
        times.append(time.perf_counter() - t0)
    return np.array(times[1:]) * 1e3  # the first frame has no predict


def _naive_ukf_times(est, Z, scen, frames):
    """filterpy's UKF as documented: fx and hx called once per sigma point."""
    from dsebench.estimators.grid_process import GridProcess

    proc = GridProcess(est.filter_model_, est.layout_, est.dt_, est.substeps, est.pmu_tf, scen)
    n, m = proc.n, 3 * len(proc.cols)
    clock = {"t": 0.0}
    ukf = UnscentedKalmanFilter(n, m, est.dt_, hx=lambda x: proc.measure(x[None], clock["t"])[0],
                                fx=lambda x, dt: proc.propagate(x[None], clock["t"] - dt, clock["t"])[0],
                                points=MerweScaledSigmaPoints(n, 1e-3, 2.0, 0.0))
    ukf.x, ukf.P, ukf.Q, ukf.R = proc.y0(), np.diag(est.p0_**2), np.diag(est.q_**2), np.diag(est.r_**2)
    times = []
    for t in range(1, min(frames, len(Z))):
        clock["t"] = t * est.dt_
        t0 = time.perf_counter()
        try:
            ukf.predict()
            ukf.update(Z[t])
        except np.linalg.LinAlgError:  # plain Cholesky on a near-singular P (filterpy #62, #218, #296)
            ukf.P = 0.5 * (ukf.P + ukf.P.T) + 1e-12 * np.eye(n)
        times.append(time.perf_counter() - t0)
    return np.array(times) * 1e3


def _naive_ekf_times(est, Z, scen, frames):
    """An EKF whose Jacobians are built one state (one model call) at a time."""
    from dsebench.estimators.grid_process import GridProcess

    proc = GridProcess(est.filter_model_, est.layout_, est.dt_, est.substeps, est.pmu_tf, scen)
    y, P = proc.y0(), np.diag(est.p0_**2)
    n = len(y)
    Q, R = np.diag(est.q_**2), np.diag(est.r_**2)
    times = []
    for t in range(1, min(frames, len(Z))):
        t0 = time.perf_counter()
        t1 = t * est.dt_
        fy = proc.propagate(y[None], t1 - est.dt_, t1)[0]
        F = np.empty((n, n))
        for i in range(n):
            e = np.zeros(n)
            e[i] = 1e-6 * (1 + abs(y[i]))
            F[:, i] = (proc.propagate((y + e)[None], t1 - est.dt_, t1)[0] - fy) / e[i]
        P = F @ P @ F.T + Q
        hx = proc.measure(fy[None], t1)[0]
        H = np.empty((len(hx), n))
        for i in range(n):
            e = np.zeros(n)
            e[i] = 1e-6 * (1 + abs(fy[i]))
            H[:, i] = (proc.measure((fy + e)[None], t1)[0] - hx) / e[i]
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        y = fy + K @ np.nan_to_num(Z[t] - hx)
        P = (np.eye(n) - K @ H) @ P
        times.append(time.perf_counter() - t0)
    return np.array(times) * 1e3


def _profile(name, est, Z, scen, frames):
    import cProfile
    import pstats

    prof = cProfile.Profile()
    state = est.init_state(scen)
    for t in range(frames):
        if t == 1:
            prof.enable()
        state, _ = est.step(state, Z[t])
    prof.disable()
    print(f"--- {name}: where {frames - 1} steps spend their time (own time, top 12)")
    pstats.Stats(prof).sort_stats("tottime").print_stats(12)


def main():
    from dsebench.estimators.kalman import EKF, UKF

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="ieee39", help="a built-in case or a case file (default ieee39)")
    ap.add_argument("--layout", default="A5")
    ap.add_argument("--profile", action="store_true", help="also print where our filters' step time goes")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--baseline-frames", type=int, default=20)
    args = ap.parse_args()
    problem, data, scen = _problem(args.layout, case_name=args.case)
    Z = data.Z[0]
    print(f"{args.case}, layout {args.layout} ({len(problem.layout)} PMUs), one CPU core, per 20 ms frame:")
    rows = []
    for name, cls in (("EKF", EKF), ("UKF", UKF)):
        est = cls().fit(problem)
        ours = _time_steps(est, Z, scen, args.frames)
        if args.profile:
            _profile(name, est, Z, scen, min(args.frames, 40))
        base = (_naive_ekf_times if name == "EKF" else _naive_ukf_times)(est, Z, scen, args.baseline_frames)
        n = est.q_.size
        rows.append((name, n, ours, base))
    for name, n, ours, base in rows:
        print(f"  {name} (n = {n} states): p50 {np.percentile(ours, 50):6.2f} ms, p99 {np.percentile(ours, 99):6.2f} ms"
              f"   | straightforward filterpy loop: p50 {np.percentile(base, 50):7.1f} ms, "
              f"p99 {np.percentile(base, 99):7.1f} ms   -> {np.median(base) / np.median(ours):.0f}x")
    print("  targets: ieee39 under 5 ms; npcc EKF 10 ms, UKF 20 ms p50 (DSET: 71-198 ms per UKF step), "
          "inside the 20 ms frame")


if __name__ == "__main__":
    main()
