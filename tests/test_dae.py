"""The DAE estimator: the network equation it weighs, exactness in the oracle world, the robust weights
through a fault it is not told of, its Jacobian against finite differences, the contract, bad input."""

import numpy as np
import pytest

from dsebench.bench.metrics import summary
from dsebench.estimators.base import InvalidParameter, Problem
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.estimators.kalman import EKF
from dsebench.estimators.testing import check_data, check_estimator
from dsebench.grid_models.dynamics import Fault, GridModel, Topology
from dsebench.grid_models.pmu import PMUModel, channel_names, measure
from dsebench.grid_models.simulate import Scenario, simulate

FAULT = Scenario(fault=Fault(branch="16-17", location=0.4), t_fault=0.4, t_clear=0.52, trip=True)
ALL = tuple(range(1, 40))


def _stream(layout, pmu, duration, noise_model=None):
    d = check_data()
    X = simulate(d.problem.grid, [FAULT], duration=duration).full_state()
    Z, _ = measure(X, d.problem.variables, layout, pmu, seed=0)
    problem = Problem(layout, tuple(channel_names(layout)), d.problem.variables, d.problem.units, 0.02,
                      grid=d.problem.grid, noise_model=noise_model)
    return X, Z, problem


def test_the_admittance_matrix_balances_the_network_solution(ieee39):
    """Y V = I_N(E'') at the network's own solution: intact, a line fault (its node eliminated), a bus fault."""
    m = GridModel(ieee39)
    op = m.operating_point()
    x = op.x0 + 1e-2 * np.random.default_rng(0).standard_normal((3, m.n_states))
    for topo in (Topology(), Topology(fault=Fault(branch="16-17", location=0.4)), Topology(fault=Fault(bus=16))):
        ctx = m.context([(op, topo)])
        v = m.network(x, ctx)
        g = (m.admittance(op, topo) @ v.T).T - m.norton_current(m.emf(x, ctx)[0]) - m.load_current(v, ctx)
        assert np.abs(g).max() < 1e-10 * np.abs(v).max()


def test_with_the_exact_model_and_the_fault_told_it_reproduces_the_state():
    """No noise, the oracle's events, the simulator's step (4 RK4 sub-steps of 5 ms): every variable,
    the fault-on voltages included, to 1e-6 of its scale."""
    X, Z, problem = _stream(ALL, PMUModel(alpha=0.0), 0.8)
    est = DAE(substeps=4).fit(problem)
    run = est.run_streams(Z, [EventInfo.from_scenario(FAULT, "oracle")])
    scale = np.abs(X[0]).max(axis=0) + 1e-9
    err = np.abs(run.X[0] - X[0]) / scale
    assert err.max() < 1e-6, (problem.variables[int(err.max(axis=0).argmax())], err.max())
    fault_on = slice(21, 26)  # the samples at 0.42 ... 0.50 s
    v_cols = [i for i, n in enumerate(problem.variables) if n.startswith("V_")]
    assert X[0][fault_on][:, v_cols].min() < 0.5  # the fault is deep, and its voltages are reproduced
    assert err[fault_on][:, v_cols].max() < 1e-6


def test_the_faulted_buses_weights_drop_during_a_fault_it_is_not_told_of():
    """Told only the breaker operation, with C37.118 PMU errors: the balance weights of the faulted line's
    ends fall while the fault is on and return to 1 after clearing; no other bus is weighted down before
    the fault; and it estimates the state better than the EKF told the same."""
    X, Z, problem = _stream(ALL, PMUModel(error_model="c37.118"), 1.2, "c37.118")
    told = EventInfo.from_scenario(FAULT, "breakers")
    est = DAE().fit(problem)
    m = problem.grid
    ends = [m.bus_pos[16], m.bus_pos[17]]
    state = est.init_state(told)
    w, out = [], []
    for z in Z[0]:
        state, x = est.step(state, z)
        w.append(state["w"].copy())
        out.append(x)
    w = np.array(w)
    assert w[:21].min() == 1.0  # before the fault (first sample with it on: 0.42 s, frame 21)
    assert w[21:26, ends].max(axis=1).max() < 0.1  # both ends of the faulted line, every fault-on frame
    assert w[34:, ends].min() > 0.9  # back after clearing (0.52 s, frame 26), the line open
    assert est.stream_failures(state) == []
    kinds = [n.split("_")[0] for n in problem.variables]
    dae = summary(X, np.array(out)[None], problem.variables, kinds)
    ekf = summary(X, EKF().fit(problem).run_streams(Z, [told]).X, problem.variables, kinds)
    assert dae["l2rel"] < ekf["l2rel"] and dae["l2rel_V"] < 0.5 < ekf["l2rel_V"], (dae["l2rel"], ekf["l2rel"])


