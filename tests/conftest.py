import os

# The models are small: BLAS threads only add overhead (and thrash on 2 cores). Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from dsebench.grid_models.io import load_case


@pytest.fixture
def no_native_bf16(monkeypatch):
    """Play a CPU without native bfloat16 (no AVX512-BF16, no AMX: an AVX2 EPYC), whatever the host:
    SHRED's one capability check answers False, so "auto" trains in float32 and an explicit "bf16"
    is refused. A host with AMX would otherwise hide that path (issue 22)."""
    import dsebench.estimators.shred

    monkeypatch.setattr(dsebench.estimators.shred, "_native_bf16", lambda device: False)


@pytest.fixture(scope="session")
def ieee39():
    return load_case("ieee39")


@pytest.fixture(scope="session")
def andes_cases():
    """The directory of the case files the ANDES package ships (``.../andes/cases``), located with
    ``importlib.util.find_spec``, which imports nothing; the test is skipped where ANDES is missing."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("andes")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("ANDES's case files are not installed (pip install 'dsebench[andes]')")
    return Path(list(spec.submodule_search_locations)[0]) / "cases"


@pytest.fixture
def andes_case(andes_cases):
    """``andes_case("npcc/npcc.raw")``: that file of ANDES's cases (skips where it is missing)."""

    def get(name):
        path = andes_cases / name
        if not path.exists():
            pytest.skip(f"{path} not found")
        return path

    return get


@pytest.fixture
def swings_as_andes(tmp_path):
    """``check(case, gens, duration)``: a line fault on 16-17 (at 0.5 s, cleared at 0.6 s) simulated by
    ANDES on dsebench's export of ``case`` and by dsebench: the same equilibrium (the first 25 frames to
    1e-4 rad) and, for each of ``gens``, speed deviations within 15 % (l2,rel). Returns ANDES's case."""
    import numpy as np

    import dsebench.grid_models.andes_world as aw
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    def check(case, gens, duration):
        base = aw.convert_case(case, tmp_path / "case")
        lines = aw.line_index(case, base)
        sim = {"duration": duration, "rate": 50.0, "dt": 0.005, "pmu_tf": 0.05}
        sc = Scenario(fault=Fault(branch="16-17", location=0.5, z_pu=1e-5), t_fault=0.5, t_clear=0.6, trip=False)
        res = aw.run_scenario(case, base, lines, sc, sim, n_frames=int(round(duration * 50)) + 1)
        assert res["status"] == "ok", res["reason"]
        X = res["X"].astype(float)
        model = GridModel(case)
        own = simulate(model, [sc], duration=duration).full_state()[0]
        names = [r["name"] for r in variable_table(model)]
        np.testing.assert_allclose(X[:25], own[:25], atol=1e-4 * 180 / np.pi)  # the same equilibrium
        for g in gens:  # and the same swing, within the two simulators' gap
            j = names.index(f"omega_{g}")
            dw_a, dw_d = X[:, j] - 1, own[:, j] - 1
            assert np.linalg.norm(dw_a - dw_d) / np.linalg.norm(dw_d) < 0.15
        return base

    return check


@pytest.fixture
def dae_residual_differences():
    """``fd(est, state, proc, s, z, keep, t)``: -d r / d s of the DAE estimator's stacked residuals
    (``est.residuals``) by central differences, the reference its analytic Jacobian is held to."""
    import numpy as np

    def fd(est, state, proc, s, z, keep, t):
        eps = 1e-6 * (1 + np.abs(s))
        cols = []
        for j in range(len(s)):
            sp, sm = s.copy(), s.copy()
            sp[j] += eps[j]
            sm[j] -= eps[j]
            cols.append(-(est.residuals(state, proc, sp, z, keep, t)[0]
                          - est.residuals(state, proc, sm, z, keep, t)[0]) / (2 * eps[j]))
        return np.stack(cols, axis=1)

    return fd
