"""Lost track and time to recover (dsebench.bench.metrics.recovery), on synthetic records."""


import numpy as np
import pytest

from dsebench.bench.metrics import LOST_RATIO, noise_floor, recovery

DT = 0.01
T, C = 60, 10  # frames, first post-clearing frame


def record(n=3, n_vars=5, returns=False, seed=0):
    """Truth: constant pre-fault state, a step disturbance from frame C (decaying back if returns)."""
    rng = np.random.default_rng(seed)
    x_pre = 1 + rng.random((n, 1, n_vars))
    t = np.arange(T)[None, :, None]
    amp = 0.1 + rng.random((n, 1, n_vars))
    shape = np.where(t >= C, np.exp(-(t - C) / 5.0) if returns else 1.0 + 0.2 * np.sin(0.3 * (t - C)), 0.0)
    return x_pre + amp * shape, np.full(n, C)


def test_truth_as_estimate_recovers_at_once():
    X, c = record()
    out = recovery(X, X.copy(), c, DT)
    ps = out["per_scenario"]
    assert (ps["time_to_recover_s"] == 0).all() and (ps["ratio"] == 0).all()
    assert not ps["lost_track"].any() and not ps["diverged"].any()
    assert out["lost_track"] == 0 and out["lost_track_share"] == 0.0
    assert out["recovered_share"] == 1.0 and out["recover_median_s"] == 0.0 and out["recover_p90_s"] == 0.0


def test_holding_pre_fault_state_is_ratio_one_lost_and_never_recovers():
    X, c = record()
    hold = np.broadcast_to(X[:, :1, :], X.shape).copy()
    out = recovery(X, hold, c, DT)
    ps = out["per_scenario"]
    assert (ps["ratio"] == 1.0).all()  # exactly
    assert ps["lost_track"].all() and out["lost_track"] == 3  # a frozen estimate has lost the system
    assert np.isposinf(ps["time_to_recover_s"]).all()
    assert out["recovered_share"] == 0.0 and np.isposinf(out["recover_median_s"]) and np.isposinf(out["recover_p90_s"])


@pytest.mark.parametrize("k", [1, 7, 30])
def test_exact_after_k_frames_recovers_in_k_dt(k):
    X, c = record()
    X_hat = X.copy()
    X_hat[:, C:C + k, :] += 5.0  # a large error in the first k post-clearing frames
    X_hat[:, :C, :] -= 3.0  # pre-clearing errors do not count
    out = recovery(X, X_hat, c, DT)
    assert out["per_scenario"]["time_to_recover_s"] == pytest.approx(np.full(3, k * DT))
    assert out["recover_median_s"] == pytest.approx(k * DT)


def test_per_scenario_clear_frame_and_last_frame_rules():
    X, _ = record(n=2)
    c = np.array([5, 20])
    X_hat = X.copy()
    X_hat[0, 5:8] += 1.0  # scenario 0: 3 bad frames from its clearing frame 5
    X_hat[1, :T - 1] += 1.0  # scenario 1: in the band only at the last frame
    ttr = recovery(X, X_hat, c, DT)["per_scenario"]["time_to_recover_s"]
    assert ttr[0] == pytest.approx(3 * DT) and ttr[1] == pytest.approx((T - 1 - 20) * DT)
    X_hat[1, T - 1] += 1.0  # out of the band at the last frame: never recovers
    assert np.isposinf(recovery(X, X_hat, c, DT)["per_scenario"]["time_to_recover_s"][1])


def test_worse_than_holding_is_lost_track():
    X, c = record()
    x_pre = X[:, :1, :]
    X_hat = x_pre - 2 * (X - x_pre)  # twice the disturbance, opposite sign: r = 3
    X_hat[1] = X[1]  # scenario 1 tracks perfectly
    out = recovery(X, X_hat, c, DT)
    ps = out["per_scenario"]
    assert ps["ratio"][[0, 2]] == pytest.approx([3.0, 3.0]) and ps["ratio"][1] == 0.0
    assert ps["lost_track"].tolist() == [True, False, True]
    assert out["lost_track"] == 2 and out["lost_track_share"] == pytest.approx(2 / 3)


def test_lost_track_uses_the_median_over_variables():
    X, c = record(n=1, n_vars=5)
    x_pre = X[:, :1, :]
    X_hat = X.copy()
    X_hat[..., :2] = (x_pre - 2 * (X - x_pre))[..., :2]  # 2 of 5 variables far off: median r = 0
    assert not recovery(X, X_hat, c, DT)["per_scenario"]["lost_track"][0]
    X_hat[..., :3] = (x_pre - 2 * (X - x_pre))[..., :3]  # 3 of 5: median r = 3
    assert recovery(X, X_hat, c, DT)["per_scenario"]["lost_track"][0]


