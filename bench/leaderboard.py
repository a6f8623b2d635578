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
from .runner import SIM_GAP_LABEL, SIM_GAP_NAME

#: estimator names whose rows are baselines (what every estimator must beat) and floors (what none
#: can beat: the truth projected onto the SVD basis; not estimators, never ranked)
BASELINES = ("mean", "linear")
FLOOR = "svd_floor"
#: dsebench's own trajectory scored in another simulator's world: the sim-to-sim gap, a reading aid
SIM_GAP = SIM_GAP_NAME
GRID_MODEL_ESTIMATORS = ("ekf", "ukf")  # results of versions that did not record uses_grid_model
KNOWN = "model and events known"

WORLD = ["simulator", "mismatch", "events"]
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
    if "simulator" not in df.columns:  # every world before the andes one came from dsebench's simulator
        df["simulator"] = "dsebench"
    df["simulator"] = df["simulator"].fillna("dsebench").astype(str)
    return df


def world_name(mismatch: float, events: str, simulator: str = "dsebench") -> str:
    """The world in words: which grid (and simulator) made the test data, what estimators were told."""
    if simulator != "dsebench":
        grid = f"grid = design model simulated by {simulator.upper() if simulator == 'andes' else simulator} " \
               "(another simulator)"
    else:
        grid = "grid = design model" if not mismatch else f"grid ≠ design model (mismatch {mismatch:g})"
    told = {"oracle": "fault and clearing told (oracle)", "breakers": "breaker operations told",
            "none": "no events told"}.get(events, f"events {events}")
    tag = ""
    if simulator == "dsebench" and not mismatch and events == "oracle":
        tag = " — the paper's world"
    elif (mismatch or simulator != "dsebench") and events == "breakers":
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
    if abs(v) < 1e-9:  # rounding noise of an exact zero (the eta = 1 floor is the identity)
        return "0"
    return f"{v:.3f}" if abs(v) >= 0.01 else f"{v:.2g}"


def _est_order(df):
    return list(dict.fromkeys(df["estimator"]))


def precision_phrase(df) -> str:
    """Which training precision each estimator's cells used ("fp32: shred, sdn; fp64: ekf, ..."),
    from the cells' ``train_precision``: bf16 numbers reproduce only on a CPU of the same kind, so
    a board rebuilt on another machine must show which it used. Empty for results that predate it."""
    if "train_precision" not in df.columns:
        return ""
    cells = _no_floors(df)
    cells = cells[cells["train_precision"].notna()]
    return "; ".join(f"{prec}: {', '.join(_est_order(part))}" for prec, part in cells.groupby("train_precision"))


def machine_phrase(df) -> str:
    """The float64 code path (numpy's SIMD target, OpenBLAS's core: ``dsebench/numerics.py``) and
    torch's CPU capability the cells ran on, per group where they differ ("numpy X86_V3, openblas
    Haswell; torch AVX2"): the CPU's name alone does not say whether it had AVX-512. Cells that
    predate the record say "not recorded"."""
    cells = _no_floors(df)
    if cells.empty:
        return ""
    num = cells["env_numerics"] if "env_numerics" in cells.columns else pd.Series("not recorded", index=cells.index)
    cap = (cells["env_torch_cpu_capability"] if "env_torch_cpu_capability" in cells.columns
           else pd.Series("not recorded", index=cells.index))
    what = (num.fillna("not recorded").astype(str) + "; torch " + cap.fillna("not recorded").astype(str))
    groups = list(dict.fromkeys(what))
    if len(groups) == 1:
        return groups[0]
    return " | ".join(f"{g}: {', '.join(_est_order(cells[what == g]))}" for g in groups)


def row_kind(r) -> str:
    """"floor", "gap" (the sim-to-sim gap), "baseline", "reference" (a filter that knows the grid
    model in the world where the grid is the model and the events are told: it knows everything but
    the state) or "estimator"."""
    name = str(r.get("estimator_name", ""))
    if name == FLOOR:
        return "floor"
    if name == SIM_GAP:
        return "gap"
    if name in BASELINES:
        return "baseline"
    uses_grid = r.get("uses_grid_model")
    if _missing(uses_grid):
        uses_grid = name in GRID_MODEL_ESTIMATORS
    own_sim = str(r.get("simulator", "dsebench") or "dsebench") in ("dsebench", "nan")
    if bool(uses_grid) and own_sim and not float(r.get("mismatch", 0) or 0) \
            and str(r.get("events", "oracle")) == "oracle":
        return "reference"
    return "estimator"


def _kinds(part: pd.DataFrame) -> dict[str, str]:
    return {est: row_kind(part[part["estimator"] == est].iloc[0]) for est in _est_order(part)}


