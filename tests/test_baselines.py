"""Baselines (mean, linear), the SVD floor and the validation search (tuned)."""

import numpy as np
import pandas as pd
import pytest

from dsebench.bench.leaderboard import best_table, render, row_kind
from dsebench.bench.metrics import svd_floor, svd_projection
from dsebench.bench.suite import SuiteError, load_suite
from dsebench.estimators.base import InvalidParameter, Trajectories
from dsebench.estimators.baselines import Linear, Mean
from dsebench.estimators.lagwindow import mean_l2rel
from dsebench.estimators.shred import SDN, SHRED
from dsebench.estimators.svd import fit_basis
from dsebench.estimators.testing import check_data, parametrize_with_checks
from dsebench.estimators.kalman import EKF
from dsebench.estimators.residual import Residual
from dsebench.estimators.tuned import Tuned
from dsebench.grid_models.errors import DsebenchError

SMALL = dict(window_fraction=0.3, train_precision="fp32")  # (patience None: 10, never reached in these few epochs)


@parametrize_with_checks([Mean(), Linear(), Linear(lags=8, stride=3, energy=[0.99, 1.0], alpha=[0.0, 1e-3]),
                          Tuned(SDN(**SMALL), grid={"energy": [0.99, 1.0]}, budget={"epochs": [1, 2]}),
                          Residual(Linear(lags=8), SDN(epochs=1, **SMALL), folds=2)])
def test_contract(estimator, check):
    check(estimator)


def _flat(X):
    return X.reshape(-1, X.shape[-1])


def test_mean_scores_the_training_mean():
    d = check_data()
    est = Mean().fit(d.problem, d.train, d.val)
    assert np.allclose(est.estimate(d.test.Z[0]), _flat(d.train.X).mean(axis=0))


def test_linear_recovers_a_state_that_is_linear_in_the_window():
    """A state that is exactly a linear map of the current and a past frame is learned exactly
    (alpha = 0, no truncation), and the map survives streaming."""
    d = check_data()
    rng = np.random.default_rng(0)
    Z = np.concatenate([d.train.Z, d.val.Z, d.test.Z])
    A, B = rng.normal(size=(2, Z.shape[2], 7))
    past = np.concatenate([np.repeat(Z[:, :1], 4, axis=1), Z[:, :-4]], axis=1)  # frame t - 4, padded with the first
    X = 3.0 + Z @ A + past @ B
    n_tr, n_va = len(d.train.Z), len(d.val.Z)
    tr = Trajectories(Z[:n_tr], X[:n_tr])
    va = Trajectories(Z[n_tr:n_tr + n_va], X[n_tr:n_tr + n_va])
    te = Trajectories(Z[n_tr + n_va:], X[n_tr + n_va:])
    from dsebench.estimators.base import Problem

    p = d.problem
    problem = Problem(p.layout, p.channels, tuple(f"x{i}" for i in range(7)), ("p.u.",) * 7, p.dt)
    est = Linear(lags=5, stride=4, energy=1.0, alpha=0.0).fit(problem, tr, va)
    assert est.coef_.shape == (2 * Z.shape[2], 7)
    X_hat = est.estimate_many(te.Z)
    assert np.max(np.abs(X_hat - te.X)) < 1e-6 * np.max(np.abs(te.X))
    state = est.init_state()
    for t in range(10):
        state, x = est.step(state, te.Z[0, t])
    assert np.allclose(x, te.X[0, 9], rtol=1e-6, atol=1e-8)


def test_linear_chooses_alpha_and_eta_on_validation_only():
    d = check_data()
    est = Linear(energy=[0.99, 1.0], alpha=[1e-6, 1e-2, 10.0]).fit(d.problem, d.train, d.val)
    assert est.search_.shape == (6, 4)
    best = est.search_[np.argmin(est.search_[:, 3])]
    assert (est.alpha_, est.energy_) == (best[0], best[1])
    # the validation score of the chosen pair is what the fitted map scores on those windows
    again = Linear(energy=est.energy_, alpha=est.alpha_, val_windows=0).fit(d.problem, d.train, d.val)
    n, T = d.val.X.shape[:2]
    score = mean_l2rel(d.val.X.reshape(n * T, -1), again.estimate_many(d.val.Z).reshape(n * T, -1))
    if len(d.val.X.reshape(n * T, -1)) <= est.val_windows:
        assert score == pytest.approx(best[3], rel=1e-6)
    # a test set never enters: fitting with other test data changes nothing (there is no test argument)
    assert np.array_equal(est.coef_, Linear(energy=[0.99, 1.0], alpha=[1e-6, 1e-2, 10.0])
                          .fit(d.problem, d.train, d.val).coef_)


