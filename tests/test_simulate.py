"""Physics checks of the simulator and its public model interface."""

import numpy as np
import pytest

from dsebench.grid_models.dynamics import Fault, GridModel, Topology
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.simulate import Scenario, simulate, variable_table


@pytest.fixture(scope="module")
def model(ieee39):
    return GridModel(ieee39)


def _kind_cols(model):
    kinds = np.array([v["kind"] for v in variable_table(model)])
    return {k: np.flatnonzero(kinds == k) for k in dict.fromkeys(kinds)}


def test_variable_table(model):
    vt = variable_table(model)
    assert len(vt) == 177
    assert [v["name"] for v in vt[:4]] == ["V_01", "theta_01", "f_01", "V_02"]
    assert [v["name"] for v in vt[117:123]] == ["omega_G01", "delta_G01", "psi1d_G01", "psi1q_G01",
                                                "psi2q_G01", "psifd_G01"]
    assert vt[118]["unit"] == "deg" and vt[118]["generator"] == "G01" and vt[118]["bus"] == 39


@pytest.mark.parametrize("outages", [(), ("16-17",), ("26-29",)])
def test_flat_start_stays_put(model, outages):
    """Initialised from the power flow, with no event every state stays within 1e-6 over 10 s."""
    res = simulate(model, [Scenario(outages=outages)], duration=10.0)
    drift = np.abs(res.states - res.states[:, :1]).max()
    assert drift < 1e-6
    full = res.full_state()
    assert np.abs(full - full[:, :1]).max() < 1e-6  # also V, theta (deg), f, delta (deg)
    op = model.operating_point(outages)
    np.testing.assert_allclose(res.v[0, 0], np.abs(op.v0), atol=1e-9)


def test_terminal_fault_accelerates_that_generator(model):
    g = model.gen_names.index("G05")
    res = simulate(model, [Scenario(fault=Fault(bus=34), t_fault=0.5, t_clear=0.58)], duration=1.0)
    omega = res.states[0][:, model.idx["omega"]]
    k = np.searchsorted(res.t, 0.58)  # the last sample during the fault
    assert omega[k, g] > 1.0 + 1e-3
    assert omega[k, g] == omega[k].max()
    assert np.all(np.diff(omega[np.searchsorted(res.t, 0.5):k + 1, g]) > 0)


def test_speeds_return_and_coi_settles_on_droop(model):
    """After a cleared fault that trips a line, all speeds meet at the frequency the droops set."""
    scen = Scenario(fault=Fault(branch="26-29", location=0.5), t_fault=1.0, t_clear=1.08, trip=True)
    res = simulate(model, [scen], duration=40.0)
    assert res.stable[0]
    x_end = res.states[0, -1]
    omega = x_end[model.idx["omega"]]
    assert np.ptp(omega) < 1e-6  # one common frequency
    assert np.abs(res.states[0][-250:, model.idx["omega"]] - omega).max() < 1e-5  # settled
    w = omega.mean()
    # every governor sits on its droop line: Pm = P0 - (w - 1)/R
    op = model.operating_point()
    pm = x_end[model.idx["x2"]]
    np.testing.assert_allclose(pm, op.p0 - (w - 1) / model.controller("TGOV1").R, atol=1e-5)
    # and the common frequency is what the droops need to cover the change in electrical load
    ctx = model.context([(op, Topology(outages=frozenset({"26-29"})))])
    _, (vt, (e, *_)) = model.derivative(x_end[None], ctx, return_aux=True)
    pe_end = np.sum(((vt * np.conj((e - vt) / (1j * model.xpp_sys))).real)[0])
    # in steady state Pm = omega * Te (the swing equation balances torques) and Te = Pe here
    dp = w * pe_end - np.sum(op.pm0 * model.mbase_ratio)
    assert w - 1 == pytest.approx(-dp / np.sum(model.mbase_ratio / model.controller("TGOV1").R), rel=1e-3)
    assert abs(w - 1) > 1e-5  # the trip changed the load: a real test of the droop


