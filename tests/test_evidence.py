"""Evidence a reader can trust: per-scenario scores, phases, intervals, paired tests, ties (issue 23)."""

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from dsebench.bench import stats
from dsebench.bench.evidence import Column, Evidence, settle
from dsebench.bench.leaderboard import metric_table, verdict
from dsebench.bench.metrics import (PHASES, check_phase, phase_frames, phase_masks, pooled, scenario_sums,
                                    scenario_table, summary)
from dsebench.grid_models.errors import DsebenchError

KINDS = ["V", "V", "theta", "omega", "delta", "f"]


def _data(n=6, T=60, seed=0):
    rng = np.random.default_rng(seed)
    X = 1 + 0.1 * rng.normal(size=(n, T, len(KINDS))).cumsum(axis=1)
    X_hat = X + 0.01 * rng.normal(size=X.shape)
    X_hat[1, 40:] = np.nan  # a diverged stream: its later samples are left out, as summary does
    return X, X_hat


def test_per_scenario_sums_aggregate_back_to_the_pooled_numbers():
    X, X_hat = _data()
    s = summary(X, X_hat, [f"v{j}" for j in range(len(KINDS))], KINDS)
    p = pooled(scenario_sums(X, X_hat), KINDS)
    for k in ("l2rel", "l2rel_dx", "l2rel_V", "l2rel_dx_theta", "l2rel_omega"):
        assert p[k] == pytest.approx(s[k], rel=1e-12), k
    # a resample of scenarios is the pool of those scenarios
    idx = np.array([[0, 0, 2, 3, 5, 5]])
    assert pooled(scenario_sums(X, X_hat), KINDS, idx)["l2rel"][0] == pytest.approx(
        summary(X[idx[0]], X_hat[idx[0]], list("abcdef"), KINDS)["l2rel"], rel=1e-12)


def test_the_runner_keeps_sums_that_give_each_cells_pooled_score(tmp_path):
    from dsebench.bench.runner import read_scenario_sums, scenario_scores, write_scenario_scores
    from dsebench.grid_models.dynamics import Fault
    from dsebench.grid_models.simulate import Scenario

    X, X_hat = _data()
    scen = [Scenario(fault=Fault(branch="16-17"), t_fault=0.2, t_clear=0.3 + 0.02 * i) for i in range(len(X))]
    table, sums, by_phase = scenario_scores(X, X_hat, KINDS, scen, np.arange(10, 16), 0.02)
    write_scenario_scores(tmp_path, "k1", {"estimator": "E"}, table, sums)
    back = read_scenario_sums(tmp_path, "k1")
    assert list(back["ids"]) == list(range(10, 16))
    assert pooled(back, list(back["kinds"]))["l2rel"] == pytest.approx(summary(X, X_hat, list("abcdef"), KINDS)["l2rel"],
                                                                       rel=1e-12)
    kept = pd.read_parquet(tmp_path / "scores" / "k1.parquet")
    assert set(kept["phase"]) == {"all", *PHASES} and (kept["key"] == "k1").all() and (kept["estimator"] == "E").all()
    assert set(by_phase) == {f"phase_l2rel{d}_{ph}" for ph in PHASES for d in ("", "_dx")}


def test_phase_boundaries_come_from_each_scenarios_fault_and_clearing_times():
    b = phase_frames([0.2, 0.5, None], [0.3, 0.58, None], 0.02, 200)
    # the first frame after the fault (0.2 s -> frame 11), after clearing (0.3 s -> 16), one second later (66)
    assert b.tolist() == [[11, 16, 66], [26, 30, 80], [200, 200, 200]]
    m = phase_masks(b, 200)
    assert m["pre_fault"][0].sum() == 11 and m["fault_on"][0].sum() == 5 and m["first_second"][0].sum() == 50
    assert m["settled"][0].sum() == 200 - 66 and m["pre_fault"][2].all()  # no fault: pre-fault throughout
    total = sum(m[ph].astype(int) for ph in PHASES)
    assert (total == 1).all()  # the phases partition the record
    X, X_hat = _data(n=3, T=200)
    t = scenario_table(X, X_hat, KINDS, b, [7, 8, 9])
    pre = t[t["phase"] == "pre_fault"]
    assert pre["l2rel_dx"].isna().all() and pre["l2rel"].notna().all()  # no disturbance before the fault
    assert t[(t["phase"] == "fault_on") & (t["scenario"] == 9)]["l2rel"].isna().all()  # no fault-on frame


