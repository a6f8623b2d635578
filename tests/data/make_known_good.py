"""Write tests/data/known_good.npz: trajectories of the simulator that tests/test_known_good.py
holds every later version to (ANDES's known-good trajectory tests, for dsebench's own simulator).

Run it only when a change of the simulation's numbers is intended, and say so in the commit:

    python tests/data/make_known_good.py

Cases: ieee39 as shipped; ieee39 with every IEEET1 an IEEEX1 with a lead-lag (TB 2 s, TC 0.5 s);
the case with every other model of tests/test_dyr_models.py (GENSAL, saturated GENROU, GENCLS, SEXS,
EXST1, ESST3A, IEEEG1); npcc (48 machines: GENROU, GENCLS, IEEEX1, TGOV1), where ANDES's files
are installed. Each: a line fault cleared by opening the line, 1.5 s, every model state and the
bus voltages at every 5th frame, and the derivative at a state off equilibrium.
"""

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # tests/: the cases of test_dyr_models and test_gencls


def cases():
    from test_dyr_models import _every_model_case
    from test_gencls import _with_ieeex1

    from dsebench.grid_models.io import load_case

    out = {"ieee39": (load_case("ieee39"), "16-17"), "ieee39_ieeex1": (_with_ieeex1(2.0, 0.5), "16-17"),
           "every_model": (_every_model_case(), "16-17")}
    try:
        out["npcc"] = (load_case("npcc"), None)
    except Exception as exc:  # ANDES's files are not installed: npcc is skipped
        print(f"npcc skipped: {exc}")
    return out


def trajectory(case, line):
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.simulate import Scenario, simulate

    model = GridModel(case)
    line = line or next(n for n, b in zip(model.branch_names, case.branches) if b.in_service and not b.transformer)
    sc = Scenario(fault=Fault(branch=line, location=0.3, z_pu=1e-4), t_fault=0.2, t_clear=0.3, trip=True)
    res = simulate(model, [sc], duration=1.5)
    op = model.operating_point()
    ctx = model.context([(op, sc.segments()[0][1])])
    x = op.x0[None] * (1.0 + 0.01 * np.sin(np.arange(model.n_states)))[None]
    return {"states": res.states[0, ::5], "v": res.v[0, ::5], "theta": res.theta_deg[0, ::5], "f": res.f[0, ::5],
            "dx": model.derivative(x, ctx)[0], "x0": op.x0}


def main(path=HERE / "known_good.npz"):
    arrays = {}
    for name, (case, line) in cases().items():
        for k, v in trajectory(case, line).items():
            arrays[f"{name}.{k}"] = v
    np.savez_compressed(path, **arrays)
    print(f"wrote {path}: {sorted({k.split('.')[0] for k in arrays})}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "known_good.npz")