def _ordered(part: pd.DataFrame) -> list[tuple[str, str]]:
    """(estimator, kind): estimators and references first, then baselines, then floors."""
    rank = {"estimator": 0, "reference": 0, "baseline": 1, "gap": 2, "floor": 3}
    kinds = _kinds(part)
    order = {e: i for i, e in enumerate(kinds)}
    # floors by their name (eta ascending: "0.99" < "0.999" < "1"), the others as the suite lists them
    return sorted(kinds.items(), key=lambda kv: (rank[kv[1]], kv[0] if kv[1] == "floor" else "", order[kv[0]]))


def _variables_phrase(df: pd.DataFrame) -> str:
    """"all 177 variables" from the cells' ``n_vars`` (results before it was recorded: "all variables")."""
    n = df["n_vars"].dropna() if "n_vars" in df.columns else pd.Series([], dtype=float)
    return f"all {int(n.max())} variables" if len(n) else "all of the case's variables"


def _row_label(est: str, kind: str) -> str:
    return {"reference": f"{est} ({KNOWN})", "baseline": f"{est} (baseline)",
            "floor": f"*{est}: floor, not an estimator*",
            "gap": f"*{est}: a reference, not an estimator*"}.get(kind, est)


def _points(ok: pd.DataFrame):
    """(point, rows) per world and sweep point: dsebench's own worlds first (the paper's, then by
    mismatch), then those of other simulators."""
    return sorted(ok.groupby(AXES, sort=True), key=lambda kv: (kv[0][0] != "dsebench",) + tuple(kv[0]))


def metric_table(df: pd.DataFrame, metric: str, evidence=None) -> list[tuple[str, str]]:
    """(title, markdown) per world and point of the other axes: rows estimators, columns layouts.

    With ``evidence`` (:class:`dsebench.bench.evidence.Evidence`, ℓ2,rel only) each cell carries its
    95 % bootstrap interval, the best row of a column is bold only where it beats the runner-up
    at the Holm-corrected 5 % level, and the lines under the table name the ties and the table's
    resolving power."""
    df = normalise(df)
    ok = df[df["status"] == "ok"]
    out = []
    if ok.empty:
        return out
    with_ci = evidence is not None and metric == "l2rel"
    for point, part in _points(ok):
        title = point_title(dict(zip(AXES, point)))
        layouts = _layout_order(part["layout"])
        rows, missing, any_bound = [], [], False
        for est, kind in _ordered(part):
            sub = part[part["estimator"] == est]
            cells = []
            for lay in layouts:
                at = sub[sub["layout"] == lay]
                text = _fmt(at[metric].tolist())
                bound = text != "–" and _is_budget_bound(at)
                any_bound = any_bound or bound
                if with_ci and len(at) and text != "–":
                    ci = evidence.interval(at["key"].iloc[0])
                    if ci:
                        text += f" [{_num(ci[0])}, {_num(ci[1])}]"
                    else:
                        missing.append(lay)
                    col = evidence.columns.get((title, lay))
                    if col is not None and col.wins and col.best == est and col.runner_up is not None:
                        text = f"**{text}**"
                cells.append(text + (BUDGET_MARK if bound else ""))
            rows.append([_row_label(est, kind)] + cells)
        text = tabulate(rows, headers=["estimator"] + layouts, tablefmt="github", disable_numparse=True)
        if any_bound:
            text += "\n\n" + BUDGET_NOTE
        if with_ci:
            text += "\n\n" + _ties_and_power(evidence, title, layouts)
            if missing:
                text += ("\nNo interval where a cell has fewer than 5 test scenarios (n too small): "
                         + ", ".join(dict.fromkeys(missing)) + ".")
        out.append((title, text))
    return out


def _ties_and_power(evidence, title, layouts) -> str:
    """The lines under an ℓ2,rel table: where the best row ties, and how many wins a difference needs."""
    cols = [(lay, c) for lay in layouts if (c := evidence.columns.get((title, lay))) is not None
            and c.runner_up is not None]
    ties = [f"{lay}: {' ≈ '.join(c.tied)}" for lay, c in cols if c.tested and not c.wins]
    untested = [lay for lay, c in cols if not c.tested]
    lines = []
    if ties:
        lines.append("Tied (the best row does not beat these at the Holm-corrected 5 % level): " + "; ".join(ties) + ".")
    split = [f"{lay}: {_reversal(c, e)}" for lay, c in cols for e in c.reversed]
    if split:
        lines.append(f"{REVERSED_MARK} The pooled mean and the paired test disagree (a few scenarios decide the pool; "
                     "docs/metrics.md): " + "; ".join(split) + ".")
    if untested:
        lines.append(f"Not tested (fewer than 5 paired scenarios): {', '.join(untested)}; no row is called best there.")
    if cols and not ties and not untested:
        lines.append("Every column's best row beats its runner-up at the Holm-corrected 5 % level (bold).")
    n = evidence.n_scenarios.get(title, 0)
    if n:
        need = _wins_needed(n)
        lines.append(f"Resolving power: {n} paired test scenarios; a sign test needs {need} wins of {n} for a "
                     "difference at 5 %." if need else f"Resolving power: {n} paired test scenarios are too few "
                     "for any difference at 5 %.")
    return "\n".join(lines)


