"""The PMUs' current channels (``channels = "vtfi"``): named after every bus's V, theta, f, measured
with the C37.118 errors of a current phasor, the voltage channels unchanged by adding them, the
filters' and the DAE estimator's current rows equal to the network's currents, offered to every
estimator, and a channel set that does not exist refused."""

import numpy as np
import pytest

from dsebench.bench.runner import problem_channels
from dsebench.bench.suite import SuiteError, load_suite
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.estimators.grid_process import GridProcess
from dsebench.estimators.registry import make_estimator
from dsebench.estimators.testing import check_current_channels, check_data_with_currents
from dsebench.grid_models import currents
from dsebench.grid_models.dynamics import Fault, GridModel
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.io import load_case
from dsebench.grid_models.pmu import C37_EPS, I_MIN_PU, PMUModel, c37_118_sigma, check_channels
from dsebench.grid_models.simulate import Scenario, simulate

FAULT = Scenario(fault=Fault(branch="16-17", location=0.3), t_fault=0.2, t_clear=0.3, trip=True)


@pytest.fixture(scope="module")
def model():
    return GridModel(load_case("ieee39"))


def test_current_channels_follow_every_bus_voltage_channel_and_name_their_terminal(model, ieee39):
    names = problem_channels(ieee39, [16, 17], "vtfi")
    assert names[:6] == ["V_16", "theta_16", "f_16", "V_17", "theta_17", "f_17"]
    rows = currents.branches_at(model, [16, 17])
    assert names[6:] == currents.current_channel_names(rows) and len(names) == 6 + 2 * len(rows)
    assert names[6:8] == [f"Ire_16_{rows[0][1]}", f"Iim_16_{rows[0][1]}"]
    assert currents.rows_of_channels(model, names) == rows  # the filters read their terminals back
    assert problem_channels(ieee39, [16, 17]) == names[:6]  # the default is V, theta, f
    assert c37_118_sigma(names[6:8], i=0.05).tolist() == [C37_EPS * I_MIN_PU] * 2  # the smallest rated current


def test_bad_channel_names_and_sets_are_refused(model, tmp_path):
    with pytest.raises(DsebenchError, match="not a PMU channel set"):
        check_channels("vti")
    with pytest.raises(DsebenchError, match="branch '4-5' does not end at bus 16"):
        currents.rows_of_channels(model, ["Ire_16_4-5", "Iim_16_4-5"])
    with pytest.raises(DsebenchError, match="pairs"):
        currents.rows_of_channels(model, ["Ire_16_16-17"])
    suite = tmp_path / "s.toml"
    suite.write_text('[dataset]\npreset = "small"\n[[estimators]]\nname = "mean"\n'
                     '[sweep]\nlayout = ["A8"]\nchannels = ["vtf", "currents"]\n')
    with pytest.raises(SuiteError, match=r"key 'sweep.channels\[1\]'.*'currents' is not a PMU channel set"):
        load_suite(str(suite))


def test_current_errors_are_a_phasors_tve_errors_seeded_and_lost_with_their_pmu():
    i = np.full((2, 4000, 2), [1.5 - 0.5j, 0.02j])  # a loaded line, and one below the smallest rated current
    z, sigma = currents.measure_terminal_currents(i, PMUModel(error_model="c37.118"), seed=4)
    want = C37_EPS * np.array([abs(1.5 - 0.5j)] * 2 + [I_MIN_PU] * 2)
    np.testing.assert_allclose(np.std(z, axis=1), np.broadcast_to(want, (2, 4)), rtol=0.05)
    np.testing.assert_allclose(np.mean(z[..., 0::2] + 1j * z[..., 1::2], axis=1), i[:, 0], atol=2e-3)
    np.testing.assert_allclose(sigma, np.broadcast_to(want, (2, 4)))
    again, _ = currents.measure_terminal_currents(i, PMUModel(error_model="c37.118"), seed=4)
    assert np.array_equal(z, again)
    clean, _ = currents.measure_terminal_currents(i, PMUModel())
    assert np.array_equal(clean[..., 0::2] + 1j * clean[..., 1::2], i)  # no error model: the phasors
    z_v = np.ones((2, 4000, 6))
    z_v[0, 7, 3] = np.nan  # the second PMU's frame 7 lost
    lost = currents.lost_terminals(z_v, [16, 39], [(16, "16-17", "from"), (39, "1-39", "to")])
    z, _ = currents.measure_terminal_currents(i, PMUModel(), lost=lost)
    assert np.isnan(z[0, 7, 2:]).all() and np.isfinite(z[0, 7, :2]).all() and np.isfinite(z[1]).all()


