"""PNG plots next to a leaderboard (matplotlib, headless): pure functions of the results directory."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dsebench.grid_models.storage import atomic_write  # noqa: E402

from .leaderboard import FLOOR, _layout_order, normalise, row_kind, world_name  # noqa: E402
from .metrics import CLASSES  # noqa: E402


def _save(fig, path: Path, dpi: int) -> Path:
    """Write the figure as a PNG in one piece (a stopped run leaves the old plot, not half a new one)."""
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=dpi, format="png", bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


def heatmap(df: pd.DataFrame, path: Path) -> Path | None:
    """l2,rel per variable class (rows) and layout (columns), one panel per estimator."""
    df = headline_world(df)
    ok = df[(df["status"] == "ok") & (df["noise"] == df["noise"].min()) & (df["dropout"] == 0)]
    if "estimator_name" in ok.columns:  # the floors have a table of their own, not a panel
        ok = ok[ok["estimator_name"] != FLOOR]
    cols = [c for c in CLASSES if f"l2rel_{c}" in ok.columns]
    ests = list(dict.fromkeys(ok["estimator"]))
    if ok.empty or not cols:
        return None
    fig, axes = plt.subplots(1, len(ests), figsize=(3.2 + 1.0 * len(set(ok["layout"])) * len(ests), 4.2),
                             squeeze=False)
    for ax, est in zip(axes[0], ests):
        sub = ok[ok["estimator"] == est]
        layouts = _layout_order(sub["layout"])
        M = np.array([[sub[sub["layout"] == lay][f"l2rel_{c}"].mean() for lay in layouts] for c in cols])
        im = ax.imshow(M, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(layouts)), layouts, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(cols)), cols)
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                ax.text(j, i, f"{M[i, j]:.2f}", ha="center", va="center", fontsize=6,
                        color="w" if M[i, j] < np.nanmean(M) else "k")
        ax.set_title(est, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"ℓ2,rel [%] per variable class and PMU layout ({_world_of(ok)})")
    fig.tight_layout()
    return _save(fig, path, dpi=100)


def headline_world(df: pd.DataFrame) -> pd.DataFrame:
    """The rows of the world a single-world plot shows: a real grid's (the largest mismatch, breakers
    told) where the results have it, else the paper's world, else the first."""
    df = normalise(df)
    own = df[df["simulator"] == "dsebench"]
    if own.empty:
        own = df
    worlds = sorted({(float(m), str(e)) for m, e in zip(own["mismatch"], own["events"])})
    real = [w for w in worlds if w[0] > 0 and w[1] == "breakers"]
    m, e = real[-1] if real else ((0.0, "oracle") if (0.0, "oracle") in worlds else worlds[0])
    return own[(own["mismatch"] == m) & (own["events"] == e)]


def _world_of(rows: pd.DataFrame) -> str:
    r = rows.iloc[0]
    return world_name(float(r["mismatch"]), str(r["events"]), str(r.get("simulator", "dsebench")))


