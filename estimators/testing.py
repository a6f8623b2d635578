"""The estimator contract suite, public: every built-in passes it, and a plugin author runs it.

    from dsebench.estimators.testing import check_estimator
    check_estimator(MyEstimator())            # raises AssertionError naming the broken rule

or, in pytest, one test per (estimator, check)::

    from dsebench.estimators.testing import parametrize_with_checks

    @parametrize_with_checks([MyEstimator(), MyEstimator(alpha=2)])
    def test_contract(estimator, check):
        check(estimator)

The checks run on a small simulated problem (a few short fault scenarios of the IEEE 39-bus
case, two PMUs), built once per process.
"""

from __future__ import annotations

import functools
import pickle
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

from .base import Estimator, NotFittedError, Problem, Resumable, StreamEstimates, Trajectories


@dataclass
class CheckData:
    problem: Problem
    train: Trajectories
    val: Trajectories
    test: Trajectories


@functools.lru_cache(maxsize=1)
def _check_scenarios() -> list:
    """The 10 line faults of :func:`check_data` (at 0.4 s, cleared 30 to 100 ms later), seeded."""
    from dsebench.grid_models.dynamics import Fault
    from dsebench.grid_models.simulate import Scenario

    rng = np.random.default_rng(0)
    lines = ["16-17", "4-5", "26-27", "21-22", "2-3", "6-7", "13-14", "17-18", "23-24", "28-29"]
    return [Scenario(fault=Fault(branch=ln, location=float(rng.uniform(0.1, 0.9))), t_fault=0.4,
                     t_clear=0.4 + float(rng.uniform(0.03, 0.1))) for ln in lines]


def check_data() -> CheckData:
    """A tiny, real problem: 10 scenarios of 2 s (fault at 0.4 s), PMUs at buses 16 and 39."""
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.pmu import channel_names, measure
    from dsebench.grid_models.simulate import simulate, variable_table

    from .events import EventInfo

    model = GridModel(load_case("ieee39"))
    scen = _check_scenarios()
    res = simulate(model, scen, duration=2.0)
    X = res.full_state()
    vt = variable_table(model)
    names = [v["name"] for v in vt]
    layout = (16, 39)
    Z, _ = measure(X, names, layout)
    problem = Problem(layout, tuple(channel_names(layout)), tuple(names), tuple(v["unit"] for v in vt), 0.02,
                      grid=model)

    told = [EventInfo.from_scenario(s, "oracle") for s in scen]

    def part(a, b):
        return Trajectories(Z[a:b], X[a:b], told[a:b])

    return CheckData(problem, part(0, 6), part(6, 8), part(8, 10))


@functools.lru_cache(maxsize=1)
def check_data_with_currents() -> CheckData:
    """:func:`check_data` with the ``vtfi`` channel set: besides V, theta, f of buses 16 and 39, the
    current phasor (Re, Im) of every branch terminal at those buses, noise-free (what
    :func:`check_current_channels` fits and runs on)."""
    from dsebench.grid_models.currents import branches_at, current_channel_names, terminal_currents_of

    base = check_data()
    model = base.problem.grid
    scen = _check_scenarios()
    rows = branches_at(model, base.problem.layout)
    parts = [base.train, base.val, base.test]
    X = np.concatenate([p.X for p in parts])
    t = np.arange(X.shape[1]) * base.problem.dt
    zi = terminal_currents_of(model, scen, t, X, base.problem.variables, rows)
    problem = Problem(base.problem.layout, base.problem.channels + tuple(current_channel_names(rows)),
                      base.problem.variables, base.problem.units, base.problem.dt, grid=model)
    out, start = [], 0
    for p in parts:
        n = len(p.X)
        out.append(Trajectories(np.concatenate([p.Z, zi[start:start + n]], axis=2), p.X, p.events))
        start += n
    return CheckData(problem, *out)