def test_the_filters_current_rows_are_the_networks_currents_in_every_topology(model):
    """At the true states of a simulated fault (told), the filter's current channels equal the
    currents of the simulated bus voltages (``branch_currents``: the faulted line as two sections,
    the line then opened), before, during and after the fault."""
    res = simulate(model, [FAULT], duration=0.6)
    v = res.v[0] * np.exp(1j * np.deg2rad(res.theta_deg[0]))
    layout = (16, 17, 39)
    truth, rows = currents.branch_currents(model, FAULT, res.t, v, layout)
    proc = GridProcess(model, layout, 0.02, 2, 0.05, EventInfo.from_scenario(FAULT, "oracle"), currents=rows)
    y = np.concatenate([res.states[0], np.zeros((len(res.t), len(layout)))], axis=1)
    got = np.array([proc.measure(y[k:k + 1], t)[0, proc.m3:] for k, t in enumerate(res.t)])
    np.testing.assert_allclose(got[:, 0::2] + 1j * got[:, 1::2], truth, rtol=0, atol=1e-8 * np.abs(truth).max())
    on = (res.t > FAULT.t_fault) & (res.t <= FAULT.t_clear)
    j = [r[1] for r in rows].index("16-17")
    assert np.abs(truth[on, j]).min() > 2 * np.abs(truth[~on & (res.t <= FAULT.t_fault), j]).max()


def test_the_dae_current_rows_jacobian_matches_finite_differences(dae_residual_differences):
    d = check_data_with_currents()
    est = DAE().fit(d.problem)
    state = est.init_state(EventInfo.from_scenario(FAULT, "oracle"))
    proc = state["proc"]
    assert proc.n_meas > proc.m3
    t = 0.26
    rng = np.random.default_rng(1)
    y = proc.y0() + 1e-3 * rng.standard_normal(proc.n)
    v = proc.network(y[None, :proc.nx], t)[0] * (1 + 0.01 * rng.standard_normal(proc.m.n_bus))
    s = np.concatenate([y, v.real, v.imag])
    z = proc.measure(y[None], t)[0]
    keep = est._usable_channels(z)
    J = est.jacobian(state, proc, s, keep, t).toarray()
    fd = dae_residual_differences(est, state, proc, s, z, keep, t)
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("name, params", [("mean", {}), ("linear", {}), ("shred", {"epochs": 2, "patience": 2}),
                                          ("sdn", {"epochs": 2, "patience": 2}), ("ekf", {}), ("ukf", {}),
                                          ("dae", {}), ("ensemble", "sdn")])
def test_every_estimator_takes_the_current_channels(name, params):
    if name == "ensemble":  # a member per PMU: each sees its own bus's V, theta, f and currents
        member = make_estimator("sdn", epochs=2, patience=2)
        est = make_estimator("ensemble", members=[member, member], layouts=[[16], [39]])
    else:
        est = make_estimator(name, **params)
    check_current_channels(est)


def test_with_the_exact_model_the_currents_make_the_estimate_better():
    """In the oracle world (design model, fault told) with C37.118 PMU errors on every channel, the
    DAE estimator given the currents at buses 16 and 39 is closer to the truth than without them."""
    import dataclasses

    from dsebench.bench.metrics import summary

    d = check_data_with_currents()
    problem = dataclasses.replace(d.problem, noise_model="c37.118")
    m3 = 3 * len(problem.layout)
    rng = np.random.default_rng(5)

    def noisy(Z):
        i = np.repeat(np.hypot(Z[..., m3::2], Z[..., m3 + 1::2]), 2, axis=-1)
        v = np.concatenate([np.abs(Z[..., :m3]), i], axis=-1)
        sig = c37_118_sigma(problem.channels, v=np.where(np.arange(Z.shape[-1]) < m3, v, 1.0),
                            i=np.where(np.arange(Z.shape[-1]) >= m3, v, 0.0))
        return Z + rng.standard_normal(Z.shape) * sig

    Z = noisy(d.test.Z)
    kinds = [n.split("_")[0] for n in problem.variables]
    err = {}
    for name, prob, z in (("vtf", dataclasses.replace(problem, channels=problem.channels[:m3]), Z[..., :m3]),
                          ("vtfi", problem, Z)):
        X_hat = DAE().fit(prob).run_streams(z, d.test.events).X
        err[name] = summary(d.test.X, X_hat, problem.variables, kinds)["l2rel"]
    assert err["vtfi"] < 0.93 * err["vtf"], err  # 0.162 against 0.186 here (2 PMUs, 2 scenarios)