REVERSED_MARK = "†"


def _reversal(col, row) -> str:
    """One reversed comparison in words: ``row`` lower than the pooled best in most scenarios."""
    c = col.versus_best[row]
    return (f"{row} is lower than {col.best} in {c['wins']} of {c['n']} scenarios (median ratio "
            f"{_num(c['ratio'])}, p = {_p(c['p_holm'])}), {col.best} lower pooled ({_num(col.means[col.best])} "
            f"against {_num(col.means[row])})")


def _wins_needed(n):
    from .stats import wins_needed

    return wins_needed(n)


def verdict(df: pd.DataFrame, evidence) -> list[str]:
    """The board's opening lines: per world (the real grid's first) and layout, the best deployable
    estimator or tied set with its interval, the runner-up and the corrected p; at most 40 lines."""
    df = normalise(df)
    ok = df[df["status"] == "ok"]
    points = sorted(_points(ok), key=lambda kv: (not _is_real(dict(zip(AXES, kv[0]))),))
    layouts = _layout_order(ok["layout"])
    rows, legend = [], []
    any_reversed = False
    for i, (point, part) in enumerate(points, 1):
        title = point_title(dict(zip(AXES, point)))
        legend.append(f"W{i}: {title}")
        best_row, second_row = [f"W{i} best"], [f"W{i} runner-up, p"]
        for lay in layouts:
            col = evidence.columns.get((title, lay)) if evidence is not None else None
            if col is None:
                best_row.append("–")
                second_row.append("–")
                continue
            at = part[(part["layout"] == lay) & (part["estimator"] == col.best)]
            ci = evidence.interval(at["key"].iloc[0]) if len(at) else None
            value = _num(col.means[col.best]) + (f" [{_num(ci[0])}, {_num(ci[1])}]" if ci else "")
            if col.runner_up is not None and not col.tested:
                best_row.append(f"{col.best} {value} (lowest; n too small to test)")
            else:
                name = col.best if col.wins or col.runner_up is None else " ≈ ".join(
                    e + (REVERSED_MARK if e in col.reversed else "") for e in col.tied)
                best_row.append(f"**{name}** {value}" if col.wins else f"{name} {value}")
                any_reversed = any_reversed or bool(col.reversed)
            p = col.p_runner_up
            lower = ""
            if col.runner_up in col.reversed:
                c = col.versus_best[col.runner_up]
                lower = f", lower in {c['wins']} of {c['n']}"
            second_row.append(("–" if col.runner_up is None else
                               f"{col.runner_up} {_num(col.means[col.runner_up])}, p = {_p(p)}{lower}" if col.tested
                               else f"{col.runner_up} {_num(col.means[col.runner_up])}, not tested"))
        rows += [best_row, second_row]
    head = ["Best deployable estimator per world (W) and layout: mean ℓ2,rel [%] with its 95 % bootstrap interval "
            "over the test scenarios; **bold** where it beats the runner-up (paired Wilcoxon, Holm-corrected "
            "p < 0.05), A ≈ B where they tie. p: the runner-up against the best.", ""]
    if any_reversed:
        legend.append(f"{REVERSED_MARK}: lower than the first-named row in most scenarios, significantly (paired "
                      "Wilcoxon, Holm-corrected), though its pooled mean is higher: a few scenarios' large errors "
                      "decide the pool there (the per-layout tables list them; docs/metrics.md).")
    return head + tabulate(rows, headers=["world"] + layouts, tablefmt="github", disable_numparse=True).splitlines() \
        + [""] + legend


def _p(p) -> str:
    if p is None or not np.isfinite(p):
        return "–"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.0e}"


def _is_real(p: dict) -> bool:
    return bool((float(p["mismatch"]) or p.get("simulator", "dsebench") != "dsebench") and p["events"] == "breakers")


