"""Would branch currents at the PMU buses make the filters' state observable?

The observability analysis of ``dsebench.estimators.observability`` (the linearised O = [H; H F; ...]
over 1 s at the pre-fault operating point, states scaled by P0_BASE, rows by their noise), run twice
per layout: with today's PMU channels (V, theta, f per PMU), and with H augmented by the magnitude
and angle of the current of every in-service branch at each PMU bus, I = Yff V_from + Yft V_to
(``grid_models/currents.py``: the case's pi-model branches, taps included), differenced in every
state as H is, with the IEEE C37.118.1 errors of ``currents.c37_118_current_sigma`` (1 % TVE at 3
sigma, a current below 0.1 p.u. measured as well as one of 0.1 p.u.).
The dead states and identical twins are taken out as ``observability.analyse`` takes them out.

This answers the DAE issue's condition ("if it needs branch currents at the PMU buses to be
observable"); the PMU channel that feeds them to the estimators came after it
(``channels = "vtfi"``, rectangular channels; ``observability.analyse(..., currents=...)`` gives
the same analysis for them: docs/kalman.md, "Observability and failures").

    python bench/analysis/currents_observability.py [--case ieee39] [--layouts A1,A4,A5,A6,A7,A8]
"""

from __future__ import annotations

import argparse

import numpy as np

from dsebench.estimators import observability as ob
from dsebench.estimators.grid_process import P0_BASE, R_FLOOR, GridProcess
from dsebench.grid_models.dynamics import GEN_STATES, GridModel
from dsebench.grid_models.io import load_case
from dsebench.grid_models.layouts import named_layouts
from dsebench.grid_models import currents

HORIZON_FRAMES = 50  # 1 s at 50 frames/s, as observability.analyse


def analyse(model: GridModel, layout, with_currents: bool) -> dict:
    proc = GridProcess(model, layout, 0.02, 2, 0.05)
    y, n = proc.y0(), proc.n
    F = proc.transition(y, 0.0, 0.02)
    H = proc.jacobian_measure(y, 0.0)
    r = np.array([R_FLOOR[("V", "theta", "f")[j % 3]] for j in range(H.shape[0])])
    if with_currents:
        eps = 1e-6 * (1.0 + np.abs(y))
        pert = np.repeat(y[None], n + 1, axis=0)
        pert[np.arange(n), np.arange(n)] += eps
        v = proc.m.network(pert[:, : proc.nx], proc.ctx_before(0.0))
        i_all = currents.pi_currents(model, currents.branches_at(model, layout), v)
        i0 = i_all[-1]
        d_mag = (np.abs(i_all[:-1]) - np.abs(i0)) / eps[:, None]
        d_ang = np.angle(i_all[:-1] / i0) / eps[:, None]  # rad
        H = np.vstack([H, d_mag.T, d_ang.T])
        s_mag, s_ang = currents.c37_118_current_sigma(i0)
        r = np.concatenate([r, s_mag, np.deg2rad(s_ang)])
    scale = np.array([P0_BASE[k] for k in proc.kinds()])
    Fs, M = F * scale[None, :] / scale[:, None], H * scale[None, :] / r[:, None]
    blocks = []
    for _ in range(HORIZON_FRAMES):
        blocks.append(M)
        M = M @ Fs
    O = np.vstack(blocks)
    _, s, vt = np.linalg.svd(O, full_matrices=False)
    rank = int(np.sum(s > ob.RANK_TOL * s[0]))
    kinds = proc.kinds()
    machine = np.array([k in GEN_STATES for k in kinds])
    dead = np.flatnonzero(np.linalg.norm(O, axis=0) <= ob.DEAD_TOL * s[0])
    known = ob._explained(proc, dead, ob.twin_machines(model))
    null = vt[rank:]
    rest = null - (null @ known) @ known.T if known.size else null
    touching = int(np.sum(np.linalg.svd(rest[:, machine], compute_uv=False) > ob.OUTPUT_TOL)) if len(rest) else 0
    share = np.sum(null**2, axis=0) if len(null) else np.zeros(n)
    classes: dict = {}
    for j in np.flatnonzero(share > 0.5):
        classes[kinds[j]] = classes.get(kinds[j], 0) + 1
    return {"channels": H.shape[0], "n": n, "rank": rank, "touching": touching,
            "cond": float(s[0] / s[rank - 1]), "classes": classes}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", default="ieee39")
    p.add_argument("--layouts", default="A1,A4,A5,A6,A7,A8")
    args = p.parse_args(argv)
    model = GridModel(load_case(args.case))
    layouts = named_layouts(model.case)
    print(f"{args.case}: rank of O over 1 s at the pre-fault point; 'touching': unobservable directions in "
          "the machine states (dead states and twins taken out); mostly unobservable states by class\n")
    print("| layout | PMUs | channels | measurements | rank / n | touching | condition | mostly unobservable |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.layouts.split(","):
        lay = layouts[name]
        for with_i in (False, True):
            res = analyse(model, lay, with_i)
            cls = ", ".join(f"{k} {v}" for k, v in res["classes"].items()) or "none"
            print(f"| {name} | {len(lay)} | {'V, θ, f + branch I' if with_i else 'V, θ, f'} | {res['channels']} | "
                  f"{res['rank']} / {res['n']} | {res['touching']} | {res['cond']:.2g} | {cls} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
