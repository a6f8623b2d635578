"""The estimator interface: contract suite on the built-ins, the docs' worked example, the registry."""

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dsebench.bench.runner import write_curve
from dsebench.estimators import registry, window_kernel
from dsebench.estimators.base import Estimator, InvalidParameter, NotFittedError, in_range
from dsebench.estimators.ensemble import Ensemble
from dsebench.estimators.baselines import Mean
from dsebench.estimators.kalman import EKF, UKF
from dsebench.estimators.learning import budget_bound
from dsebench.estimators.shred import SDN, SHRED, hold_fill, mean_l2rel, native_bf16, svd_rank
from dsebench.estimators.testing import check_data, check_estimator, parametrize_with_checks

FAST = dict(epochs=3, window_fraction=0.5, val_windows=0)


@parametrize_with_checks([
    SHRED(lags=6, **FAST),
    SDN(**FAST),
    Ensemble(members=[SDN(**FAST), SHRED(lags=4, **FAST)], layouts=[(16,), (39,)]),
    Ensemble(members=[SDN(**FAST), SDN(**FAST)]),
])
def test_builtin_contract(estimator, check):
    check(estimator)


def _doc_blocks():
    text = (Path(__file__).parents[1] / "docs" / "adding_an_estimator.md").read_text()
    return {lang: re.findall(rf"```{lang}\n(.*?)```", text, re.S) for lang in ("python", "toml", "sh")}


def test_worked_example_from_the_docs(tmp_path, tmp_path_factory):
    """The one-file estimator and its suite, written as the docs show them into an empty folder,
    and the docs' command run there as a new user would: no packaging, no install of the file."""
    import os
    import subprocess

    blocks = _doc_blocks()
    (tmp_path / "lstsq_estimator.py").write_text(blocks["python"][0])
    (tmp_path / "lstsq.toml").write_text(blocks["toml"][0])
    command = blocks["sh"][0].strip()
    assert command == "python lstsq_estimator.py && dsebench run lstsq.toml"
    env = {**os.environ, "DSEBENCH_DATA": str(tmp_path_factory.getbasetemp() / "datasets")}
    done = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    board = (tmp_path / "leaderboards" / "lstsq.md").read_text()
    assert "LSTSQ" in board and "Linear" in board
    import pandas as pd

    df = pd.read_parquet(tmp_path / "results" / "lstsq" / "results.parquet")
    mine = df[df["estimator"] == "LSTSQ"]
    assert len(mine) == 4 and (mine["status"] == "ok").all() and (mine["l2rel"] > 0).all()
    assert set(mine["estimator_name"]) == {"lstsq_estimator.py:LeastSquaresDecoder"}


def test_a_suite_names_an_estimator_by_file_or_module_and_errors_name_the_key(tmp_path):
    from dsebench.bench.suite import SuiteError, load_suite

    (tmp_path / "est").mkdir()
    (tmp_path / "est" / "mine.py").write_text(_doc_blocks()["python"][0]
                                              + "\nclass NotOne:\n    pass\n\nbroken = 1 / 1\n")
    (tmp_path / "bad.py").write_text("raise RuntimeError('fails on import')\n")
    base = _doc_blocks()["toml"][0].replace('name = "lstsq_estimator.py:LeastSquaresDecoder"', 'name = "{name}"')

    def load(name, params=True):
        p = tmp_path / "s.toml"
        p.write_text(base.replace("{name}", name).replace("" if params else "params = { ridge = 1e-6 }\n", ""))
        return load_suite(str(p))

    spec = load("est/mine.py:LeastSquaresDecoder").estimators[0]
    assert spec.target == f"{tmp_path / 'est' / 'mine.py'}:LeastSquaresDecoder" and len(spec.sources) == 1
    assert load("dsebench.estimators.baselines:Mean", params=False).estimators[0].target == ""
    for name, message in [("nothere.py:X", f"estimator 'nothere.py:X': file {tmp_path / 'nothere.py'} not found"),
                          ("est/mine.py:Missing", "has no class 'Missing'"),
                          ("est/mine.py:NotOne", "NotOne is not a subclass of dsebench.estimators.Estimator"),
                          ("bad.py:X", "failed to import: RuntimeError: fails on import"),
                          ("no_such_module:X", "failed to import: ModuleNotFoundError"),
                          ("lstsq", "unknown estimator 'lstsq'")]:
        with pytest.raises(SuiteError, match=re.escape("key 'estimators[0].name'")) as e:
            load(name)
        assert message in str(e.value), (name, str(e.value))
    # a wrong hyperparameter of a file's class is named like a built-in's
    p = tmp_path / "s.toml"
    p.write_text(base.replace("{name}", "est/mine.py:LeastSquaresDecoder").replace("ridge = 1e-6", "ridge = -1"))
    with pytest.raises(SuiteError, match=re.escape("key 'estimators[0].params.ridge'")):
        load_suite(str(p))