def check_current_channels(est: Estimator, data: CheckData | None = None) -> None:
    """An estimator offered the PMUs' current channels (``channels = "vtfi"``) fits on them and gives
    finite estimates of every variable, the streaming loop equal to the batch."""
    data = data or check_data_with_currents()
    fitted = _fit(est.clone() if hasattr(est, "clone") else est, data)
    X_hat = fitted.estimate_many(data.test.Z, data.test.events)
    assert X_hat.shape == data.test.X.shape, f"{type(est).__name__}: estimates of shape {X_hat.shape} with currents"
    assert np.isfinite(X_hat).all(), f"{type(est).__name__}: non-finite estimates with the current channels"
    state = fitted.init_state(data.test.events[0] if data.test.events else None)
    for k, z in enumerate(data.test.Z[0][:5]):
        state, x = fitted.step(state, z)
        np.testing.assert_allclose(x, X_hat[0, k], rtol=1e-6, atol=1e-9,
                                   err_msg=f"{type(est).__name__}: step differs from the batch with currents")


def _fit(est: Estimator, data: CheckData, seed: int = 0) -> Estimator:
    return est.clone().fit(data.problem, data.train, data.val, seed=seed)


def _stream(data: CheckData, k: int = 0):
    return data.test.Z[k], data.test.events[k]


# ---- the checks ------------------------------------------------------------------------------
def check_init_stores_only(est: Estimator, data: CheckData):
    """__init__ stores the hyperparameters and nothing else; get_params round-trips through clone."""
    names = type(est)._param_names()
    extra = sorted(set(vars(est)) - set(names))
    assert not extra, f"__init__ sets attributes that are not hyperparameters: {extra}"
    params = est.get_params()
    assert set(params) == set(names)
    again = est.clone().get_params()
    assert repr(again) == repr(params), "clone() changed the hyperparameters"
    assert not est.is_fitted()


def check_params_pure(est, data):
    """check_params accepts the estimator's own hyperparameters and changes nothing: the harness
    calls it on unfitted estimators when it loads a suite."""
    e = est.clone()
    before = repr(e.get_params())
    e.check_params()
    assert repr(e.get_params()) == before, "check_params changed the hyperparameters"
    extra = sorted(set(vars(e)) - set(type(e)._param_names()))
    assert not extra and not e.is_fitted(), f"check_params set attributes: {extra}"


def check_fit_returns_self(est, data):
    e = est.clone()
    out = e.fit(data.problem, data.train, data.val, seed=0)
    assert out is e, "fit must return self"
    assert e.is_fitted()


def check_not_fitted_error(est, data):
    """init_state, step and estimate before fit raise NotFittedError with a message that says so."""
    e = est.clone()
    z = data.test.Z[0]
    for what, call in (("init_state", lambda: e.init_state()), ("step", lambda: e.step(None, z[0])),
                       ("estimate", lambda: e.estimate(z))):
        try:
            call()
        except NotFittedError as exc:
            assert "fit" in str(exc), f"{what}: the error does not say to call fit: {exc}"
        except Exception as exc:
            raise AssertionError(f"{what} before fit raised {type(exc).__name__} ({exc}), "
                                 "not NotFittedError") from exc
        else:
            raise AssertionError(f"{what} before fit must raise NotFittedError")


def check_output_shape_dtype_finite(est, data):
    e = _fit(est, data)
    z, sc = _stream(data)
    state = e.init_state(sc)
    state, x = e.step(state, z[0])
    assert isinstance(x, np.ndarray) and x.shape == (data.problem.n_vars,), f"step returned shape {np.shape(x)}"
    assert x.dtype == np.float64, f"step returned dtype {x.dtype}"
    X = e.estimate(z, sc)
    assert X.shape == (z.shape[0], data.problem.n_vars) and X.dtype == np.float64
    assert np.isfinite(X).all(), "estimate returned non-finite values"