def test_undisturbed_variables_are_skipped():
    X, c = record(n=1, n_vars=4)
    X[..., 3] = X[:, :1, 3]  # variable 3 never moves
    X_hat = X.copy()
    X_hat[..., 3] += 1.0  # a huge relative error on it would dominate if it were scored
    X_hat[..., 2] += 1.0
    out = recovery(X, X_hat, c, DT)
    assert out["per_scenario"]["ratio"][0] == 0.0 and out["per_scenario"]["time_to_recover_s"][0] == 0.0


def test_nan_scenario_is_diverged_not_lost():
    X, c = record()
    X_hat = X.copy()
    X_hat[0, 40:] = np.nan  # diverged after clearing
    X_hat[1, :C] = np.nan  # NaN only before clearing: not a divergence
    X_hat[2, C:C + 4] += 0.2  # out of the band for 4 frames, but r < LOST_RATIO: recovers, not lost
    out = recovery(X, X_hat, c, DT)
    ps = out["per_scenario"]
    assert 0 < ps["ratio"][2] < LOST_RATIO
    assert ps["diverged"].tolist() == [True, False, False]
    assert not ps["lost_track"][0] and np.isnan(ps["time_to_recover_s"][0]) and np.isnan(ps["ratio"][0])
    assert ps["time_to_recover_s"][1:] == pytest.approx([0.0, 4 * DT])
    assert out["recovered_share"] == 1.0 and out["n_scored"] == 2
    assert out["recover_median_s"] == pytest.approx(2 * DT)  # median over the 2 non-diverged only
    assert out["lost_track_share"] == 0.0


def test_band_parameter_is_respected():
    X, c = record(n=1, n_vars=3)
    s = np.sqrt(np.mean((X[:, C:] - X[:, :1]) ** 2, axis=1))  # (1, V) RMS disturbance
    X_hat = X.copy()
    X_hat[:, C:C + 5] += 0.3 * s  # e = 0.3 for 5 frames
    X_hat[:, C + 5:C + 9] += 0.15 * s  # then e = 0.15 for 4 frames, then exact
    ttr = lambda band: recovery(X, X_hat, c, DT, band=band)["per_scenario"]["time_to_recover_s"][0]
    assert ttr(0.1) == pytest.approx(9 * DT)
    assert ttr(0.2) == pytest.approx(5 * DT)
    assert ttr(0.5) == 0.0


def test_summaries_with_inf_and_p90():
    X, c = record(n=4)
    X_hat = X.copy()
    X_hat[0, C:C + 2] += 5.0
    X_hat[1, C:C + 4] += 5.0
    X_hat[2:] = X[2:, :1]  # held: never recovers
    out = recovery(X, X_hat, c, DT)
    assert out["recovered_share"] == 0.5
    assert np.isposinf(out["recover_median_s"]) and np.isposinf(out["recover_p90_s"])
    X_hat[3] = X[3]
    out = recovery(X, X_hat, c, DT)  # times 2, 4, inf, 0 frames
    assert out["recover_median_s"] == pytest.approx(3 * DT) and np.isposinf(out["recover_p90_s"])


def test_bad_inputs():
    X, c = record()
    with pytest.raises(ValueError):
        recovery(X, X[:, :5], c, DT)
    with pytest.raises(ValueError):
        recovery(X, X, np.full(3, T), DT)
    with pytest.raises(ValueError):
        recovery(X, X, c[:2], DT)
    with pytest.raises(ValueError):
        recovery(X, X, c.astype(float), DT)


def test_a_benchmark_sized_record():
    """A cell's record (20 scenarios x 500 frames x 177 variables) with one stopped filter. (Its
    speed is a benchmark's business, not a test's: a timed assertion fails on a loaded machine.)"""
    rng = np.random.default_rng(1)
    X = 1 + 0.1 * rng.standard_normal((20, 500, 177))
    X_hat = X + 0.01 * rng.standard_normal(X.shape)
    X_hat[3, 300:] = np.nan
    c = rng.integers(10, 60, 20)
    out = recovery(X, X_hat, c, DT)
    assert out["per_scenario"]["diverged"].sum() == 1


def test_band_edge_counts_as_inside():
    """e(t) <= band is inside: a disturbance of +-1 (RMS exactly 1) with an error of exactly 0.125."""
    X = np.zeros((1, T, 2))
    X[0, C:, :] = np.where(np.arange(T - C) % 2, 1.0, -1.0)[:, None]
    X_hat = X.copy()
    X_hat[0, C:C + 3] += 0.5
    X_hat[0, C + 3:] += 0.125
    ttr = lambda band: recovery(X, X_hat, np.array([C]), DT, band=band)["per_scenario"]["time_to_recover_s"][0]
    assert ttr(0.125) == pytest.approx(3 * DT)
    assert np.isposinf(ttr(0.124))