def error_vs_pmus(df: pd.DataFrame, path: Path) -> Path | None:
    """Mean l2,rel against the number of PMUs, one line per estimator, one panel per world, with the
    cells' 95 % bootstrap intervals as bands where the results have them (``l2rel_low``,
    ``l2rel_high``); a log error axis where the values span more than two decades. None where
    fewer than two PMU counts are scored, or where two layouts share a count (a placement study:
    a point would be the mean of different placements, which the tables compare instead)."""
    df = normalise(df)
    ok = df[(df["status"] == "ok") & (df["dropout"] == 0)]
    if ok.empty or ok["n_pmus"].nunique() < 2 or (ok.groupby("n_pmus")["layout"].nunique() > 1).any():
        return None
    # one panel per world: a row per events level, a column per grid (mismatch, then other simulators)
    mismatches = sorted({(s != "dsebench", s, float(m)) for s, m in zip(ok["simulator"], ok["mismatch"])})
    levels = [e for e in ("oracle", "breakers", "none") if e in set(ok["events"])]
    fig, axes = plt.subplots(len(levels), len(mismatches), figsize=(5.2 * len(mismatches), 3.8 * len(levels)),
                             squeeze=False, sharey=True)
    # an exact-zero floor (eta = 1: no truncation) has no place on a log axis; it is in the tables
    ok = ok[~((ok.get("estimator_name", pd.Series("", index=ok.index)) == FLOOR) & (ok["l2rel"] < 1e-9))]
    values = ok["l2rel"][np.isfinite(ok["l2rel"]) & (ok["l2rel"] > 0)]
    log = len(values) and values.max() / values.min() > 100
    for ax, (e, (_, sim, m)) in zip(axes.flat, [(e, w) for e in levels for w in mismatches]):
        part = ok[(ok["mismatch"] == m) & (ok["events"] == e) & (ok["simulator"] == sim)]
        if part.empty:
            ax.axis("off")
            continue
        for est in dict.fromkeys(part["estimator"]):
            rows = part[part["estimator"] == est]
            sub = rows.groupby("n_pmus")["l2rel"].mean()
            kind = row_kind(rows.iloc[0])
            style = {"floor": dict(ls="--", color="0.5", marker=None, lw=1), "baseline": dict(ls=":", marker="s"),
                     "gap": dict(ls="-.", color="0.2", marker=None, lw=1)}.get(kind, dict(marker="o"))
            line, = ax.plot(sub.index, sub.values, label=est, **style)
            if {"l2rel_low", "l2rel_high"} <= set(rows.columns) and rows["l2rel_low"].notna().any():
                band = rows.groupby("n_pmus")[["l2rel_low", "l2rel_high"]].mean()  # the 95 % bootstrap interval
                ax.fill_between(band.index, band["l2rel_low"], band["l2rel_high"], color=line.get_color(),
                                alpha=0.15, lw=0)
        ax.set_xscale("log")
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("number of PMUs")
        ax.set_title(world_name(m, e, sim).replace(", ", ",\n", 1), fontsize=8)
        ax.grid(alpha=0.3, which="both")
    for row in axes:
        row[0].set_ylabel("mean ℓ2,rel [%]")
    legend: dict = {}  # every panel's lines (another simulator's panels add the sim-to-sim gap)
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab, h)
    fig.legend(list(legend.values()), list(legend), fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return _save(fig, path, dpi=100)


def distribution(df: pd.DataFrame, scores: pd.DataFrame | None, path: Path) -> Path | None:
    """Per-scenario ℓ2,rel of every estimator in the headline world (a real grid's where the results
    have one), one box per estimator and layout: what a mean hides (a few scenarios far off)."""
    if scores is None or scores.empty:
        return None
    rows = headline_world(df)
    rows = rows[(rows["status"] == "ok") & (rows["noise"] == rows["noise"].min()) & (rows["dropout"] == 0)]
    if "estimator_name" in rows.columns:
        rows = rows[rows["estimator_name"] != FLOOR]
    per = scores[(scores["phase"] == "all") & scores["key"].isin(set(rows["key"]))]
    if per.empty:
        return None
    layouts = _layout_order(rows["layout"])
    ests = list(dict.fromkeys(rows["estimator"]))
    fig, axes = plt.subplots(1, len(layouts), figsize=(1.0 + 0.55 * len(ests) * len(layouts), 4.0), squeeze=False,
                             sharey=True)
    for ax, lay in zip(axes[0], layouts):
        data = [per[(per["layout"] == lay) & (per["estimator"] == e)]["l2rel"].dropna().to_numpy() for e in ests]
        ax.boxplot([d if len(d) else [np.nan] for d in data], showfliers=True, widths=0.6)
        ax.set_xticks(range(1, len(ests) + 1), ests, rotation=60, ha="right", fontsize=7)
        ax.set_title(lay, fontsize=9)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y", which="both")
    axes[0][0].set_ylabel("ℓ2,rel per test scenario [%]")
    fig.suptitle(f"Per-scenario error ({_world_of(rows)})", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=100)


def reconstruction_cells(df: pd.DataFrame):
    """The cells :func:`reconstruction` draws, the layout it shows and the ensembles' unions beside
    it: ``(rows, layout, unions)``, or None where the results have no scored cell."""
    df = headline_world(df)
    ok = df[(df["status"] == "ok") & df["key"].notna()]
    if ok.empty:
        return None
    order = _layout_order(ok["layout"])
    layout = ([lay for lay in order if "+" not in lay] or order)[-1]  # the sparsest named layout shown
    # with it, the ensembles over unions of clusters that include it (the paper's mean reconstruction)
    in_union = ok["layout"].map(lambda lay: "+" in lay and layout in lay.split("+"))
    sub = ok[((ok["layout"] == layout) | in_union) & (ok["noise"] == ok["noise"].min())]
    return sub, layout, sorted(set(sub.loc[in_union, "layout"]))


def reconstruction(df: pd.DataFrame, results_dir: Path, variable_names, path: Path, t=None) -> Path | None:
    """One test fault: V, f, theta at buses 12, 16, 28, 39; omega, delta, psi's of G01 and G05."""
    drawn = reconstruction_cells(df)
    if drawn is None:
        return None
    sub, layout, unions = drawn
    panels = [f"{k}_{b}" for k in ("V", "f", "theta") for b in ("12", "16", "28", "39")] + \
        [f"{k}_{g}" for g in ("G01", "G05") for k in ("omega", "delta", "psi1d", "psi1q", "psi2q", "psifd")]
    names = list(variable_names)
    panels = [p for p in panels if p in names]
    fig, axes = plt.subplots(4, 6, figsize=(18, 10), squeeze=False)
    truth_drawn = False
    for _, r in sub.drop_duplicates("estimator").iterrows():
        f = results_dir / "samples" / f"{r['key']}.npz"
        if not f.exists():
            continue
        with np.load(f) as d:
            x_true, x_hat = d["x_true"], d["x_hat"]
        tt = np.arange(len(x_true)) * 0.02 if t is None else t
        for ax, p in zip(axes.flat, panels):
            j = names.index(p)
            if not truth_drawn:
                ax.plot(tt, x_true[:, j], "k", lw=2, label="truth")
            ax.plot(tt, x_hat[:, j], lw=1, label=r["estimator"])
            ax.set_title(p, fontsize=9)
        truth_drawn = True
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"Reconstruction of one test fault, layout {layout}"
                 + (f" (ensembles on {', '.join(unions)})" if unions else "") + f"; {_world_of(sub)}")
    fig.tight_layout()
    return _save(fig, path, dpi=90)