def check_step_loop_equals_estimate(est, data):
    e = _fit(est, data)
    z, sc = _stream(data)
    state = e.init_state(sc)
    looped = np.empty((z.shape[0], data.problem.n_vars))
    for t in range(z.shape[0]):
        state, looped[t] = e.step(state, z[t])
    batch = e.estimate(z, sc)
    scale = np.abs(batch).max(axis=0) + 1e-9
    assert np.max(np.abs(looped - batch) / scale) < 1e-5, "estimate differs from the step loop"
    many = e.estimate_many(data.test.Z, data.test.events)
    assert np.max(np.abs(many[0] - batch) / scale) < 1e-5, "estimate_many differs from estimate"


def check_run_streams(est, data):
    """run_streams, what the harness scores, gives estimate_many's estimates and one list of failures
    per stream (dicts with kind, t, reason), and keeps nothing on the estimator: no attribute
    appears or changes, so a fitted estimator scores any number of worlds without a reset. Both
    refuse, with a DsebenchError, a batch of streams of different lengths and an events list
    that does not match the streams (the base class checks them: ``check_streams``)."""
    e = _fit(est, data)
    before = {k: repr(v) for k, v in vars(e).items()}
    run = e.run_streams(data.test.Z, data.test.events)
    assert isinstance(run, StreamEstimates), f"run_streams returned {type(run).__name__}, not StreamEstimates"
    many = e.estimate_many(data.test.Z, data.test.events)
    scale = np.abs(many).max(axis=(0, 1)) + 1e-9
    assert run.X.shape == many.shape and np.max(np.abs(run.X - many) / scale) < 1e-5, \
        "run_streams differs from estimate_many"
    assert len(run.failures) == len(data.test.Z) and all(isinstance(f, list) for f in run.failures), \
        "run_streams must give one list of failures per stream"
    assert all({"kind", "t", "reason"} <= set(f) for fs in run.failures for f in fs), \
        "a failure must name its kind, time t and reason"
    assert set(vars(e)) == set(before), "run_streams set attributes on the estimator"
    from dsebench.grid_models.errors import DsebenchError

    ragged = [data.test.Z[0], data.test.Z[1][:-1]]
    for Z, events, what in ((ragged, data.test.events[:2], "streams of different lengths"),
                            (data.test.Z, data.test.events[:1], "fewer event records than streams")):
        for call in (e.run_streams, e.estimate_many):
            try:
                call(Z, events)
            except DsebenchError:
                continue
            raise AssertionError(f"{call.__name__} accepted {what}: it must raise a DsebenchError that names them")