def test_a_tripped_line_is_read_as_a_fault_on_it_and_the_frames_since_re_estimated():
    """infer_fault: told only that 16-17 opened at 0.52 s, with two PMUs (16, 39) and C37.118 errors,
    it places a bolted fault on 16-17 from the frame before the disturbance it saw (0.40 s) to the
    opening, near where it was (0.4 of the line), and after clearing it is much closer to the truth
    than without: within twice the error of the estimator told the fault itself. The frames before
    the opening keep what they streamed; a fault cleared without a line opening (nothing told) is
    left alone."""
    layout = (16, 39)
    X, Z, problem = _stream(layout, PMUModel(error_model="c37.118"), 2.0, "c37.118")
    kinds = [n.split("_")[0] for n in problem.variables]
    after = slice(27, None)  # the samples after the opening (0.52 s, frame 26)

    def run(level, **kw):
        est = DAE(**kw).fit(problem)
        state, out = est.init_state(EventInfo.from_scenario(FAULT, level)), []
        for z in Z[0]:
            state, x = est.step(state, z)
            out.append(x)
        err = summary(X[:, after], np.array(out)[None, after], problem.variables, kinds)["l2rel"]
        return state, np.array(out), err

    st, out, err = run("breakers")
    _, out_off, err_off = run("breakers", infer_fault=False)
    _, _, err_told = run("oracle")
    line, loc, t_q, t_op = st["fault_found"]
    assert line == "16-17" and abs(t_q - 0.4) < 1e-9 and abs(t_op - 0.52) < 1e-9, st["fault_found"]
    assert abs(loc - 0.4) <= 0.1, st["fault_found"]
    assert err < 0.5 * err_off and err < 2.0 * err_told, (err, err_off, err_told)
    np.testing.assert_array_equal(out[:26], out_off[:26])
    untripped = Scenario(fault=FAULT.fault, t_fault=0.4, t_clear=0.52, trip=False)
    Xu = simulate(problem.grid, [untripped], duration=1.0).full_state()
    Zu, _ = measure(Xu, problem.variables, layout, PMUModel(error_model="c37.118"), seed=0)
    told = [EventInfo.from_scenario(untripped, "breakers")]
    np.testing.assert_array_equal(DAE(search_lines=False).fit(problem).run_streams(Zu, told).X,
                                  DAE(infer_fault=False, search_lines=False).fit(problem).run_streams(Zu, told).X)