def learning_curves(curves: pd.DataFrame | None, path: Path) -> Path | None:
    """Validation error against epochs and against CPU minutes, one row of panels per learned
    estimator, one line per fit (layout, and noise where fits differ in it), the kept epoch marked
    (a star); a budget-bound fit's line is dashed and says so in the legend."""
    if curves is None or curves.empty or not np.isfinite(curves["val_error"]).any():
        return None
    ests = list(dict.fromkeys(curves["estimator"]))
    fig, axes = plt.subplots(len(ests), 2, figsize=(10.0, 3.0 * len(ests)), squeeze=False)
    several_noises = curves.groupby("estimator")[["noise", "noise_model"]].nunique(dropna=False).max().max() > 1
    for (ax_e, ax_t), est in zip(axes, ests):
        part = curves[curves["estimator"] == est]
        layout_of = part.groupby("fit_key", sort=False)["layout"].first()
        order = _layout_order(layout_of)
        lines = []  # (fit key, member): an ensemble's members each have a line
        for key in sorted(layout_of.index, key=lambda k: order.index(layout_of[k])):
            fit = part[part["fit_key"] == key]
            members = fit["member"] if "member" in fit.columns else pd.Series(np.nan, index=fit.index)
            for m in dict.fromkeys(members.dropna().astype(int)) or [None]:
                lines.append((key, m, fit if m is None else fit[members == m]))
        for key, member, c in lines:
            r = c.iloc[0]
            label = str(r["layout"]) + (f", {r['noise_model'] or f'α={r.noise:g}'}" if several_noises else "")
            label += f", member {member}" if member is not None else ""
            bound = bool(c["budget_bound"].iloc[0])
            style = dict(ls="--" if bound else "-", lw=1.2)
            line, = ax_e.plot(c["epoch"] + 1, c["val_error"], label=label + (" (budget-bound)" if bound else ""),
                              **style)
            ax_t.plot(c["cpu_s"] / 60.0, c["val_error"], color=line.get_color(), **style)
            sel = c[c["selected"].astype(bool)]
            if len(sel):
                ax_e.plot(sel["epoch"] + 1, sel["val_error"], "*", color=line.get_color(), ms=9)
                ax_t.plot(sel["cpu_s"] / 60.0, sel["val_error"], "*", color=line.get_color(), ms=9)
        for ax, xlabel in ((ax_e, "epoch"), (ax_t, "CPU minutes (process, all threads)")):
            ax.set_xlabel(xlabel)
            ax.set_ylabel("validation ℓ2,rel [%]")
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
        ax_e.set_title(f"{est}: validation error per epoch (★ kept)", fontsize=9)
        ax_t.set_title(f"{est}: against CPU time", fontsize=9)
        ax_e.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _save(fig, path, dpi=90)