def check_resumable_equals_one_fit(est, data):
    """An estimator that claims the Resumable protocol (and is resumable with these hyperparameters):
    starting, training to half its budget, then to all of it, and finishing gives what one fit gives."""
    if not isinstance(est, Resumable) or not est.clone().resumable():
        return
    budget = getattr(est, est.budget_param)
    z, sc = _stream(data)
    one = _fit(est, data, seed=2).estimate(z, sc)
    staged = est.clone()
    assert staged.start_training(data.problem, data.train, data.val, seed=2) is staged, "start_training must return self"
    assert staged.in_training()
    staged.train_more(max(1, budget // 2))
    staged.train_more(budget)
    assert staged.finish_training() is staged, "finish_training must return self"
    assert not staged.in_training() and staged.is_fitted()
    assert np.allclose(staged.estimate(z, sc), one, rtol=1e-9, atol=1e-12), \
        f"training to {budget} {est.budget_param} in two stages differs from one fit"


def check_refit_replaces_the_fit(est, data):
    """A second fit, on other data, leaves nothing of the first (weights, scalers, a cached
    inference kernel): its step loop equals that of a fresh fit with the same data and seed."""
    z, sc = _stream(data)

    def looped(e):
        state, out = e.init_state(sc), np.empty((z.shape[0], data.problem.n_vars))
        for t in range(z.shape[0]):
            state, out[t] = e.step(state, z[t])
        return out

    e = est.clone().fit(data.problem, data.val, data.train, seed=1)  # the first fit: other data, other seed
    looped(e)  # used once, so that whatever it caches for streaming exists
    e.fit(data.problem, data.train, data.val, seed=0)
    assert np.allclose(looped(e), looped(_fit(est, data, seed=0)), rtol=1e-9, atol=1e-12), \
        "after a second fit the estimates still depend on the first"


def check_same_seed_same_output(est, data):
    z, sc = _stream(data)
    a = _fit(est, data, seed=3).estimate(z, sc)
    b = _fit(est, data, seed=3).estimate(z, sc)
    assert np.array_equal(a, b), "the same seed gave different estimates"


def check_causal(est, data):
    e = _fit(est, data)
    z, sc = _stream(data)
    t = z.shape[0] // 2
    z2 = z.copy()
    z2[t + 1:] += 0.5 * (np.nanstd(z, axis=0) + 0.1)
    a, b = e.estimate(z, sc), e.estimate(z2, sc)
    assert np.allclose(a[: t + 1], b[: t + 1], rtol=1e-9, atol=1e-12), \
        "changing measurements after t changed the estimate at or before t"
    if e.uses_measurements:
        assert not np.allclose(a[t + 1:], b[t + 1:]), "the estimate ignores the measurements"
    else:  # a declared baseline that ignores them (the training mean) must really ignore them
        assert np.allclose(a, b, rtol=1e-9, atol=1e-12), "uses_measurements is False, yet the estimate depends on them"


def check_nan_tolerated(est, data):
    e = _fit(est, data)
    z, sc = _stream(data)
    z = z.copy()
    z[10:14, :3] = np.nan  # the first PMU drops out for four frames
    z[30] = np.nan  # every PMU loses one frame
    X = e.estimate(z, sc)
    assert np.isfinite(X).all(), "a NaN measurement produced a non-finite estimate"


def check_save_load_round_trip(est, data):
    e = _fit(est, data)
    z, sc = _stream(data)
    ref = e.estimate(z, sc)
    with tempfile.TemporaryDirectory() as d:
        e.save(d)
        back = type(e).load(d, grid=data.problem.grid)
    assert np.allclose(back.estimate(z, sc), ref, rtol=1e-9, atol=1e-12), "save/load changed the estimates"
    cls = type(e)
    if getattr(sys.modules.get(cls.__module__), cls.__qualname__, None) is cls:  # importable: pickle must work
        clone = pickle.loads(pickle.dumps(e))
        assert np.allclose(clone.estimate(z, sc), ref, rtol=1e-9, atol=1e-12), "pickle changed the estimates"


CHECKS = (
    check_init_stores_only,
    check_params_pure,
    check_fit_returns_self,
    check_not_fitted_error,
    check_output_shape_dtype_finite,
    check_step_loop_equals_estimate,
    check_run_streams,
    check_resumable_equals_one_fit,
    check_refit_replaces_the_fit,
    check_same_seed_same_output,
    check_causal,
    check_nan_tolerated,
    check_save_load_round_trip,
)


def _bind(check):
    @functools.wraps(check)
    def run(est):
        return check(est, check_data())

    return run


def check_estimator(est: Estimator) -> None:
    """Run every contract check on ``est`` (unfitted); raise AssertionError naming the first failure."""
    assert isinstance(est, Estimator), f"{est!r} is not a dsebench.estimators.base.Estimator"
    data = check_data()
    for check in CHECKS:
        try:
            check(est, data)
        except AssertionError as exc:
            raise AssertionError(f"{type(est).__name__} fails {check.__name__}: {exc}") from exc


def parametrize_with_checks(estimators):
    """A pytest decorator yielding (estimator, check) pairs, one test per check."""
    import pytest

    params, ids = [], []
    for est in estimators:
        for check in CHECKS:
            params.append((est, _bind(check)))
            ids.append(f"{type(est).__name__}-{check.__name__}")
    return pytest.mark.parametrize("estimator, check", params, ids=ids)