def test_an_unknown_phase_and_too_few_resamples_are_clear_errors():
    with pytest.raises(ValueError, match="unknown phase 'during' .phases: all, pre_fault, fault_on"):
        check_phase("during")
    X, X_hat = _data()
    with pytest.raises(DsebenchError, match="at least 100 resamples, got 99"):
        stats.pooled_interval(scenario_sums(X, X_hat), KINDS, n_resamples=99)
    with pytest.raises(DsebenchError, match="an interval needs at least 5 scenarios, got 4"):
        stats.pooled_interval(scenario_sums(X[:4], X_hat[:4]), KINDS)


def test_the_bootstrap_interval_covers_a_known_value_at_about_its_nominal_rate():
    """One variable, x^2 = 1 per scenario, e^2 ~ Gamma: the pooled l2rel of a large pool tends to
    100 sqrt(E[e^2]); over 200 draws of 40 scenarios the 95 % interval covers it about 95 % of the time."""
    rng = np.random.default_rng(7)
    shape, scale = 4.0, 0.25
    truth = 100 * np.sqrt(shape * scale)
    hits = 0
    for draw in range(200):
        e2 = rng.gamma(shape, scale, size=(40, 1))
        sums = {"e2": e2, "x2": np.ones((40, 1)), "dx2": np.ones((40, 1)), "n": np.ones(40)}
        lo, hi = stats.pooled_interval(sums, ["V"], n_resamples=500, seed=draw)
        hits += lo <= truth <= hi
    assert 0.89 <= hits / 200 <= 0.99, hits


def test_the_interval_is_seeded_and_resamples_seeds_too():
    X, X_hat = _data(n=8)
    s = scenario_sums(X, X_hat)
    assert stats.pooled_interval(s, KINDS, seed=3) == stats.pooled_interval(s, KINDS, seed=3)
    other = scenario_sums(X, X + 0.02 * np.random.default_rng(1).normal(size=X.shape))
    lo, hi = stats.pooled_interval([s, other], KINDS, n_resamples=400, seed=1)
    assert lo < np.mean([pooled(s, KINDS)["l2rel"], pooled(other, KINDS)["l2rel"]]) < hi


def test_an_exact_estimate_has_the_interval_zero_to_zero_without_a_warning():
    import warnings

    X, _ = _data(n=8)
    s = scenario_sums(X, X.copy())  # no error anywhere: the SVD floor with its full basis
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert stats.pooled_interval(s, KINDS, seed=0) == (0.0, 0.0)
        assert stats.pooled_interval([s, s], KINDS, n_resamples=200, seed=0) == (0.0, 0.0)


def test_wilcoxon_and_holm_equal_scipys_and_a_hand_worked_example():
    rng = np.random.default_rng(2)
    a = rng.uniform(1, 2, 30)
    b = a * rng.uniform(0.85, 1.25, 30)
    c = stats.compare(a, b, n_resamples=500)
    assert c["p"] == sps.wilcoxon(a, b).pvalue
    assert c["wins"] == int((a < b).sum()) and c["losses"] == int((a > b).sum()) and c["n"] == 30
    assert c["ratio"] == pytest.approx(np.median(a / b)) and c["ratio_low"] <= c["ratio"] <= c["ratio_high"]
    # Holm by hand: sorted 0.01, 0.03, 0.04, 0.2 times 4, 3, 2, 1 -> 0.04, 0.09, 0.08 (raised to 0.09), 0.2
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.2]), [0.04, 0.09, 0.09, 0.2])
    assert stats.holm([0.5, 0.6]).tolist() == [1.0, 1.0]
    assert stats.wins_needed(20) == 15 and stats.wins_needed(68) == 43 and stats.wins_needed(5) is None