def test_a_class_that_overrides_fit_is_refused_with_what_to_override():
    with pytest.raises(TypeError, match=re.escape("Mine overrides fit(): override _fit(self, problem, train, val, "
                                                  "seed) instead")):
        class Mine(Estimator):
            def fit(self, problem, train=None, val=None, *, seed=0):
                return self

            def init_state(self, events=None):
                return None

            def step(self, state, z_t):
                return state, z_t


def test_contract_catches_a_broken_estimator():
    class Peeking(Estimator):  # uses the next frame: not causal
        name = "peek"

        def __init__(self):
            pass

        def _fit(self, problem, train, val, seed):
            self.W_ = np.zeros((problem.n_channels, problem.n_vars))

        def init_state(self, scenario=None):
            return None

        def step(self, state, z_t):
            return state, np.nan_to_num(z_t) @ self.W_

        def estimate(self, Z, scenario=None):
            Z = np.nan_to_num(np.asarray(Z))
            return np.roll(Z, -1, axis=0) @ self.W_ + np.roll(Z, -1, axis=0)[:, :1]

    with pytest.raises(AssertionError, match="Peeking fails check_step_loop_equals_estimate"):
        check_estimator(Peeking())


def test_svd_rank_and_hold_fill():
    assert svd_rank(np.array([90.0, 9.0, 0.9, 0.1]), 0.99) == 2
    assert svd_rank(np.array([90.0, 9.0, 0.9, 0.1]), 0.995) == 3
    assert svd_rank(np.array([90.0, 9.0, 0.9, 0.1]), 0.9) == 1
    z = np.array([[[np.nan, 1.0], [2.0, np.nan], [np.nan, np.nan], [3.0, 4.0]]])
    out = hold_fill(z, np.array([7.0, 8.0]))
    np.testing.assert_array_equal(out[0], [[7, 1], [2, 1], [2, 1], [3, 4]])


def test_shred_training_options_take_effect_and_are_seeded():
    d = check_data()
    z = d.test.Z[0]

    def fit(**options):
        return SHRED(lags=4, **FAST, train_precision="fp32", **options).fit(d.problem, d.train, d.val, seed=3)

    plain = fit()
    cosine = fit(lr_schedule="cosine")
    raw = fit(ema_decay=0.0)  # the raw weights only, no moving average
    np.testing.assert_array_equal(plain.estimate(z), fit().estimate(z))  # seeded: identical
    assert all(np.isfinite(e.estimate(z)).all() for e in (plain, cosine, raw))
    assert not np.array_equal(plain.estimate(z), cosine.estimate(z))
    # the same raw training either way; averaging adds the average's scores (columns 2, 3) beside it
    np.testing.assert_array_equal(raw.history_[:, 2:4], plain.history_[:, 4:])
    assert np.isnan(raw.history_[:, 4:]).all() and not np.allclose(plain.history_[:, 2:4], plain.history_[:, 4:])
    assert plain.fit_info()["train_precision"] == "fp32"


