"""Observability of the filter state from a PMU layout, at the pre-fault operating point.

The linearised observability matrix over a horizon of N frames,

    O = [H; H F; H F^2; ...; H F^(N-1)],

with F the frame-to-frame transition Jacobian and H the measurement Jacobian of the filter
(see :mod:`dsebench.estimators.kalman`), both made dimensionless: states divided by their typical
excursion (``P0_BASE``, the filter's initial uncertainty) and measurements by their noise
standard deviation. The horizon is 1 s (N = 50 frames at 50 frames/s): long enough for the
electromechanical dynamics to show, short enough that decaying modes do not swamp the
condition number. From the singular value decomposition O = U S V':

- rank: the number of singular values above 1e-10 * s_max; the unobservable directions are the
  n - rank right singular vectors below it;
- *dead* states: states whose column of O is zero (below 1e-7 of s_max: round-off), which enter no measurement over the
  horizon and, through no output equation, no reported variable either (npcc's 29 TGOV1 reheater
  states x2: their T2 = T3 = 6 s makes the reheater's lead-lag 1, so x2 has weight 1 - T2/T3 = 0 in
  Pm). The filter cannot estimate them, and need not: no estimate depends on them;
- *twins*: identical parallel units at one bus (npcc's G54_1 and G54_2: the same machine,
  exciter and governor data), whose difference no network measurement sees, only their sum; the
  filter, started from the equilibrium, keeps them equal, as a fault on the network does too;
- the unobservable directions that touch the reported variables, once the dead states and the
  twins' differences are taken out: the rank of the rest of the unobservable subspace restricted
  to the machine states (delta, omega, the fluxes: what the bus voltages and
  the reported machine states are made of; singular values above 0.1, a tenth of a direction's
  norm), and per state class the number of states that are mostly unobservable (over half of the
  state's unit vector in the unobservable subspace);
- condition number: s_max over the smallest singular value above the rank threshold (the
  observable part's conditioning; the unobservable directions are counted, not folded into it);
- verdict: ``unobservable`` if some unobservable direction (other than the dead states and the
  twins' differences) touches the machine states;
  ``weakly observable`` if the condition number exceeds 1e8 (some direction of the state moves the
  measurements 10^8 times less than another, i.e. below the noise for any practical signal);
  otherwise ``observable``, with the number of internal (exciter, governor, lag) states that are
  not, where there are any.
"""

from __future__ import annotations

import numpy as np

from dsebench.grid_models.dynamics import GEN_STATES, GridModel
from dsebench.grid_models.perturb import misspecified_case

from .grid_process import P0_BASE, R_FLOOR, GridProcess

RANK_TOL = 1e-10
WEAK_COND = 1e8
#: an unobservable direction touches the machine states where at least this share of it (in norm) lies in them:
#: the unobservable subspace restricted to the machine states has singular values above it
OUTPUT_TOL = 0.1
#: a state is dead where its whole column of O is below this share of s_max (the finite-difference
#: round-off of a state with no effect reaches 1e-10 of it)
DEAD_TOL = 1e-7


def misspecified_model(model: GridModel, error: float, seed: int) -> GridModel:
    """The filter's own, wrong copy of the grid model."""
    return GridModel(misspecified_case(model.case, error, seed), load_model=model.zip if model.zip != (1.0, 0.0, 0.0)
                     else "impedance")


