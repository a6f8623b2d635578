"""The one metrics module: every estimator is scored by this code, in the tests, benchmarks and harness.

For a variable j over all test samples (every scenario and time step):

- ``l2rel`` (the paper's metric): 100 * ||x_j - x_hat_j||_2 / ||x_j||_2  [%];
- ``l2rel_dx``: the same error relative to the size of the disturbance,
  100 * ||x_j - x_hat_j||_2 / ||x_j - x_j,pre||_2, with x_j,pre each scenario's pre-fault
  (first) value. omega ~ 1 p.u. makes the plain l2rel of speeds tiny whatever the estimate;
  the Delta-x variant does not flatter it;
- ``rmse`` in the variable's own unit.

Class means (V, f, theta, omega, delta, psi1d, psi1q, psi2q, psifd) average the per-variable
values of a class; ``mean`` averages all variables. Samples where the estimate is not finite
(a diverged filter) are left out and counted in ``coverage``.

``svd_floor`` scores the SVD projection of the truth (the training split's basis at energy eta,
as SHRED, SDN and the linear baseline use it): what no estimator that decodes to that basis can
beat, scored by the same code as every estimator. It is a floor, not an estimator: no PMU
measurement enters it.

``recovery`` counts the failures a user would count, per scenario, over the frames after the
fault is cleared: a *lost track* (median over the disturbed variables of
||x_j - x_hat_j||_2 / ||x_j - x_j,pre||_2, the noise floor added to the disturbance, at least
LOST_RATIO = 0.5: holding the pre-fault state scores 1) and the *time to recover* (from clearing
until the median normalised error stays within a band to the end of the record); a disturbance
within the PMU noise floor is scored as tracking. docs/metrics.md, "Failures a user would count",
has the exact rules.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

CLASSES = ("V", "f", "theta", "omega", "delta", "psi1d", "psi1q", "psi2q", "psifd")


def per_variable(X, X_hat, names, kinds) -> pd.DataFrame:
    """One row per variable: name, kind, l2rel, l2rel_dx, rmse (X, X_hat: (n, T, n_vars))."""
    X = np.asarray(X, dtype=np.float64)
    X_hat = np.asarray(X_hat, dtype=np.float64)
    if X.shape != X_hat.shape:
        raise ValueError(f"truth {X.shape} and estimate {X_hat.shape} differ in shape")
    ok = np.isfinite(X_hat).all(axis=2)  # (n, T) samples with a usable estimate
    err = np.where(ok[..., None], X - X_hat, 0.0)
    x = np.where(ok[..., None], X, 0.0)
    dx = np.where(ok[..., None], X - X[:, :1, :], 0.0)
    n_ok = max(int(ok.sum()), 1)
    e2 = np.sqrt(np.sum(err**2, axis=(0, 1)))
    with np.errstate(divide="ignore", invalid="ignore"):
        l2rel = 100 * e2 / np.sqrt(np.sum(x**2, axis=(0, 1)))
        l2rel_dx = 100 * e2 / np.sqrt(np.sum(dx**2, axis=(0, 1)))
    return pd.DataFrame({"variable": list(names), "kind": list(kinds), "l2rel": l2rel, "l2rel_dx": l2rel_dx,
                         "rmse": e2 / np.sqrt(n_ok)})


def summary(X, X_hat, names, kinds, measured=None) -> dict:
    """Means over all variables and per class, plus the share of usable samples. ``measured``: the
    names of the variables the PMUs measure (a cell's channels, ``V_16``, ``theta_16``, ``f_16``):
    then also the mean over those (``l2rel_measured``) and over the rest (``l2rel_unmeasured``),
    which say whether an estimator's error is in what it is shown or in what it must infer."""
    pv = per_variable(X, X_hat, names, kinds)
    finite = np.isfinite(np.asarray(X_hat)).all(axis=2)
    out = {"l2rel": float(pv["l2rel"].mean()), "l2rel_dx": float(pv["l2rel_dx"].replace(np.inf, np.nan).mean()),
           "coverage": float(finite.mean())}
    if measured is not None:
        seen = pv["variable"].isin(set(measured))
        out["l2rel_measured"] = float(pv.loc[seen, "l2rel"].mean()) if seen.any() else float("nan")
        out["l2rel_unmeasured"] = float(pv.loc[~seen, "l2rel"].mean()) if (~seen).any() else float("nan")
    for k in CLASSES:
        sel = pv[pv["kind"] == k]
        if len(sel):
            out[f"l2rel_{k}"] = float(sel["l2rel"].mean())
            out[f"l2rel_dx_{k}"] = float(sel["l2rel_dx"].replace(np.inf, np.nan).mean())
            out[f"rmse_{k}"] = float(sel["rmse"].mean())
    return out


def svd_projection(X_train, X_test, energy: float) -> tuple[np.ndarray, int]:
    """The test states projected onto the training states' SVD basis at energy eta, and its rank.

    ``X_train`` (..., n_vars), ``X_test`` (n, T, n_vars) in physical units; the basis is the one
    SHRED fits (:func:`dsebench.estimators.svd.fit_basis`: training standardisation, rank by cumulative
    energy), so the projection is exactly what a perfect decoder to its coefficients outputs."""
    from dsebench.estimators.svd import check_energy, fit_basis

    X_test = np.asarray(X_test, dtype=np.float64)
    check_energy(energy)
    if energy >= 1.0:  # no truncation: the projection is the identity (exactly, not to rounding)
        return X_test.copy(), int(X_test.shape[-1])
    basis = fit_basis(np.asarray(X_train, dtype=np.float64), energy)
    return basis.project(X_test), basis.rank


def svd_floor(X_train, X_test, energy: float, names, kinds) -> dict:
    """:func:`summary` of the SVD projection of ``X_test`` at eta, with ``svd_rank``: the floor."""
    X_proj, rank = svd_projection(X_train, X_test, energy)
    return {**summary(X_test, X_proj, names, kinds), "svd_rank": rank}


def _quantile_inf(v, q: float) -> float:
    """Linear-interpolated quantile q of v that may hold +inf (numpy's gives nan there); nan if empty."""
    v = np.sort(np.asarray(v, dtype=np.float64))
    if v.size == 0:
        return float("nan")
    h = (v.size - 1) * q
    lo, hi = int(np.floor(h)), int(np.ceil(h))
    if lo == hi:
        return float(v[lo])
    if np.isinf(v[hi]):
        return float("inf")
    return float(v[lo] + (h - lo) * (v[hi] - v[lo]))


#: the accuracy a good PMU reaches in a transient, per class, in each variable's unit (V, fluxes p.u.;
#: theta, delta degrees; f, omega p.u.): the noise floor below which a disturbance is not one
ACCURACY = {"V": 1e-3, "theta": 0.05, "f": 1e-4, "omega": 1e-4, "delta": 0.05, "psifd": 1e-3, "psi1d": 1e-3,
            "psi1q": 1e-3, "psi2q": 1e-3}
#: a scenario has lost track when the median disturbed variable's post-clearing error is at least this share
#: of what holding the pre-fault state makes (holding it scores 1; a tracking estimate scores well below)
LOST_RATIO = 0.5
#: the measured class whose PMU error a state's floor follows (a speed as a frequency, a rotor angle as a bus angle)
_MEASURED_AS = {"V": "V", "theta": "theta", "f": "f", "omega": "f", "delta": "theta", "psifd": "V", "psi1d": "V",
                "psi1q": "V", "psi2q": "V"}


def noise_floor(kinds, noise_model: str | None = None, f_nominal_hz: float = 60.0) -> np.ndarray:
    """Per variable, the noise floor of the failure rules: the larger of :data:`ACCURACY` and the
    standard deviation of the PMUs' named error model (``"c37.118"``) for the class it is measured as."""
    floor = np.array([ACCURACY.get(k, 0.0) for k in kinds], dtype=float)
    if noise_model:
        from dsebench.grid_models.pmu import c37_118_sigma

        sig = dict(zip(("V", "theta", "f"), c37_118_sigma(["V_1", "theta_1", "f_1"], f_nominal_hz)))
        floor = np.maximum(floor, [sig[_MEASURED_AS[k]] if k in _MEASURED_AS else 0.0 for k in kinds])
    return floor


def recovery(X, X_hat, clear_frame, dt, *, band=0.2, floor=None) -> dict:
    """Lost track and time to recover, per scenario, over the post-clearing frames (docs/metrics.md).

    X, X_hat: (n, T, n_vars) truth and estimate (X_hat may hold NaN); clear_frame: (n,) int, the first
    frame after the fault is cleared (frames t >= clear_frame are post-clearing); dt: frame period [s];
    band: the recovery band on the median normalised error; floor: (n_vars,) the noise floor of each
    variable in its unit (:func:`noise_floor`; default 0): a variable whose post-clearing disturbance
    (RMS of x - x_pre) is within it is not disturbed, and it is added in quadrature to every
    disturbance the errors are measured against, so that errors within the noise never flag.

    Returns the summaries ``lost_track`` (count), ``lost_track_share`` (over all n),
    ``recovered_share`` (finite time to recover, over the scored scenarios), ``recover_median_s``
    and ``recover_p90_s`` (over the scored scenarios, inf counted as inf; nan if none), ``n_scored``,
    and ``per_scenario``: a dict of (n,) arrays ``lost_track`` (bool), ``diverged`` (bool),
    ``time_to_recover_s`` (float; inf never recovers, nan diverged/unscored) and ``ratio`` (median r).
    Scored scenarios: the ones that did not diverge. One without a disturbed variable (its disturbance
    within the noise floor) is scored as tracking: not lost, recovered at once.
    """
    X = np.asarray(X, dtype=np.float64)
    X_hat = np.asarray(X_hat, dtype=np.float64)
    if X.ndim != 3 or X.shape != X_hat.shape:
        raise ValueError(f"truth {X.shape} and estimate {X_hat.shape} must be the same (n, T, n_vars)")
    if not np.isfinite(X).all():
        raise ValueError("the truth X must be finite")
    n, T, _ = X.shape
    c = np.asarray(clear_frame)
    if c.shape != (n,) or not np.issubdtype(c.dtype, np.integer):
        raise ValueError(f"clear_frame must be an integer array of shape ({n},), got {c.dtype} {c.shape}")
    if (c < 0).any() or (c >= T).any():
        raise ValueError(f"clear_frame must lie in [0, {T - 1}] (at least one post-clearing frame)")
    if not dt > 0 or not band >= 0:
        raise ValueError("dt must be > 0 and band >= 0")

    frames = np.arange(T)
    post = frames[None, :] >= c[:, None]  # (n, T)
    n_post = (T - c).astype(np.float64)  # (n,)
    diverged = ~(np.isfinite(X_hat) | ~post[..., None]).all(axis=(1, 2))  # non-finite post-clearing

    x_pre = X[:, :1, :]  # (n, 1, V) each scenario's first sample
    dx = np.where(post[..., None], X - x_pre, 0.0)
    err = np.where(post[..., None] & np.isfinite(X_hat), X - X_hat, 0.0)
    D = np.sqrt(np.sum(dx**2, axis=1))  # (n, V) post-clearing disturbance
    E = np.sqrt(np.sum(err**2, axis=1))  # (n, V) post-clearing error (same arithmetic as D)
    sig = np.zeros(X.shape[2]) if floor is None else np.broadcast_to(np.asarray(floor, dtype=np.float64), X.shape[2:])
    root_n = np.sqrt(n_post)[:, None]
    # disturbed: above the noise floor (and above round-off where the floor is 0)
    disturbed = (D > root_n * sig[None, :]) & (D > 1e-9 * root_n * (1 + np.abs(x_pre[:, 0, :])))
    k = disturbed.sum(axis=1)  # (n,) disturbed variables per scenario
    scored = ~diverged
    quiet = scored & (k == 0)  # a disturbance within the noise: scored as tracking

    def masked_median(vals, mask, count):
        """Median over the last axis of vals where mask holds (count of them > 0); nan where count = 0."""
        srt = np.sort(np.where(mask, vals, np.inf), axis=-1)  # the unmasked values first, in order
        cnt = np.broadcast_to(count, srt.shape[:-1])
        lo = np.maximum(cnt - 1, 0) // 2
        hi = np.maximum(cnt, 1) // 2
        a = np.take_along_axis(srt, lo[..., None], axis=-1)[..., 0]
        b = np.take_along_axis(srt, hi[..., None], axis=-1)[..., 0]
        return np.where(cnt > 0, 0.5 * (a + b), np.nan)

    with np.errstate(divide="ignore", invalid="ignore"):
        r = E / np.sqrt(D**2 + n_post[:, None] * sig[None, :] ** 2)
        ratio = masked_median(r, disturbed, k)
        # RMS over the post-clearing frames of (x_j - x_pre,j), the noise floor added in quadrature
        s = np.sqrt(D**2 / n_post[:, None] + sig[None, :] ** 2)
        e = masked_median(np.abs(err) / s[:, None, :], disturbed[:, None, :], k[:, None])  # (n, T)
    ratio = np.where(scored & ~quiet, ratio, np.nan)
    lost = scored & ~quiet & (ratio >= LOST_RATIO)

    out_band = post & ~(e <= band)  # post-clearing frames outside the band
    any_out = out_band.any(axis=1)
    last_out = T - 1 - np.argmax(out_band[:, ::-1], axis=1)  # last out-of-band frame (if any)
    t_r = np.where(any_out, last_out + 1, c)  # first frame from which e stays in the band
    ttr = np.where(t_r < T, (t_r - c) * float(dt), np.inf)
    ttr = np.where(quiet, 0.0, ttr)
    ttr = np.where(scored, ttr, np.nan)

    times = ttr[scored]
    return {
        "lost_track": int(lost.sum()),
        "lost_track_share": float(lost.sum() / n) if n else float("nan"),
        "recovered_share": float(np.isfinite(times).mean()) if times.size else float("nan"),
        "recover_median_s": _quantile_inf(times, 0.5),
        "recover_p90_s": _quantile_inf(times, 0.9),
        "n_scored": int(scored.sum()),
        "per_scenario": {"lost_track": lost, "diverged": diverged, "time_to_recover_s": ttr, "ratio": ratio},
    }


# ---- per scenario and per phase ------------------------------------------------------------------
#: the phases of a fault scenario, from its own fault and clearing times (docs/metrics.md)
PHASES = ("pre_fault", "fault_on", "first_second", "settled")
#: "all" (every frame) and the phases: what a per-scenario score may be over
SPANS = ("all",) + PHASES


def check_phase(name: str) -> str:
    """``name`` if it is a span ("all" or a phase), else a ValueError naming the allowed ones."""
    if name not in SPANS:
        raise ValueError(f"unknown phase {name!r} (phases: {', '.join(SPANS)})")
    return name


def phase_frames(t_fault, t_clear, dt: float, T: int) -> np.ndarray:
    """(n, 3) frame bounds of each scenario's phases: the first frame after the fault's inception,
    the first after its clearing (as :func:`recovery`'s ``clear_frame``), and the first after the
    second that follows clearing; each clipped to [0, T]. Frame k is the sample at k dt. A scenario
    without a fault (``t_fault`` None or NaN) is pre-fault throughout; one never cleared stays fault-on."""
    def first_after(t):
        t = np.array([np.nan if v is None else v for v in np.atleast_1d(t)], dtype=float)
        return np.where(np.isnan(t), T, np.floor(np.nan_to_num(t) / dt + 1e-9) + 1)

    f = first_after(t_fault)
    c = np.where(np.isnan(np.array([np.nan if v is None else v for v in np.atleast_1d(t_clear)], float)), T,
                 first_after(t_clear))
    c = np.maximum(c, f)
    s = np.where(c < T, c + round(1.0 / dt), T)
    return np.clip(np.stack([f, c, s], axis=1), 0, T).astype(int)


def phase_masks(bounds: np.ndarray, T: int) -> dict:
    """{span: (n, T) bool} for "all" and every phase, from :func:`phase_frames`'s bounds."""
    k = np.arange(T)[None, :]
    f, c, s = (bounds[:, i:i + 1] for i in range(3))
    return {"all": np.ones((len(bounds), T), dtype=bool), "pre_fault": k < f, "fault_on": (k >= f) & (k < c),
            "first_second": (k >= c) & (k < s), "settled": k >= s}


def scenario_sums(X, X_hat, mask=None) -> dict:
    """Per scenario and variable, the sums the pooled metric is made of: ``e2`` = sum (x - x_hat)^2,
    ``x2`` = sum x^2, ``dx2`` = sum (x - x_pre)^2 over the usable samples (finite estimate, and in
    ``mask`` (n, T) if given), each (n, n_vars); ``n`` (n,) the usable samples. Summed over
    scenarios they give :func:`summary`'s numbers (:func:`pooled`)."""
    X = np.asarray(X, dtype=np.float64)
    X_hat = np.asarray(X_hat, dtype=np.float64)
    ok = np.isfinite(X_hat).all(axis=2)
    if mask is not None:
        ok = ok & mask
    err = np.where(ok[..., None], X - X_hat, 0.0)
    x = np.where(ok[..., None], X, 0.0)
    dx = np.where(ok[..., None], X - X[:, :1, :], 0.0)
    return {"e2": np.sum(err**2, axis=1), "x2": np.sum(x**2, axis=1), "dx2": np.sum(dx**2, axis=1),
            "n": ok.sum(axis=1)}


def _scores(e2, x2, dx2, kinds, prefix="", keep=None) -> dict:
    """Mean l2rel, l2rel of Delta-x and per class of per-variable sums (..., n_vars). ``keep`` (same
    shape, bool): the variables a phase's means are over (the others NaN); None: every variable,
    as the paper's pooled metric has it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        l2 = 100 * np.sqrt(e2) / np.sqrt(x2)
        l2dx = 100 * np.sqrt(e2) / np.sqrt(dx2)
    l2dx = np.where(np.isinf(l2dx), np.nan, l2dx)
    mean = np.mean
    if keep is not None:
        l2, l2dx, mean = np.where(keep, l2, np.nan), np.where(keep, l2dx, np.nan), np.nanmean
    kinds = np.asarray(kinds)
    with np.errstate(invalid="ignore"), _quiet_nanmean():
        out = {f"{prefix}l2rel": mean(l2, axis=-1), f"{prefix}l2rel_dx": np.nanmean(l2dx, axis=-1)}
        for k in CLASSES:
            sel = kinds == k
            if sel.any():
                out[f"{prefix}l2rel_{k}"] = mean(l2[..., sel], axis=-1)
                out[f"{prefix}l2rel_dx_{k}"] = np.nanmean(l2dx[..., sel], axis=-1)
    return out


def resolvable(sums: dict, kinds, axis=None) -> np.ndarray:
    """The variables a phase's scores are over: those whose RMS over the phase's samples exceeds their
    :data:`ACCURACY` floor. Before the fault the slack bus's angle is exactly 0, and its l2,rel there
    (an error over a norm of round-off) would swamp the mean over variables. ``axis``: sum the sums
    over it first (the pool of several scenarios)."""
    x2, n = np.asarray(sums["x2"]), np.asarray(sums["n"], dtype=float)
    if axis is not None:
        x2, n = x2.sum(axis=axis), n.sum(axis=axis)
    floor = np.array([ACCURACY.get(k, 0.0) for k in kinds])
    return x2 > n[..., None] * floor**2


class _quiet_nanmean:
    """nanmean of an all-NaN slice (the Delta-x of the pre-fault phase) is NaN, said once in docs, not warned."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def pooled(sums: dict, kinds, index=None, phase: bool = False) -> dict:
    """The pooled scores (as :func:`summary`: per variable over all samples of the scenarios, then
    the mean over variables and per class) of :func:`scenario_sums` of the scenarios ``index``
    (default all; an (m, n_sel) index array gives m resampled pools at once). ``phase``: the sums
    are a phase's, and its means are over the :func:`resolvable` variables only."""
    take = (lambda a: a) if index is None else (lambda a: a[np.asarray(index)])
    e2, x2, dx2 = (take(sums[k]).sum(axis=-2) for k in ("e2", "x2", "dx2"))
    keep = None
    if phase:
        keep = resolvable({"x2": x2, "n": take(np.asarray(sums["n"])).sum(axis=-1)}, kinds)
    return {k: (float(v) if np.ndim(v) == 0 else v) for k, v in _scores(e2, x2, dx2, kinds, keep=keep).items()}


def scenario_table(X, X_hat, kinds, bounds, scenario_ids) -> pd.DataFrame:
    """The long per-scenario table: one row per (scenario, span), its ``l2rel``, ``l2rel_dx`` and
    their per-class values over that span's frames (NaN where a span has no frame or, for Delta-x,
    no disturbance: the pre-fault phase). A phase's means are over its :func:`resolvable` variables;
    "all" is over every variable, as the cell's pooled metric."""
    masks = phase_masks(bounds, np.asarray(X).shape[1])
    parts = []
    for span, mask in masks.items():
        s = scenario_sums(X, X_hat, mask)
        sc = _scores(s["e2"], s["x2"], s["dx2"], kinds, keep=None if span == "all" else resolvable(s, kinds))
        if span == "pre_fault":  # no disturbance yet: Delta-x is undefined there
            sc = {k: (np.full(len(v), np.nan) if k.startswith("l2rel_dx") else v) for k, v in sc.items()}
        empty = s["n"] == 0
        parts.append(pd.DataFrame({"scenario": np.asarray(scenario_ids, dtype=int), "phase": span, "frames": s["n"],
                                   **{k: np.where(empty, np.nan, v) for k, v in sc.items()}}))
    return pd.concat(parts, ignore_index=True)
