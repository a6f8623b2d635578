"""Markdown leaderboards from a results table: pure functions of the table (tabulate, GitHub style).

Every table names its world: the grid the test data came from (the design model itself, or a
grid that differs from it by a mismatch m) and what estimators were told of events (oracle,
breakers, none). Tables: mean l2,rel [%] per estimator and layout for every world and every
other sweep point (noise, dropout), as mean +- spread (std over seeds); the same for the
Delta-x variant; l2,rel per variable class (the paper's heatmap as numbers); failures a user
would count (divergences, lost tracks) and the time to recover after clearing; the layouts'
linearised observability (a property of the layout, not of a scenario); per-step latency
p50/p99 against the 20 ms PMU frame, and fit time. A footer names the commit, the environment
and the command.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from tabulate import tabulate

from .metrics import CLASSES

WORLD = ["mismatch", "events"]
AXES = WORLD + ["noise", "noise_model", "dropout"]
FRAME_MS = 20.0


def normalise(df: pd.DataFrame) -> pd.DataFrame:
    """Results of every version with the current axes: earlier tables lack the world axes (they were
    measured in the paper's world: the design model, events told) and the named noise model."""
    df = df.copy()
    if "mismatch" not in df.columns:  # (an earlier model_error was the filters' own model, not the grid)
        df["mismatch"] = 0.0
    if "events" not in df.columns:
        df["events"] = (np.where(df["topology_known"].astype(bool), "oracle", "none")
                        if "topology_known" in df.columns else "oracle")
    if "noise_model" not in df.columns:
        df["noise_model"] = ""
    df["noise_model"] = df["noise_model"].fillna("").astype(str)
    return df


def world_name(mismatch: float, events: str) -> str:
    """The world in words: which grid made the test data, what estimators were told."""
    grid = "grid = design model" if not mismatch else f"grid ≠ design model (mismatch {mismatch:g})"
    told = {"oracle": "fault and clearing told (oracle)", "breakers": "breaker operations told",
            "none": "no events told"}.get(events, f"events {events}")
    tag = ""
    if not mismatch and events == "oracle":
        tag = " — the paper's world"
    elif mismatch and events == "breakers":
        tag = " — a real grid's world"
    return f"{grid}, {told}{tag}"


def noise_name(noise: float, noise_model: str) -> str:
    parts = [f"PMU errors {noise_model}"] if noise_model else []
    if noise or not noise_model:
        parts.append(f"α = {noise:g}")
    return " + ".join(parts)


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
    """(title, markdown) per world and point of the other axes: rows estimators, columns layouts."""
    df = normalise(df)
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
        out.append((point_title(dict(zip(AXES, point))), tabulate(rows, headers=["estimator"] + layouts,
                                                                   tablefmt="github")))
    return out


def point_title(p: dict) -> str:
    title = f"{world_name(p['mismatch'], p['events'])}; {noise_name(p['noise'], p['noise_model'])}"
    return title + (f", dropout {p['dropout']:g}" if p["dropout"] else "")


def class_table(df: pd.DataFrame) -> str:
    df = normalise(df)
    ok = df[df["status"] == "ok"]
    cols = [f"l2rel_{c}" for c in CLASSES if f"l2rel_{c}" in ok.columns]
    if ok.empty or not cols:
        return "(no results)"
    grouped = ok.groupby(["estimator", "layout"] + AXES, sort=False)[cols].mean().reset_index()
    rows = []
    for _, r in grouped.iterrows():
        rows.append([r["estimator"], r["layout"], _short_point(r)] + [_num(r[c]) for c in cols])
    return tabulate(rows, headers=["estimator", "layout", "world; noise"] + [c.replace("l2rel_", "") for c in cols],
                    tablefmt="github")


def _short_point(r) -> str:
    """A sweep point in a few words: m, events, noise (and dropout where set)."""
    noise = r["noise_model"] or f"α={r['noise']:g}"
    if r["noise_model"] and r["noise"]:
        noise += f"+α={r['noise']:g}"
    parts = [f"m={r['mismatch']:g}", str(r["events"]), noise]
    if r["dropout"]:
        parts.append(f"dropout={r['dropout']:g}")
    return ", ".join(parts)


def failure_table(df: pd.DataFrame) -> str:
    """Per cell, what a user would count as a failure: a divergence (the filter stopped), a lost
    track (after clearing, worse than holding the pre-fault state), and the time to recover."""
    df = normalise(df)
    rows = []
    for _, r in df.iterrows():
        if r["status"] != "ok":
            detail = r.get("error") or r.get("status_detail", "")
            rows.append([r["estimator"], r["layout"], _short_point(r), "–", "–", "–", "–",
                         f"{r['status']}: {detail}"[:120]])
            continue
        n = int(r.get("n_test_scenarios", 0) or 0)
        lost = r.get("lost_track", np.nan)
        lost_s = "–" if lost is None or not np.isfinite(lost) else f"{int(lost)}/{n} ({100 * lost / n:.0f} %)"
        rows.append([r["estimator"], r["layout"], _short_point(r) + f", seed {r['seed']}",
                     f"{int(r['diverged'])}/{n} ({100 * r['diverged_share']:.0f} %)", lost_s,
                     _seconds(r.get("recover_median_s")), _share(r.get("recovered_share")), ""])
    return tabulate(rows, headers=["estimator", "layout", "world; noise", "divergences", "lost track",
                                   "recovery median [s]", "recovered", "cell errors"], tablefmt="github")


def _seconds(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    return "never" if np.isinf(v) else f"{v:.2f}"


def _share(v) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{100 * v:.0f} %"


def observability_table(df: pd.DataFrame) -> str | None:
    """The linearised observability of each layout (rank, condition number, verdict): a fact about
    the layout and the filter's model, the same in every scenario (see docs/kalman.md)."""
    if "obs_verdict" not in df.columns:
        return None
    ok = df[(df["status"] == "ok") & df["obs_verdict"].notna()]
    ok = ok[ok["obs_verdict"].astype(str) != ""]
    if ok.empty:
        return None
    order = _layout_order(ok["layout"])
    rows = []
    for (est, lay), part in ok.groupby(["estimator", "layout"], sort=False):
        r = part.iloc[0]
        rows.append([lay, est, f"{int(r['obs_rank'])}/{int(r['obs_n'])}", f"{float(r['obs_cond']):.3g}",
                     r["obs_verdict"]])
    rows.sort(key=lambda x: (order.index(x[0]), x[1]))
    return tabulate(rows, headers=["layout", "filter", "rank / n", "condition number", "verdict"],
                    tablefmt="github")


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
    df = normalise(df)
    env = {k[4:]: df[k].iloc[0] for k in df.columns if k.startswith("env_")}
    parts = [f"# Leaderboard: {suite_name}", ""]
    worlds = sorted({(float(m), str(e)) for m, e in zip(df["mismatch"], df["events"])})
    parts.append("Worlds: " + "; ".join(f"**{world_name(m, e)}**" for m, e in worlds) +
                 " (see `docs/protocol.md`).")
    real = [m for m, e in worlds if m and e == "breakers"]
    if real:
        parts.append(f"The real-grid world is the grid ≠ design model (mismatch {', '.join(f'{m:g}' for m in real)}) "
                     "with only the breaker operations told: its tables answer which estimator to run on a real grid.")
    parts.append("")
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
    obs = observability_table(df)
    if obs:
        parts += ["## Observability of each layout (linearised, at the pre-fault operating point)", "", obs, ""]
    parts += ["## Failures: divergences, lost tracks, time to recover after clearing", "", failure_table(df), ""]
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
