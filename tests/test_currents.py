"""Branch currents at PMU buses (grid_models/currents.py): they balance at every bus, the faulted
line's sections included, an opened line carries none, and their C37.118 errors are as stated."""

import numpy as np
import pytest

from dsebench.grid_models import currents
from dsebench.grid_models.dynamics import Fault, GridModel
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.io import load_case
from dsebench.grid_models.pmu import C37_EPS, C37_TVE_LIMIT
from dsebench.grid_models.simulate import Scenario, simulate


@pytest.fixture(scope="module")
def run():
    model = GridModel(load_case("ieee39"))
    # a fault 30 % along 16-17 (bus 17: neither load nor machine), cleared by opening the line
    sc = Scenario(fault=Fault(branch="16-17", location=0.3), t_fault=0.2, t_clear=0.3, trip=True)
    res = simulate(model, [sc], duration=0.8)
    v = res.v[0] * np.exp(1j * np.deg2rad(res.theta_deg[0]))
    return model, sc, res.t, v


def _balance(model, sc, t, v, bus):
    """sum over the bus's branches of the current leaving it + its load's: what its machines inject."""
    i, rows = currents.branch_currents(model, sc, t, v, [bus])
    op = model.operating_point(sc.outages)
    k = model.bus_pos[bus]
    return i.sum(axis=1) + op.y_load[k] * v[:, k], rows, i


def test_currents_balance_at_a_bus_without_machines_before_during_and_after_the_fault(run):
    model, sc, t, v = run
    for bus in (17, 16, 4):  # 17: the faulted line's end, no load; 16 the other end, with load; 4 a load bus
        assert not any(model.gen_bus == model.bus_pos[bus])
        mismatch, rows, i = _balance(model, sc, t, v, bus)
        scale = np.abs(i).max()
        assert scale > 1.0 and np.abs(mismatch).max() < 1e-8 * scale, bus
    # during the fault the faulted line's current at bus 17 is its section's, not the pi model's
    on = (t > sc.t_fault) & (t <= sc.t_clear)
    i, rows = currents.branch_currents(model, sc, t, v, [17])
    j = [r[1] for r in rows].index("16-17")
    pi_model = currents.pi_currents(model, [rows[j]], v)[:, 0]
    assert np.abs(i[on, j] - pi_model[on]).min() > 0.1 * np.abs(i[on, j]).max()
    assert np.allclose(i[t <= sc.t_fault, j], pi_model[t <= sc.t_fault])


def test_an_opened_line_carries_nothing_and_is_measured_as_nan(run):
    model, sc, t, v = run
    i, rows = currents.branch_currents(model, sc, t, v, [16, 17])
    names = currents.channel_names(rows)
    assert names[:2] == [f"I_16_{rows[0][1]}", f"phi_16_{rows[0][1]}"] and len(names) == 2 * len(rows)
    opened = [j for j, r in enumerate(rows) if r[1] == "16-17"]
    assert len(opened) == 2  # seen from both ends
    after = t > sc.t_clear
    assert (i[after][:, opened] == 0).all() and (np.abs(i[~after][:, opened]) > 0).all()
    z = currents.measure_currents(i, seed=3)
    assert np.isnan(z[after][:, [2 * opened[0], 2 * opened[0] + 1]]).all()
    assert np.isfinite(z[~after]).all()
    assert np.array_equal(z, currents.measure_currents(i, seed=3), equal_nan=True)  # seeded


def test_c37_118_current_errors_meet_one_percent_tve_above_the_smallest_rated_current():
    rng = np.random.default_rng(0)
    i = (0.2 + 5 * rng.random((4000, 6))) * np.exp(1j * rng.uniform(-np.pi, np.pi, (4000, 6)))
    z = currents.measure_currents(i, seed=1)
    meas = z[:, 0::2] * np.exp(1j * np.deg2rad(z[:, 1::2]))
    tve = np.abs(meas - i) / np.abs(i)
    # the Rayleigh radius of scale eps exceeds 1 % with probability exp(-9) = 1.2e-4
    assert (tve > C37_TVE_LIMIT).mean() < 5e-4 and np.isclose(np.sqrt(np.mean(tve**2)), np.sqrt(2) * C37_EPS, rtol=0.05)
    s_mag, s_ang = currents.c37_118_current_sigma(np.array([0.01, 0.1, 2.0]))
    assert np.allclose(s_mag, C37_EPS * np.array([0.1, 0.1, 2.0]))  # below 0.1 p.u., the error of 0.1 p.u.
    assert np.allclose(np.deg2rad(s_ang), C37_EPS * np.array([10.0, 1.0, 1.0]))


def test_bad_input_is_named():
    model = GridModel(load_case("ieee39"))
    with pytest.raises(DsebenchError, match="bus 99"):
        currents.branches_at(model, [99])
    with pytest.raises(DsebenchError, match="do not match"):
        currents.branch_currents(model, Scenario(), np.zeros(3), np.zeros((3, 5)), [16])
    with pytest.raises(DsebenchError, match="i_min"):
        currents.c37_118_current_sigma(np.ones(2), i_min=0.0)
    with pytest.raises(DsebenchError, match="unknown branch"):
        currents.branch_currents(model, Scenario(outages=("16-99",)), np.zeros(1), np.ones((1, 39)), [16])
    with pytest.raises(DsebenchError, match="no variable V_01"):
        currents.trajectory_currents(model, Scenario(), np.zeros(1), np.ones((1, 3)), ["a", "b", "c"], [16])


def test_a_datasets_and_a_worlds_currents_balance_on_the_grid_each_row_ran_on(tmp_path):
    from dsebench.grid_models.dataset import build_dataset, preset_spec
    from dsebench.grid_models.worlds import build_world

    ds = build_dataset(preset_spec("small"), tmp_path / "small", n_jobs=1, progress=False)
    world = build_world(ds, 0.05, seed=0, split="test", n_jobs=1, progress=False)
    # buses 17 and 14 have neither load nor machine: their branches' currents sum to zero, in every
    # configuration (a line out of service reads zero) and while a fault is on any line
    for i, rows in (currents.dataset_currents(ds, [17, 14]), currents.dataset_currents(ds, [17, 14], world=world)):
        assert i.shape[:2] in ((ds.X.shape[0], len(ds.t)), (len(world.index), len(ds.t)))
        at17 = np.array([r[0] == 17 for r in rows])
        for part in (at17, ~at17):
            total = np.abs(i[:, :, part].sum(axis=2))
            # float32 trajectories: the balance holds to their rounding, far below a current's C37.118 error
            assert total.max() < 1e-4 * np.abs(i).max()
    assert currents.dataset_currents(ds, [17], index=[0, 1])[0].shape[:2] == (2, len(ds.t))
