"""Lag windows of PMU frames, shared by SHRED, SDN and the linear baseline.

- Inputs are standardised per channel with training statistics (NaN ignored).
- A missing measurement (NaN, a PMU dropout) is replaced by the channel's last valid value in
  that stream (zero-order hold; the training mean before any valid value), in training and in
  streaming.
- A lag window never spans two scenarios: each scenario is padded in front with ``L - 1`` copies
  of its first frame (the pre-fault steady state), which is causal.
- ``mean_l2rel`` is the benchmark's score, for model selection on the validation split.
"""

from __future__ import annotations

import numpy as np


def mean_l2rel(X: np.ndarray, X_hat: np.ndarray) -> float:
    """The benchmark's score, 100 * ||x_j - x_hat_j|| / ||x_j|| averaged over the variables j
    (X, X_hat: (samples, n_vars) in physical units), as ``dsebench.bench.metrics`` computes it (a test keeps
    the two equal); for model selection on the validation split. Variables that are 0 throughout
    (no relative error exists) are left out."""
    norm = np.sqrt(np.sum(X**2, axis=0))
    err = np.sqrt(np.sum((X - X_hat) ** 2, axis=0))
    keep = norm > 0
    return float(100 * np.mean(err[keep] / norm[keep]))


def hold_fill(Z: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Replace NaN by the last valid value along time (axis -2), else by ``fallback`` (per channel)."""
    Z = np.array(Z, dtype=np.float64, copy=True)
    bad = np.isnan(Z)
    if not bad.any():
        return Z
    T = Z.shape[-2]
    idx = np.where(~bad, np.arange(T)[:, None], -1)
    np.maximum.accumulate(idx, axis=-2, out=idx)
    filled = np.take_along_axis(Z, np.maximum(idx, 0), axis=-2)
    return np.where(idx < 0, np.broadcast_to(fallback, Z.shape), filled)


def input_scaler(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std of training measurements ``Z`` (n, T, C), NaN ignored; a
    constant (or never measured) channel gets std 1."""
    C = Z.shape[-1]
    mean = np.nan_to_num(np.nanmean(Z.reshape(-1, C), axis=0))
    std = np.nan_to_num(np.nanstd(Z.reshape(-1, C), axis=0))
    return mean, np.where(std > 1e-12, std, 1.0)


def pad_with_first(Zs: np.ndarray, lags: int) -> np.ndarray:
    """(n, T, C) -> (n, T + lags - 1, C): each scenario preceded by lags - 1 copies of its first frame."""
    if lags <= 1:
        return Zs
    return np.concatenate([np.repeat(Zs[:, :1], lags - 1, axis=1), Zs], axis=1)


def advance_window(window, last, z_t, mean, std, lags, dtype=np.float64):
    """One streaming step of a lag window, as in training: hold NaN channels at their ``last``
    valid value, standardise, and shift the frame in (the first frame fills the whole window).
    Returns (window (lags, C) of ``dtype``, the held frame: the next step's ``last``)."""
    z = np.asarray(z_t, dtype=np.float64)
    bad = np.isnan(z)
    if bad.any():
        z = np.where(bad, last, z)
    zs = ((z - mean) / std).astype(dtype)
    if window is None:
        return np.repeat(zs[None], lags, axis=0), z
    win = np.empty_like(window)
    win[:-1] = window[1:]
    win[-1] = zs
    return win, z
