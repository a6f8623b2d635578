"""Uncertainty of the boards' numbers: intervals over scenarios and paired tests between estimators.

Every cell's score is a statistic of its test scenarios, which are a sample of the faults a grid
can see; another draw of scenarios would give another number. Here (docs/metrics.md,
"Uncertainty"):

- :func:`pooled_interval`: a 95 % bootstrap interval of a cell's pooled ℓ2,rel, resampling whole
  scenarios (``scipy.stats.bootstrap``, BCa, seeded), recomputing the pooled metric from the
  resampled scenarios' sums (:func:`dsebench.bench.metrics.pooled`) each time. With several seeds:
  scenarios resampled, then seeds (a two-level bootstrap, by hand: scipy has one level), and the
  seed spread reported on its own.
- :func:`compare`: two estimators paired by scenario: the median per-scenario error ratio with a
  paired bootstrap interval, wins and losses, and the Wilcoxon signed-rank p
  (``scipy.stats.wilcoxon``), as Demšar (2006) and Benavoli et al. (2016) recommend for comparing
  methods over many data sets (here, scenarios).
- :func:`holm`: Holm's step-down correction of a table's p-values (not in scipy; statsmodels'
  ``multipletests(method="holm")`` computes the same).
- :func:`wins_needed`: a table's resolving power, the fewest paired wins out of n that a
  two-sided sign test (``scipy.stats.binomtest``) calls significant at 5 %.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from dsebench.grid_models.errors import DsebenchError

#: the fewest scenarios an interval is computed on; below it the tables print "n too small"
MIN_SCENARIOS = 5
#: the fewest bootstrap resamples accepted
MIN_RESAMPLES = 100


def check_resamples(n_resamples) -> int:
    if not isinstance(n_resamples, (int, np.integer)) or isinstance(n_resamples, bool) or n_resamples < MIN_RESAMPLES:
        raise DsebenchError(f"the bootstrap needs at least {MIN_RESAMPLES} resamples, got {n_resamples!r}")
    return int(n_resamples)


def _check_n(n: int, what: str):
    if n < MIN_SCENARIOS:
        raise DsebenchError(f"{what} needs at least {MIN_SCENARIOS} scenarios, got {n}")


def pooled_interval(sums, kinds, *, statistic="l2rel", confidence=0.95, n_resamples=2000, seed=0):
    """(low, high) bootstrap interval of a cell's pooled ``statistic``, resampling its scenarios.

    ``sums``: one dict of :func:`~dsebench.bench.metrics.scenario_sums` (n scenarios), or a list of
    them, one per seed over the same scenarios: then each resample draws scenarios, then seeds
    (with replacement, each level), and the statistic is the mean over the drawn seeds' pooled
    values; the interval is the resamples' percentile interval. Seeded: the same inputs give the
    same interval."""
    from .metrics import pooled

    n_resamples = check_resamples(n_resamples)
    per_seed = list(sums) if isinstance(sums, (list, tuple)) else [sums]
    n = len(per_seed[0]["e2"])
    _check_n(n, "an interval")
    if not any(np.any(np.asarray(s["e2"]) != 0) for s in per_seed):
        return 0.0, 0.0  # an exact estimate (the SVD floor with its full basis): every resample scores 0,
        # where the BCa interval of a constant is undefined (scipy warns and gives NaN)
    rng = np.random.default_rng(seed)
    if len(per_seed) == 1:
        s = per_seed[0]

        def stat(idx, axis=-1):
            return pooled(s, kinds, np.asarray(idx, dtype=int))[statistic]

        res = stats.bootstrap((np.arange(n),), stat, vectorized=True, n_resamples=n_resamples,
                              confidence_level=confidence, method="BCa", random_state=rng)
        return float(res.confidence_interval.low), float(res.confidence_interval.high)
    k = len(per_seed)
    idx = rng.integers(0, n, size=(n_resamples, n))
    seeds = rng.integers(0, k, size=(n_resamples, k))
    values = np.array([pooled(per_seed[j], kinds, idx)[statistic] for j in range(k)])  # (k, n_resamples)
    draws = np.take_along_axis(values.T, seeds, axis=1).mean(axis=1)
    a = (1 - confidence) / 2
    return float(np.quantile(draws, a)), float(np.quantile(draws, 1 - a))


def seed_spread(values) -> float:
    """The standard deviation over seeds of a cell's score (ddof 1; NaN for one seed)."""
    v = np.asarray(values, dtype=float)
    return float(np.std(v, ddof=1)) if v.size > 1 else float("nan")


def compare(a, b, *, confidence=0.95, n_resamples=2000, seed=0) -> dict:
    """Estimator A against B, paired by scenario (``a``, ``b``: per-scenario errors, same order).

    Returns ``ratio`` (the median of a/b), ``ratio_low``/``ratio_high`` (its paired BCa bootstrap
    interval), ``wins`` (scenarios where A's error is lower), ``losses``, ``ties``, ``p`` (two-sided
    Wilcoxon signed-rank of a - b; 1.0 where every pair ties) and ``n``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise DsebenchError(f"paired scores must be two 1-d arrays of one length, got {a.shape} and {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b) & (b > 0)
    a, b = a[ok], b[ok]
    n = len(a)
    _check_n(n, "a paired comparison")
    n_resamples = check_resamples(n_resamples)
    ratio = a / b
    res = stats.bootstrap((ratio,), np.median, n_resamples=n_resamples, confidence_level=confidence,
                          method="BCa", random_state=np.random.default_rng(seed))
    low, high = res.confidence_interval
    d = a - b
    p = 1.0 if not np.any(d != 0) else float(stats.wilcoxon(a, b).pvalue)
    return {"ratio": float(np.median(ratio)), "ratio_low": float(low), "ratio_high": float(high),
            "wins": int((d < 0).sum()), "losses": int((d > 0).sum()), "ties": int((d == 0).sum()), "p": p, "n": n}


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjusted p-values (each: the family-wise error rate at which it is rejected),
    in the order given: sorted ascending, p_(i) * (m - i) with a running maximum, capped at 1."""
    p = np.asarray(p_values, dtype=float)
    m = p.size
    if m == 0:
        return p
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    out = np.empty(m)
    out[order] = adj
    return out


def wins_needed(n: int, alpha: float = 0.05) -> int | None:
    """The fewest wins out of n paired scenarios (no ties) that a two-sided sign test calls
    significant at ``alpha``; None if no count can (n below 6 at 5 %)."""
    for k in range((n + 1) // 2, n + 1):
        if stats.binomtest(k, n, 0.5).pvalue < alpha:
            return k
    return None
