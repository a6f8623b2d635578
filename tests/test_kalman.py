"""EKF and UKF: exactness on a linear system, Jacobians, tracking, observability, dropouts, divergence."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from dsebench.bench.metrics import summary
from dsebench.estimators.base import Problem
from dsebench.estimators.events import EventInfo
from dsebench.estimators.grid_process import GridProcess
from dsebench.estimators.dae import DAE
from dsebench.estimators.kalman import EKF, UKF
from dsebench.estimators.kalman_core import BatchUKF, ekf_predict, ekf_update, guarded_sqrt, make_ekf, make_points
from dsebench.estimators.observability import analyse
from dsebench.estimators.testing import check_data, check_estimator
from dsebench.grid_models.perturb import misspecified_case
from dsebench.grid_models.pmu import PMUModel, channel_names, measure


def _linear_system(seed=0):
    rng = np.random.default_rng(seed)
    n, m = 4, 2
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    H = rng.standard_normal((m, n))
    Q = 0.01 * np.eye(n)
    R = 0.1 * np.eye(m)
    x, zs = np.zeros(n), []
    for _ in range(30):
        x = F @ x + rng.multivariate_normal(np.zeros(n), Q)
        zs.append(H @ x + rng.multivariate_normal(np.zeros(m), R))
    return F, H, Q, R, zs


def test_ekf_and_ukf_equal_the_exact_kalman_filter_on_a_linear_system():
    F, H, Q, R, zs = _linear_system()
    n, m = F.shape[0], H.shape[0]
    kf = KalmanFilter(n, m)
    kf.F, kf.H, kf.Q, kf.R, kf.P = F, H, Q, R, np.eye(n)
    ekf = make_ekf(n, m)
    ekf.x, ekf.P = np.zeros(n), np.eye(n)
    ukf = BatchUKF(n, m, 1.0, fx_batch=lambda s, dt: s @ F.T, hx_batch=lambda s: s @ H.T,
                   points=make_points(n, alpha=0.5))
    ukf.Q, ukf.R, ukf.P = Q, R, np.eye(n)
    for z in zs:
        kf.predict()
        kf.update(z)
        ekf_predict(ekf, F @ ekf.x, F, Q)
        ekf_update(ekf, z, H, H @ ekf.x, R)
        ukf.predict()
        ukf.update(z, UT=ukf._ut)
        for other in (ekf, ukf):
            np.testing.assert_allclose(other.x, kf.x.ravel(), atol=1e-9)
            np.testing.assert_allclose(other.P, kf.P, atol=1e-9)


def test_guarded_sqrt_survives_near_singular_covariance():
    v = np.random.default_rng(1).standard_normal((6, 2))
    P = v @ v.T  # rank 2: plain Cholesky fails
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P)
    U = guarded_sqrt(P)
    np.testing.assert_allclose(U.T @ U, P, atol=1e-8)


@pytest.fixture(scope="module")
def proc():
    d = check_data()
    return GridProcess(d.problem.grid, (16, 39), 0.02, 2, 0.05, d.test.events[0])


def test_jacobians_forward_central_and_propagation_agree(proc):
    y = proc.y0()
    y = y + 1e-3 * np.random.default_rng(2).standard_normal(len(y)) * np.abs(y).clip(1e-2)
    ctx = proc.ctx_after(0.0)
    A = proc.jacobian_rhs(y, ctx)  # forward differences
    eps = 1e-6 * (1 + np.abs(y))
    A_central = ((proc.rhs(y[None] + np.diag(eps), ctx) - proc.rhs(y[None] - np.diag(eps), ctx))
                 / (2 * eps[:, None])).T
    assert np.abs(A - A_central).max() < 1e-4 * np.abs(A).max()
    # H: forward differences in the EMF and lag states only; every other column is zero
    H = proc.jacobian_measure(y, 0.5)
    H_central = ((proc.measure(y[None] + np.diag(eps), 0.5) - proc.measure(y[None] - np.diag(eps), 0.5))
                 / (2 * eps[:, None])).T
    assert np.abs(H - H_central).max() < 1e-4 * np.abs(H).max()
    F = proc.transition(y, 0.0, 0.02)
    d = 1e-6 * np.random.default_rng(3).standard_normal(len(y))
    step = proc.propagate(np.stack([y + d, y - d]), 0.0, 0.02)
    # F is the linearisation at the start of the frame; along the 20 ms the Jacobian drifts a little
    np.testing.assert_allclose((step[0] - step[1]) / 2, F @ d, atol=1e-2 * np.abs(F @ d).max())



@pytest.mark.parametrize("inward", [False, True])
def test_jacobian_of_a_state_within_eps_of_its_limit(proc, inward):
    """A governor valve a few 1e-9 above its lower limit (as after a load rejection, where the paper
    data set's EKF diverged): a central difference steps across the limit and its gate switches,
    d/(2 eps) ~ 5e3/s. Moving out it is held (row 0); moving in, the slope is one-sided, inside."""
    m = proc.m
    j = np.arange(proc.n)[m.sl["p1"]][0]
    y = proc.y0()
    y[j] = m.controller("TGOV1").VMIN[0] + 3e-9
    # the valve's derivative is (P0 - dw/R - p1)/T1: a speed of 1 +- 0.01 points it out or in
    y[m.sl["omega"].start] = 0.99 if inward else 1.01
    ctx = proc.ctx_after(0.0)
    f0 = proc.rhs(y[None], ctx)[0]
    assert (f0[j] > 0) == inward
    A = proc.jacobian_rhs(y, ctx)
    if inward:
        yj = y.copy()
        yj[j] += 1e-4
        slope = (proc.rhs(yj[None], ctx)[0] - f0) / 1e-4
        np.testing.assert_allclose(A[:, j], slope, atol=1e-3 * np.abs(slope).max())
        assert A[j, j] == pytest.approx(-1.0 / m.controller("TGOV1").T1[0], rel=1e-4)
    else:
        assert not A[j].any()
    F = proc.transition(y, 0.0, 0.02)
    assert np.abs(F[:, j]).max() < 2.0  # the valve's column of the frame map stays O(1)

def _all_pmus(alpha=0.01):
    d = check_data()
    layout = tuple(range(1, 40))
    names = list(d.problem.variables)
    Z, _ = measure(d.test.X, names, layout, PMUModel(alpha=alpha), seed=1)
    problem = Problem(layout, tuple(channel_names(layout)), d.problem.variables, d.problem.units, 0.02,
                      noise_alpha=alpha, grid=d.problem.grid)
    return d, problem, Z, [n.split("_")[0] for n in names]


@pytest.mark.parametrize("cls", [EKF, UKF])
def test_all_pmus_exact_model_tracks_a_fault(cls):
    """39 PMUs, exact model, 1 % noise: l2,rel below 0.2 % and the Delta-x variant below 5 %."""
    d, problem, Z, kinds = _all_pmus()
    est = cls().fit(problem)
    assert est.observability_["verdict"] != "unobservable"
    run = est.run_streams(Z[:1], d.test.events[:1])
    s = summary(d.test.X[:1], run.X, problem.variables, kinds)
    assert s["coverage"] == 1.0 and run.failures == [[]]
    assert s["l2rel"] < 0.2 and s["l2rel_dx"] < 5.0, s


def test_one_pmu_is_reported_and_the_run_completes():
    d = check_data()
    problem = d.problem.sub_problem((39,))
    assert analyse(problem.grid, (39,))["verdict"] in ("unobservable", "weakly observable")
    est = EKF().fit(problem)
    run = est.run_streams(d.test.Z[:1, :, 3:], d.test.events[:1])
    assert run.X.shape == (1, 101, 177)
    # the verdict belongs to the layout: reported once by layout_diagnostics, never as a per-scenario failure
    diag = est.layout_diagnostics()
    assert diag["obs_verdict"] in ("unobservable", "weakly observable") and diag["obs_rank"] <= diag["obs_n"]
    assert not [f for f in run.failures[0] if f["kind"] == "observability"]


@pytest.mark.parametrize("cls", [EKF, UKF])
def test_nan_measurement_is_skipped_predict_only(cls):
    d = check_data()
    est = cls().fit(d.problem, d.train)
    z = d.test.Z[0]
    state = est.init_state(d.test.events[0])
    for t in range(5):
        state, _ = est.step(state, z[t])
    y_prev, P_prev = state["y"].copy(), state["P"].copy()
    state, x_hat = est.step(state, np.full_like(z[5], np.nan))
    assert np.isfinite(x_hat).all()
    proc = state["proc"]
    if cls is EKF:  # the posterior is the prior: x = f(x), P = F P F' + Q
        np.testing.assert_allclose(state["y"], proc.propagate(y_prev[None], 0.08, 0.1)[0], atol=1e-12)
        F = proc.transition(y_prev, 0.08, 0.1)
        np.testing.assert_allclose(state["P"], F @ P_prev @ F.T + np.diag(est.q_**2), rtol=1e-6, atol=1e-14)
    assert len(state["nis"]) == 5  # no innovation was computed for the missing frame


def test_divergence_is_recorded_not_raised():
    d = check_data()
    est = EKF().fit(d.problem, d.train)
    z = d.test.Z[0].copy()
    z[40:, 0::3] *= 0.5  # the voltages halve: no state explains it
    run = est.run_streams(np.stack([z, d.test.Z[0]]), d.test.events[:1] * 2)
    X_hat, fails = run.X[0], [f for f in run.failures[0] if f["kind"] == "diverged"]
    assert fails and 0.8 <= fails[0]["t"] <= 2.0
    k = int(round(fails[0]["t"] / 0.02))
    assert np.isnan(X_hat[k:]).all() and np.isfinite(X_hat[:k]).all()
    # the failure travels with its stream: the next stream of the same estimator starts clean
    assert run.failures[1] == [] and np.isfinite(run.X[1]).all()
    np.testing.assert_array_equal(X_hat, est.estimate(z, d.test.events[0]))


def test_perturbed_model_and_unknown_topology_run():
    d = check_data()
    case = d.problem.grid.case
    wrong = misspecified_case(case, 0.05, seed=1)
    h = [r.params["H"] for r in case.dynamics if r.model == "GENROU"]
    h2 = [r.params["H"] for r in wrong.dynamics if r.model == "GENROU"]
    assert all(abs(b / a - 1) <= 0.05 for a, b in zip(h, h2)) and h != h2
    assert misspecified_case(case, 0.05, seed=1).dynamics == wrong.dynamics  # seeded
    unknown = EventInfo("none", d.test.events[0].outages)  # the pre-fault network throughout
    for est, told in ((EKF(model_error=0.05, model_seed=1), d.test.events[0]), (UKF(), unknown)):
        X_hat = est.fit(d.problem, d.train).estimate(d.test.Z[0], told)
        assert X_hat.shape == (101, 177)


@pytest.mark.parametrize("est", [EKF(), UKF()], ids=["EKF", "UKF"])
def test_contract(est):
    check_estimator(est)


def _unknown_fault_stream(noise_seed=0):
    """A bolted fault on 16-17 at 0.4 s, cleared by opening the line 0.12 s later, with C37.118 PMU errors."""
    from dsebench.grid_models.dynamics import Fault
    from dsebench.grid_models.simulate import Scenario, simulate

    d = check_data()
    sc = Scenario(fault=Fault(branch="16-17", location=0.4), t_fault=0.4, t_clear=0.52, trip=True)
    res = simulate(d.problem.grid, [sc, Scenario()], duration=2.0)
    X = res.full_state()
    Z, _ = measure(X, d.problem.variables, d.problem.layout, PMUModel(error_model="c37.118"), seed=noise_seed)
    problem = Problem(d.problem.layout, d.problem.channels, d.problem.variables, d.problem.units, 0.02,
                      grid=d.problem.grid, noise_model="c37.118")
    return d, sc, X, Z, problem


@pytest.mark.parametrize("cls", [EKF, UKF], ids=["EKF", "UKF"])
def test_disturbance_rules_carry_a_filter_through_a_fault_it_is_not_told_of(cls):
    d, sc, X, Z, problem = _unknown_fault_stream()
    told = EventInfo.from_scenario(sc, "breakers")
    kinds = list(d.problem.variables)
    err = {}
    for handling in (True, False):
        est = cls(disturbance_handling=handling).fit(problem, d.train)
        state = est.init_state(told)
        out, flagged = [], []
        for k, z in enumerate(Z[0]):
            state, x = est.step(state, z)
            out.append(x)
            if state["disturbed"]:
                flagged.append(k)
        err[handling] = summary(X[:1], np.array(out)[None], kinds, [k.split("_")[0] for k in kinds])
        if handling:
            # the chi-square test fires at the fault's first frame (0.42 s) and for a few frames after
            # clearing (0.52 s), while the state is still off; then the filter re-anchors
            assert flagged[0] == 21 and len(flagged) <= 15 and state["n_reanchored"] >= 1
            assert est.stream_failures(state) == []
    assert err[True]["coverage"] == 1.0
    assert err[True]["l2rel"] < err[False]["l2rel"] or err[False]["coverage"] < 1.0


def test_the_disturbance_test_stays_quiet_without_a_disturbance():
    d, sc, X, Z, problem = _unknown_fault_stream()
    est = EKF().fit(problem, d.train)
    state = est.init_state(EventInfo("none"))
    for z in Z[1]:  # the undisturbed scenario
        state, _ = est.step(state, z)
    assert state["n_disturbed"] == 0 and state["n_reanchored"] == 0
    # and told the fault (oracle), the rules do not run at all
    assert not est.init_state(EventInfo.from_scenario(sc, "oracle"))["handling"]


def test_observability_names_what_is_unobservable_and_agrees_with_the_trackers(andes_case):
    """npcc at every bus: the 29 dead TGOV1 x2 (T2 = T3) and the identical parallel units G54_1/G54_2
    are named and do not make the layout unobservable (the filters track it to 0.7 %); ieee39 with one
    PMU is unobservable in the machine states, with 39 PMUs observable."""
    from dsebench.estimators.observability import describe
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout

    andes_case("npcc/npcc.raw")
    npcc = load_case("npcc")
    res = analyse(GridModel(npcc), resolve_layout("A1", npcc))
    assert res["n_dead"] == 29 and res["dead_states"] == ["x2"] and ["G54_1", "G54_2"] in res["twins"]
    assert res["n_unobservable_outputs"] == 0 and res["verdict"] != "unobservable"
    assert "29 dead state(s) (x2" in describe(res) and "G54_1/G54_2" in describe(res)
    ieee = load_case("ieee39")
    one = analyse(GridModel(ieee), resolve_layout("A8", ieee))
    assert one["verdict"] == "unobservable" and one["n_unobservable_outputs"] > 0 and one["n_dead"] == 0
    assert analyse(GridModel(ieee), resolve_layout("A1", ieee))["verdict"] == "observable"


@pytest.mark.parametrize("cls", [EKF, UKF, DAE])
def test_an_angle_a_turn_off_is_reported_on_its_branch(cls):
    """An angle is defined modulo a turn. A filter whose unmeasured bus angle went round the other way
    through a fault, or whose rotor estimate slipped a pole, holds a state physically the same as one
    without the turn; its outputs must be the same too, not 360 degrees off for the rest of the record
    (docs/kalman.md, "Angles a turn off"). One PMU at bus 39: bus 1 is unmeasured."""
    d = check_data()
    problem = d.problem.sub_problem((39,))
    est = cls().fit(problem)
    z = d.test.Z[0, :, 3:]
    st, turned = est.init_state(d.test.events[0]), est.init_state(d.test.events[0])
    for t in range(8):  # two streams of the same data: the same state
        st, _ = est.step(st, z[t])
        turned, _ = est.step(turned, z[t])
    m = est.filter_model_
    turned["theta_out"][m.bus_pos[1]] += 2 * np.pi  # the reported angle of bus 1 a turn ahead,
    turned["zf"][m.bus_pos[1]] += 2 * np.pi  # and its output lag (for f) with it
    turned["y"][m.sl["delta"].start + 2] -= 2 * np.pi  # the third machine's rotor a pole behind
    for t in range(8, 11):
        st, out = est.step(st, z[t])
        turned, out_turned = est.step(turned, z[t])
        np.testing.assert_allclose(out_turned, out, rtol=0, atol=1e-6)  # rounding of sin, cos at a turn off