def analyse(model: GridModel, layout, *, dt: float = 0.02, substeps: int = 2, pmu_tf: float = 0.05,
            r_std=None, horizon_s: float = 1.0, currents=()) -> dict:
    """Rank, condition number and verdict of the layout's observability; see the module docstring.
    ``currents``: the PMUs' current channels' ``(bus, branch, end)``, as :class:`GridProcess` takes them."""

    proc = GridProcess(model, layout, dt, substeps, pmu_tf, currents=currents)
    y = proc.y0()
    n = proc.n
    m = proc.n_meas
    F = proc.transition(y, 0.0, dt)
    H = proc.jacobian_measure(y, 0.0)
    scale = np.array([P0_BASE[k] for k in proc.kinds()])
    if r_std is None:
        r_std = np.array([R_FLOOR[("V", "theta", "f")[j % 3] if j < proc.m3 else "Ire"] for j in range(m)])
    Fs = F * scale[None, :] / scale[:, None]  # D^-1 F D
    Hs = H * scale[None, :] / np.asarray(r_std)[:, None]
    N = max(1, int(round(horizon_s / dt)))
    blocks, M = [], Hs
    for _ in range(N):
        blocks.append(M)
        M = M @ Fs
    O = np.vstack(blocks)
    _, s, vt = np.linalg.svd(O, full_matrices=False)
    rank = int(np.sum(s > RANK_TOL * s[0]))
    cond = float(s[0] / s[rank - 1]) if rank else float("inf")
    kinds = proc.kinds()
    machine = np.array([k in GEN_STATES for k in kinds])
    # dead: a column of O below the rank threshold (zero but for the round-off of the finite-difference
    # Jacobians: x + (T2/T3)(p - x) with T2 = T3 moves by an ulp when x does)
    dead = np.flatnonzero(np.linalg.norm(O, axis=0) <= DEAD_TOL * s[0])
    null = vt[rank:]  # (n - rank, n): an orthonormal basis of the unobservable directions
    twins = twin_machines(model)
    known = _explained(proc, dead, twins)  # dead states and the twins' differences: unobservable, and harmless
    rest = null - (null @ known) @ known.T if known.size else null
    if len(rest) and machine.any():
        sv = np.linalg.svd(rest[:, machine], compute_uv=False)
        touching = int(np.sum(sv > OUTPUT_TOL))
    else:
        touching = 0
    # each state's share in the unobservable subspace, |P_null e_j|^2 in [0, 1]: per class, the states
    # that are mostly unobservable (share above one half)
    share = np.sum(null**2, axis=0) if len(null) else np.zeros(n)
    classes: dict = {}
    for j in np.flatnonzero(share > 0.5):
        classes[kinds[j]] = classes.get(kinds[j], 0) + 1
    if touching:
        verdict = "unobservable"
    elif cond > WEAK_COND:
        verdict = "weakly observable"
    else:
        verdict = "observable"
    return {"layout": [int(b) for b in layout], "n": n, "m": m, "horizon_frames": N, "rank": rank,
            "condition_number": cond, "verdict": verdict, "n_unobservable": n - rank,
            "n_unobservable_outputs": touching, "unobservable_classes": dict(sorted(classes.items())),
            "dead_states": sorted({kinds[j] for j in dead}), "n_dead": int(len(dead)),
            "twins": [list(t) for t in twins],
            "thresholds": {"rank_tol": RANK_TOL, "weak_cond": WEAK_COND, "output_tol": OUTPUT_TOL,
                           "dead_tol": DEAD_TOL}}


def twin_machines(model: GridModel) -> list[tuple[str, ...]]:
    """Groups of machines at one bus with the same machine, exciter and governor records (their
    parameters): identical parallel units, whose difference no measurement at the network sees."""
    groups: dict = {}
    for g in model.gens:
        recs = tuple((r.model, tuple(sorted(r.params.items()))) if r is not None else None
                     for r in (model.case.dynamic(g, grp) for grp in ("machine", "exciter", "governor")))
        groups.setdefault((g.bus, g.mbase_mva, recs), []).append(g.name)
    return [tuple(v) for v in groups.values() if len(v) > 1]


def _explained(proc, dead, twins) -> np.ndarray:
    """An orthonormal basis (n, k) of the directions known to be unobservable and harmless: each dead
    state, and the difference of each twin's states from its group's first (same kind)."""
    m = proc.m
    cols = []
    for j in dead:
        e = np.zeros(proc.n)
        e[j] = 1.0
        cols.append(e)
    index = {(k, o): j for j, (k, o) in enumerate(zip(m.state_kinds, m.state_owners))}
    for group in twins:
        for other in group[1:]:
            for (kind, owner), j in index.items():
                if owner == group[0] and (kind, other) in index:
                    e = np.zeros(proc.n)
                    e[j], e[index[(kind, other)]] = 1.0, -1.0
                    cols.append(e)
    if not cols:
        return np.zeros((proc.n, 0))
    q, r = np.linalg.qr(np.array(cols).T)
    return q[:, np.abs(np.diag(r)) > 1e-12]


def describe(result: dict) -> str:
    """The analysis in a few words: the verdict, and what is unobservable and why."""
    text = result["verdict"]
    n_un, n_out, n_dead = result["n_unobservable"], result["n_unobservable_outputs"], result.get("n_dead", 0)
    if n_un:
        cls = ", ".join(f"{k} {v}" for k, v in result["unobservable_classes"].items())
        text += (f": {n_un} unobservable direction(s), {n_out} touching the machine states"
                 + (f"; mostly unobservable states: {cls}" if cls else ""))
        if n_dead:
            text += f"; {n_dead} dead state(s) ({', '.join(result['dead_states'])}: enter no measurement nor output)"
        if result.get("twins"):
            text += ("; identical parallel units " + ", ".join("/".join(t) for t in result["twins"])
                     + ": only their sum reaches the network")
    return text