def phase_table(df: pd.DataFrame) -> str | None:
    """Mean ℓ2,rel [%] per phase (pre-fault, fault-on, the first second after clearing, settled) in the
    real grid's world(s): who loses where. Rows estimator and layout; None without phase scores."""
    from .metrics import PHASES

    cols = [f"phase_l2rel_{ph}" for ph in PHASES]
    df = normalise(df)
    ok = df[(df["status"] == "ok")]
    if not set(cols) <= set(ok.columns):
        return None
    real = ok[[_is_real(r) for _, r in ok.iterrows()]]
    if real.empty:
        return None
    rows = []
    for point, part in _points(real):
        for est, kind in _ordered(part):
            if kind == "floor":
                continue
            for lay in _layout_order(part[part["estimator"] == est]["layout"]):
                at = part[(part["estimator"] == est) & (part["layout"] == lay)]
                rows.append([_row_label(est, kind), lay, _short_point(at.iloc[0])] + [_fmt(at[c].tolist()) for c in cols]
                            + [_fmt(at["l2rel"].tolist())])
    return tabulate(rows, headers=["estimator", "layout", "world; noise", *[ph.replace("_", " ") for ph in PHASES],
                                   "all"], tablefmt="github", disable_numparse=True)


def measured_table(df: pd.DataFrame) -> str | None:
    """Mean ℓ2,rel [%] over the variables the PMUs measure (V, θ, f at the PMU buses) and over the
    rest, in the real grid's world(s): whether an estimator's error is in what it is shown or in
    what it must infer (a decoder through an SVD basis can miss even the measured channels, which
    a map from them keeps). Rows estimator, columns layouts, each cell "measured / rest"; None
    without these scores."""
    cols = ("l2rel_measured", "l2rel_unmeasured")
    df = normalise(df)
    ok = df[df["status"] == "ok"]
    if not set(cols) <= set(ok.columns) or ok["l2rel_measured"].isna().all():
        return None
    real = ok[[_is_real(r) for _, r in ok.iterrows()]]
    if real.empty:
        return None
    layouts = _layout_order(real["layout"])
    rows = []
    for point, part in _points(real):
        for est, kind in _ordered(part):
            if kind == "floor":
                continue
            at = part[part["estimator"] == est]
            cells = []
            for lay in layouts:
                here = at[at["layout"] == lay]
                m, u = here["l2rel_measured"].mean(), here["l2rel_unmeasured"].mean()
                cells.append("–" if here.empty or _missing(m) else f"{m:.3g} / {u:.3g}")
            rows.append([_row_label(est, kind), _short_point(at.iloc[0])] + cells)
    return tabulate(rows, headers=["estimator", "world; noise", *layouts], tablefmt="github", disable_numparse=True)


def best_table(df: pd.DataFrame, metric: str = "l2rel") -> list[tuple[str, str]]:
    """Per world and sweep point, one line per layout: the best deployable estimator (not a floor,
    not a filter told the exact model and the events), its score, and its margin over the linear
    baseline (negative: below it)."""
    df = normalise(df)
    ok = df[df["status"] == "ok"]
    out = []
    for point, part in _points(ok):
        kinds = _kinds(part)
        usable = [e for e, k in kinds.items() if k in ("estimator", "baseline")]
        linear = [e for e in usable if str(part[part["estimator"] == e]["estimator_name"].iloc[0]) == "linear"]
        rows = []
        for lay in _layout_order(part["layout"]):
            at = part[part["layout"] == lay]
            means = {e: at[at["estimator"] == e][metric].mean() for e in usable if (at["estimator"] == e).any()}
            means = {e: v for e, v in means.items() if np.isfinite(v)}
            if not means:
                continue
            best = min(means, key=means.get)
            lin = means.get(linear[0]) if linear else None
            if lin is None:
                rows.append([lay, best, _num(means[best]), "–", "–"])
                continue
            if best == linear[0]:  # the margin of the best of the others: how far they stay above it
                others = {e: v for e, v in means.items() if e != best}
                runner_up = min(others, key=others.get) if others else None
                margin = (f"{best} is best; next {runner_up} {100 * (others[runner_up] / lin - 1):+.1f} %"
                          if runner_up else "–")
            else:
                margin = f"{100 * (means[best] / lin - 1):+.1f} %"
            rows.append([lay, best, _num(means[best]), _num(lin), margin])
        if rows:
            out.append((point_title(dict(zip(AXES, point))),
                        tabulate(rows, headers=["layout", "best deployable", metric, "linear", "margin over linear"],
                                 tablefmt="github", disable_numparse=True)))
    return out