def test_round_off_motion_is_below_the_floor():
    X, c = record(n=1, n_vars=3)
    X[..., 1:] = X[:, :1, 1:] + 1e-13 * np.sin(np.arange(T))[None, :, None]  # move by round-off only
    X_hat = X.copy()
    X_hat[..., 1:] = X[:, :1, 1:] + 1e-11  # huge relative to that "disturbance", irrelevant in fact
    out = recovery(X, X_hat, c, DT)["per_scenario"]  # only variable 0 is scored, and it is exact
    assert out["ratio"][0] == 0.0 and out["time_to_recover_s"][0] == 0.0 and not out["lost_track"][0]


def test_a_disturbance_within_the_noise_floor_is_scored_not_flagged():
    X, c = record(n=2, n_vars=3)
    X[1] = X[1, :1] + 1e-4 * (X[1] - X[1, :1])  # scenario 1 barely moves: within a 1e-3 floor
    rng = np.random.default_rng(3)
    X_hat = X + 5e-4 * rng.standard_normal(X.shape)  # errors at half the floor: noise, not a failure
    out = recovery(X, X_hat, c, DT, floor=np.full(3, 1e-3))
    ps = out["per_scenario"]
    assert out["n_scored"] == 2 and not ps["lost_track"].any()
    assert np.isnan(ps["ratio"][1]) and ps["time_to_recover_s"][1] == 0.0  # scored as tracking
    assert ps["ratio"][0] < 0.1
    # without the floor the same errors read as lost on the quiet scenario
    assert recovery(X, X_hat, c, DT)["per_scenario"]["lost_track"][1]


def test_noise_floor_follows_the_pmu_error_model():
    kinds = ["V", "theta", "f", "omega", "delta", "psifd"]
    plain, c37 = noise_floor(kinds), noise_floor(kinds, "c37.118", 60.0)
    assert plain.tolist() == [1e-3, 0.05, 1e-4, 1e-4, 0.05, 1e-3]
    eps = 0.01 / (3 * np.sqrt(2))
    assert c37[0] == pytest.approx(eps) and c37[1] == pytest.approx(np.degrees(eps)) and c37[4] == c37[1]
    assert c37[2] == 1e-4 and c37[5] == c37[0]  # the accuracy floor where it is larger than the model's f error


def _fault_records(case_name, duration):
    """Two line faults on a case and the oracle EKF's estimate of them (A5, C37.118 PMUs)."""
    from dsebench.estimators.base import Problem
    from dsebench.estimators.events import EventInfo
    from dsebench.estimators.kalman import EKF
    from dsebench.grid_models.dynamics import Fault, GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.layouts import resolve_layout
    from dsebench.grid_models.pmu import PMUModel, channel_names, measure
    from dsebench.grid_models.simulate import Scenario, simulate, variable_table

    case = load_case(case_name)
    model = GridModel(case)
    lines = [n for n, b in zip(model.branch_names, case.branches) if b.in_service and not b.transformer]
    scen = [Scenario(fault=Fault(branch=lines[k], location=0.4), t_fault=0.3, t_clear=0.4) for k in (0, len(lines) // 2)]
    X = simulate(model, scen, duration=duration).full_state()
    vt = variable_table(model)
    names, kinds = [v["name"] for v in vt], [v["kind"] for v in vt]
    layout = resolve_layout("A5", case)
    Z, _ = measure(X, names, layout, PMUModel(error_model="c37.118"), seed=1)
    problem = Problem(tuple(layout), tuple(channel_names(layout)), tuple(names), tuple(v["unit"] for v in vt), 0.02,
                      grid=model, noise_model="c37.118")
    run = EKF().fit(problem).run_streams(Z, [EventInfo.from_scenario(s, "oracle") for s in scen])
    clear = np.array([int(np.floor(s.t_clear / 0.02 + 1e-9)) + 1 for s in scen])
    return X, run.X, clear, noise_floor(kinds, "c37.118", float(case.frequency_hz))


@pytest.mark.parametrize("case_name", ["ieee39", "npcc"])
def test_the_rules_flag_a_frozen_estimate_and_not_the_oracle_filter(case_name, request):
    """On ieee39 and npcc alike: the EKF told the fault, with the exact model, is not flagged; an
    estimate frozen at the pre-fault state is lost and never recovers."""
    if case_name == "npcc":
        request.getfixturevalue("andes_case")("npcc/npcc.raw")  # skips where npcc's files are not installed
    X, ekf, clear, floor = _fault_records(case_name, 3.0 if case_name == "ieee39" else 2.0)
    tracked = recovery(X, ekf, clear, 0.02, floor=floor)
    assert tracked["lost_track"] == 0 and tracked["n_scored"] == 2, tracked["per_scenario"]
    assert np.nanmax(tracked["per_scenario"]["ratio"]) < LOST_RATIO
    frozen = recovery(X, np.repeat(X[:, :1], X.shape[1], axis=1), clear, 0.02, floor=floor)
    assert frozen["lost_track"] == 2 and frozen["recovered_share"] == 0.0
