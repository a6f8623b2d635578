"""Selection on the validation split: the DAE estimator under two or more settings of one hyperparameter.

    python bench/perf/dae_validation.py                       # hold_voltages, A1, A4, A5, 10 scenarios
    python bench/perf/dae_validation.py --layouts A1,A8 --scenarios 20
    python bench/perf/dae_validation.py --vary adapt_g=false,true --mismatch 0 --events oracle --alpha 0.15

Scores ``dae`` with each value of ``--vary`` (default ``hold_voltages=false,true``) on the
validation scenarios of a world: by default the 5 % world (``val-m0.05-s0``, the validation split
re-simulated on perturbed grids with seeds apart from every test world's, as randomised training
builds it), told only the breaker operations, with C37.118 PMU errors: the real grid's world of the
boards, on data no board scores; ``--mismatch 0`` is the validation split on the design model
itself, ``--events oracle`` tells the fault, ``--alpha`` adds the paper's noise. Prints the pooled
ℓ2,rel [%] of each setting and every scenario's, the scenarios that lose track (the boards'
rule, ``bench.metrics.recovery``), and in how many scenarios each later setting is better than
the first. A hyperparameter default of the DAE is chosen here, never on the test split.
"""

from __future__ import annotations

import argparse

import numpy as np

from dsebench.bench import runner
from dsebench.bench.environment import environment
from dsebench.bench.metrics import noise_floor, recovery, summary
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
    ap.add_argument("--events", default="breakers", choices=["breakers", "oracle"])
    ap.add_argument("--noise", default="c37.118", help="the PMU error model: c37.118 or none")
    ap.add_argument("--alpha", type=float, default=0.0, help="the paper's noise level alpha (default 0)")
    ap.add_argument("--vary", default="hold_voltages=false,true",
                    help="NAME=V1,V2,...: the DAE hyperparameter to compare (numbers, true, false)")
    args = ap.parse_args(argv)
    name, _, values = args.vary.partition("=")
    settings = [_value(v) for v in values.split(",")]
    if not name or len(settings) < 2:
        raise SystemExit(f"--vary {args.vary!r}: give NAME=V1,V2 (two values or more)")
    error_model = None if args.noise == "none" else args.noise
    ds = runner.dataset_for({"preset": "paper"})
    case = load_case(ds.manifest["spec"]["case"])
    grid = GridModel(case)
    if args.mismatch > 0:
        world = build_world(ds, args.mismatch, seed=0, split="val", progress=True)
        index, X_world = world.index, world.X
    else:  # the design model itself: the dataset's own validation scenarios
        index = ds.split_index("val")
        X_world = np.asarray(ds.X)[index]
    n = min(args.scenarios, len(index))
    ids = index[:n]
    X = np.asarray(X_world[:n], dtype=np.float64)
    scen = ds.scenario_list()
    names, kinds = list(ds.variable_names), list(ds.variables["kind"])
    # the boards' failure rule (bench.runner): lost track over the frames after clearing, with the noise floor
    clear_frame = np.array([int(np.floor(scen[i].t_clear / (1.0 / ds.rate) + 1e-9)) + 1 for i in ids])
    floor = noise_floor(kinds, error_model, float(case.frequency_hz))
    print(f"# {environment()['cpu']}; validation world m={args.mismatch:g}, {n} scenarios, {args.events}, "
          f"{args.noise}, alpha {args.alpha:g}; DAE {name} in {settings}")
    for lay in args.layouts.split(","):
        buses = layout_buses(lay, case)
        Z = runner.measured_with(ds, [(index, X_world)], buses, PMUModel(alpha=args.alpha, error_model=error_model),
                                 0, float(case.frequency_hz))[ids]
        problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(names), tuple(ds.variables["unit"]),
                          1.0 / ds.rate, args.alpha, 0.0, grid, error_model)
        told = [EventInfo.from_scenario(scen[i], args.events, dt=problem.dt) for i in ids]
        per = []
        for value in settings:
            X_hat = DAE(**{name: value}).fit(problem).run_streams(Z, told).X
            per.append(np.array([summary(X[i:i + 1], X_hat[i:i + 1], names, kinds)["l2rel"] for i in range(n)]))
            pooled = summary(X, X_hat, names, kinds)
            lost = recovery(X, X_hat, clear_frame, problem.dt, floor=floor)["per_scenario"]["lost_track"]
            print(f"{lay} {name}={value!s:6} pooled {pooled['l2rel']:.3f} (V class {pooled.get('l2rel_V', float('nan')):.3f}), "
                  f"lost track in {int(lost.sum())} (scenarios {np.flatnonzero(lost).tolist()})  "
                  f"per scenario {np.round(per[-1], 3).tolist()}", flush=True)
        for value, p in zip(settings[1:], per[1:]):
            print(f"{lay} {name}={value} better than {name}={settings[0]} in {int((p < per[0]).sum())} of {n}",
                  flush=True)


def _value(text: str):
    """A command-line value: true/false, an int, a float."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(low)
    except ValueError:
        return float(low)


if __name__ == "__main__":
    main()