def search_table(df: pd.DataFrame) -> str | None:
    """What each searched or selected estimator chose on the validation split, and what the search
    cost (CPU minutes: process time, all threads); one row per fit."""
    if "selected_params" not in df.columns:
        return None
    ok = df[(df["status"] == "ok") & df["selected_params"].notna()]
    ok = ok[ok["selected_params"].astype(str) != ""]
    if ok.empty:
        return None
    rows = []
    order = _layout_order(ok["layout"])
    for (est, lay, noise, model, seed), part in ok.groupby(["estimator", "layout", "noise", "noise_model", "seed"],
                                                           sort=False):
        r = part.iloc[0]
        cpu = r.get("search_cpu_s")
        budget = r.get("search_budget_cpu_s")
        rank = r.get("svd_rank")
        noise_s = model or f"α={noise:g}"
        spent = "–" if cpu is None or not np.isfinite(cpu) else f"{cpu / 60:.1f}"
        exhausted = r.get("search_budget_exhausted")
        if spent != "–" and isinstance(exhausted, (bool, np.bool_)) and exhausted:
            spent += " (budget spent)"
        rows.append([est, lay, noise_s + (f", seed {seed}" if seed else ""), r["selected_params"],
                     "–" if rank is None or not np.isfinite(rank) else int(rank),
                     "none" if budget is None or not np.isfinite(budget) else f"{budget / 60:.1f}", spent])
    rows.sort(key=lambda x: (x[0], order.index(x[1])))
    return tabulate(rows, headers=["estimator", "layout", "noise", "chosen on validation", "SVD rank",
                                   "budget [CPU min]", "search [CPU min]"], tablefmt="github")


BUDGET_MARK = "†"
BUDGET_NOTE = (f"{BUDGET_MARK} budget-bound fit: it ran to its epoch cap and its validation loss was still reaching "
               "new lows in its last 10 % of epochs, so more training would probably lower its error "
               "(`docs/estimators.md`, \"Learning curves\").")


def _is_budget_bound(rows: pd.DataFrame) -> bool:
    return "budget_bound" in rows.columns and rows["budget_bound"].fillna(False).astype(bool).any()


def fits_table(df: pd.DataFrame) -> str | None:
    """One row per fit that trains in epochs: how long it ran against its cap, what ended it, the
    epoch kept, its CPU cost and the budget-bound flag (the learning curves' figure shows them)."""
    if "epochs_run" not in df.columns:
        return None
    ok = df[(df["status"] == "ok") & df["epochs_run"].notna()]
    if ok.empty:
        return None
    order = _layout_order(ok["layout"])
    rows = []
    for _, part in ok.groupby("fit_key" if "fit_key" in ok.columns else ["estimator", "layout"], sort=False):
        r = part.iloc[0]
        cap = r.get("epochs_cap")
        stopped = r.get("stopped_early")
        cpu = r.get("fit_cpu_s")
        search = r.get("search_cpu_s")
        rows.append([r["estimator"], r["layout"], r["noise_model"] or f"α={r['noise']:g}",
                     f"{int(r['epochs_run'])}" if _missing(cap) else f"{int(r['epochs_run'])} / {int(cap)}",
                     "?" if _missing(stopped) else ("early stopping" if bool(stopped) else "cap"),
                     "–" if _missing(r.get("selected_epoch")) else int(r["selected_epoch"]) + 1,
                     "–" if _missing(cpu) else f"{cpu / 60:.1f}",
                     "–" if _missing(search) else f"{search / 60:.1f}",
                     BUDGET_MARK + " yes" if _is_budget_bound(part) else "no"])
    rows.sort(key=lambda x: (x[0], order.index(x[1]), x[2]))
    return tabulate(rows, headers=["estimator", "layout", "noise", "epochs run / cap", "ended by", "epoch kept",
                                   "kept fit [CPU min]", "search [CPU min]", "budget-bound"],
                    tablefmt="github", disable_numparse=True)


def point_title(p: dict) -> str:
    title = f"{world_name(p['mismatch'], p['events'], p.get('simulator', 'dsebench'))}; " \
            f"{noise_name(p['noise'], p['noise_model'])}"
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
    sim = str(r.get("simulator", "dsebench"))
    parts = ([sim] if sim != "dsebench" else [f"m={r['mismatch']:g}"]) + [str(r["events"]), noise]
    if r["dropout"]:
        parts.append(f"dropout={r['dropout']:g}")
    return ", ".join(parts)


def failure_table(df: pd.DataFrame) -> str:
    """Per cell, what a user would count as a failure: a divergence (the filter stopped), a lost
    track (after clearing, at least half the error of holding the pre-fault state), and the time to recover."""
    df = _no_floors(normalise(df))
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


def _missing(v) -> bool:
    """A value a results row does not have (None, or NaN where an older run lacks the column)."""
    return v is None or (isinstance(v, float) and np.isnan(v))


def _seconds(v) -> str:
    if _missing(v):
        return "–"
    return "never" if np.isinf(v) else f"{v:.2f}"


