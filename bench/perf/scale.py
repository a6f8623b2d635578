"""Benchmark: how every cost grows with the grid, ieee39 against npcc (and any case given by path).

    python bench/perf/scale.py [--case ieee39 --case npcc ...] [--scenarios 40] [--andes 3]
                               [--frames 60] [--epochs 5] [--out bench/perf/results/scale.md]

One table, one column per case and one ratio column per case after the first (the 39-bus one):

- the model: buses, machines, dynamic states, full-state variables;
- dataset build: seconds per stable scenario of a ``--scenarios``-run build in one process
  (the dataset's own batched simulation, 10 s runs, the paper set's drawing);
- the simulator against ANDES: the first ``--andes`` of those scenarios simulated one at a time
  by dsebench and by ANDES (``andes run`` on dsebench's v33 export of the same case, as the andes
  world does), seconds per scenario and dsebench's speed-up (skipped without ANDES);
- dataset memory: MB per scenario (float32, 501 frames) and for the case's preset;
- each estimator on that small dataset: fit seconds (SHRED and SDN for a fixed ``--epochs``
  epochs, so that the figure is the cost of training at this size, not of early stopping; the quicker
  of two fits), and the
  p50/p99 [ms] of one streaming step over ``--frames`` frames of a test scenario, at A5 and A1
  (every bus), with the PMU errors of IEEE C37.118.1 and the breaker operations told.

Everything runs on one core: BLAS and torch threads are pinned to 1 before numpy loads. The
ratios are those of this run; timings of a shared machine move by 10 % or so between runs.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tabulate import tabulate  # noqa: E402

#: the estimators and their hyperparameters for the fit figures (SHRED and SDN: a fixed budget)
ESTIMATORS = ("shred", "sdn", "linear", "mean", "ekf", "ukf")
LAYOUTS = ("A5", "A1")
PRESET_OF = {"ieee39": "paper", "npcc": "npcc"}


def _spec(case: str, n: int):
    from dsebench.grid_models.dataset import PRESETS, preset_spec

    preset = PRESET_OF.get(case)
    base = preset_spec(preset) if preset else replace(PRESETS["paper"], case=case)
    # a few configurations, so that the candidates' outages are drawn as the preset draws them
    return replace(base, n_scenarios=n, n_configurations=min(base.n_configurations, 4)), preset


def _model_rows(case_name):
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.simulate import variable_table

    case = load_case(case_name)
    model = GridModel(case)
    return case, model, {"buses": len(case.buses), "machines": model.n_gen, "dynamic states": model.n_states,
                         "full-state variables": len(variable_table(model))}


def _build(spec, tmp):
    from dsebench.grid_models.dataset import build_dataset

    t0 = time.perf_counter()
    ds = build_dataset(spec, Path(tmp) / "ds", n_jobs=1, progress=False)
    return ds, (time.perf_counter() - t0) / ds.X.shape[0]


def _vs_andes(case, model, ds, k):
    """(dsebench s/scenario one at a time, ANDES s/scenario) over the first k scenarios, or Nones."""
    from dsebench.grid_models import andes_world as aw
    from dsebench.grid_models.simulate import simulate

    try:
        aw.andes_version()
    except aw.AndesMissing:
        return None, None
    scen = ds.scenario_list()[:k]
    spec = ds.manifest["spec"]
    sim = {key: spec[key] for key in ("duration", "rate", "dt", "pmu_tf")}
    t0 = time.perf_counter()
    for s in scen:
        simulate(model, [s], duration=sim["duration"], rate=sim["rate"], dt=sim["dt"], pmu_tf=sim["pmu_tf"])
    ours = (time.perf_counter() - t0) / len(scen)
    with tempfile.TemporaryDirectory() as tmp:
        base = aw.convert_case(case, Path(tmp) / "case")
        lines = aw.line_index(case, base)
        n_frames = len(ds.t)
        secs = [aw.run_scenario(case, base, lines, s, sim, n_frames, work_dir=tmp)["seconds"] for s in scen]
    return ours, float(np.mean(secs))


def _memory(ds, preset):
    from dsebench.grid_models.dataset import preset_spec

    per = ds.X[0].size * 4 / 2**20
    n = preset_spec(preset).n_scenarios if preset else 680
    return per, per * n, n


def _problem(ds, X, case, model, layout):
    from dsebench.estimators.base import Problem, Trajectories
    from dsebench.estimators.events import EventInfo
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names

    buses = resolve_layout(layout, case)
    pmu = PMUModel(alpha=0.0, error_model="c37.118")
    Z, _ = ds.measurements(buses, pmu, seed=0, f_nominal_hz=float(case.frequency_hz))
    problem = Problem(tuple(buses), tuple(channel_names(buses)), tuple(ds.variable_names),
                      tuple(ds.variables["unit"]), 1.0 / ds.rate, 0.0, 0.0, model, "c37.118")
    scen = ds.scenario_list()
    data = {}
    for split in ("train", "val", "test"):
        i = ds.split_index(split)
        told = [EventInfo.from_scenario(scen[k], "breakers", dt=problem.dt) for k in i]
        data[split] = Trajectories(Z[i], X[i], told)
    return problem, data


def _estimator(name, epochs):
    from dsebench.estimators.registry import make_estimator

    if name in ("shred", "sdn"):
        # a fixed budget: no early stop, fp32 (the training cost at this size, per epoch)
        return make_estimator(name, epochs=epochs, patience=epochs + 1, train_precision="fp32")
    return make_estimator(name)


def measure(case_name, args):
    import torch

    from dsebench.bench.runner import step_latency

    torch.set_num_threads(1)
    out = {}
    case, model, rows = _model_rows(case_name)
    out.update(rows)
    spec, preset = _spec(case_name, args.scenarios)
    with tempfile.TemporaryDirectory() as tmp:
        ds, build = _build(spec, tmp)
        out["dataset build [s per scenario]"] = build
        ours, andes = _vs_andes(case, model, ds, args.andes) if args.andes else (None, None)
        out["simulate one scenario alone [s]"] = ours
        out["ANDES, same scenario [s]"] = andes
        out["ANDES / dsebench"] = andes / ours if ours and andes else None
        per, total, n = _memory(ds, preset)
        out["dataset memory [MB per scenario]"] = per
        out["its preset"] = f"{preset or 'none'} ({n} runs)"
        out["dataset memory of the preset [MB]"] = total
        X = np.asarray(ds.X, dtype=np.float64)  # the true states, shared by every layout
        for layout in LAYOUTS:
            problem, data = _problem(ds, X, case, model, layout)
            out[f"PMUs at {layout}"] = len(problem.layout)
            for name in ESTIMATORS:
                if layout == "A1" and name in ("mean", "linear"):
                    continue  # no step worth timing twice
                fit = np.inf
                for _ in range(2):  # the quicker of two fits: the first in a process pays torch's and numba's warm-up
                    est = _estimator(name, args.epochs)
                    t0 = time.perf_counter()
                    est.fit(problem, data["train"], data["val"], seed=0)
                    fit = min(fit, time.perf_counter() - t0)
                p50, p99 = step_latency(est, data["test"], args.frames)
                tag = f"{name} {layout}"
                out[f"{tag}: fit [s]"] = fit
                out[f"{tag}: step p50 [ms]"] = p50
                out[f"{tag}: step p99 [ms]"] = p99
                print(f"  {case_name} {tag}: fit {fit:.1f} s, step p50 {p50:.2f} ms, p99 {p99:.2f} ms", flush=True)
    return out


def _fmt(v):
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    if isinstance(v, int):
        return str(v)
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def table(cases, results) -> str:
    keys = list(results[cases[0]])
    for c in cases[1:]:
        keys += [k for k in results[c] if k not in keys]
    rows = []
    for k in keys:
        vals = [results[c].get(k) for c in cases]
        ratios = []
        for v in vals[1:]:
            b = vals[0]
            ok = isinstance(v, (int, float)) and isinstance(b, (int, float)) and b != 0
            ratios.append(_fmt(v / b) if ok else "n/a")
        rows.append([k, *(_fmt(v) for v in vals), *ratios])
    head = ["figure", *cases, *(f"{c} / {cases[0]}" for c in cases[1:])]
    return tabulate(rows, headers=head, tablefmt="github", disable_numparse=True)


def _commit():
    """The short commit, with " (dirty)" where tracked files differ from it."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=here).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=here).stdout.strip()
    except OSError:
        return "unknown"
    return head + (" (dirty)" if dirty else "")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", help="a built-in case or a case file (repeat; default ieee39, npcc)")
    ap.add_argument("--scenarios", type=int, default=40, help="runs of the small dataset (default 40)")
    ap.add_argument("--andes", type=int, default=3, help="scenarios simulated by ANDES too (0: skip)")
    ap.add_argument("--frames", type=int, default=60, help="frames timed per streaming step figure")
    ap.add_argument("--epochs", type=int, default=5, help="SHRED's and SDN's fixed training budget")
    ap.add_argument("--out", default=None, help="also write the table (markdown) here")
    args = ap.parse_args()
    cases = args.case or ["ieee39", "npcc"]
    results = {}
    for c in cases:
        print(f"measuring {c} ...", flush=True)
        results[c] = measure(c, args)
    text = table(cases, results)
    head = (f"Cost growth, `python bench/perf/scale.py {' '.join(f'--case {c}' for c in cases)} --scenarios "
            f"{args.scenarios} --andes {args.andes} --frames {args.frames} --epochs {args.epochs}` at commit "
            f"{_commit()}, one core of {platform.processor() or platform.machine()} ({os.cpu_count()} cores), "
            f"{time.strftime('%Y-%m-%d')}.\n\n")
    print()
    print(text)
    if args.out:
        Path(args.out).write_text(head + text + "\n")


if __name__ == "__main__":
    main()