def test_longer_clearing_never_gives_smaller_first_swing(model):
    clears = [0.04, 0.08, 0.12, 0.16, 0.20]
    scen = [Scenario(fault=Fault(branch="2-25", location=0.2), t_fault=0.5, t_clear=0.5 + c) for c in clears]
    res = simulate(model, scen, duration=2.0)
    delta = res.states[:, :, model.idx["delta"]]
    coi = np.stack([model.coi_angle(res.states[b]) for b in range(len(scen))])
    swing = np.abs(delta - coi[:, :, None]).max(axis=(1, 2))  # first swing: within 1.5 s of the fault
    assert np.all(np.diff(swing) >= 0)
    assert swing[-1] > swing[0]


def test_halving_the_step(model):
    """dt 5 ms vs 2.5 ms, events off the step grid: differences within the stated tolerances."""
    scen = [Scenario(fault=Fault(branch="16-17", location=0.37), t_fault=1.0013, t_clear=1.0871, trip=True),
            Scenario(outages=("2-3",), fault=Fault(bus=16), t_fault=0.5, t_clear=0.6133)]
    a = simulate(model, scen, duration=4.0, dt=0.005).full_state()
    b = simulate(model, scen, duration=4.0, dt=0.0025).full_state()
    tol = {"V": 1e-3, "theta": 0.1, "f": 1e-4, "omega": 1e-5, "delta": 0.1, "psi1d": 1e-3, "psi1q": 1e-3,
           "psi2q": 1e-3, "psifd": 1e-3}
    for kind, cols in _kind_cols(model).items():
        assert np.abs(a[:, :, cols] - b[:, :, cols]).max() < tol[kind], kind


def test_event_timing_and_left_limits(model):
    res = simulate(model, [Scenario(fault=Fault(bus=16), t_fault=1.0, t_clear=1.1)], duration=2.0)
    k = int(np.flatnonzero(np.isclose(res.t, 1.0))[0])
    pre = res.v[0, 0, 15]
    assert res.v[0, k, 15] == pytest.approx(pre, abs=1e-9)  # the sample at t_fault is pre-fault
    assert res.v[0, k + 1, 15] < 0.01  # bolted fault at bus 16
    kc = int(np.flatnonzero(np.isclose(res.t, 1.1))[0])
    assert res.v[0, kc, 15] < 0.01 and res.v[0, kc + 1, 15] > 0.7  # left limit at clearing too


def test_loss_of_synchronism_flagged_and_batch_equals_single(model):
    stable = Scenario(fault=Fault(branch="4-5", location=0.5), t_fault=0.5, t_clear=0.6)
    unstable = Scenario(fault=Fault(bus=34), t_fault=0.5, t_clear=0.8)
    both = simulate(model, [stable, unstable], duration=3.0)
    assert both.stable.tolist() == [True, False]
    assert 0.5 < both.t_unstable[1] < 3.0 and np.isnan(both.t_unstable[0])
    alone = simulate(model, [stable], duration=3.0)
    np.testing.assert_allclose(both.full_state()[0], alone.full_state()[0], rtol=0, atol=1e-9)


def test_bus_frequency_is_the_filtered_angle_derivative(model):
    """f follows d(theta)/dt through the PMU filter, not a machine speed."""
    res = simulate(model, [Scenario(fault=Fault(branch="21-22", location=0.5), t_fault=0.5, t_clear=0.6)],
                   duration=4.0, rate=200.0, dt=0.005)
    th = np.deg2rad(res.theta_deg[0, :, 20])  # bus 21
    f = res.f[0, :, 20]
    dt = res.t[1]
    raw = 1.0 + np.gradient(th, dt) / model.omega_b
    # discrete first-order filter, Tf = 0.05 s, of the numerical derivative
    filt = np.empty_like(raw)
    filt[0] = 1.0
    a = dt / (0.05 + dt)
    for j in range(1, len(raw)):
        filt[j] = filt[j - 1] + a * (raw[j] - filt[j - 1])
    late = res.t > 1.0
    assert np.abs(f[late] - filt[late]).max() < 2e-4
    omegas = res.states[0][:, model.idx["omega"]]
    assert np.min(np.abs(f[late, None] - omegas[late]).max(axis=0)) > 1e-4  # not a copy of any speed


