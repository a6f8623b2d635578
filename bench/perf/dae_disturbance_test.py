"""What the DAE estimator's disturbance test sees: on the validation split of the 5 % world, told
only the breakers, C37.118 PMUs, the largest chi-square d2 of the test (``DAE._is_disturbed``) in
each scenario's frames before the fault, while it is on (to the frame after clearing) and after,
beside the threshold that ``dist_factor`` sets:

    python bench/perf/dae_disturbance_test.py --layout A8 --scenarios 20 --dist-factor 10

A threshold between the quiet frames' d2 and the fault-on frames' flags every fault and nothing
else. The default ``dist_factor`` was set from this at 1 PMU and then validated with
``bench/perf/dae_validation.py --vary dist_factor=10,2``
(``bench/perf/results/dae_search_lines_validation.log``). The search is off here, since only the
test's inputs are wanted; ``--dist-factor`` sets the stream's own (the frames it flags are
predicted and updated as disturbed, which moves the later frames' d2).
"""

from __future__ import annotations

import argparse

import numpy as np

from dsebench.bench import runner
from dsebench.bench.suite import layout_buses
from dsebench.estimators import kalman
from dsebench.estimators.base import Problem
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.grid_models.dynamics import GridModel
from dsebench.grid_models.io import load_case
from dsebench.grid_models.pmu import PMUModel, channel_names
from dsebench.grid_models.worlds import build_world


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layout", default="A8")
    ap.add_argument("--scenarios", type=int, default=20, help="the first N validation scenarios")
    ap.add_argument("--dist-factor", type=float, default=None, help="the stream's dist_factor (default: DAE's)")
    args = ap.parse_args(argv)
    ds = runner.dataset_for({"preset": "paper"})
    case = load_case(ds.manifest["spec"]["case"])
    world = build_world(ds, 0.05, seed=0, split="val", progress=False)
    ids = world.index[:args.scenarios]
    scen = ds.scenario_list()
    buses = layout_buses(args.layout, case)
    Z = runner.measured_with(ds, [(world.index, world.X)], buses, PMUModel(alpha=0, error_model="c37.118"), 0,
                             float(case.frequency_hz))[ids]
    problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(ds.variable_names),
                      tuple(ds.variables["unit"]), 1.0 / ds.rate, 0.0, 0.0, GridModel(case), "c37.118")
    kw = {} if args.dist_factor is None else {"dist_factor": args.dist_factor}
    est = DAE(search_lines=False, **kw).fit(problem)
    seen = []
    test = est._is_disturbed

    def spy(st, d2, m):  # the test's input, frame by frame
        seen.append((st["k"], d2, m))
        return test(st, d2, m)

    est._is_disturbed = spy
    m = None
    for j, i in enumerate(ids):
        s = scen[i]
        st = est.init_state(EventInfo.from_scenario(s, "breakers", dt=problem.dt))
        seen.clear()
        for k in range(Z.shape[1]):
            st, _ = est.step(st, Z[j, k])
        k_fault = round(s.t_fault / problem.dt)
        k_clear = int(np.ceil(s.t_clear / problem.dt - 1e-9))
        d2 = {k: v for k, v, _ in seen}
        m = seen[-1][2]

        def most(sel):
            vals = [v for k, v in d2.items() if sel(k)]
            return max(vals) if vals else float("nan")

        print(f"scen {i} {'tripped' if s.trip else 'not tripped'}: d2 before {most(lambda k: k <= k_fault):.1f}, "
              f"fault on {most(lambda k: k_fault < k <= k_clear + 1):.1f}, after {most(lambda k: k > k_clear + 1):.1f}; "
              f"frames with an injection {st['n_injection']}", flush=True)
    point = kalman._chi2_point(1.0 - kalman.DIST_P, m)
    print(f"chi-square point (1 - {kalman.DIST_P}) of {m} channels {point:.1f}: threshold {est.dist_factor:g} x = "
          f"{est.dist_factor * point:.1f} (the EKF's {kalman.DIST_FACTOR:g} x = {kalman.DIST_FACTOR * point:.1f})")


if __name__ == "__main__":
    main()
