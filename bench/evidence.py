"""What the boards can claim: each cell's interval, and which differences between estimators are real.

Built from a results directory's per-scenario scores (``OUT/scores/``: the long table and each
cell's per-scenario sums, written by the runner) by :func:`gather`, and read by the leaderboard:

- every cell's pooled ℓ2,rel gets a 95 % bootstrap interval over its scenarios (and seeds);
- in every table column (a world, a sweep point, a layout), every deployable estimator is
  compared, paired by scenario, with ``linear`` and with the column's best row
  (:func:`dsebench.bench.stats.compare`), and the p-values of a table are Holm-corrected together;
- the best row is a *winner* only where it beats the runner-up at the corrected 5 % level, in the
  direction of the pooled means (the runner-up is worse in most scenarios); else it and every row
  it does not beat are a *tie*;
- a row that is significantly *better* per scenario than the row with the lowest pooled mean is
  *reversed*: the pooled mean and the paired test disagree, which happens where a few scenarios'
  large errors decide the pool (docs/metrics.md, "When the pool and the pairs disagree").

Statistics and their sources: docs/metrics.md, "Uncertainty".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import stats

ALPHA = 0.05


@dataclass
class Column:
    """One table column: its rows' means, the best row, the runner-up and what can be said of them."""

    means: dict  # estimator -> pooled l2rel (mean over seeds)
    best: str
    runner_up: str | None
    tied: list  # the best and every row it does not beat (the best alone when it wins)
    p_runner_up: float  # Holm-corrected p of best against runner-up (nan where not computed)
    versus_best: dict = field(default_factory=dict)  # estimator -> compare() dict, with "p_holm"
    versus_linear: dict = field(default_factory=dict)
    n: int = 0  # paired scenarios
    reversed: list = field(default_factory=list)  # rows better than the pooled best per scenario, significantly

    @property
    def tested(self) -> bool:
        """The best row was tested against the runner-up (enough paired scenarios)."""
        return self.runner_up is not None and self.runner_up in self.versus_best

    @property
    def wins(self) -> bool:
        """The best row beats the runner-up at the corrected level (False where there is none to beat)."""
        return self.tested and len(self.tied) == 1


@dataclass
class Evidence:
    """Intervals per cell key and verdicts per (table title, layout)."""

    intervals: dict  # cell key -> (low, high) or None (n too small)
    columns: dict  # (title, layout) -> Column
    n_resamples: int
    n_scenarios: dict  # title -> paired scenarios of its columns (the smallest)

    def interval(self, key):
        return self.intervals.get(key)


def settle(col: Column, alpha: float = ALPHA) -> Column:
    """Set ``col.tied`` and ``col.reversed`` from its Holm-corrected comparisons with the best row.

    The best row (lowest pooled mean) beats a row only if their paired test is significant and the
    row's median per-scenario error ratio to the best exceeds 1: a significant difference the other
    way round (the row lower in most scenarios, the pool dominated by a few) is no win for the best.
    Such a row is tied with the best and listed in ``reversed``."""
    vb = col.versus_best
    if col.runner_up is not None and col.runner_up in vb:
        col.p_runner_up = vb[col.runner_up]["p_holm"]
        beaten = {e for e, c in vb.items() if c["p_holm"] < alpha and c["ratio"] > 1.0}
        col.reversed = sorted((e for e, c in vb.items() if c["p_holm"] < alpha and c["ratio"] < 1.0),
                              key=col.means.get)
        col.tied = sorted({col.best} | (set(vb) - beaten), key=col.means.get)
    elif col.runner_up is not None:  # too few scenarios to tell: every row is tied with the best
        col.tied = sorted(col.means, key=col.means.get)
    return col


def _errors(scores: pd.DataFrame, keys) -> pd.Series:
    """Per-scenario l2rel over all frames, averaged over the cells ``keys`` (seeds), by scenario id."""
    rows = scores[(scores["phase"] == "all") & scores["key"].isin(list(keys))]
    return rows.groupby("scenario")["l2rel"].mean()


def read_sums(results_dir, key):
    from .runner import read_scenario_sums

    return read_scenario_sums(results_dir, key)


