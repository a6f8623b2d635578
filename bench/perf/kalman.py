"""Benchmark: the EKF, the UKF and the DAE estimator on the full model of a case, one CPU core: per-step
latency of one stream, and throughput per scenario-frame of a cell's streams in lockstep.

    python bench/perf/kalman.py [--case ieee39|npcc|PATH] [--layouts A1,A5] [--filters EKF,UKF,DAE]
                                [--frames 150] [--streams 68] [--stream-frames 100] [--profile]
                                [--allocator tuned|default] [--markdown FILE]

(defaults on a case other than ieee39: layouts A8,A5,A4,A1, 16 streams of 50 frames)

Latency: p50/p99 per PMU frame (20 ms) of one stream stepped frame by frame (a line fault at 1 s
cleared at 1.1 s by opening the line, told), with the model's compiled kernel (numba, the default)
and with its numpy form (the model before the kernel), the two alternating frame by frame (this
machine's speed drifts by up to 2x between runs: only side-by-side figures compare); and as the
baseline the straightforward filterpy loop (fx/hx per sigma point; an EKF with Jacobians one state
at a time; none for the DAE estimator, which has no filterpy form).

Throughput: ``--streams`` scenarios (line faults across the case's lines, cleared by opening the
line 40 to 180 ms later, told as breaker operations, C37.118 PMU errors), ``--stream-frames`` frames
each, as the harness scores them: ``run_streams`` with the streams in lockstep (one batched model
call per kind per frame) against the one-at-a-time loop of each stream's steps, each with both
kernels, the four alternating over four parts of the streams; ms per scenario-frame, and the
largest difference of the estimates from the numpy loop's (the code before this change).

Runs on one core: BLAS threads are pinned to 1 before numpy loads. ``--profile`` prints where the
time of our filters' steps goes (cProfile, by own time). ``--allocator default`` leaves glibc's
allocator as it is; the default, ``tuned``, keeps freed memory as ``dsebench`` does
(:mod:`dsebench.bench.allocator`): it is process-wide, so the two are compared in two runs.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter  # noqa: E402


def _problem(layout_name, alpha=0.05, case_name="ieee39", kernel=None):
    from dsebench.estimators.base import Problem, Trajectories
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names, measure
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    case = load_case(case_name)
    model = GridModel(case, kernel=kernel)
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


def _streams(case_name, layout_name, n, frames, kernel):
    """(problem, Z (n, frames, 3k), events): n line faults told as breaker operations, C37.118 PMUs."""
    from dsebench.estimators.base import Problem
    from dsebench.estimators.events import EventInfo
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names, measure
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    case = load_case(case_name)
    model = GridModel(case, kernel=kernel)
    layout = resolve_layout(layout_name, case)
    lines = [nm for nm, b in zip(model.branch_names, case.branches) if b.in_service and not b.transformer]
    rng = np.random.default_rng(0)
    scen = [Scenario(fault=Fault(branch=lines[i % len(lines)], location=float(rng.uniform(0.1, 0.9))), t_fault=0.2,
                     t_clear=0.2 + float(rng.uniform(0.04, 0.18)), trip=True) for i in range(n)]
    res = simulate(model, scen, duration=max(frames * 0.02, 0.5))
    vt = variable_table(model)
    names = [v["name"] for v in vt]
    Z, _ = measure(res.full_state()[:, :frames], names, layout, PMUModel(error_model="c37.118"), seed=0)
    problem = Problem(tuple(layout), tuple(channel_names(layout)), tuple(names), tuple(v["unit"] for v in vt), 0.02,
                      grid=model, noise_model="c37.118")
    return problem, Z, [EventInfo.from_scenario(sc, "breakers") for sc in scen]


def _interleaved_steps(ests, Z, scen, frames):
    """Per-frame times (ms) of one stream stepped by each estimator of ``ests`` (name -> fitted), the
    estimators alternating frame by frame (in turn first), so that drift in the machine's speed falls
    on all of them alike."""
    states = {k: e.init_state(scen) for k, e in ests.items()}
    times = {k: [] for k in ests}
    names = list(ests)
    for t in range(min(frames, len(Z))):
        for k in (names if t % 2 else names[::-1]):
            t0 = time.perf_counter()
            states[k], _ = ests[k].step(states[k], Z[t])
            times[k].append(time.perf_counter() - t0)
    return {k: np.array(v[3:]) * 1e3 for k, v in times.items()}  # the first frames: no predict, a kernel load


def _throughput(cls, case_name, layout_name, n, frames, rounds=4):
    """ms per scenario-frame of run_streams (lockstep) and of the stream-by-stream loop, each with both
    kernels; the four variants alternate over ``rounds`` parts of the streams. Also the estimates'
    largest difference from the numpy loop's (units of each variable's largest magnitude)."""
    from dsebench.grid_models.dynamics import GridModel

    problem, Z, events = _streams(case_name, layout_name, n, frames, "numba")
    ests = {k: cls().fit(dataclasses.replace(problem, grid=GridModel(problem.grid.case, kernel=k)))
            for k in ("numba", "numpy")}
    for e in ests.values():
        e.run_streams(Z[:2, :3], events[:2])  # compile or load the kernel outside the clock
    spent = {v: 0.0 for v in ("lockstep numba", "loop numba", "lockstep numpy", "loop numpy")}
    out = {v: np.empty(Z.shape[:2] + (problem.n_vars,)) for v in spent}
    for part in np.array_split(np.arange(n), rounds):
        for v in spent:
            how, kernel = v.split()
            t0 = time.perf_counter()
            if how == "lockstep":
                out[v][part] = ests[kernel].run_streams(Z[part], [events[i] for i in part]).X
            else:
                out[v][part] = np.stack([ests[kernel]._loop(Z[i], events[i])[0] for i in part])
            spent[v] += time.perf_counter() - t0
    ref = out["loop numpy"]
    scale = np.nanmax(np.abs(ref), axis=(0, 1)) + 1e-6
    diff = max(float(np.nanmax(np.abs(x - ref) / scale)) for x in out.values())
    return {v: t / (n * frames) * 1e3 for v, t in spent.items()}, diff


def main():
    from dsebench.estimators.dae import DAE
    from dsebench.estimators.kalman import EKF, UKF

    filters = {"EKF": EKF, "UKF": UKF, "DAE": DAE}

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="ieee39", help="a built-in case or a case file (default ieee39)")
    ap.add_argument("--layouts", default=None, help="comma-separated layouts (default ieee39 A1,A5; npcc A8,A5,A4,A1)")
    ap.add_argument("--filters", default="EKF,UKF,DAE", help="comma-separated, of EKF, UKF, DAE")
    ap.add_argument("--profile", action="store_true", help="also print where our filters' step time goes")
    ap.add_argument("--frames", type=int, default=150, help="frames of the latency stream")
    ap.add_argument("--baseline-frames", type=int, default=10)
    ap.add_argument("--streams", type=int, default=None,
                    help="scenarios of the throughput batch (0: none; default 68 on ieee39, 16 on a larger case)")
    ap.add_argument("--stream-frames", type=int, default=None, help="their frames (default 100; 50 on a larger case)")
    ap.add_argument("--markdown", help="also write the tables to this file")
    ap.add_argument("--allocator", choices=("tuned", "default"), default="tuned",
                    help="tuned (as dsebench runs): glibc keeps freed memory; default: glibc's defaults")
    args = ap.parse_args()
    from dsebench.bench.allocator import allocator_note, tune_allocator

    if args.allocator == "tuned":
        tune_allocator()
    unknown = sorted(set(args.filters.split(",")) - set(filters))
    if unknown:
        ap.error(f"unknown filter {', '.join(unknown)} (allowed: {', '.join(filters)})")
    chosen = [(f, filters[f]) for f in args.filters.split(",")]
    small = args.case == "ieee39"  # the committed runs' sizes: a larger case costs 3-10x per frame
    args.layouts = args.layouts or ("A1,A5" if small else "A8,A5,A4,A1")
    args.streams = args.streams if args.streams is not None else (68 if small else 16)
    args.stream_frames = args.stream_frames or (100 if small else 50)
    lines = [f"`python bench/perf/kalman.py --case {args.case} --layouts {args.layouts} --frames {args.frames} "
             f"--baseline-frames {args.baseline_frames} --filters {args.filters} "
             f"--streams {args.streams} --stream-frames {args.stream_frames} --allocator {args.allocator}`, one "
             f"core of {platform.machine()} ({_cpu()}), {time.strftime('%Y-%m-%d')}; {allocator_note()}.", "",
             "Latency per 20 ms frame of one stream, ms (p50 / p99):", "",
             "| layout | PMUs | filter | n | kernel (numba) | numpy model | numpy / kernel | filterpy loop |",
             "|---|---|---|---|---|---|---|---|"]
    for layout in args.layouts.split(","):
        for name, cls in chosen:
            ests = {}
            for kernel in ("numba", "numpy"):
                problem, data, scen = _problem(layout, case_name=args.case, kernel=kernel)
                ests[kernel] = cls().fit(problem)
            res = _interleaved_steps(ests, data.Z[0], scen, args.frames)
            if args.profile:
                _profile(f"{name} {layout}", ests["numba"], data.Z[0], scen, min(args.frames, 40))
            naive = {"EKF": _naive_ekf_times, "UKF": _naive_ukf_times}.get(name)
            base = f"{np.median(naive(ests['numba'], data.Z[0], scen, args.baseline_frames)):.0f}" if naive else "-"
            k, p = res["numba"], res["numpy"]
            lines.append(f"| {layout} | {len(problem.layout)} | {name} | {ests['numba'].q_.size} | {np.median(k):.2f} / "
                         f"{np.percentile(k, 99):.2f} | {np.median(p):.2f} / {np.percentile(p, 99):.2f} | "
                         f"{np.median(p) / np.median(k):.2f} | {base} |")
            print(lines[-1], flush=True)
    if args.streams:
        lines += ["", f"Throughput, {args.streams} scenarios x {args.stream_frames} frames (breakers told, C37.118 "
                  "PMUs), ms per scenario-frame; the estimates' largest difference from the numpy loop's, in "
                  "units of each variable's largest magnitude:", "",
                  "| layout | filter | lockstep, kernel | loop, kernel | lockstep, numpy | loop, numpy (before) | "
                  "before / lockstep kernel | max difference |", "|---|---|---|---|---|---|---|---|"]
        for layout in args.layouts.split(","):
            for name, cls in chosen:
                t, diff = _throughput(cls, args.case, layout, args.streams, args.stream_frames)
                lines.append(f"| {layout} | {name} | {t['lockstep numba']:.2f} | {t['loop numba']:.2f} | "
                             f"{t['lockstep numpy']:.2f} | {t['loop numpy']:.2f} | "
                             f"{t['loop numpy'] / t['lockstep numba']:.2f} | {diff:.1e} |")
                print(lines[-1], flush=True)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("\n".join(lines) + "\n")


def _cpu():
    try:
        with open("/proc/cpuinfo") as fh:
            return next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"


if __name__ == "__main__":
    main()