def _share(v) -> str:
    return "–" if _missing(v) else f"{100 * v:.0f} %"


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
        detail = r.get("obs_detail")
        rows.append([lay, est, f"{int(r['obs_rank'])}/{int(r['obs_n'])}", f"{float(r['obs_cond']):.3g}",
                     detail if isinstance(detail, str) and detail else r["obs_verdict"]])
    rows.sort(key=lambda x: (order.index(x[0]), x[1]))
    return tabulate(rows, headers=["layout", "filter", "rank / n", "condition number (observable part)",
                                   "verdict: what is unobservable"], tablefmt="github")


def _no_floors(df: pd.DataFrame) -> pd.DataFrame:
    """Without the rows that are not estimators (floors, the sim-to-sim gap)."""
    if "estimator_name" not in df.columns:
        return df
    return df[~df["estimator_name"].isin([FLOOR, SIM_GAP])]


def latency_table(df: pd.DataFrame) -> str:
    ok = _no_floors(df[df["status"] == "ok"])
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


def cost_table(df: pd.DataFrame) -> str | None:
    """Where the run's time went, per estimator: its cells and fits, the fits' time (each fit once,
    as long as it took when it was made), the time to estimate the test streams, and every cell's
    wall time in the run that scored it (its fit where that run made it, the latency timing and
    the rest); the total in CPU hours, each worker one core."""
    ok = _no_floors(df[df["status"] == "ok"])
    if ok.empty or "cell_seconds" not in ok.columns:
        return None
    rows, total = [], float(ok["cell_seconds"].sum())
    for est in _est_order(ok):
        sub = ok[ok["estimator"] == est]
        fits = sub.drop_duplicates("fit_key") if "fit_key" in sub.columns else sub
        cpu = fits["fit_cpu_s"].sum() if "fit_cpu_s" in fits.columns and fits["fit_cpu_s"].notna().any() else np.nan
        cells = float(sub["cell_seconds"].sum())
        rows.append([est, len(sub), len(fits), f"{fits['fit_s'].sum() / 60:.1f}",
                     "–" if _missing(cpu) else f"{cpu / 60:.1f}", f"{sub['estimate_s'].sum() / 60:.1f}",
                     f"{cells / 60:.1f}", f"{100 * cells / total:.0f} %" if total > 0 else "–"])
    table = tabulate(rows, headers=["estimator", "cells", "fits", "fits [min]", "fits [CPU min]",
                                    "estimating the test streams [min]", "cells, this run [min]", "share"],
                     tablefmt="github", disable_numparse=True)
    return table + f"\n\nAll cells: {total / 3600:.2f} CPU hours (one core per worker; a cell whose saved fit was " \
                   "loaded counts the fit under *fits* only)."


def render(df: pd.DataFrame, suite_name: str, command: str, plots: list[str] = (),
           rebuilt_by: str | None = None, evidence=None, detail: str | None = None, missing=None) -> str:
    """The leaderboard markdown; ``command`` reproduces the results, ``rebuilt_by`` (if any) rebuilt this file.
    ``missing``: the suite's cells the results lack (``report.missing_cells``); a board with some
    says so first, and which.

    The verdict first (with ``evidence``: :func:`verdict`, at most 40 lines), then its figures, the
    ℓ2,rel tables with intervals and ties, the real grid's phases; the rest is on the detail page
    ``detail`` (:func:`render_detail`), which this board links."""
    df = normalise(df)
    parts = [f"# Leaderboard: {suite_name}", ""]
    if missing is not None and len(missing):
        parts += partial_note(missing, suite_name) + [""]
    if evidence is not None:
        parts += ["## Verdict", ""] + verdict(df, evidence) + [""]
    else:
        parts += ["These results predate the per-scenario scores (`OUT/scores/`): no intervals, paired tests or "
                  "verdict. Rerun the suite for them.", ""]
    figures = [p for p in plots if p.endswith(("error-vs-pmus.png", "distribution.png"))]
    for p in figures:
        parts += [f"![{p}]({p})", ""]
    # the summary ends with its figures: what the tables below score, and where, under its own heading
    parts += ["## Worlds, rows and scores", ""] + _worlds_header(df)
    best = dict(best_table(df))
    for title, table in metric_table(df, "l2rel", evidence):
        parts += [f"## Mean ℓ2,rel [%] ({title})", "", table, ""]
        if title in best:
            parts += ["Best deployable estimator per layout, and its margin over the linear baseline:", "",
                      best[title], ""]
    phases = phase_table(df)
    if phases:
        parts += ["## Mean ℓ2,rel [%] per phase in the real grid's world: who loses where", "",
                  "Phases from each scenario's own fault and clearing times (`docs/metrics.md`): pre-fault, "
                  "fault-on (fault to clearing), the first second after clearing, settled (the rest).", "",
                  phases, ""]
    measured = measured_table(df)
    if measured:
        parts += ["## Mean ℓ2,rel [%] on the measured channels / on the rest, in the real grid's world", "",
                  "Measured: V, θ and f at the PMU buses, which the estimator is shown (with the PMUs' errors); "
                  "the rest: every other bus's and every machine's variables, which it must infer. An estimator "
                  "that trails on the measured channels loses in its decoder (its SVD basis: see the floor rows "
                  "above), not in what the PMUs leave unseen.", "", measured, ""]
    if detail:
        parts += [f"Detail: [{detail}]({detail}): ℓ2,rel of Δx, per variable class, the searches' choices, "
                  "observability, failures, latency and fit time, and the other figures.", ""]
    return "\n".join(parts + _footer(df, command, rebuilt_by))