@pytest.mark.skipif(not native_bf16(), reason="this CPU trains in bf16 only emulated (no AVX512-BF16 or AMX): "
                                              "an explicit 'bf16' is refused here (test_explicit_bf16_is_refused...)")
def test_shred_bf16_training_is_seeded_and_differs_from_float32():
    d = check_data()
    z = d.test.Z[0]

    def fit(precision):
        return SHRED(lags=4, **FAST, train_precision=precision).fit(d.problem, d.train, d.val, seed=3)

    bf16 = fit("bf16")
    np.testing.assert_array_equal(bf16.estimate(z), fit("bf16").estimate(z))
    assert np.isfinite(bf16.estimate(z)).all() and not np.array_equal(fit("fp32").estimate(z), bf16.estimate(z))
    assert bf16.fit_info()["train_precision"] == "bf16"
    assert fit("auto").fit_info()["train_precision"] == "bf16"


# ---- a CPU without native bf16, played on every host (issue 22) ------------------------------------
@parametrize_with_checks([SHRED(lags=6, **FAST)])  # SDN and the ensembles train through the same code
def test_builtin_contract_without_native_bf16(estimator, check, no_native_bf16):
    check(estimator)


def test_auto_precision_trains_in_float32_without_native_bf16(no_native_bf16):
    d = check_data()
    z = d.test.Z[0]
    auto = SHRED(lags=4, **FAST).fit(d.problem, d.train, d.val, seed=3)
    fp32 = SHRED(lags=4, **FAST, train_precision="fp32").fit(d.problem, d.train, d.val, seed=3)
    np.testing.assert_array_equal(auto.estimate(z), fp32.estimate(z))
    assert auto.fit_info()["train_precision"] == "fp32"
    ens = Ensemble(members=[SDN(**FAST), SHRED(lags=4, **FAST)]).fit(d.problem, d.train, d.val)
    assert ens.fit_info()["train_precision"] == "fp32"


@pytest.mark.parametrize("cls", [SHRED, SDN])
def test_explicit_bf16_is_refused_before_training_without_native_bf16(cls, no_native_bf16, monkeypatch):
    d = check_data()
    est = cls(**FAST, train_precision="bf16")
    monkeypatch.setattr("dsebench.estimators.shred._Training.__init__", lambda *a: pytest.fail("no training may start"))
    for call in (est.check_params, lambda: est.fit(d.problem, d.train, d.val),
                 lambda: est.start_training(d.problem, d.train, d.val)):
        with pytest.raises(InvalidParameter, match="train_precision = 'bf16' needs native bfloat16, and this CPU "
                                                   "has neither AVX512-BF16 nor AMX; use 'auto'") as e:
            call()
        assert e.value.param == "train_precision"
    assert not est.is_fitted()


def test_saved_shred_keeps_its_training_precision(tmp_path):
    d = check_data()
    est = SHRED(lags=4, **FAST, train_precision="fp32").fit(d.problem, d.train, d.val)
    again = Estimator.load(est.save(tmp_path / "m"))
    assert again.fit_info()["train_precision"] == "fp32"


@pytest.mark.parametrize("bad", [dict(lr_schedule="linear"), dict(train_precision="fp16"), dict(select_on="mse"),
                                 dict(ema_decay=1.0), dict(ema_decay="0.99"),
                                 dict(ema_decay=True)])
def test_shred_rejects_unknown_training_options(bad):
    d = check_data()
    key = next(iter(bad))
    with pytest.raises(ValueError, match=key):
        SHRED(**FAST, **bad).fit(d.problem, d.train, d.val)


def test_in_range_refuses_bools_strings_and_nan():
    assert in_range(0.5, 0, 1) and in_range(np.float32(0.5), 0, 1) and in_range(np.int64(3), 1, integer=True)
    assert not in_range(True, 0, 1) and not in_range("0.5", 0, 1) and not in_range(float("nan"))
    assert not in_range(0, 0, 1, low_open=True) and not in_range(1, 0, 1, high_open=True) and in_range(1, 0, 1)
    assert not in_range(2.0, 1, integer=True)