def test_a_fault_cleared_with_no_line_opened_is_found_by_searching_the_lines(monkeypatch):
    """search_lines: the 16-17 fault cleared at 0.52 s with no line opened, two PMUs (16, 39), C37.118
    errors, nothing told. SEARCH_WAIT frames after the disturbance was first flagged it tries faults
    on the lines and keeps the one that predicts the PMUs: 16-17, from 0.40 s, cleared 0.11 to 0.13 s later.
    For time the search is cut here to the 7 lines at buses 16 and 17, two clearing times, then the
    best line only and the compass search (a few tens of hypotheses; on every line, about 170), and
    one fit serves every run (the switches are not used by the fit). After that frame it is much closer to the truth than without
    the search, and within twice the error of the estimator told the fault; the frames before it
    keep what they streamed. With the search's acceptance share below any hypothesis's, nothing is
    kept and the stream is the one without the search; a line opened since the disturbance began
    leaves it to the tripped search."""
    from dsebench.estimators import dae

    near = ["15-16", "16-17", "16-19", "16-21", "16-24", "17-18", "17-27"]
    monkeypatch.setattr(dae.DAE, "_candidate_lines", lambda self, events: near)
    monkeypatch.setattr(dae, "SEARCH_DURATIONS", (0.05, 0.11))
    monkeypatch.setattr(dae, "SEARCH_LINES", 1)
    monkeypatch.setattr(dae, "SEARCH_FINE_DURATIONS", (0.09, 0.11, 0.13))
    untripped = Scenario(fault=FAULT.fault, t_fault=0.4, t_clear=0.52, trip=False)
    layout = (16, 39)
    Xt, Zt, problem = _stream(layout, PMUModel(error_model="c37.118"), 1.4, "c37.118")
    X = simulate(problem.grid, [untripped], duration=1.4).full_state()
    Z, _ = measure(X, problem.variables, layout, PMUModel(error_model="c37.118"), seed=0)
    kinds = [n.split("_")[0] for n in problem.variables]
    est = DAE().fit(problem)
    assert est.fit_info()["search_lines"] is True  # recorded with the cell's other choices

    def run(level, search=True, scenario=untripped, Z=Z):
        est.search_lines = search
        state, out = est.init_state(EventInfo.from_scenario(scenario, level)), []
        for z in Z[0]:
            state, x = est.step(state, z)
            out.append(x)
        return state, np.array(out)

    st, out = run("breakers")
    _, out_off = run("breakers", search=False)
    _, out_told = run("oracle")
    line, loc, t_q, t_clear = st["fault_found"]
    # cleared within the frame that ends at 0.52 s, or the one after: the same frames see it
    assert line == "16-17" and abs(t_q - 0.4) < 1e-9 and abs(t_clear - 0.52) < 0.01 + 1e-9, st["fault_found"]
    k = round(t_q / 0.02) + 1 + dae.SEARCH_WAIT  # the frame of the search
    np.testing.assert_array_equal(out[:k], out_off[:k])
    after = slice(k + 1, None)

    def err(out):
        return summary(X[:, after], out[None, after], problem.variables, kinds)["l2rel"]

    assert err(out) < 0.5 * err(out_off) and err(out) < 2.0 * err(out_told), (err(out), err(out_off), err(out_told))
    monkeypatch.setattr(dae.DAE, "_candidate_lines", lambda self, events: ["16-17"])
    monkeypatch.setattr(dae, "SEARCH_ACCEPT", 1e-12)
    st, out_none = run("breakers")
    assert "fault_found" not in st
    np.testing.assert_array_equal(out_none, out_off)
    est.infer_fault = False  # the tripped fault, its search off: this one must not take it up
    _, out_tripped = run("breakers", scenario=FAULT, Z=Zt)
    np.testing.assert_array_equal(out_tripped, run("breakers", search=False, scenario=FAULT, Z=Zt)[1])


def test_its_jacobian_matches_finite_differences(ieee39, dae_residual_differences):
    """J = -dr/ds (PMU rows, the balance with ZIP loads, during a fault) against central differences."""
    model = GridModel(ieee39, load_model=(0.4, 0.3, 0.3))
    layout = (4, 16, 39)
    d = check_data()
    problem = Problem(layout, tuple(channel_names(layout)), d.problem.variables, d.problem.units, 0.02, grid=model)
    est = DAE().fit(problem)
    state = est.init_state(EventInfo.from_scenario(FAULT, "oracle"))
    proc = state["proc"]
    t = 0.46  # the fault on
    rng = np.random.default_rng(1)
    y = proc.y0() + 1e-3 * rng.standard_normal(proc.n)
    v = proc.network(y[None, :proc.nx], t)[0] * (1 + 0.01 * rng.standard_normal(model.n_bus))
    s = np.concatenate([y, v.real, v.imag])
    z = proc.measure(y[None], t)[0]
    keep = est._usable_channels(z)
    J = est.jacobian(state, proc, s, keep, t).toarray()
    fd = dae_residual_differences(est, state, proc, s, z, keep, t)
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_held_voltages_predict_the_machines_at_the_voltages_found():
    """The machines' prediction at held bus voltages: at the network's own voltages the model's
    derivative is the network's, bit for bit; through a fault the estimator is not told of, holding
    the voltages it found (its default) tracks the machines better than predicting them on the
    model's network, which has no fault."""
    d = check_data()
    m = d.problem.grid
    op = m.operating_point()
    x = op.x0 + 1e-2 * np.random.default_rng(2).standard_normal((2, m.n_states))
    ctx = m.context([(op, Topology(fault=Fault(branch="16-17", location=0.4)))])
    vt = m.network(x, ctx)[:, m.gen_bus]
    np.testing.assert_array_equal(m.derivative(x, ctx, v_terminal=vt), m.derivative(x, ctx))
    X, Z, problem = _stream(ALL, PMUModel(error_model="c37.118"), 1.2, "c37.118")
    told = EventInfo.from_scenario(FAULT, "breakers")
    kinds = [n.split("_")[0] for n in problem.variables]
    machines = [j for j, k in enumerate(kinds) if k in ("omega", "delta", "psifd", "psi1d", "psi1q", "psi2q")]
    fault_on = slice(21, 27)
    err = {}
    for hold in (True, False):
        est = DAE(hold_voltages=hold).fit(problem)
        X_hat = est.run_streams(Z, [told]).X
        err[hold] = summary(X[:, fault_on][:, :, machines], X_hat[:, fault_on][:, :, machines],
                            [problem.variables[j] for j in machines], [kinds[j] for j in machines])["l2rel"]
    assert err[True] < err[False], err
    assert DAE().fit(problem).fit_info()["hold_voltages"] is True