def _board(tied: bool):
    """Two estimators in one column of one world, with an Evidence that ties them or not."""
    rows = [dict(estimator=e, estimator_name=n, layout="A5", mismatch=0.05, events="breakers", simulator="dsebench",
                 noise=0.0, noise_model="", dropout=0.0, seed=0, status="ok", l2rel=v, key=k, uses_grid_model=False,
                 n_test_scenarios=20, dataset_hash="d")
            for e, n, v, k in (("Linear", "linear", 1.345, "k1"), ("SDN", "sdn", 1.418, "k2"))]
    df = pd.DataFrame(rows)
    from dsebench.bench.leaderboard import AXES, point_title

    title = point_title(dict(zip(AXES, (df.iloc[0][a] for a in AXES))))
    cmp = {"SDN": {"p": 0.3 if tied else 1e-4, "p_holm": 0.3 if tied else 1e-4, "n": 20, "wins": 9, "losses": 11,
                   "ratio": 1.05, "ratio_low": 0.98, "ratio_high": 1.1, "ties": 0}}
    col = Column({"Linear": 1.345, "SDN": 1.418}, "Linear", "SDN", ["Linear", "SDN"] if tied else ["Linear"],
                 cmp["SDN"]["p_holm"], versus_best=cmp, n=20)
    ev = Evidence({"k1": (1.2, 1.5), "k2": (1.3, 1.6)}, {(title, "A5"): col}, 2000, {title: 20})
    return df, ev


def test_a_board_with_a_tie_names_the_tie_and_bolds_no_winner():
    df, ev = _board(tied=True)
    (_, table), = metric_table(df, "l2rel", ev)
    assert "**" not in table.split("\n\n")[0] and "A5: Linear ≈ SDN" in table
    assert "1.345 [1.200, 1.500]" in table and "a sign test needs 15 wins of 20" in table
    lines = verdict(df, ev)
    assert any("Linear ≈ SDN 1.345 [1.200, 1.500]" in ln for ln in lines)
    assert any("SDN 1.418, p = 0.3" in ln for ln in lines)
    df, ev = _board(tied=False)
    (_, table), = metric_table(df, "l2rel", ev)
    assert "**1.345 [1.200, 1.500]**" in table and "≈" not in table
    assert any("**Linear** 1.345" in ln for ln in verdict(df, ev))


def test_a_row_better_in_most_scenarios_is_no_loser_to_the_pooled_best():
    """Linear's pooled mean is lower, but SDN is lower in 17 of 20 scenarios, significantly: the pool
    is decided by a few scenarios. Linear must not be bolded as beating SDN; the board says why."""
    df, ev = _board(tied=False)
    (col,) = ev.columns.values()
    col.versus_best["SDN"].update(wins=17, losses=3, ratio=0.8)
    settle(col)
    assert col.tied == ["Linear", "SDN"] and col.reversed == ["SDN"] and not col.wins
    (_, table), = metric_table(df, "l2rel", ev)
    assert "**" not in table.split("\n\n")[0]
    assert "SDN is lower than Linear in 17 of 20 scenarios (median ratio 0.800, p = 1e-04)" in table
    lines = verdict(df, ev)
    assert any("Linear ≈ SDN† 1.345" in ln for ln in lines)
    assert any("SDN 1.418, p = 1e-04, lower in 17 of 20" in ln for ln in lines)
    assert any(ln.startswith("†: lower than the first-named row") for ln in lines)
    # the same significance in the pooled direction is a win
    col.versus_best["SDN"].update(wins=3, losses=17, ratio=1.25)
    assert settle(col).tied == ["Linear"] and col.reversed == [] and col.wins