def _layout_runs(layouts) -> str:
    """Layouts in order, each run of consecutive numbered ones as a range: "A1–A3, A5, B2"."""
    def follows(prev: str, lay: str) -> bool:  # B3 after B2; never a union of clusters
        return (prev[:1] == lay[:1] and prev[:1] in ("A", "B") and prev[1:].isdigit() and lay[1:].isdigit()
                and int(lay[1:]) == int(prev[1:]) + 1)

    runs: list[list[str]] = []
    for lay in _layout_order(layouts):
        if runs and follows(runs[-1][-1], lay):
            runs[-1].append(lay)
        else:
            runs.append([lay])
    return ", ".join(r[0] if len(r) == 1 else f"{r[0]}–{r[-1]}" for r in runs)


def partial_note(missing: pd.DataFrame, suite_name: str, max_rows: int = 12) -> list[str]:
    """Lines that say a board is partial: how many of the suite's cells it lacks, and which (one
    line per estimator, world and seed, with its layouts), at most ``max_rows`` of them."""
    n = int(missing["n_cells"].iloc[0])
    lines = [f"**A partial board: {n - len(missing)} of the suite's {n} cells.** Its tables show only what is "
             f"there, and a verdict is only as complete as its column. Missing "
             f"(`dsebench run {suite_name} --out DIR --plan` says what they cost):", ""]
    groups = list(missing.groupby(["estimator", "world", "seed"], sort=False))
    for (est, world, seed), part in groups[:max_rows]:
        lines.append(f"- {est}, {world}, seed {seed}: {_layout_runs(part['layout'])}")
    if len(groups) > max_rows:
        lines.append(f"- and {len(groups) - max_rows} more groups ({len(missing)} cells in all)")
    return lines


def render_detail(df: pd.DataFrame, suite_name: str, command: str, plots: list[str] = (),
                  rebuilt_by: str | None = None, board: str | None = None) -> str:
    """The detail page that a board links: Δx tables, per class, searches, observability,
    failures, latency and the figures the board does not show."""
    df = normalise(df)
    parts = [f"# Leaderboard detail: {suite_name}", ""]
    if board:
        parts += [f"The verdict, intervals and paired tests: [{board}]({board}).", ""]
    parts += _worlds_header(df)
    for title, table in metric_table(df, "l2rel_dx"):
        parts += [f"## Mean ℓ2,rel of Δx [%] ({title})", "", table, ""]
    parts += ["## ℓ2,rel [%] per variable class", "", class_table(df), ""]
    search = search_table(df)
    if search:
        parts += ["## Configurations chosen on the validation split, and the search's cost", "", search, ""]
    fits = fits_table(df)
    if fits:
        parts += ["## Learned fits: epochs, what ended them, CPU cost, budget-bound flags", "",
                  "One row per fit that trains in epochs (a fit serves every world of its layout); the figure "
                  "*learning-curves* plots each one's validation error against epochs and CPU time.", "", fits, ""]
    obs = observability_table(df)
    if obs:
        parts += ["## Observability of each layout (linearised, at the pre-fault operating point)", "", obs, ""]
    parts += ["## Failures: divergences, lost tracks, time to recover after clearing", "", failure_table(df), ""]
    parts += ["## Per-step latency (one streaming step, against the 20 ms PMU frame) and fit time", "",
              latency_table(df), ""]
    cost = cost_table(df)
    if cost:
        parts += ["## Where the run's time went", "", cost, ""]
    for p in plots:
        if not p.endswith(("error-vs-pmus.png", "distribution.png")):
            parts += [f"![{p}]({p})", ""]
    return "\n".join(parts + _footer(df, command, rebuilt_by))