def test_the_adaptive_balance_noise_tightens_where_the_model_is_exact():
    """adapt_g: on the exact model, told the fault, C37.118 PMUs at every bus, the balance noise's
    factor falls well below the prior's 1 within 1.2 s (the model's balance holds; only the PMUs'
    errors remain) and the estimate is better than with the fixed q_g; without adapt_g it stays 1."""
    X, Z, problem = _stream(ALL, PMUModel(error_model="c37.118"), 1.2, "c37.118")
    told = EventInfo.from_scenario(FAULT, "oracle")
    kinds = [n.split("_")[0] for n in problem.variables]
    err, lam = {}, {}
    for adapt in (False, True):
        est = DAE(adapt_g=adapt).fit(problem)
        state, out = est.init_state(told), []
        for z in Z[0]:
            state, x = est.step(state, z)
            out.append(x)
        lam[adapt] = state["g_factor"]
        err[adapt] = summary(X, np.array(out)[None], problem.variables, kinds)["l2rel"]
        assert est.fit_info()["adapt_g"] is adapt
    assert lam[False] == 1.0 and lam[True] < 0.2, lam
    assert err[True] < err[False], err


def test_the_pmu_noise_factors_grow_where_the_pmus_are_noisier_than_r_says():
    """adapt_r estimates R's factor per channel kind with the balance noise's: PMUs with a noise of
    alpha = 0.02 beyond the C37.118 errors the problem declares (R too small) get factors above 1,
    the angle's most (its R is the tightest), and the estimate is better than with R as declared."""
    d = check_data()
    X = simulate(d.problem.grid, [FAULT], duration=1.2).full_state()
    Z, _ = measure(X, d.problem.variables, ALL, PMUModel(alpha=0.02, error_model="c37.118"), seed=0)
    problem = Problem(ALL, tuple(channel_names(ALL)), d.problem.variables, d.problem.units, 0.02,
                      grid=d.problem.grid, noise_model="c37.118")
    kinds = [n.split("_")[0] for n in problem.variables]
    err, factors = {}, {}
    for adapt in (False, True):
        est = DAE(adapt_g=adapt, adapt_r=adapt).fit(problem)
        state, out = est.init_state(EventInfo.from_scenario(FAULT, "oracle")), []
        for z in Z[0]:
            state, x = est.step(state, z)
            out.append(x)
        err[adapt], factors[adapt] = summary(X, np.array(out)[None], problem.variables, kinds)["l2rel"], state["r_factor"]
    assert (factors[False] == 1.0).all()
    assert factors[True][:2].min() > 1.5 and factors[True][1] == factors[True][:3].max(), factors[True]
    assert factors[True][3] == 1.0  # no current channels: their factor stays at its prior
    assert err[True] < 0.7 * err[False], err