def test_a_phase_scores_only_the_variables_it_can_resolve():
    """Before the fault a slack-bus angle is exactly 0: its l2rel there is an error over round-off and
    would swamp the pre-fault mean; the phase leaves it out, "all" (the paper's pool) keeps it."""
    X, X_hat = _data(n=3, T=60)
    X[:, :11, 2] = 1e-13  # theta of the slack: 0 until the fault
    X_hat = X + 0.01 * np.random.default_rng(5).normal(size=X.shape)
    b = phase_frames([0.2] * 3, [0.3] * 3, 0.02, 60)
    pre = scenario_sums(X, X_hat, phase_masks(b, 60)["pre_fault"])
    assert pooled(pre, KINDS)["l2rel"] > 1e6 and pooled(pre, KINDS, phase=True)["l2rel"] < 10
    t = scenario_table(X, X_hat, KINDS, b, [0, 1, 2])
    assert t[t["phase"] == "pre_fault"]["l2rel"].max() < 10
    assert t[t["phase"] == "all"]["l2rel"].tolist() == pytest.approx(
        [summary(X[i:i + 1], X_hat[i:i + 1], list("abcdef"), KINDS)["l2rel"] for i in range(3)], rel=1e-12)


def test_the_summary_of_a_realistic_sized_board_fits_on_one_screen():
    """Eight worlds by eight layouts (the realistic suite's size): the board's Verdict section,
    its figures included, is at most 40 lines, and what follows it is under its own headings."""
    from dsebench.bench.leaderboard import AXES, point_title, render

    rows, columns, intervals = [], {}, {}
    layouts = [f"A{i}" for i in range(1, 9)]
    for w, (m, events) in enumerate([(m, e) for m in (0.0, 0.05, 0.1, 0.2) for e in ("breakers", "oracle")]):
        for lay in layouts:
            for e, n, v in (("Linear", "linear", 1.345), ("SDN", "sdn", 1.418)):
                key = f"{n}-{w}-{lay}"
                rows.append(dict(estimator=e, estimator_name=n, layout=lay, mismatch=m, events=events,
                                 simulator="dsebench", noise=0.0, noise_model="", dropout=0.0, seed=0, status="ok",
                                 l2rel=v, key=key, uses_grid_model=False, n_test_scenarios=68, dataset_hash="d"))
                intervals[key] = (v - 0.1, v + 0.1)
    df = pd.DataFrame(rows)
    titles = {point_title(dict(zip(AXES, (r[a] for a in AXES)))) for r in rows}
    cmp = {"SDN": {"p": 1e-4, "p_holm": 1e-4, "n": 68, "wins": 10, "losses": 58, "ratio": 1.05, "ratio_low": 1.01,
                   "ratio_high": 1.1, "ties": 0}}
    for t in titles:
        for lay in layouts:
            columns[(t, lay)] = settle(Column({"Linear": 1.345, "SDN": 1.418}, "Linear", "SDN", ["Linear"],
                                              1e-4, versus_best=dict(cmp), n=68))
    md = render(df, "realistic", "dsebench run realistic", plots=["realistic-error-vs-pmus.png",
                                                                  "realistic-distribution.png"],
                evidence=Evidence(intervals, columns, 2000, {t: 68 for t in titles})).splitlines()
    start = md.index("## Verdict")
    end = next(i for i in range(start + 1, len(md)) if md[i].startswith("## "))
    assert end - start <= 40, end - start
    assert md[end] == "## Worlds, rows and scores"
    assert any("realistic-distribution.png" in ln for ln in md[start:end])


def test_the_error_against_pmu_count_figure_is_drawn_only_where_a_count_is_one_layout(tmp_path):
    """A placement study (B1..B3, ten PMUs each) has no error-against-count curve: a point would be
    the mean of different placements. A PMU-count study has one."""
    from dsebench.bench.plots import error_vs_pmus

    def results(layouts):
        return pd.DataFrame([dict(estimator="Linear", estimator_name="linear", layout=lay, n_pmus=n, mismatch=0.0,
                                  events="oracle", simulator="dsebench", dropout=0.0, status="ok", l2rel=1.0 + 0.1 * n)
                             for lay, n in layouts])

    assert error_vs_pmus(results([("B1", 10), ("B2", 10), ("B1+B2+B3", 30)]), tmp_path / "b.png") is None
    assert not (tmp_path / "b.png").exists()
    out = error_vs_pmus(results([("A8", 1), ("A5", 5), ("A4", 10)]), tmp_path / "a.png")
    assert out is not None and out.exists()