@pytest.mark.parametrize("est, param", [
    (EKF(substeps=0), "substeps"), (UKF(alpha=2.0), "alpha"), (EKF(disturbance_handling="yes"), "disturbance_handling"),
    (Ensemble(members=[]), "members"), (Ensemble(members=[SDN(lr=-1.0)]), "members[0].params.lr"),
    (Ensemble(members=[SDN(), SDN()], layouts=[[16]]), "layouts"),
])
def test_check_params_names_the_hyperparameter(est, param):
    with pytest.raises(InvalidParameter) as info:
        est.check_params()
    assert info.value.param == param


def test_selection_score_is_the_benchmark_metric():
    from dsebench.bench.metrics import summary

    d = check_data()
    X = d.test.X
    X_hat = X + np.random.default_rng(0).normal(scale=0.01, size=X.shape) * np.abs(X).mean(axis=(0, 1))
    names = d.problem.variables
    expected = summary(X, X_hat, names, ["V"] * len(names))["l2rel"]
    assert mean_l2rel(X.reshape(-1, X.shape[2]), X_hat.reshape(-1, X.shape[2])) == pytest.approx(expected, rel=1e-12)


def test_shred_stops_validating_the_raw_weights_once_the_average_has_settled():
    d = check_data()
    # decay 0.5: a memory of 2 steps, so the raw weights are candidates for the first 10 steps
    # (2 steps per epoch on this data: 303 windows in batches of 256); given as numpy float32, as
    # a sweep over np.linspace or a loaded array would give it
    h = SHRED(lags=4, epochs=7, patience=7, window_fraction=0.5, ema_decay=np.float32(0.5),
              train_precision="fp32").fit(
        d.problem, d.train, d.val, seed=0).history_
    assert np.isfinite(h[:5, 4:]).all() and np.isnan(h[5:, 4:]).all()
    assert np.isfinite(h[:, 2:4]).all()


def _val_scores(est, d):
    """Validation loss (coefficient MSE) and mean l2rel of a fitted SHRED, over all windows."""
    import torch

    zv = torch.from_numpy(est._prepare_inputs(d.val.Z))
    yv = est._targets(d.val.X)
    n, T = d.val.Z.shape[:2]
    s, t = (torch.from_numpy(a) for a in np.divmod(np.arange(n * T), T))
    with torch.no_grad():
        pred = est.net_(zv[s[:, None], t[:, None] + torch.arange(est.lags)]).numpy()
    loss = np.mean(np.mean((pred - yv.reshape(n * T, -1)) ** 2, axis=1))
    return loss, mean_l2rel(d.val.X.reshape(n * T, -1), est._decode(pred.astype(np.float64)))


def test_shred_keeps_the_epoch_chosen_by_select_on():
    d = check_data()
    # a short, fast-moving training (lr 3e-3, raw weights) in which the two criteria pick different epochs
    fits = {sel: SHRED(lags=4, epochs=10, patience=10, window_fraction=0.5, lr=3e-3, ema_decay=0.0,
                       train_precision="fp32", select_on=sel).fit(d.problem, d.train, d.val, seed=2) for sel in ("l2rel", "loss")}
    h = fits["l2rel"].history_
    np.testing.assert_array_equal(h, fits["loss"].history_)  # the same training; only the kept epoch differs
    by_l2rel, by_loss = np.argmin(h[:, 3]), np.argmin(h[:, 2])
    assert by_l2rel != by_loss, "this seed no longer separates the two criteria: pick another"
    assert _val_scores(fits["l2rel"], d) == pytest.approx(tuple(h[by_l2rel, 2:4]), rel=1e-4)
    assert _val_scores(fits["loss"], d) == pytest.approx(tuple(h[by_loss, 2:4]), rel=1e-4)
    assert np.isnan(h[:, 4:]).all()  # no averaging: no second candidate