@pytest.mark.parametrize("est, param, text", [
    (Linear(energy=1.5), "energy", "(0, 1]"),
    (Linear(energy=[0.99, 0.0]), "energy", "(0, 1]"),
    (Linear(alpha=-1.0), "alpha", ">= 0"),
    (Linear(alpha=[1e-3, -1e-3]), "alpha", ">= 0"),
    (Linear(stride=0), "stride", ">= 1"),
    (SHRED(energy=0.0), "energy", "(0, 1]"),
    (SHRED(energy=1.01), "energy", "(0, 1]"),
])
def test_bad_hyperparameters_are_named(est, param, text):
    with pytest.raises(InvalidParameter) as exc:
        est.check_params()
    assert exc.value.param == param and text in str(exc.value)


@pytest.mark.parametrize("est", [Linear(lags=500), SHRED(lags=500, epochs=1)])
def test_a_lag_window_longer_than_a_scenario_is_refused(est):
    d = check_data()
    T = d.train.Z.shape[1]
    with pytest.raises(InvalidParameter, match=rf"lags = 500 frames is longer than the training scenarios \({T} "):
        est.fit(d.problem, d.train, d.val)
    assert SDN(lags=500, epochs=1, **SMALL).fit(d.problem, d.train, d.val).is_fitted()  # SDN reads one frame


def test_svd_floor_is_zero_at_the_rank_of_the_state():
    rng = np.random.default_rng(1)
    r = 4
    X = (rng.normal(size=(300, r)) @ rng.normal(size=(r, 15))).reshape(6, 50, 15) + rng.normal(size=15)
    names, kinds = [f"v{i}" for i in range(15)], ["V"] * 15
    eigen = fit_basis(X, 1.0).singular_values ** 2
    energy_r = float(np.cumsum(eigen)[r - 1] / eigen.sum())  # the energy at which rank r is kept
    at_r = svd_floor(X, X, min(energy_r, 1.0 - 1e-9), names, kinds)
    assert at_r["svd_rank"] == r and at_r["l2rel"] < 1e-10
    below = svd_floor(X, X, float(np.cumsum(eigen)[r - 2] / eigen.sum()), names, kinds)
    assert below["svd_rank"] == r - 1 and below["l2rel"] > 1e-3
    # eta = 1 is no truncation: the identity, also on states the basis never saw
    other = rng.normal(size=(2, 50, 15))
    proj, rank = svd_projection(X, other, 1.0)
    assert rank == 15 and np.allclose(proj, other)


def test_the_floor_bounds_shred_on_its_basis():
    """SHRED decodes to the same basis: its error on the test set is never below the floor."""
    d = check_data()
    est = SHRED(epochs=2, **SMALL).fit(d.problem, d.train, d.val)
    X_hat = est.estimate_many(d.test.Z)
    kinds = ["V"] * d.problem.n_vars
    floor = svd_floor(d.train.X, d.test.X, est.energy, d.problem.variables, kinds)
    assert floor["svd_rank"] == est.rank_
    from dsebench.bench.metrics import summary

    assert summary(d.test.X, X_hat, d.problem.variables, kinds)["l2rel"] >= floor["l2rel"]


def test_successive_halving_continues_runs_exactly_and_keeps_the_better_half():
    d = check_data()
    grid = {"energy": [0.99, 0.999, 0.9999, 1.0]}
    t = Tuned(SHRED(**SMALL), grid=grid, budget={"epochs": [1, 2, 3]}).fit(d.problem, d.train, d.val, seed=2)
    rungs = [s["params"]["epochs"] for s in t.search_]
    assert rungs == [1] * 4 + [2] * 2 + [3]  # 4 candidates, the better 2, the best
    first = sorted(t.search_[:4], key=lambda s: s["val_l2rel"])
    assert {s["params"]["energy"] for s in t.search_[4:6]} == {s["params"]["energy"] for s in first[:2]}
    assert t.best_params_ == t.search_[-1]["params"] and t.best_params_["epochs"] == 3
    fresh = SHRED(**SMALL, epochs=3, energy=t.best_params_["energy"]).fit(d.problem, d.train, d.val, seed=2)
    assert np.array_equal(fresh.estimate(d.test.Z[0]), t.estimate(d.test.Z[0]))  # staged = one run
    info = t.fit_info()
    assert info["search_evaluations"] == 7 and info["search_cpu_s"] > 0 and '"epochs": 3' in info["selected_params"]


def test_a_search_without_a_budget_fits_every_candidate():
    d = check_data()
    t = Tuned(Linear(), grid={"lags": [1, 5], "stride": [1, 2]}).fit(d.problem, d.train, d.val)
    assert len(t.search_) == 4
    assert t.search_[int(np.argmin([s["val_l2rel"] for s in t.search_]))]["params"] == t.best_params_


