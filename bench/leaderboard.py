"""Markdown leaderboards from a results table: pure functions of the table (tabulate, GitHub style).

Tables: mean l2,rel [%] per estimator and layout for every other sweep point (noise,
dropout, model error, topology knowledge), as mean +- spread (std over seeds); the same for
the Delta-x variant; l2,rel per variable class (the paper's heatmap as numbers); observability
failures and divergences (count and share of test scenarios); per-step latency p50/p99 against
the 20 ms PMU frame, and fit time. A footer names the commit, the environment and the command.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from tabulate import tabulate

from .metrics import CLASSES

AXES = ["noise", "dropout", "model_error", "topology_known"]
FRAME_MS = 20.0


def _layout_order(layouts):
    def key(lay):  # A1..A8, B1..B9, other names, then unions of clusters (ensembles)
        head = lay.split("+")[0]
        union = "+" in lay
        if head[:1] in "AB" and head[1:].isdigit():
            return (union, 0 if head[0] == "A" else 1, int(head[1:]), lay)
        return (union, 2, 0, lay)

    return sorted(set(layouts), key=key)


def _fmt(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return "–"
    if len(values) == 1:
        return _num(values[0])
    return f"{_num(np.mean(values))} ± {_num(np.std(values))}"


def _num(v):
    """Three decimals; two significant digits below 0.01 (an EKF's 0.0003 % is not 0)."""
    return f"{v:.3f}" if v == 0 or abs(v) >= 0.01 else f"{v:.2g}"


def _est_order(df):
    return list(dict.fromkeys(df["estimator"]))


def metric_table(df: pd.DataFrame, metric: str) -> list[tuple[str, str]]:
    """(title, markdown) per combination of the non-layout axes: rows estimators, columns layouts."""
    ok = df[df["status"] == "ok"]
    out = []
    if ok.empty:
        return out
    for point, part in ok.groupby(AXES, sort=True):
        layouts = _layout_order(part["layout"])
        rows = []
        for est in _est_order(part):
            sub = part[part["estimator"] == est]
            rows.append([est] + [_fmt(sub[sub["layout"] == lay][metric].tolist()) for lay in layouts])
        title = ", ".join(f"{k} = {v}" for k, v in zip(AXES, point))
        out.append((title, tabulate(rows, headers=["estimator"] + layouts, tablefmt="github")))
    return out


def class_table(df: pd.DataFrame) -> str:
    ok = df[df["status"] == "ok"]
    cols = [f"l2rel_{c}" for c in CLASSES if f"l2rel_{c}" in ok.columns]
    if ok.empty or not cols:
        return "(no results)"
    grouped = ok.groupby(["estimator", "layout"] + AXES, sort=False)[cols].mean().reset_index()
    rows = []
    for _, r in grouped.iterrows():
        point = ", ".join(f"{k}={r[k]}" for k in AXES if not (k == "topology_known" and r[k]) and r[k] not in (0, 0.0))
        rows.append([r["estimator"], r["layout"] + (f" ({point})" if point else "")] +
                    [_num(r[c]) for c in cols])
    return tabulate(rows, headers=["estimator", "layout"] + [c.replace("l2rel_", "") for c in cols],
                    tablefmt="github")


def failure_table(df: pd.DataFrame) -> str:
    rows = []
    for _, r in df.iterrows():
        if r["status"] != "ok":
            rows.append([r["estimator"], r["layout"], _point(r), "–", "–", f"error: {r['error']}"[:120]])
            continue
        n = int(r.get("n_test_scenarios", 0) or 0)
        rows.append([r["estimator"], r["layout"], _point(r),
                     f"{int(r['observability_failures'])}/{n} ({100 * r['observability_share']:.0f} %)",
                     f"{int(r['diverged'])}/{n} ({100 * r['diverged_share']:.0f} %)", ""])
    return tabulate(rows, headers=["estimator", "layout", "sweep point", "observability failures",
                                   "divergences", "cell errors"], tablefmt="github")


def _point(r):
    parts = [f"α={r['noise']:g}"]
    if r["dropout"]:
        parts.append(f"dropout={r['dropout']:g}")
    if r["model_error"]:
        parts.append(f"model error={r['model_error']:g}")
    if not r["topology_known"]:
        parts.append("topology unknown")
    parts.append(f"seed {r['seed']}")
    return ", ".join(parts)


def latency_table(df: pd.DataFrame) -> str:
    ok = df[df["status"] == "ok"]
    if ok.empty:
        return "(no results)"
    rows = []
    for est in _est_order(ok):
        sub = ok[ok["estimator"] == est]
        p50, p99 = sub["latency_p50_ms"].median(), sub["latency_p99_ms"].max()
        rows.append([est, f"{p50:.3f}", f"{p99:.3f}", f"{100 * p50 / FRAME_MS:.1f} %",
                     f"{sub['fit_s'].median():.1f}", f"{sub['fit_s'].max():.1f}"])
    return tabulate(rows, headers=["estimator", "step p50 [ms]", "step p99 [ms]", "p50 / 20 ms frame",
                                   "fit median [s]", "fit max [s]"], tablefmt="github")


def render(df: pd.DataFrame, suite_name: str, command: str, plots: list[str] = (),
           rebuilt_by: str | None = None) -> str:
    """The leaderboard markdown; ``command`` reproduces the results, ``rebuilt_by`` (if any) rebuilt this file."""
    env = {k[4:]: df[k].iloc[0] for k in df.columns if k.startswith("env_")}
    parts = [f"# Leaderboard: {suite_name}", ""]
    n_test = df["n_test_scenarios"].dropna()
    parts.append(f"{len(df)} cells; scored on {int(n_test.max()) if len(n_test) else 0} test scenarios of the "
                 f"dataset {str(df['dataset_hash'].dropna().iloc[0])[:16] if df['dataset_hash'].notna().any() else '?'}"
                 "; ℓ2,rel as defined in `docs/metrics.md` (mean over all 177 variables, ± std over seeds).")
    parts.append("")
    for title, table in metric_table(df, "l2rel"):
        parts += [f"## Mean ℓ2,rel [%] ({title})", "", table, ""]
    for title, table in metric_table(df, "l2rel_dx"):
        parts += [f"## Mean ℓ2,rel of Δx [%] ({title})", "", table, ""]
    parts += ["## ℓ2,rel [%] per variable class", "", class_table(df), ""]
    parts += ["## Observability failures and divergences", "", failure_table(df), ""]
    parts += ["## Per-step latency (one streaming step, against the 20 ms PMU frame) and fit time", "",
              latency_table(df), ""]
    for p in plots:
        parts += [f"![{p}]({p})", ""]
    dirty = " (dirty)" if env.get("dirty") else ""
    parts += ["---", f"Commit `{env.get('commit', '?')}`{dirty}; {env.get('cpu', '?')} ({env.get('cpu_count', '?')} CPUs"
              f", torch threads {env.get('torch_threads', '?')}, GPU {env.get('gpu', 'none')}); Python "
              f"{env.get('python', '?')}, numpy {env.get('version_numpy', '?')}, torch {env.get('version_torch', '?')}"
              f", filterpy {env.get('version_filterpy', '?')}.", "",
              f"Reproduce: `{command}`" + (f" (this file rebuilt from the stored results by `{rebuilt_by}`)"
                                           if rebuilt_by else ""), ""]
    return "\n".join(parts)