def test_model_interface_shapes_and_angle_rate(model):
    op = model.operating_point()
    ctx = model.context([(op, Topology(fault=Fault(bus=16)))])
    rng = np.random.default_rng(0)
    x = op.x0 + 1e-3 * rng.standard_normal((7, model.n_states))
    dx = model.derivative(x, ctx)
    assert dx.shape == (7, model.n_states)
    v = model.network(x, ctx)
    assert v.shape == (7, 39) and v.dtype == complex
    rate = model.bus_angle_rate(x, dx, ctx)
    eps = 1e-7
    fd = np.angle(model.network(x + eps * dx, ctx) * np.conj(v)) / eps
    np.testing.assert_allclose(rate, fd, atol=1e-4 * np.abs(rate).max())


def test_pmu_function_matches_simulation(model):
    res = simulate(model, [Scenario()], duration=0.1)
    op = model.operating_point()
    z = model.pmu(op.x0[None], model.context([(op, Topology())]), [16, 39])
    np.testing.assert_allclose(z[0, 0::3], res.v[0, 0, [15, 38]], atol=1e-12)
    np.testing.assert_allclose(z[0, 1::3], res.theta_deg[0, 0, [15, 38]], atol=1e-9)
    np.testing.assert_allclose(z[0, 2::3], 1.0, atol=1e-10)


def test_pss_records_are_refused(ieee39):
    import dataclasses

    from dsebench.grid_models.case import DynamicRecord
    from dsebench.grid_models.errors import CaseDataError

    p = dict(ICS=1, IB=0, A1=0, A2=0, A3=0, A4=0, A5=0, A6=0, T1=0.1, T2=0.02, T3=0.1, T4=0.02, T5=10, T6=10,
             KS=10, LSMAX=0.1, LSMIN=-0.1, VCU=0, VCL=0)
    case = dataclasses.replace(ieee39, dynamics=ieee39.dynamics + [DynamicRecord("IEEEST", 39, "1", p, "x.dyr:9")])
    with pytest.raises(CaseDataError, match="x.dyr:9: IEEEST .* not simulated"):
        GridModel(case)


def test_zip_loads(ieee39):
    zip_model = GridModel(ieee39, load_model=(0.4, 0.3, 0.3))
    flat = simulate(zip_model, [Scenario()], duration=2.0)
    assert np.abs(flat.states - flat.states[:, :1]).max() < 1e-6
    scen = [Scenario(fault=Fault(bus=16), t_fault=0.5, t_clear=0.6)]
    z = simulate(GridModel(ieee39), scen, duration=2.0)
    zp = simulate(zip_model, scen, duration=2.0)
    assert zp.stable[0] and np.abs(zp.v - z.v).max() > 1e-3
    with pytest.raises(DsebenchError, match="sum to 1"):
        GridModel(ieee39, load_model=(0.5, 0.5, 0.5))


def test_bad_scenarios(model):
    with pytest.raises(DsebenchError, match="must come after the fault"):
        simulate(model, [Scenario(fault=Fault(bus=16), t_fault=1.0, t_clear=0.9)])
    with pytest.raises(DsebenchError, match="needs a line fault"):
        simulate(model, [Scenario(fault=Fault(bus=16), t_fault=1.0, t_clear=1.1, trip=True)])
    with pytest.raises(DsebenchError, match="unknown branch"):
        simulate(model, [Scenario(outages=("1-99",))])
    with pytest.raises(DsebenchError, match="transformer"):
        simulate(model, [Scenario(fault=Fault(branch="2-30"), t_fault=1.0, t_clear=1.1)], duration=2.0)
    with pytest.raises(DsebenchError, match="must divide"):
        simulate(model, [Scenario()], dt=0.003)