def test_the_balance_rows_redundancy_needs_only_the_factors_trailing_block():
    """_group_redundancy from row ``first`` on (the balance rows, when R's factors are not
    estimated) equals the full computation's sums for those groups, and both equal the diagonal
    of the explicit inverse of S."""
    import scipy.linalg

    rng = np.random.default_rng(3)
    m, first = 40, 15
    A = rng.normal(size=(m, m))
    S = A @ A.T + m * np.eye(m)
    L = scipy.linalg.cholesky(S, lower=True)
    a, W = rng.normal(size=m), rng.uniform(0.5, 2.0, m)
    group = np.concatenate([rng.integers(0, 4, first), np.full(m - first, 4)])
    use = rng.uniform(size=m) > 0.3
    num, den = DAE._group_redundancy(L, a, W, group, use)
    num_b, den_b = DAE._group_redundancy(L, a, W, group, use, first=first)
    assert np.isclose(num_b[4], num[4], rtol=1e-12) and np.isclose(den_b[4], den[4], rtol=1e-12)
    assert (num_b[:4] == 0).all() and (den_b[:4] == 0).all()
    tail = use & (group == 4)
    assert np.isclose(den[4], np.sum((W * np.diag(np.linalg.inv(S)))[tail]), rtol=1e-10)


def test_a_fault_nobody_told_of_does_not_move_the_balance_noise_estimate():
    """Told only the breaker operation: the frames with an injection on (the fault) and the one after
    leave the factor as it was, and those frames solve with at least the prior's noise."""
    X, Z, problem = _stream(ALL, PMUModel(error_model="c37.118"), 1.0, "c37.118")
    est = DAE(adapt_g=True).fit(problem)
    state = est.init_state(EventInfo.from_scenario(FAULT, "breakers"))
    lam, injection = [], []
    for z in Z[0]:
        state, _ = est.step(state, z)
        lam.append(state["g_factor"])
        injection.append(state["injection"])
    injection = np.array(injection)
    assert injection[21:26].all() and not injection[:21].any()  # the fault is on at frames 21 ... 25
    assert len(set(lam[20:27])) == 1 and lam[20] < 1.0  # unchanged from the frame before it to the one after
    assert lam[-1] != lam[20]  # and moving again once the network is quiet
    assert est.stream_failures(state) == []


def test_contract():
    check_estimator(DAE())


def test_the_disturbance_test_threshold_is_dist_factor_times_the_chi_square_point():
    """dist_factor: a frame is flagged where its innovations' chi-square passes dist_factor times the
    (1 - DIST_P) point of chi2(m), the EKF's rule with its own factor; the other rules stay the EKF's
    (while handling, after the first frame, for at most DIST_MAX_FRAMES in a row)."""
    from dsebench.estimators import dae, kalman

    point = kalman._chi2_point(1.0 - kalman.DIST_P, 3)
    st = {"handling": True, "k": 5, "disturbed": 0}
    assert DAE(dist_factor=2.0)._is_disturbed(st, 3.0 * point, 3)
    assert not DAE(dist_factor=4.0)._is_disturbed(st, 3.0 * point, 3)
    assert DAE()._is_disturbed(st, 2.1 * point, 3) and not DAE()._is_disturbed(st, 1.9 * point, 3)
    assert DAE().dist_factor == dae.DIST_TEST_FACTOR == 2.0
    assert not DAE(dist_factor=2.0)._is_disturbed(dict(st, disturbed=kalman.DIST_MAX_FRAMES), 3.0 * point, 3)
    assert not DAE(dist_factor=2.0)._is_disturbed(dict(st, handling=False), 3.0 * point, 3)


@pytest.mark.parametrize("param, value", [("q_g", 0.0), ("q_g", -1.0), ("huber_c", 0.0), ("iterations", 0),
                                          ("iterations", 1.5), ("v_prior", 0.0), ("hold_voltages", "yes"),
                                          ("current_error", -0.01), ("adapt_g", "yes"), ("adapt_r", 1),
                                          ("g_memory", 0.5), ("infer_fault", "yes"),
                                          ("search_lines", 1), ("dist_factor", 0.0), ("dist_factor", -2.0)])
def test_bad_hyperparameters_are_named(param, value):
    with pytest.raises(InvalidParameter, match=f"DAE: {param} must be"):
        DAE(**{param: value}).fit(check_data().problem)
