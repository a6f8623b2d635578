"""Selection on the validation split: the DAE estimator with and without held voltages.

    python bench/perf/dae_validation.py                       # A1, A4, A5, the first 10 scenarios
    python bench/perf/dae_validation.py --layouts A1,A8 --scenarios 20

Scores ``dae`` with ``hold_voltages`` False and True on the validation scenarios of the 5 % world
(``val-m0.05-s0``, the validation split re-simulated on perturbed grids with seeds apart from every
test world's, as randomised training builds it), told only the breaker operations, with C37.118
PMU errors: the real grid's world of the boards, on data no board scores. Prints the pooled
ℓ2,rel [%] of each and every scenario's, and in how many scenarios held voltages are better.
A hyperparameter default of the DAE is chosen here, never on the test split.
"""

from __future__ import annotations

import argparse

import numpy as np

from dsebench.bench import runner
from dsebench.bench.environment import environment
from dsebench.bench.metrics import summary
from dsebench.bench.suite import layout_buses
from dsebench.estimators.base import Problem
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.grid_models.dynamics import GridModel
from dsebench.grid_models.io import load_case
from dsebench.grid_models.pmu import PMUModel, channel_names
from dsebench.grid_models.worlds import build_world


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layouts", default="A1,A4,A5")
    ap.add_argument("--scenarios", type=int, default=10, help="the first N validation scenarios (default 10)")
    ap.add_argument("--mismatch", type=float, default=0.05)
    args = ap.parse_args(argv)
    ds = runner.dataset_for({"preset": "paper"})
    case = load_case(ds.manifest["spec"]["case"])
    grid = GridModel(case)
    world = build_world(ds, args.mismatch, seed=0, split="val", progress=True)
    n = min(args.scenarios, len(world.index))
    ids = world.index[:n]
    X = np.asarray(world.X[:n], dtype=np.float64)
    scen = ds.scenario_list()
    names, kinds = list(ds.variable_names), list(ds.variables["kind"])
    print(f"# {environment()['cpu']}; validation world m={args.mismatch:g}, {n} scenarios, breakers, c37.118")
    for lay in args.layouts.split(","):
        buses = layout_buses(lay, case)
        Z = runner.measured_with(ds, [(world.index, world.X)], buses, PMUModel(error_model="c37.118"), 0,
                                 float(case.frequency_hz))[ids]
        problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(names), tuple(ds.variables["unit"]),
                          1.0 / ds.rate, 0.0, 0.0, grid, "c37.118")
        told = [EventInfo.from_scenario(scen[i], "breakers", dt=problem.dt) for i in ids]
        per = {}
        for hold in (False, True):
            X_hat = DAE(hold_voltages=hold).fit(problem).run_streams(Z, told).X
            per[hold] = np.array([summary(X[i:i + 1], X_hat[i:i + 1], names, kinds)["l2rel"] for i in range(n)])
            pooled = summary(X, X_hat, names, kinds)["l2rel"]
            print(f"{lay} hold_voltages={hold!s:5}  pooled {pooled:.3f}  per scenario {np.round(per[hold], 3).tolist()}",
                  flush=True)
        print(f"{lay} held voltages better in {int((per[True] < per[False]).sum())} of {n}", flush=True)


if __name__ == "__main__":
    main()
