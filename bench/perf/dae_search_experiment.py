"""An experiment behind ``search_lines`` (the DAE estimator's search for a fault cleared with no line
opened): on the validation split of the 5 % world, told only the breakers, C37.118 PMUs, for each
fault cleared with no line opened among the first N scenarios, the estimator's search run
``--wait`` frames after the disturbance was first flagged, beside the fault itself (its true line,
place and clearing time) and no fault, all from the same state and over the same frames:

    python bench/perf/dae_search_experiment.py --layout A8 --scenarios 20 --wait 15

It prints each one's PMU chi-square (the sum over the frames of the innovations' chi-square under
the designer's R: what the search minimises), the true line's rank after the first stage, and the
l2,rel [%] over the frames after the search's frame of the stream without the search ("base"),
going on from the hypothesis found, and going on from the truth. The estimator's acceptance rule
(``SEARCH_ACCEPT``) was set from its output at 1 and 3 PMUs; its effect was then measured by
``bench/perf/dae_validation.py --vary search_lines=false,true``
(``bench/perf/results/dae_search_lines_validation.log``). It calls the DAE's own search
(``DAE._search_stages``) and replay (``DAE._replay``), as an experiment on it may, so it runs
the stages the estimator runs. ``--ids`` picks scenarios among the first N; each line also
gives the true fault's start and the search's t_q."""

from __future__ import annotations

import argparse
import time

import numpy as np

from dsebench.bench import runner
from dsebench.bench.metrics import summary
from dsebench.bench.suite import layout_buses
from dsebench.estimators import dae as daem
from dsebench.estimators.base import Problem
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.grid_models.dynamics import GridModel, Topology
from dsebench.grid_models.io import load_case
from dsebench.grid_models.pmu import PMUModel, channel_names
from dsebench.grid_models.worlds import build_world


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layout", default="A8")
    ap.add_argument("--scenarios", type=int, default=20, help="the first N validation scenarios")
    ap.add_argument("--wait", type=int, default=daem.SEARCH_WAIT, help="frames after the first flagged one")
    ap.add_argument("--ids", default="", help="only these scenario ids among them (comma-separated)")
    args = ap.parse_args(argv)
    ds = runner.dataset_for({"preset": "paper"})
    case = load_case(ds.manifest["spec"]["case"])
    grid = GridModel(case)
    world = build_world(ds, 0.05, seed=0, split="val", progress=False)
    ids = world.index[:args.scenarios]
    X = np.asarray(world.X[:args.scenarios], dtype=float)
    scen = ds.scenario_list()
    names, kinds = list(ds.variable_names), list(ds.variables["kind"])
    buses = layout_buses(args.layout, case)
    Z = runner.measured_with(ds, [(world.index, world.X)], buses, PMUModel(alpha=0, error_model="c37.118"), 0,
                             float(case.frequency_hz))[ids]
    problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(names), tuple(ds.variables["unit"]),
                      1.0 / ds.rate, 0.0, 0.0, grid, "c37.118")
    est = DAE(search_lines=False).fit(problem)  # the stream without the search: the search is run here
    dt = problem.dt
    for j, i in enumerate(ids):
        s = scen[i]
        if s.trip or (args.ids and str(i) not in args.ids.split(",")):
            continue
        events = EventInfo.from_scenario(s, "breakers", dt=dt)
        st, outs, hit = est.init_state(events), [], None
        for k in range(Z.shape[1]):
            if hit is None and st["pending"] is not None and len(st["pending"][1]) == args.wait:
                hit = (k, st["pending"])
            st, out = est.step(st, Z[j, k])
            outs.append(out)
        base = np.array(outs)
        if hit is None:
            pooled = summary(X[j:j + 1], base[None], names, kinds)["l2rel"]
            print(f"scen {i} {s.fault.branch}: no disturbance flagged; l2,rel {pooled:.3f} (whole record)", flush=True)
            continue
        k, (start, frames) = hit
        frames = list(frames) + [Z[j, k]]
        t_q = (start["k"] - 1) * dt
        t0 = time.time()

        def replay(segments):
            return est._replay(start, frames, events, segments)

        fits, found = est._search_stages(start, frames, events, t_q, ())  # the estimator's own stages
        if found is None:
            print(f"scen {i} {s.fault.branch}: every hypothesis diverged", flush=True)
            continue
        b = found[3]
        per_line = {}
        for (line, loc, dur), f in fits.items():
            if loc == 0.5 and dur in daem.SEARCH_DURATIONS:  # the first stage's
                per_line[line] = min(per_line.get(line, np.inf), f)
        order = sorted(per_line, key=per_line.get)
        f_true, st_true, _ = replay(((0.0, Topology()), (s.t_fault, Topology(fault=s.fault)), (s.t_clear, Topology())))
        f_none = replay(((0.0, Topology()),))[0]
        st_found = found[1]
        post = slice(k + 1, None)

        def going_on(state):
            state = dict(state)
            state.update({"fit": None, "handling": True, "pending": None})
            rest = []
            for kk in range(k + 1, Z.shape[1]):
                state, out = est.step(state, Z[j, kk])
                rest.append(out)
            return summary(X[j:j + 1, post], np.array(rest)[None], names, kinds)["l2rel"]

        e_base = summary(X[j:j + 1, post], base[None, post], names, kinds)["l2rel"]
        print(f"scen {i} {s.fault.branch}@{s.fault.location:.2f} from {s.t_fault:.3f} s (t_q {t_q:.2f}) "
              f"cleared after {s.t_clear - s.t_fault:.3f} s: "
              f"chi2 truth {f_true:.0f}, no fault {f_none:.0f}, found {b} {fits[b]:.0f} "
              f"({fits[b] / f_none:.3g} of no fault); true line's rank after stage 1 "
              f"{order.index(s.fault.branch) + 1}/{len(order)}; {len(fits)} hypotheses, {time.time() - t0:.0f} s; "
              f"l2,rel after the search's frame: base {e_base:.3f}, found {going_on(st_found):.3f}, "
              f"truth {going_on(st_true):.3f}", flush=True)


if __name__ == "__main__":
    main()