def test_the_currents_suite_pairs_every_estimator_with_and_without_currents():
    from dsebench.bench.runner import select

    cells = load_suite("currents").cells()
    with_i = select(cells, "channels=vtfi")
    assert len(with_i) == len(cells) // 2 and {c.channels for c in with_i} == {"vtfi"}
    labels = {c.identity()["estimator"] for c in cells}
    assert {"DAE", "DAE +I", "EKF", "EKF +I", "Linear", "Linear +I"} <= labels
    vtf = next(c for c in cells if c.channels == "vtf")
    # a V, theta, f cell's fit key is what it was before the axis existed (no "channels" in its payload)
    import dataclasses
    import hashlib
    import json

    before = json.dumps({"estimator": vtf.estimator.key(), "dataset": "h", "layout": vtf.layout, "noise": vtf.noise,
                         "noise_model": vtf.noise_model, "dropout": vtf.dropout, "seed": vtf.seed, "code": "c"},
                        sort_keys=True)
    assert vtf.fit_key("h", "c") == hashlib.sha256(before.encode()).hexdigest()[:20]
    assert vtf.fit_key("h", "c") != dataclasses.replace(vtf, channels="vtfi").fit_key("h", "c")


@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_told_only_the_breakers_the_filters_keep_tracking_with_the_currents(model, name):
    """A line fault the filter is not told of (only its breakers' opening), on a filter model 5 %
    off the grid, PMUs at the 5 buses of A5: with the current channels the EKF and UKF stay on track,
    as close to the truth as without them. Before the disturbance rules judged the end of a fault
    on the V, theta, f channels alone (``_test_nis``) and left the currents out until the recovery
    was over (``_recovery_channels``), the currents' innovations kept the filter "disturbed", predicting
    only, after the clearing, and both filters diverged here (EKF in 2 of 2 scenarios, UKF in 1)."""
    from dsebench.bench.metrics import summary
    from dsebench.estimators.base import Problem
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import channel_names, measure
    from dsebench.grid_models.simulate import variable_table

    buses = [int(b) for b in resolve_layout("A5", model.case)]
    scen = [Scenario(fault=Fault(branch="10-11", location=0.6), t_fault=0.4, t_clear=0.59, trip=True),
            Scenario(fault=Fault(branch="16-17", location=0.3), t_fault=0.4, t_clear=0.55, trip=True)]
    X = simulate(model, scen, duration=2.5).full_state()
    vt = variable_table(model)
    names, units, kinds = ([v[k] for v in vt] for k in ("name", "unit", "kind"))
    Z, _ = measure(X, names, buses, PMUModel(alpha=0.0), seed=0, dataset_rate=50.0, f_nominal_hz=60.0)
    rows = currents.branches_at(model, buses)
    Zi = np.concatenate([Z, currents.terminal_currents_of(model, scen, np.arange(X.shape[1]) * 0.02, X, names, rows)],
                        axis=2)
    told = [EventInfo.from_scenario(s, "breakers", dt=0.02) for s in scen]
    err = {}
    for ch, z, chans in (("vtf", Z, channel_names(buses)),
                         ("vtfi", Zi, channel_names(buses) + currents.current_channel_names(rows))):
        problem = Problem(tuple(buses), tuple(chans), tuple(names), tuple(units), 0.02, grid=model)
        got = make_estimator(name, model_error=0.05).fit(problem).run_streams(z, told)
        assert got.failures == [[], []], (ch, got.failures)
        err[ch] = summary(X, got.X, names, kinds)["l2rel"]
    assert err["vtfi"] < 1.05 * err["vtf"], err  # EKF 15.45 against 15.41, UKF 15.23 against 15.15 here


def test_the_disturbance_test_leaves_the_voltage_channels_decision_alone():
    """Without current channels the test's NIS is the one over all channels, whatever the state (so
    V, theta, f cells compute what they did); with them, over the V, theta, f channels only while the
    filter is disturbed or recovering, over all of them otherwise."""
    from dsebench.estimators.kalman import EKF
    from dsebench.estimators.kalman_core import nis

    rng = np.random.default_rng(1)
    A = rng.standard_normal((8, 8))
    S, nu, d2 = A @ A.T + 8 * np.eye(8), rng.standard_normal(8), 123.0
    quiet, after = {"disturbed": 0, "recovering": 0}, {"disturbed": 2, "recovering": 0}
    vtf_rows, with_i = np.arange(8), np.array([0, 1, 2, 3, 4, 5, 16, 17])  # with m3 = 9, all 8 of vtf_rows are V, theta, f rows
    assert EKF._test_nis(after, nu, vtf_rows, S, d2, m3=9) == (d2, 8)
    assert EKF._test_nis(quiet, nu, with_i, S, d2, m3=6) == (d2, 8)
    got = EKF._test_nis({"disturbed": 0, "recovering": 3}, nu, with_i, S, d2, m3=6)
    assert got == (pytest.approx(nis(nu[:6], S[:6, :6])), 6)
    assert EKF._test_nis(after, nu, with_i, S, d2, m3=6)[1] == 6
