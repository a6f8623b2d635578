"""The compiled model kernel against the numpy model, on every model (the known-good cases: ieee39, IEEEX1,
the case with every other model, npcc) and with ZIP loads: the state derivative, the EMFs, the PMU
quantities and the PMU lags' rate to 1e-12 of their scale, at states near rest and far from it (controllers pushed through their
limits), in the pre-fault and the fault-on network, one row, a batch, and grouped contexts."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from dsebench.grid_models.dynamics import Fault, GridModel, Topology
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.io import load_case

_spec = importlib.util.spec_from_file_location("make_known_good", Path(__file__).parent / "data" / "make_known_good.py")
known = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(known)


def _states(model, op, n, spread, seed):
    """States about the equilibrium; ``spread`` of each state's scale, and rows with every controller
    state far off (through its non-windup limits, where the hold and clip branches act)."""
    rng = np.random.default_rng(seed)
    scale = np.abs(op.x0).clip(0.1)
    x = op.x0 + spread * scale * rng.standard_normal((n, model.n_states))
    far = np.array([k not in ("delta", "omega", "psifd", "psi1d", "psi1q", "psi2q") for k in model.state_kinds])
    x[: n // 2, far] = op.x0[far] * (1 + 3.0 * rng.standard_normal((n // 2, far.sum())))
    return x


def _close(a, b, what, scale=None):
    """b equals a to 1e-12 of each column's scale (by default a's largest magnitude): at rest a derivative
    is the cancellation of terms of order one, so its scale is taken from states away from rest."""
    scale = (np.abs(a).max(axis=0) if scale is None else scale) + 1e-3
    np.testing.assert_allclose(b / scale, a / scale, rtol=0, atol=1e-12, err_msg=what)


@pytest.mark.parametrize("name", ["ieee39", "ieee39_ieeex1", "every_model", "npcc", "ieee39_zip"])
def test_the_compiled_kernel_equals_the_numpy_model(name, request):
    if name == "npcc":
        request.getfixturevalue("andes_case")("npcc/npcc.raw")  # skips where npcc's files are not installed
    loads = "impedance"
    if name == "ieee39_zip":
        name, loads = "ieee39", (0.4, 0.3, 0.3)
    case, line = known.cases()[name]
    ref, kern = GridModel(case, load_model=loads, kernel="numpy"), GridModel(case, load_model=loads, kernel="numba")
    op = ref.operating_point()
    line = line or ref.branch_names[0]
    topos = [Topology(), Topology(fault=Fault(branch=line, location=0.3))]
    buses = [b.number for b in case.buses][::3]
    for topo in topos:
        ctx = ref.context([(op, topo)])
        scale = np.abs(ref.derivative(_states(ref, op, 40, 1e-2, seed=0), ctx)).max(axis=0)
        for n, spread in ((1, 0.0), (40, 1e-2)):
            x = _states(ref, op, n, spread, seed=n)
            what = f"{name}, {'fault' if topo.fault else 'pre-fault'}, {n} rows"
            _close(ref.derivative(x, ctx), kern.derivative(x, ctx), f"derivative, {what}", scale)
            for a, b in zip(ref.emf(x, ctx)[:3], kern.emf(x, ctx)[:3]):
                _close(a, b, f"emf, {what}")
            _close(ref.pmu(x, ctx, buses), kern.pmu(x, ctx, buses), f"pmu, {what}")
            v, z = ref.network(x, ctx), np.tile(np.linspace(-7.0, 7.0, len(buses) * 3)[:ref.n_bus], (n, 1))
            _close(ref.lag_rate(v, z, 0.05), kern.lag_rate(v, z, 0.05), f"PMU lag rate, {what}")
    # one context per row (the simulator's batch) and grouped rows (the filters' lockstep)
    per_row = ref.context([(op, topos[k % 2]) for k in range(6)])
    grouped = ref.grouped_context([ref.context([(op, t)]) for t in topos], 3)
    x = _states(ref, op, 6, 1e-2, seed=7)
    for ctx, what in ((per_row, "a context per row"), (grouped, "grouped contexts")):
        _close(ref.derivative(x, ctx), kern.derivative(x, ctx), f"derivative, {name}, {what}")


def test_the_kernel_is_chosen_by_argument_or_environment(monkeypatch):
    case = load_case("ieee39")
    monkeypatch.delenv("DSEBENCH_KERNEL", raising=False)
    assert GridModel(case).kernel == "numba"
    monkeypatch.setenv("DSEBENCH_KERNEL", "numpy")
    assert GridModel(case).kernel == "numpy" and GridModel(case, kernel="numba").kernel == "numba"
    monkeypatch.setenv("DSEBENCH_KERNEL", "fortran")
    with pytest.raises(DsebenchError, match="DSEBENCH_KERNEL = 'fortran'"):
        GridModel(case)
    with pytest.raises(DsebenchError, match="kernel = 'c'"):
        GridModel(case, kernel="c")


def test_results_name_the_kernel_and_keep_the_numpy_forms_cells_apart(monkeypatch):
    from dsebench.bench import environment

    from dsebench.bench import runner

    def fresh():  # the kernel is fixed per process: its caches are cleared to play another process
        environment.code_version.cache_clear()
        environment.environment.cache_clear()
        runner._CELL_CODE.clear()
        return environment.environment()["model_kernel"], environment.code_version()

    monkeypatch.delenv("DSEBENCH_KERNEL", raising=False)
    try:
        kernel, version = fresh()
        assert kernel == "numba" and not version.endswith("-model")
        from dsebench.bench.suite import load_suite

        cell = next(c for c in load_suite("smoke").cells() if c.estimator.name == "ekf")
        case = load_case("ieee39")
        cell_version = runner.cell_code_version(cell, case)
        monkeypatch.setenv("DSEBENCH_KERNEL", "numpy")
        kernel, other = fresh()
        assert kernel == "numpy" and other == version + ".numpy-model"
        # a finished cell's key names the kernel too
        assert runner.cell_code_version(cell, case) == cell_version + ".numpy-model"
    finally:
        monkeypatch.delenv("DSEBENCH_KERNEL", raising=False)
        fresh()