def _worlds_header(df) -> list[str]:
    parts = []
    worlds = sorted({(s != "dsebench", s, float(m), str(e)) for s, m, e in
                     zip(df["simulator"], df["mismatch"], df["events"])})
    parts.append("Worlds: " + "; ".join(f"**{world_name(m, e, s)}**" for _, s, m, e in worlds) +
                 " (see `docs/protocol.md`).")
    real = [m for _, s, m, e in worlds if m and e == "breakers" and s == "dsebench"]
    if real:
        parts.append(f"The real-grid world is the grid ≠ design model (mismatch {', '.join(f'{m:g}' for m in real)}) "
                     "with only the breaker operations told: its tables answer which estimator to run on a real grid.")
    others = sorted({s for _, s, _, _ in worlds if s != "dsebench"})
    if others:
        parts.append(f"In the world of another simulator ({', '.join(others)}) the test trajectories come from a "
                     "simulator that made none of the training data and that no filter models; the row "
                     f"*{SIM_GAP_LABEL}* scores dsebench's own trajectory of each scenario there, the sim-to-sim gap.")
        failed = df[(df["simulator"] != "dsebench") & (df["status"] == "ok")]
        if "world_failed" in failed.columns and failed["world_failed"].fillna(0).max() > 0:
            n_f = int(failed["world_failed"].fillna(0).max())
            parts.append(f"{n_f} test scenario(s) did not finish in that simulator: they are counted, not scored "
                         "there (`runs.json` of the world says why).")
    parts.append("")
    n_test = df["n_test_scenarios"].dropna()
    names = df["estimator_name"] if "estimator_name" in df.columns else pd.Series([], dtype=str)
    n_floor, n_gap = int((names == FLOOR).sum()), int((names == SIM_GAP).sum())
    parts.append(f"{len(df) - n_floor - n_gap} cells" + (f" and {n_floor} floor rows" if n_floor else "")
                 + (f" and {n_gap} sim-to-sim gap rows" if n_gap else "") + f"; scored on {int(n_test.max()) if len(n_test) else 0} test scenarios of the "
                 f"dataset {str(df['dataset_hash'].dropna().iloc[0])[:16] if df['dataset_hash'].notna().any() else '?'}"
                 f"; ℓ2,rel as defined in `docs/metrics.md` (mean over {_variables_phrase(df)}, ± std over seeds; "
                 "[low, high]: the 95 % bootstrap interval over the test scenarios).")
    parts.append("")
    parts += ["Rows: estimators; *(baseline)*: what every estimator must beat (`mean`: the training mean; "
              "`linear`: ridge regression on SHRED's lag window); *floor*: the truth projected onto the SVD "
              f"basis, what no decoder to that basis can beat (not an estimator, never ranked); *({KNOWN})*: a "
              "Kalman filter given the exact grid and the fault, a reference rather than a deployable estimator. "
              "See `docs/estimators.md`."
              + (" *+I*: the same estimator given the PMUs' current channels besides V, θ, f (the current phasor "
                 "of every branch terminal at each PMU bus: `channels = \"vtfi\"`, `docs/protocol.md`)."
                 if "channels" in df.columns and (df["channels"].fillna("vtf") != "vtf").any() else ""), ""]
    return parts


def _footer(df, command, rebuilt_by) -> list[str]:
    env = {k[4:]: df[k].iloc[0] for k in df.columns if k.startswith("env_")}
    dirty = " (dirty)" if env.get("dirty") else ""
    commit = f"Commit `{env.get('commit', '?')}`{dirty}"
    if "env_commit" in df.columns and df["env_commit"].nunique() > 1:  # rows added to a board by a later run
        commit = "Cells from commits " + "; ".join(
            f"`{c}`{' (dirty)' if part['env_dirty'].astype(bool).any() else ''}: {', '.join(_est_order(part))}"
            # the commit with the most cells first, then by hash: the same order whatever the rows' order
            for c, part in sorted(df.groupby("env_commit"), key=lambda kv: (-len(kv[1]), kv[0])))
    return ["---", f"{commit}; {env.get('cpu', '?')} ({env.get('cpu_count', '?')} CPUs"
            f", torch threads {env.get('torch_threads', '?')}, GPU {env.get('gpu', 'none')}); Python "
            f"{env.get('python', '?')}, numpy {env.get('version_numpy', '?')}, torch {env.get('version_torch', '?')}"
            f", filterpy {env.get('version_filterpy', '?')}, model kernel {env.get('model_kernel', 'numpy')}"
            + (f", allocator {env['allocator']}" if isinstance(env.get("allocator"), str) else "") + "."
            + (f" Code paths: {machine_phrase(df)}." if machine_phrase(df) else "")
            + (f" Training precision: {precision_phrase(df)}." if precision_phrase(df) else ""), "",
            f"Reproduce: `{command}`" + (f" (this file rebuilt from the stored results by `{rebuilt_by}`)"
                                         if rebuilt_by else ""), ""]