def _check_one_run(results_dir, est, layout, title, cells, sums) -> None:
    """The cells of one estimator, layout and world are its seeds, scored on the same scenarios. Two
    with one seed, or with other scenarios, are results of different runs (a results folder keeps the
    cells of older code beside the new ones; a run's ``results.parquet`` lists only its own)."""
    from dsebench.grid_models.errors import DsebenchError

    where = f"{results_dir}: {est} at {layout} ({title})"
    if cells["seed"].duplicated().any():
        raise DsebenchError(f"{where} has {len(cells)} cells for seeds {sorted(cells['seed'].tolist())}: cells of "
                            "different runs (OUT/cells keeps those of older code); rebuild the board from one run's "
                            "results.parquet, or move the stale cells out")
    ids = {tuple(np.asarray(s["ids"]).tolist()) for s in sums}
    if len(ids) > 1:
        raise DsebenchError(f"{where}: its seeds were scored on different test scenarios "
                            f"({', '.join(str(len(i)) for i in sorted(ids, key=len))} of them): cells of different runs")


def gather(df: pd.DataFrame, results_dir, *, n_resamples: int = 2000, seed: int = 0, titles=None) -> Evidence | None:
    """Intervals and verdicts of the results ``df`` from ``results_dir``'s per-scenario scores (None
    where the results kept none: they predate them). ``titles(point) -> str`` names a table as the
    leaderboard does."""
    from .leaderboard import AXES, _kinds, _points, normalise, point_title

    n_resamples = stats.check_resamples(n_resamples)
    path = Path(results_dir) / "scores.parquet"
    if not path.exists():
        return None
    scores = pd.read_parquet(path)
    df = normalise(df)
    ok = df[(df["status"] == "ok") & df["key"].isin(set(scores["key"]))]
    intervals: dict = {}
    columns: dict = {}
    n_by_title: dict = {}
    for point, part in _points(ok):
        title = point_title(dict(zip(AXES, point))) if titles is None else titles(point)
        kinds = _kinds(part)
        usable = [e for e, k in kinds.items() if k in ("estimator", "baseline")]
        raw_p, slots = [], []
        pending = {}
        for lay, at in part.groupby("layout"):
            for est, cells in at.groupby("estimator"):
                keys = list(cells["key"])
                sums = [s for s in (read_sums(results_dir, k) for k in keys) if s is not None]
                _check_one_run(results_dir, est, lay, title, cells, sums)
                ci = None
                if sums and len(sums[0]["e2"]) >= stats.MIN_SCENARIOS:
                    ci = stats.pooled_interval(sums if len(sums) > 1 else sums[0], list(sums[0]["kinds"]),
                                               n_resamples=n_resamples, seed=seed)
                for k in keys:
                    intervals[k] = ci
            errs = {e: _errors(scores, at[at["estimator"] == e]["key"]) for e in usable if (at["estimator"] == e).any()}
            means = {e: float(at[at["estimator"] == e]["l2rel"].mean()) for e in errs}
            means = {e: v for e, v in means.items() if np.isfinite(v)}
            if not means:
                continue
            order = sorted(means, key=means.get)
            best = order[0]
            linear = next((e for e in means if str(at[at["estimator"] == e]["estimator_name"].iloc[0]) == "linear"),
                          None)
            col = Column(means, best, order[1] if len(order) > 1 else None, [best], float("nan"))
            for e in order[1:]:
                for ref, into in ((best, col.versus_best), (linear if linear != best else None, col.versus_linear)):
                    if ref is None or ref == e:
                        continue
                    a, b = errs[e].align(errs[ref], join="inner")
                    if len(a) < stats.MIN_SCENARIOS:
                        continue
                    into[e] = stats.compare(a.to_numpy(), b.to_numpy(), n_resamples=n_resamples, seed=seed)
                    col.n = max(col.n, into[e]["n"])
                    raw_p.append(into[e]["p"])
                    slots.append(into[e])
            pending[(title, lay)] = col
        for slot, p in zip(slots, stats.holm(raw_p)):  # one family per table
            slot["p_holm"] = float(p)
        for (t, lay), col in pending.items():
            columns[(t, lay)] = settle(col)
        ns = [c.n for (t, _), c in pending.items() if c.n]
        n_by_title[title] = min(ns) if ns else 0
    return Evidence(intervals, columns, n_resamples, n_by_title)
