"""The ``dsebench`` command line.

User mistakes (bad files, unknown names, bad options) end with a one-line
``dsebench: error: ...`` on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib.metadata import PackageNotFoundError, version

from tabulate import tabulate

from dsebench.grid_models.errors import DsebenchError


def _version() -> str:
    try:
        return version("dsebench")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def _add_case_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="ieee39",
                   help="built-in case name, a case directory, or a network file (.raw v33 or MATPOWER .m); "
                        "default: ieee39")
    p.add_argument("--dyr", default=None, help="PSS/E DYR file with the dynamic data (default: the .dyr beside "
                                               "the network file or in the case directory)")


def _print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


# ---- grid -----------------------------------------------------------------------------------
def cmd_grid_info(args) -> int:
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import named_layouts
    from dsebench.grid_models.shortcircuit import short_circuit_power

    case = load_case(args.case, args.dyr)
    sc = short_circuit_power(case)
    names = case.branch_names()
    info = {
        "case": case.name,
        "base_mva": case.base_mva,
        "frequency_hz": case.frequency_hz,
        "buses": [
            {"bus": b.number, "name": b.name, "base_kv": b.base_kv, "hv": b.hv, "scc_mva": float(s)}
            for b, s in zip(case.buses, sc.scc_mva)
        ],
        "generators": [
            {"name": g.name, "bus": g.bus, "mva": g.mbase_mva,
             "models": [r.model for r in case.dynamics if (r.bus, r.id) == (g.bus, g.id)]}
            for g in case.generators
        ],
        "branches": [
            {"name": n, "from_bus": br.from_bus, "to_bus": br.to_bus, "ckt": br.ckt,
             "kind": "transformer" if br.transformer else "line", "r_pu": br.r_pu, "x_pu": br.x_pu,
             "b_pu": br.b_pu, "ratio": br.tap, "in_service": br.in_service}
            for n, br in zip(names, case.branches)
        ],
        "scc_ranking": sc.ranking(),
        "layouts": named_layouts(case),
    }
    if args.json:
        _print_json(info)
        return 0
    print(f"case {case.name}: {len(case.buses)} buses, {len(case.generators)} generators, "
          f"{len(case.branches)} branches, base {case.base_mva:g} MVA, {case.frequency_hz:g} Hz")
    print()
    rows = [(b["bus"], b["name"], b["base_kv"], "HV" if b["hv"] else "MV", f"{b['scc_mva']:.0f}")
            for b in info["buses"]]
    print(tabulate(rows, headers=["bus", "name", "kV", "level", "S_cc [MVA]"]))
    print()
    print(tabulate([(g["name"], g["bus"], g["mva"], " ".join(g["models"])) for g in info["generators"]],
                   headers=["generator", "bus", "MVA", "dynamic models"]))
    print()
    print("S_cc ranking (highest first):", " ".join(f"{b:02d}" for b in info["scc_ranking"]))
    return 0


def cmd_grid_powerflow(args) -> int:
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.powerflow import run_powerflow

    # a power flow needs the network only: a DYR is read (and checked) when given with --dyr
    case = load_case(args.case, args.dyr, dynamics=args.dyr is not None)
    res = run_powerflow(case, tol=args.tol, flat_start=args.flat_start, enforce_q_limits=args.q_limits)
    if args.json:
        _print_json(res.to_dict())
        return 0
    print(f"power flow of {case.name}: converged in {res.iterations} iterations, "
          f"max mismatch {res.max_mismatch_pu:.2e} p.u.")
    print()
    print(tabulate([(b.number, b.name, f"{vm:.6f}", f"{va:.4f}")
                    for b, vm, va in zip(case.buses, res.vm_pu, res.va_deg)],
                   headers=["bus", "name", "V [p.u.]", "theta [deg]"]))
    print()
    print(tabulate([(g.name, g.bus, f"{p:.3f}", f"{q:.3f}")
                    for g, p, q in zip(case.generators, res.p_gen_mw, res.q_gen_mvar)],
                   headers=["generator", "bus", "P [MW]", "Q [Mvar]"]))
    return 0


def cmd_grid_export(args) -> int:
    from dsebench.grid_models.export import export_psse
    from dsebench.grid_models.io import load_case

    case = load_case(args.case, args.dyr)
    raw, dyr = export_psse(case, args.out)
    if args.json:
        _print_json({"raw": str(raw), "dyr": str(dyr)})
    else:
        print(f"wrote {raw} and {dyr}")
    return 0


# ---- simulate -------------------------------------------------------------------------------
def _parse_z(text: str) -> complex:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise DsebenchError(f"--fault-impedance {text!r}: give R,X in p.u. (e.g. 0,0.01) or one number") from None
    if len(parts) == 1:
        return complex(parts[0], 0.0)
    if len(parts) == 2:
        return complex(parts[0], parts[1])
    raise DsebenchError(f"--fault-impedance {text!r}: give R,X in p.u.")


def cmd_simulate(args) -> int:
    import pandas as pd

    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.storage import atomic_write
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    case = load_case(args.case, args.dyr)
    model = GridModel(case)
    fault = None
    if args.fault_bus is not None or args.fault_line is not None:
        if args.fault_bus is not None and args.fault_line is not None:
            raise DsebenchError("give either --fault-bus or --fault-line, not both")
        z = _parse_z(args.fault_impedance)
        if args.fault_bus is not None:
            if args.fault_bus not in case.bus_index():
                raise DsebenchError(f"--fault-bus {args.fault_bus}: no such bus in case {case.name!r}")
            fault = Fault(bus=args.fault_bus, z_pu=z)
        else:
            if args.fault_line not in model.branch_names:
                raise DsebenchError(f"--fault-line {args.fault_line}: no such branch (names look like "
                                    f"'16-17'; see 'dsebench grid info')")
            fault = Fault(branch=args.fault_line, location=args.fault_location, z_pu=z)
    elif args.trip:
        raise DsebenchError("--trip needs --fault-line")
    scen = Scenario(outages=tuple(args.outage or ()), fault=fault, t_fault=args.t_fault,
                    t_clear=None if fault is None else args.t_fault + args.clear, trip=args.trip)
    res = simulate(model, [scen], duration=args.duration, rate=args.rate, dt=args.dt)
    names = [v["name"] for v in variable_table(model)]
    frame = pd.DataFrame(res.full_state()[0], columns=names)
    frame.insert(0, "t", res.t)
    from pathlib import Path

    out = Path(args.out)
    if not out.parent.exists():
        raise DsebenchError(f"--out {out}: directory {out.parent} does not exist")
    atomic_write(out, lambda p: frame.to_csv(p, index=False, float_format="%.9g"))
    summary = {"out": str(out), "samples": len(frame), "variables": len(names), "stable": bool(res.stable[0]),
               "t_loss_of_synchronism": None if res.stable[0] else float(res.t_unstable[0])}
    if args.json:
        _print_json(summary)
    else:
        print(f"wrote {out}: {len(frame)} samples x {len(names)} variables")
    if not res.stable[0]:
        print(f"dsebench: warning: loss of synchronism at t = {res.t_unstable[0]:.2f} s "
              "(rotor-angle spread beyond 180 degrees from the centre of inertia)", file=sys.stderr)
    return 0


# ---- dataset --------------------------------------------------------------------------------
def cmd_dataset_build(args) -> int:
    from dsebench.grid_models.dataset import build_dataset, default_dir, preset_spec

    from dsebench.grid_models.perturb import check_mismatch

    for mismatch in args.mismatch or []:  # a bad value fails before anything is simulated
        check_mismatch(mismatch)
    if "andes" in (args.world or []):  # a missing ANDES fails before anything is simulated
        from dsebench.grid_models.andes_world import andes_version

        andes_version()
    spec = preset_spec(args.preset, n_scenarios=args.scenarios, seed=args.seed, case=args.case)
    out = args.out or default_dir(spec, args.preset)
    ds = build_dataset(spec, out, preset=args.preset, n_jobs=args.jobs, progress=not args.json)
    m = ds.manifest
    info = {"path": str(ds.path), "shape": m["shape"]["X"], "content_hash": m["content_hash"],
            "n_candidates": m["n_candidates"], "n_unstable_skipped": m["n_unstable_skipped"],
            "split_counts": m["split_counts"], "build_seconds": m["build_seconds"], "worlds": []}
    worlds = []
    for mismatch in args.mismatch or []:  # the grid's worlds: the test scenarios re-simulated, nothing else
        import time

        from dsebench.grid_models.worlds import build_world

        t0 = time.perf_counter()
        w = build_world(ds, mismatch, seed=args.world_seed, split="test", n_jobs=args.jobs, progress=not args.json)
        worlds.append(w)
        info["worlds"].append({"mismatch": mismatch, "path": str(w.path), "world_hash": w.world_hash,
                               "scenarios": len(w.index), "redrawn": w.n_redrawn,
                               "seconds": round(time.perf_counter() - t0, 1)})
    for world in dict.fromkeys(args.world or []):  # another simulator's world: the test scenarios in ANDES
        info["worlds"].append(_andes_world_info(ds, args))
    if args.json:
        _print_json(info)
    else:
        n, T, v = info["shape"]
        print(f"dataset {ds.path}: {n} scenarios x {T} samples x {v} variables "
              f"({info['n_unstable_skipped']} unstable candidates skipped), split {info['split_counts']}, "
              f"content hash {info['content_hash'][:16]}")
        for w in info["worlds"]:
            if w.get("simulator") == "andes":
                print(f"world andes: {w['scenarios']} test scenarios re-simulated by ANDES {w['andes_version']} "
                      f"in {w['seconds']:g} s ({w['seconds_per_scenario_median']} s per scenario, median); "
                      f"{w['failed']} did not finish -> {w['path']}")
                for f in w["failures"]:
                    print(f"  scenario {f['scenario']}: {' '.join(f['reason'].split())}")
                if w["retried"]:
                    print(f"  {len(w['retried'])} bolted faults finished at a fault reactance of "
                          f"{w['retried'][0]['fault_x_pu']:g} p.u. after failing at the first (scenarios "
                          f"{', '.join(str(r['scenario']) for r in w['retried'])})")
                if w["unmapped"]:
                    print(f"  {len(w['unmapped'])} variables have no ANDES counterpart (scored as missing)")
                gap = ", ".join(f"{k} {v:.3f}" for k, v in w["sim_gap_l2rel"].items())
                print(f"  sim-to-sim gap, l2,rel [%] of dsebench's trajectories against ANDES's: {gap}")
                continue
            print(f"world mismatch {w['mismatch']:g}: {w['scenarios']} test scenarios re-simulated on perturbed grids "
                  f"({w['redrawn']} unstable draws redrawn) in {w['seconds']:g} s -> {w['path']}")
    return 0


def _andes_world_info(ds, args) -> dict:
    """Build the andes world of the test split; its summary, with the sim-to-sim gap per class."""
    import time

    from dsebench.bench.metrics import CLASSES
    from dsebench.bench.runner import sim_gap
    from dsebench.grid_models.andes_world import build_andes_world

    t0 = time.perf_counter()
    w = build_andes_world(ds, split="test", n_jobs=args.jobs, progress=not args.json)
    gap = {}
    if (~w.failed).any():
        score = sim_gap(ds, w, w.index[~w.failed])
        gap = {"all": score["l2rel"], **{c: score[f"l2rel_{c}"] for c in CLASSES if f"l2rel_{c}" in score}}
    return {"simulator": "andes", "andes_version": w.manifest["andes_version"], "path": str(w.path),
            "world_hash": w.world_hash, "scenarios": len(w.index), "failed": w.n_failed,
            "failures": w.manifest["failed"], "retried": w.manifest.get("retried", []), "unmapped": w.unmapped,
            "seconds": round(time.perf_counter() - t0, 1),
            "seconds_per_scenario_median": w.manifest["seconds_per_scenario_median"], "sim_gap_l2rel": gap}


def cmd_dataset_info(args) -> int:
    from dsebench.grid_models.dataset import load_dataset

    ds = load_dataset(args.path)
    m = ds.manifest
    if args.json:
        _print_json(m)
        return 0
    n, T, v = m["shape"]["X"]
    print(f"{ds.path}: {n} scenarios x {T} samples x {v} variables, {m['rate_hz']:g} frames/s, "
          f"content hash {m['content_hash'][:16]}")
    counts = ds.scenarios.groupby("configuration_name").size()
    print(tabulate(counts.reset_index().values.tolist(), headers=["configuration", "scenarios"]))
    return 0


# ---- observability ----------------------------------------------------------------------------
def cmd_observability(args) -> int:
    from dsebench.estimators.observability import analyse, describe
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout

    case = load_case(args.case, args.dyr)
    layout = resolve_layout(args.layout, case)
    res = analyse(GridModel(case), layout, dt=1.0 / args.rate, horizon_s=args.horizon)
    res["layout_name"] = args.layout
    if args.json:
        _print_json(res)
    else:
        print(f"layout {args.layout}: {len(layout)} PMU(s) at buses {' '.join(f'{b:02d}' for b in layout)}")
        print(f"filter state n = {res['n']}, measurements m = {res['m']}, horizon {res['horizon_frames']} frames")
        print(f"rank of the observability matrix: {res['rank']} of {res['n']}; condition number "
              f"{res['condition_number']:.3g}")
        print(f"verdict: {describe(res)} (unobservable: an unobservable direction moves the machine states; "
              f"condition > {res['thresholds']['weak_cond']:.0e}: weakly observable)")
    return 0


# ---- run / report / compare ----------------------------------------------------------------------
def _command_line(argv_tail) -> str:
    import shlex

    return "dsebench " + " ".join(shlex.quote(a) for a in argv_tail)


def cmd_run(args) -> int:
    import os

    if args.jobs > 1:  # workers share the cores: BLAS threads per worker, for processes started afresh (Dask's);
        # the forked workers of the local executor have numpy loaded already and limit theirs (runner._share_cores)
        share = str(max(1, (os.cpu_count() or 1) // args.jobs))
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, share)
    from dsebench.bench.report import write_report
    from dsebench.bench.runner import run_suite
    from dsebench.bench.suite import load_suite

    suite = load_suite(args.suite)
    out = args.out or f"results/{suite.name}"
    if args.plan:
        return _plan(suite, out, args)
    df = run_suite(suite, out, only=args.only, jobs=args.jobs, executor=args.executor, scheduler=args.scheduler,
                   resume=args.resume, progress=not args.json)
    # a partial run (--only) never overwrites the suite's committed board in leaderboards/: unless
    # told where, its board of what is there goes beside its cells
    boards = args.leaderboards or (os.path.join(out, "leaderboards") if args.only else None)
    md = write_report(out, suite.name, args.command_line, out_dir=boards)
    n_err = int((df["status"] == "error").sum())
    floors = int((df.get("estimator_name") == "svd_floor").sum()) if "estimator_name" in df.columns else 0
    n_cells = len(df) - floors
    if args.json:
        _print_json({"results": str(out), "leaderboard": str(md), "cells": n_cells, "floors": floors,
                     "errors": n_err})
    else:
        print(f"{n_cells} cells ({n_err} failed) and {floors} floor rows -> {out}/results.parquet; leaderboard {md}")
        for _, r in df[df["status"] == "error"].iterrows():
            print(f"  cell {r['estimator']} on {r['layout']} failed: {r['error']}", file=sys.stderr)
    return 0


def _plan(suite, out, args) -> int:
    from dsebench.bench import plan

    plan.check_out_dir(out)
    cells = plan.plan(suite, out, only=args.only)
    if args.json:
        table = plan.summary(cells)
        _print_json({"suite": suite.name, "results": str(out), "cells": len(cells),
                     "done": int(cells["done"].sum()), "dataset_hash": cells.attrs["dataset_hash"],
                     "other_datasets": cells.attrs["other_datasets"],
                     "estimators": [{k: (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
                                    for r in table.to_dict("records")]})
    else:
        print(plan.render(cells, suite.name, out))
    return 0


def cmd_report(args) -> int:
    import json as _json
    from pathlib import Path

    from dsebench.bench.report import write_report

    results = Path(args.results)
    cells = sorted((results / "cells").glob("*.json")) if results.is_dir() else []
    if results.is_dir() and cells and (args.collect or not (results / "results.parquet").exists()):
        from dsebench.bench.runner import collect

        collect(results)
    name = args.suite or (_json.loads(cells[0].read_text())["suite"] if cells else results.stem)
    md = write_report(results, name, args.command_line, out_dir=args.leaderboards)
    print(f"wrote {md}")
    return 0


def cmd_archive_pack(args) -> int:
    import json as _json
    from pathlib import Path

    from dsebench.bench.archive import pack

    out = Path(args.results)
    cells = sorted((out / "cells").glob("*.json")) if out.is_dir() else []
    # (no cells: pack says so before it writes anything)
    dest = args.into or (f"runs/{_json.loads(cells[0].read_text())['suite']}" if cells else "runs")
    counts = pack(out, dest)
    print(f"{counts['cells']} cells packed into {dest} ({counts['kept']} already there), "
          f"{counts['curves']} learning curves, {counts['samples']} reconstruction samples")
    return 0


def cmd_archive_unpack(args) -> int:
    from dsebench.bench.archive import unpack

    counts = unpack(args.packed, args.out)
    print(f"{counts['cells']} cells unpacked into {args.out} ({counts['kept']} already there), "
          f"{counts['curves']} learning curves, {counts['samples']} reconstruction samples")
    return 0


def cmd_compare(args) -> int:
    from dsebench.bench.compare import compare, parse_rules, read_results

    rules = parse_rules(args.fail_on)
    table, violations = compare(read_results(args.old), read_results(args.new), rules)
    print(table)
    if violations:
        for v in violations:
            print(f"dsebench: regression: {v}", file=sys.stderr)
        return 1
    return 0


# ---- list -----------------------------------------------------------------------------------
def cmd_list(args) -> int:
    if args.what == "layouts":
        from dsebench.grid_models.io import load_case
        from dsebench.grid_models.layouts import named_layouts

        layouts = named_layouts(load_case(args.case, args.dyr))
        if args.json:
            _print_json(layouts)
        else:
            print(tabulate([(k, len(v), " ".join(f"{b:02d}" for b in v)) for k, v in layouts.items()],
                           headers=["layout", "PMUs", "buses"]))
    elif args.what == "estimators":
        from dsebench.estimators.registry import check_all

        entries = check_all()
        rows = [{"name": e.name, "target": e.target, "origin": e.origin, "status": "ok" if e.error is None else
                 "import failed", "error": e.error} for e in entries]
        if args.json:
            _print_json(rows)
        else:
            print(tabulate([(r["name"], r["origin"], r["target"], r["status"] if r["error"] is None else r["error"])
                            for r in rows], headers=["estimator", "from", "class", "status"]))
    elif args.what == "suites":
        from dsebench.bench.suite import SuiteError, load_suite, shipped_suites

        rows = []
        for name in shipped_suites():
            try:
                su = load_suite(name)
            except SuiteError as exc:  # e.g. npcc's files are not installed here: list it, say why
                rows.append({"name": name, "cells": None, "description": f"not runnable here: {exc}"})
                continue
            rows.append({"name": name, "cells": len(su.cells()), "description": su.description})
        if args.json:
            _print_json(rows)
        else:
            print(tabulate([(r["name"], "–" if r["cells"] is None else r["cells"], r["description"]) for r in rows],
                           headers=["suite", "cells", "description"]))
    elif args.what == "cases":
        from dsebench.grid_models.io import BUILTIN_CASES

        if args.json:
            _print_json(list(BUILTIN_CASES))
        else:
            print("\n".join(BUILTIN_CASES))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dsebench",
        description="Benchmark suite for power-system dynamic state estimation (SHRED, SDN, EKF, UKF) "
                    "on the IEEE 39-bus system.",
    )
    parser.add_argument("--version", action="version", version=f"dsebench {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    grid = sub.add_parser("grid", help="the network case: info, power flow, export",
                          description="Inspect the network case: data, power flow, short-circuit power, export.")
    gsub = grid.add_subparsers(dest="grid_command", metavar="SUBCOMMAND")
    gsub.required = True

    p = gsub.add_parser("info", help="buses, generators, branches, S_cc ranking and PMU layouts",
                        description="Print buses (with S_cc), generators, branches, the S_cc ranking and "
                                    "the named PMU layouts.")
    _add_case_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    p.set_defaults(func=cmd_grid_info)

    p = gsub.add_parser("powerflow", help="Newton-Raphson AC power flow",
                        description="Solve the AC power flow (Newton-Raphson) and print bus voltages and "
                                    "generator outputs.")
    _add_case_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    p.add_argument("--flat-start", action="store_true", help="start from 1 p.u., 0 degrees")
    p.add_argument("--q-limits", action="store_true", help="enforce generator reactive limits (PV -> PQ)")
    p.add_argument("--tol", type=float, default=1e-10, help="mismatch tolerance in p.u. (default 1e-10)")
    p.set_defaults(func=cmd_grid_powerflow)

    p = gsub.add_parser("export", help="write the case as PSS/E RAW v33 + DYR",
                        description="Write the case as PSS/E RAW v33 + DYR, readable by PSS/E, ANDES, "
                                    "PowerWorld.")
    _add_case_args(p)
    p.add_argument("--format", choices=["psse"], default="psse", help="output format (default psse)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--json", action="store_true", help="print the written paths as JSON")
    p.set_defaults(func=cmd_grid_export)

    p = sub.add_parser("simulate", help="simulate one scenario and write its trajectory as CSV",
                       description="Simulate one scenario (optional fault, clearing, line outages) and write one "
                                   "CSV row per PMU sample: t, then V_BUS, theta_BUS, f_BUS for every bus, then "
                                   "omega, delta, psi1d, psi1q, psi2q, psifd for every generator.")
    _add_case_args(p)
    p.add_argument("--outage", action="append", metavar="LINE",
                   help="branch out of service for the whole run, e.g. 16-17 (repeatable)")
    p.add_argument("--fault-bus", type=int, metavar="N", help="three-phase fault at bus N")
    p.add_argument("--fault-line", metavar="FROM-TO", help="three-phase fault on line FROM-TO")
    p.add_argument("--fault-location", type=float, default=0.5,
                   help="fault position along the line, 0..1 from the from-bus (default 0.5)")
    p.add_argument("--fault-impedance", default="0,1e-5", metavar="R,X",
                   help="fault impedance in p.u. (default 0,1e-5: bolted)")
    p.add_argument("--t-fault", type=float, default=1.0, help="fault time in s (default 1.0)")
    p.add_argument("--clear", type=float, default=0.1, help="clearing time after the fault, s (default 0.10)")
    p.add_argument("--trip", action="store_true", help="clear by opening the faulted line")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time, s (default 10)")
    p.add_argument("--rate", type=float, default=50.0, help="PMU frames per second (default 50)")
    p.add_argument("--dt", type=float, default=0.005, help="integration step, s (default 0.005)")
    p.add_argument("--out", required=True, help="output CSV file")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_simulate)

    ds = sub.add_parser("dataset", help="build or inspect the fault-scenario dataset",
                        description="Build or inspect the fault-scenario dataset.")
    dsub = ds.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    dsub.required = True
    p = dsub.add_parser("build", help="simulate the dataset (cached: a second run reuses it)",
                        description="Simulate the fault-scenario dataset into DIR (X.npy, t.npy, variables.csv, "
                                    "scenarios.csv, manifest.json). Reuses a complete dataset built with the same "
                                    "arguments and resumes an interrupted build.")
    p.add_argument("--preset", default="paper", help="paper (680 scenarios, 15 configurations, ieee39), small (tests) or npcc (the paper's drawing "
                        "on the NPCC 140-bus system)")
    p.add_argument("--scenarios", type=int, default=None, help="number of stable scenarios (preset default)")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    p.add_argument("--case", default=None, help="case (default: the preset's, ieee39 or npcc)")
    p.add_argument("--out", default=None, help="directory (default: a cache directory named by the arguments)")
    p.add_argument("-j", "--jobs", type=int, default=None, help="worker processes (default: CPU count)")
    p.add_argument("--mismatch", type=float, action="append", metavar="M",
                   help="also simulate the test scenarios on grids that differ from the design model by up to M "
                        "(a fraction in [0, 1); repeat for several worlds; see docs/protocol.md)")
    p.add_argument("--world-seed", type=int, default=0, help="seed of the grids' draws (default 0)")
    p.add_argument("--world", action="append", choices=["andes"],
                   help="also re-simulate the test scenarios in another simulator: andes (ANDES on the exported "
                        "case, run as a separate program; the optional extra dsebench[andes]); prints the "
                        "sim-to-sim gap")
    p.add_argument("--json", action="store_true", help="print a JSON summary, no progress bar")
    p.set_defaults(func=cmd_dataset_build)
    p = dsub.add_parser("info", help="describe a built dataset", description="Describe a built dataset.")
    p.add_argument("path", help="dataset directory")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.set_defaults(func=cmd_dataset_info)

    p = sub.add_parser("run", help="run a benchmark suite and write its leaderboard",
                       description="Run a suite (a shipped name like 'smoke', or a TOML file): expand its sweep into "
                                   "cells, run them, write results (parquet + csv) and the markdown leaderboard "
                                   "with plots.")
    p.add_argument("suite", help="shipped suite name (see 'dsebench list suites') or a path to a TOML file")
    p.add_argument("--only", help="select cells, e.g. estimator=ukf,layout=A5")
    p.add_argument("-j", "--jobs", type=int, default=1, help="parallel workers (default 1)")
    p.add_argument("--executor", choices=["local", "dask"], default="local", help="where cells run")
    p.add_argument("--scheduler", help="Dask scheduler address (default: a LocalCluster)")
    p.add_argument("--resume", action="store_true",
                   help="continue a run in --out (the default: cells already there are never recomputed)")
    p.add_argument("--out", help="results directory (default results/SUITE)")
    p.add_argument("--leaderboards", help="where the leaderboard and plots go (default leaderboards/; "
                                          "with --only, OUT/leaderboards)")
    p.add_argument("--json", action="store_true", help="print a JSON summary, no progress bars")
    p.add_argument("--plan", action="store_true",
                   help="run nothing: say which cells of the suite (or --only) are done in --out, and what the "
                        "rest will cost in CPU hours, from the done cells' own times")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="rebuild leaderboard and plots from stored results",
                       description="Rebuild the leaderboard and plots from a results directory without rerunning.")
    p.add_argument("results", help="results directory (with results.parquet or cells/)")
    p.add_argument("--suite", help="suite name for the file names (default: from the results)")
    p.add_argument("--leaderboards", help="output directory (default leaderboards/)")
    p.add_argument("--collect", action="store_true",
                   help="collect every cell of RESULTS/cells first (a folder that several runs, e.g. the pieces of "
                        "a long board, wrote into: its results.parquet lists the last run's cells only)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("archive", help="a results folder in the compact form a repository keeps, and back",
                       description="Pack a results folder's cells, per-scenario scores and learning curves into the "
                                   "compact form a repository keeps (runs/SUITE: docs/suites.md, 'Running a long "
                                   "board across sessions'), or unpack one into a results folder that 'dsebench run "
                                   "--out' resumes and 'dsebench report' reads. Both only add what is missing.")
    asub = p.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
    q = asub.add_parser("pack", help="add a results folder's cells to a packed run",
                        description="Add the cells of a results folder that the packed run lacks.")
    q.add_argument("results", help="results directory (dsebench run --out)")
    q.add_argument("--into", help="packed run (default runs/SUITE, SUITE from the cells)")
    q.set_defaults(func=cmd_archive_pack)
    q = asub.add_parser("unpack", help="write a packed run's cells into a results folder",
                        description="Write the cells of a packed run that the results folder lacks.")
    q.add_argument("packed", help="packed run, e.g. runs/realistic-rerun")
    q.add_argument("--out", required=True, help="results directory to write (dsebench run --out, dsebench report)")
    q.set_defaults(func=cmd_archive_unpack)

    p = sub.add_parser("compare", help="compare two results tables; non-zero exit on a regression",
                       description="Compare two results tables cell by cell; with --fail-on, exit 1 when a metric "
                                   "got worse by more than allowed (e.g. l2rel:+5%%, latency_p50_ms:+0.5).")
    p.add_argument("old", help="old results (directory, .parquet or .csv)")
    p.add_argument("new", help="new results")
    p.add_argument("--fail-on", help="comma-separated METRIC:+X%% (relative) or METRIC:+X (absolute) rules")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("observability", help="observability of the Kalman filters' state from a PMU layout",
                       description="Linearised observability analysis at the pre-fault operating point: rank and "
                                   "condition number of the observability matrix over a horizon, and a verdict.")
    _add_case_args(p)
    p.add_argument("--layout", required=True, help="A1..A8, B1..B9, or a comma-separated bus list")
    p.add_argument("--rate", type=float, default=50.0, help="PMU frames per second (default 50)")
    p.add_argument("--horizon", type=float, default=1.0, help="horizon in s (default 1)")
    p.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    p.set_defaults(func=cmd_observability)

    p = sub.add_parser("list", help="list estimators, layouts, cases",
                       description="List the estimators (built-in and plugins, with import errors), the named PMU "
                                   "layouts, or the built-in cases.")
    p.add_argument("what", choices=["suites", "estimators", "layouts", "cases"])
    _add_case_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    p.set_defaults(func=cmd_list)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = _command_line(sys.argv[1:] if argv is None else argv)
    from dsebench import numerics
    from dsebench.bench.allocator import tune_allocator

    tune_allocator()  # the filters' large arrays: keep freed memory (same numbers, half the UKF's npcc step)

    if (bad := numerics.check_mode()) is not None:
        print(f"dsebench: error: {bad}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except DsebenchError as exc:
        print(f"dsebench: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co.: not an error
        sys.stderr.close()
        return 0
    except OSError as exc:  # unreadable input, unwritable output
        print(f"dsebench: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dsebench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
