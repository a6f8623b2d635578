"""Benchmark: build the paper's 680-scenario dataset from scratch, and the integrator's accuracy.

    python bench/perf/simulate.py [--scenarios 680] [--jobs 2] [--accuracy 24] [--andes 12]

Prints scenarios per second of the whole build (stable scenarios kept, and all simulated
candidates, unstable ones included), the ratio to ANDES (3 to 5 s per 10 s scenario of this
case on these machines: about 30 minutes for 680 on 2 cores), and the accuracy of the 5 ms
RK4 step against a run at a 10x smaller step on scenarios drawn like the dataset's.

``--andes N`` (needs the ``dsebench[andes]`` extra) measures the ratio in the same run instead of
against the reference: the first N scenarios of the dataset just built, each simulated by ANDES (in
its own process, as the ``andes`` world runs it: :func:`dsebench.grid_models.andes_world.run_scenario`,
one at a time on one core) and by dsebench (one core, the model's kernel already compiled: one
:func:`simulate` call per scenario, alternating with ANDES's, then all N in one batched call as the
dataset build simulates them); the seconds per scenario of each and their ratios, and ANDES's
against the build's core-seconds per stable scenario.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from dsebench.grid_models.dataset import build_dataset, choose_configurations, draw_candidate, preset_spec
from dsebench.grid_models.dynamics import GridModel
from dsebench.grid_models.io import load_case
from dsebench.grid_models.simulate import simulate, variable_table

ANDES_SECONDS_FOR_680 = 30 * 60


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=680)
    ap.add_argument("--jobs", type=int, default=os.cpu_count())
    ap.add_argument("--accuracy", type=int, default=24, help="scenarios for the step-accuracy check (0: none)")
    ap.add_argument("--andes", type=int, default=0, metavar="N",
                    help="also time ANDES and dsebench on the same N scenarios, in this run (0: none)")
    args = ap.parse_args()

    spec = preset_spec("paper", n_scenarios=args.scenarios)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ds = build_dataset(spec, os.path.join(tmp, "ds"), n_jobs=args.jobs, progress=False)
        wall = time.perf_counter() - t0
        scenarios = ds.scenario_list()[: args.andes]
        sim = {k: ds.manifest["spec"][k] for k in ("duration", "rate", "dt", "pmu_tf")}
    n, cand = ds.X.shape[0], ds.manifest["n_candidates"]
    print(f"dataset build: {n} stable scenarios ({cand} simulated, {cand - n} unstable skipped) "
          f"of {spec.duration:g} s in {wall:.1f} s on {args.jobs} worker(s)")
    print(f"  {n / wall:.1f} stable scenarios/s, {cand / wall:.1f} simulated scenarios/s")
    scale = args.scenarios / 680
    print(f"  ANDES reference: ~{ANDES_SECONDS_FOR_680 * scale:.0f} s for {args.scenarios} -> "
          f"{ANDES_SECONDS_FOR_680 * scale / wall:.0f}x faster")
    if scenarios:
        same_scenarios(spec, scenarios, sim, wall / n * args.jobs)

    if not args.accuracy:
        return
    model = GridModel(load_case(spec.case))
    configs = choose_configurations(model, spec)
    scen = [draw_candidate(model, configs, spec, k)[0] for k in range(args.accuracy)]
    t0 = time.perf_counter()
    coarse = simulate(model, scen, dt=spec.dt)
    t_coarse = time.perf_counter() - t0
    t0 = time.perf_counter()
    fine = simulate(model, scen, dt=spec.dt / 10)
    t_fine = time.perf_counter() - t0
    ok = coarse.stable & fine.stable
    a, b = coarse.full_state()[ok], fine.full_state()[ok]
    kinds = np.array([v["kind"] for v in variable_table(model)])
    print(f"accuracy, dt = {spec.dt * 1e3:g} ms vs {spec.dt * 1e2:g} ms on {ok.sum()} stable scenarios "
          f"({t_coarse:.1f} s vs {t_fine:.1f} s):")
    print(f"  {'class':8s} {'max |err|':>12s} {'median-scenario max':>20s} {'l2,rel [%]':>12s}")
    for k in dict.fromkeys(kinds):
        err = a[..., kinds == k] - b[..., kinds == k]
        rel = 100 * np.linalg.norm(err) / np.linalg.norm(b[..., kinds == k])
        per_scenario = np.abs(err).max(axis=(1, 2))
        print(f"  {k:8s} {np.abs(err).max():12.3e} {np.median(per_scenario):20.3e} {rel:12.2e}")
    swing = [np.rad2deg(np.abs(fine.states[b][:, model.idx["delta"]]
                               - model.coi_angle(fine.states[b])[:, None]).max()) for b in np.flatnonzero(ok)]
    worst = int(np.argmax(np.abs(a - b).max(axis=(1, 2))))
    print(f"  the largest error is in the scenario with a {swing[worst]:.0f} degree first swing (median swing "
          f"{np.median(swing):.0f}): near the stability limit, small differences grow")


def same_scenarios(spec, scenarios, sim, build_core_s) -> None:
    """ANDES and dsebench on the same scenarios, one after the other on one core, in this run."""
    from dsebench.grid_models.andes_world import andes_version, convert_case, line_index, run_scenario

    case = load_case(spec.case)
    model = GridModel(case)
    n_frames = int(round(sim["duration"] * sim["rate"])) + 1
    simulate(model, scenarios[:1], duration=sim["duration"], dt=sim["dt"])  # compiled, warm
    ours, theirs, failed = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        base = convert_case(case, os.path.join(tmp, "case"))
        lines = line_index(case, base)
        for sc in scenarios:  # alternating, so that a drift of this machine's speed hits both
            t0 = time.perf_counter()
            simulate(model, [sc], duration=sim["duration"], dt=sim["dt"])
            ours.append(time.perf_counter() - t0)
            res = run_scenario(case, base, lines, sc, sim, n_frames, work_dir=tmp)
            theirs.append(res["seconds"])
            failed += res["status"] != "ok"
    t0 = time.perf_counter()
    simulate(model, scenarios, duration=sim["duration"], dt=sim["dt"])  # as the dataset build does: batched
    batched = (time.perf_counter() - t0) / len(scenarios)
    a, d = float(np.median(theirs)), float(np.median(ours))
    print(f"same {len(scenarios)} scenarios in this run, one core, s per {sim['duration']:g} s scenario: "
          f"ANDES {andes_version()} {a:.2f} (median; its process start included; {failed} failed)")
    print(f"  dsebench one scenario a call {d:.3f} (median) -> {a / d:.0f}x; all {len(scenarios)} in one batched "
          f"call {batched:.3f} -> {a / batched:.0f}x")
    print(f"  the dataset build above: {build_core_s:.3f} core-s per stable scenario (its unstable draws "
          f"included) -> {a / build_core_s:.0f}x")


if __name__ == "__main__":
    main()