def test_shred_fit_details():
    d = check_data()
    # float32 training: the recorded validation losses are recomputed below to 1e-4
    est = SHRED(lags=5, epochs=4, patience=1, window_fraction=0.5, train_precision="fp32").fit(
        d.problem, d.train, d.val, seed=1)
    assert 1 <= est.rank_ <= 177 and est.basis_.shape == (177, est.rank_)
    np.testing.assert_allclose(est.basis_.T @ est.basis_, np.eye(est.rank_), atol=1e-10)
    h = est.history_
    assert h.shape[1] == 6 and len(h) <= 4
    # the restored weights are those of the best validation epoch (not the last), averaged or raw
    l2rel = np.stack([h[:, 3], h[:, 5]], axis=1)
    best, raw = np.unravel_index(np.argmin(l2rel), l2rel.shape)
    assert est.selected_ == {"epoch": best, "weights": "raw" if raw else "average"}
    assert _val_scores(est, d) == pytest.approx(tuple(h[best, [4, 5] if raw else [2, 3]]), rel=1e-4)
    # statistics come from the training split only
    np.testing.assert_allclose(est.x_mean_, d.train.X.reshape(-1, 177).mean(axis=0))


def test_budget_bound_flags_a_fit_cut_short_and_not_one_stopped_early(tmp_path):
    # the rule itself: at its cap with a new low in the last 10 % of epochs, and nothing else
    falling = np.linspace(2.0, 1.0, 20)
    assert budget_bound(falling, cap=20, stopped_early=False)
    assert not budget_bound(falling, cap=40, stopped_early=False)  # under its cap: early stopping ended it
    assert not budget_bound(falling, cap=20, stopped_early=True)
    flat_tail = np.r_[falling[:17], [1.2, 1.3, 1.25]]  # the low came before the last 2 epochs
    assert not budget_bound(flat_tail, cap=20, stopped_early=False)
    assert not budget_bound(np.full(5, np.nan), cap=5, stopped_early=False)  # no validation: not judged
    d = check_data()
    short = SDN(epochs=4, window_fraction=0.5, val_windows=0, train_precision="fp32").fit(
        d.problem, d.train, d.val, seed=0)
    early = SDN(epochs=60, patience=2, lr=1e-2, ema_decay=0.0, window_fraction=0.5, val_windows=0,
                train_precision="fp32").fit(d.problem, d.train, d.val, seed=0)
    for est, bound in ((short, True), (early, False)):
        curve, info = est.learning_curve(), est.fit_info()
        assert curve.budget_bound is bound and info["budget_bound"] is bound
        assert info["stopped_early"] is (not bound) and info["epochs_run"] == len(curve.epoch)
        assert np.all(np.diff(curve.cpu_s) > 0) and info["fit_cpu_s"] == curve.cpu_s[-1] > 0
        np.testing.assert_array_equal(curve.val_loss, est.history_[:, 2])
    assert len(early.history_) < 60 and early.fit_info()["epochs_cap"] == 60
    early.save(tmp_path / "early")  # the curve and the stopping reason survive a save
    again = Estimator.load(tmp_path / "early", None)
    assert again.fit_info() == early.fit_info()
    np.testing.assert_array_equal(again.learning_curve().cpu_s, early.learning_curve().cpu_s)
    assert Mean().fit(d.problem, d.train).learning_curve() is None  # nothing trains in epochs
    # an ensemble: one curve per member, kept by the runner in one file, its fits summed up
    ens = Ensemble(members=[short, early]).fit(d.problem, d.train, d.val, seed=0)
    info = ens.fit_info()
    assert info["budget_bound"] and info["members_budget_bound"] == 1 and not info["stopped_early"]
    assert info["epochs_cap"] == 60 and info["fit_cpu_s"] > 0
    write_curve(tmp_path, "ens", ens)
    kept = pd.read_csv(tmp_path / "curves" / "ens.csv")
    assert sorted(kept["member"].unique()) == [0, 1] and (kept[kept["member"] == 0]["budget_bound"]).all()