def test_a_cpu_budget_stops_the_search_and_compares_only_the_deepest_rung(monkeypatch):
    import types

    import dsebench.estimators.tuned as tuned

    clock = {"t": 0.0}  # every candidate's rung costs one CPU minute on this clock
    monkeypatch.setattr(tuned, "time", types.SimpleNamespace(process_time=lambda: clock["t"]))
    real = Tuned._train

    def train(self, *args):
        clock["t"] += 60.0
        return real(self, *args)

    monkeypatch.setattr(Tuned, "_train", train)
    d = check_data()
    t = Tuned(Linear(), grid={"lags": [1, 5], "stride": [1, 2]}, cpu_minutes=2.5).fit(d.problem, d.train, d.val)
    assert len(t.search_) == 3 and t.budget_exhausted_  # the third fit passed 2.5 minutes: no fourth
    assert t.best_params_ == min(t.search_, key=lambda s: s["val_l2rel"])["params"]
    info = t.fit_info()
    assert info["search_budget_cpu_s"] == 150.0 and info["search_budget_exhausted"] and info["search_cpu_s"] == 180.0
    clock["t"] = 0.0
    halving = Tuned(SDN(**SMALL), grid={"energy": [0.99, 0.999, 0.9999, 1.0]}, budget={"epochs": [1, 2, 3]},
                    cpu_minutes=5).fit(d.problem, d.train, d.val, seed=2)
    # 4 candidates at 1 epoch, then the budget allows one at 2 epochs: it alone is at the deepest rung
    assert [s["params"]["epochs"] for s in halving.search_] == [1, 1, 1, 1, 2]
    assert halving.best_params_ == halving.search_[-1]["params"] and halving.budget_exhausted_
    clock["t"] = 0.0
    free = Tuned(Linear(), grid={"lags": [1, 5]}).fit(d.problem, d.train, d.val)
    assert not free.budget_exhausted_ and np.isnan(free.fit_info()["search_budget_cpu_s"])


def test_a_search_needs_validation_data_and_valid_candidates():
    d = check_data()
    with pytest.raises(DsebenchError, match="needs val"):
        Tuned(Linear(), grid={"lags": [1, 5]}).fit(d.problem, d.train, None)
    for bad, param in ((dict(grid={"energy": [0.99, 2.0]}), "grid.energy"), (dict(grid={"nope": [1]}), "grid.nope"),
                       (dict(grid={"energy": [0.9]}, budget={"epochs": [3, 1]}), "budget.epochs"),
                       (dict(grid={"energy": [0.9]}, keep=0), "keep"), (dict(grid={}), "grid"),
                       (dict(grid={"energy": [0.9]}, cpu_minutes=0), "cpu_minutes"),
                       (dict(grid={"energy": [0.9]}, cpu_minutes="10"), "cpu_minutes"),
                       # the search's cap is its last rung: below the patience, early stopping never ends it
                       (dict(grid={"energy": [0.9]}, budget={"epochs": [2, 4]}), "estimator.params.patience")):
        with pytest.raises(InvalidParameter) as exc:
            Tuned(SHRED(patience=6), **bad).check_params()
        assert exc.value.param == param
    # a rung below the patience is a stage of the run to the last rung, not a cap
    Tuned(SHRED(patience=6), grid={"energy": [0.9]}, budget={"epochs": [2, 6]}).check_params()
    with pytest.raises(InvalidParameter, match="patience = 6 is above the cap epochs = 2"):
        SHRED(epochs=2, patience=6).check_params()  # unless the estimator trains it in one fit


def test_suite_names_a_bad_search_by_its_key(tmp_path):
    base = load_suite("smoke").path.read_text()
    bad = base.replace("grid = { energy = [0.99, 1.0] }", "grid = { energy = [0.99, 1.5] }", 1)
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    with pytest.raises(SuiteError, match=r"estimators\[\d+\]\.params\.grid\.energy.*\(0, 1\]"):
        load_suite(str(path))
    path.write_text(base.replace('estimator = { name = "shred", params', 'estimator = { name = "nope", params', 1))
    with pytest.raises(SuiteError, match=r"params\.estimator\.name.*unknown estimator 'nope'"):
        load_suite(str(path))


