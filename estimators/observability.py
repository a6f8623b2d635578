"""Observability of the filter state from a PMU layout, at the pre-fault operating point.

The linearised observability matrix over a horizon of N frames,

    O = [H; H F; H F^2; ...; H F^(N-1)],

with F the frame-to-frame transition Jacobian and H the measurement Jacobian of the filter
(see :mod:`dsebench.estimators.kalman`), both made dimensionless: states divided by their typical
excursion (``P0_BASE``, the filter's initial uncertainty) and measurements by their noise
standard deviation. The horizon is 1 s (N = 50 frames at 50 frames/s): long enough for the
electromechanical dynamics to show, short enough that decaying modes do not swamp the
condition number. From the singular values s of O:

- rank: the number of s above 1e-10 * s_max;
- condition number s_max / s_min;
- verdict: ``unobservable`` if rank < n; ``weakly observable`` if the condition number exceeds
  1e8 (some direction of the state moves the measurements 10^8 times less than another, i.e.
  below the noise for any practical signal); otherwise ``observable``.
"""

from __future__ import annotations

import numpy as np

from dsebench.grid_models.dynamics import GridModel
from dsebench.grid_models.perturb import misspecified_case

from .grid_process import P0_BASE, R_FLOOR, GridProcess

RANK_TOL = 1e-10
WEAK_COND = 1e8


def misspecified_model(model: GridModel, error: float, seed: int) -> GridModel:
    """The filter's own, wrong copy of the grid model."""
    return GridModel(misspecified_case(model.case, error, seed), load_model=model.zip if model.zip != (1.0, 0.0, 0.0)
                     else "impedance")


def analyse(model: GridModel, layout, *, dt: float = 0.02, substeps: int = 2, pmu_tf: float = 0.05,
            r_std=None, horizon_s: float = 1.0) -> dict:
    """Rank, condition number and verdict of the layout's observability; see the module docstring."""

    proc = GridProcess(model, layout, dt, substeps, pmu_tf)
    y = proc.y0()
    n = proc.n
    m = 3 * len(proc.cols)
    F = proc.transition(y, 0.0, dt)
    H = proc.jacobian_measure(y, 0.0)
    scale = np.array([P0_BASE[k] for k in proc.kinds()])
    if r_std is None:
        r_std = np.array([R_FLOOR[("V", "theta", "f")[j % 3]] for j in range(m)])
    Fs = F * scale[None, :] / scale[:, None]  # D^-1 F D
    Hs = H * scale[None, :] / np.asarray(r_std)[:, None]
    N = max(1, int(round(horizon_s / dt)))
    blocks, M = [], Hs
    for _ in range(N):
        blocks.append(M)
        M = M @ Fs
    s = np.linalg.svd(np.vstack(blocks), compute_uv=False)
    rank = int(np.sum(s > RANK_TOL * s[0]))
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    if rank < n:
        verdict = "unobservable"
    elif cond > WEAK_COND:
        verdict = "weakly observable"
    else:
        verdict = "observable"
    return {"layout": [int(b) for b in layout], "n": n, "m": m, "horizon_frames": N, "rank": rank,
            "condition_number": cond, "verdict": verdict, "thresholds": {"rank_tol": RANK_TOL, "weak_cond": WEAK_COND}}