def test_window_kernel_tanh_is_within_a_few_float32_ulp():
    x = np.linspace(-20.0, 20.0, 400001).astype(np.float32)
    assert np.max(np.abs(window_kernel.tanh(x) - np.tanh(x.astype(np.float64)))) < 3e-7
    assert np.isnan(window_kernel.tanh(np.array([np.nan]))).all()  # not optimised into a number


def test_window_kernels_jitted_functions_are_cachable_across_processes():
    """numba keys a closure's on-disk cache entry by its pickled cells, and a jitted function among
    them pickles differently in every process: a kernel defined as a closure was compiled anew by
    every process (7-15 s). Module-level functions with no cells are found again."""
    from dsebench.estimators import window_kernel_jit

    for f in (window_kernel_jit.forward, window_kernel_jit.tanh_array, window_kernel_jit.tanh):
        assert f.py_func.__closure__ is None and f._cache.__class__.__name__ == "FunctionCache", f


@pytest.mark.parametrize("layers, sizes, recurrent", [(1, (16,), True), (2, (350, 400), True), (3, (), True),
                                                      (0, (350, 400), False)])
def test_window_kernel_equals_the_torch_network(layers, sizes, recurrent):
    """The numba streaming kernel against the torch module it was built from, on windows whose
    LSTM gates saturate and whose decoder ReLUs cut (weights scaled up from torch's init)."""
    import torch

    from dsebench.estimators.shred import _build_net, _window_kernel

    torch.manual_seed(0)
    lags, n_in = 7, 9
    net = _build_net(n_in, 11, lags, 32, max(layers, 1), sizes, 0.1, recurrent).eval()
    with torch.no_grad():
        for w in net.parameters():
            w.mul_(3.0)
    kernel = _window_kernel(net)
    rng = np.random.default_rng(0)
    for _ in range(5):
        window = (2.0 * rng.standard_normal((lags if recurrent else 1, n_in))).astype(np.float32)
        with torch.no_grad():
            ref = net(torch.from_numpy(window)[None]).numpy()[0]
        out = kernel(window)
        assert out.dtype == np.float32 and out.shape == ref.shape
        np.testing.assert_allclose(out, ref, rtol=0, atol=2e-5 * np.abs(ref).max())
    window[-1, 3] = np.nan  # a NaN reaches the output instead of vanishing in a ReLU or a clamp
    assert np.isnan(kernel(window)).all()


def test_not_fitted_message():
    with pytest.raises(NotFittedError, match="call fit"):
        SHRED().init_state()


def test_registry_lists_builtins_and_plugins(monkeypatch):
    class EP:
        def __init__(self, name, value):
            self.name, self.value, self.dist = name, value, None

    monkeypatch.setattr(registry, "entry_points", lambda group: [EP("lstsq", "dsebench.estimators.shred:SDN"),
                                                                 EP("broken", "no_such_module:X"),
                                                                 EP("shred", "no_such_module:Y")])
    entries = {e.name: e for e in registry.check_all()}
    assert {"shred", "sdn", "ensemble", "lstsq", "broken"} <= set(entries)
    assert entries["shred"].origin == "built-in" and entries["shred"].error is None  # not shadowed
    assert entries["lstsq"].error is None
    assert "ModuleNotFoundError" in entries["broken"].error and "no_such_module" in entries["broken"].error
    with pytest.raises(Exception, match="failed to import: ModuleNotFoundError"):
        registry.get_estimator_class("broken")
    assert isinstance(registry.make_estimator("sdn", epochs=2), SDN)
    with pytest.raises(Exception, match="unknown estimator 'nope'"):
        registry.make_estimator("nope")