def _rows():
    rows = []
    for est, name, m, ev, a5, a8 in [("SHRED", "shred", 0.0, "oracle", 1.5, 2.0), ("EKF", "ekf", 0.0, "oracle", 0.1, 0.2),
                                     ("Linear", "linear", 0.0, "oracle", 1.2, 2.5),
                                     ("SVD floor (η = 0.99)", "svd_floor", 0.0, "oracle", 0.7, 0.7),
                                     ("SHRED", "shred", 0.05, "breakers", 1.6, 2.1),
                                     ("EKF", "ekf", 0.05, "breakers", 1.0, 3.0),
                                     ("Linear", "linear", 0.05, "breakers", 1.4, 2.6)]:
        for lay, v, k in (("A5", a5, 5), ("A8", a8, 1)):
            rows.append({"estimator": est, "estimator_name": name, "layout": lay, "l2rel": v, "l2rel_dx": v,
                         "mismatch": m, "events": ev, "noise": 0.0, "noise_model": "", "dropout": 0.0, "seed": 0,
                         "status": "ok", "n_pmus": k, "n_test_scenarios": 20, "diverged": 0, "diverged_share": 0.0,
                         "lost_track": 0, "latency_p50_ms": 0.1, "latency_p99_ms": 0.2, "fit_s": 1.0,
                         "dataset_hash": "abc", "uses_grid_model": name == "ekf"})
    return pd.DataFrame(rows)


def test_rows_are_labelled_and_the_best_deployable_excludes_floors_and_references():
    df = _rows()
    kinds = {(r["estimator"], r["mismatch"]): row_kind(r) for _, r in df.iterrows()}
    assert kinds[("EKF", 0.0)] == "reference" and kinds[("EKF", 0.05)] == "estimator"
    assert kinds[("SVD floor (η = 0.99)", 0.0)] == "floor" and kinds[("Linear", 0.0)] == "baseline"
    best = dict(best_table(df))
    paper = next(v for k, v in best.items() if "paper's world" in k)
    real = next(v for k, v in best.items() if "real grid" in k)
    # paper's world: the EKF knows the model and the fault (a reference), the floor is not an estimator
    cells = lambda table: [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()[2:]]  # noqa: E731
    assert cells(paper)[0] == ["A5", "Linear", "1.200", "1.200", "Linear is best; next SHRED +25.0 %"]
    assert cells(real) == [["A5", "EKF", "1.000", "1.400", "-28.6 %"], ["A8", "SHRED", "2.100", "2.600", "-19.2 %"]]
    md = render(df, "t", "dsebench run t")
    assert "EKF (model and events known)" in md and "*SVD floor (η = 0.99): floor, not an estimator*" in md
    assert "Linear (baseline)" in md


def test_a_board_with_rows_from_two_commits_names_both():
    df = _rows()
    df["env_commit"], df["env_dirty"] = "aaa", False
    df.loc[df["estimator_name"] == "linear", "env_commit"] = "bbb"
    footer = render(df, "t", "dsebench run t").split("---")[-1]
    assert "Cells from commits `aaa`: SHRED, EKF, SVD floor (η = 0.99); `bbb`: Linear" in footer
    # the commits in the same order whatever the rows' order: the one with the most cells first
    flipped = render(df.iloc[::-1].reset_index(drop=True), "t", "dsebench run t").split("---")[-1]
    assert flipped.index("`aaa`") < flipped.index("`bbb`")


def test_a_rebuilt_board_lists_estimators_in_the_suites_order():
    from dsebench.bench.report import _in_suite_order

    df = pd.DataFrame({"estimator": ["Mean", "SVD floor (η = 1)", "EKF", "Linear", "SHRED"]})
    assert _in_suite_order(df, "smoke")["estimator"].tolist() == ["SHRED", "EKF", "Linear", "Mean",
                                                                  "SVD floor (η = 1)"]
    assert _in_suite_order(df, "not-a-suite")["estimator"].tolist() == df["estimator"].tolist()


def test_residual_adds_a_correction_trained_on_the_out_of_fold_residual_of_its_base():
    d = check_data()
    correction = SDN(epochs=1, **SMALL)
    r = Residual(Linear(lags=8), correction, folds=2).fit(d.problem, d.train, d.val, seed=1)
    np.testing.assert_array_equal(r.estimate_many(d.test.Z),
                                  r.base_.estimate_many(d.test.Z) + r.correction_.estimate_many(d.test.Z))
    alone = Linear(lags=8).fit(d.problem, d.train, d.val, seed=1)
    np.testing.assert_array_equal(r.base_.coef_, alone.coef_)  # the base as it is fitted on its own
    in_sample = Residual(Linear(lags=8), correction, folds=1).fit(d.problem, d.train, d.val, seed=1)
    # out of fold, the base leaves the larger residual that it leaves on unseen scenarios
    assert r.residual_scale_.mean() > in_sample.residual_scale_.mean()
    info = r.fit_info()
    assert info["epochs_run"] == 1 and info["fit_cpu_s"] > info["base_cpu_s"] > 0 and "base_svd_rank" in info
    for bad, param in ((dict(folds=0), "folds"), (dict(base=EKF()), "base"),
                       (dict(correction=SDN(epochs=2, patience=5)), "correction.params.patience")):
        with pytest.raises(InvalidParameter) as exc:
            Residual(**bad).check_params()
        assert exc.value.param == param
