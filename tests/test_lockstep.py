"""Streams in lockstep: the batched model calls equal each stream's own, and the filters' batched
run_streams equals the step loop of each stream to rounding, events, dropouts and divergence included."""

import numpy as np
import pytest

from dsebench.estimators.base import Problem, check_streams
from dsebench.estimators.baselines import Mean
from dsebench.estimators.events import EventInfo
from dsebench.estimators.grid_process import GridProcess
from dsebench.estimators.dae import DAE
from dsebench.estimators.kalman import EKF, UKF
from dsebench.estimators.kalman_core import BatchUKF, make_points
from dsebench.estimators.lockstep import ProcessBatch
from dsebench.estimators.testing import check_data
from dsebench.grid_models.dynamics import Fault, Topology
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import PMUModel, measure
from dsebench.grid_models.simulate import Scenario, simulate

# faults on three lines, cleared by opening them at times inside a frame (not on the 20 ms grid), and a
# quiet scenario: the streams of one batch have different topologies and different sub-step plans
SCENARIOS = [Scenario(fault=Fault(branch="16-17", location=0.4), t_fault=0.3, t_clear=0.41, trip=True),
             Scenario(fault=Fault(branch="4-5", location=0.7), t_fault=0.3, t_clear=0.373, trip=True),
             Scenario(fault=Fault(branch="26-27", location=0.2), t_fault=0.32, t_clear=0.4, trip=True),
             Scenario()]


@pytest.fixture(scope="module")
def streams():
    d = check_data()
    res = simulate(d.problem.grid, SCENARIOS, duration=1.2)
    Z, _ = measure(res.full_state(), d.problem.variables, d.problem.layout, PMUModel(error_model="c37.118"), seed=3)
    problem = Problem(d.problem.layout, d.problem.channels, d.problem.variables, d.problem.units, 0.02,
                      grid=d.problem.grid, noise_model="c37.118")
    return d, problem, Z


def _procs(model, layout, levels=("oracle", "breakers", "oracle", "breakers")):
    return [GridProcess(model, layout, 0.02, 2, 0.05, EventInfo.from_scenario(sc, lv))
            for sc, lv in zip(SCENARIOS, levels)]


def test_grouped_context_equals_each_context(ieee39):
    """A batch of groups of rows, each in its own topology, evaluates as each group alone."""
    from dsebench.grid_models.dynamics import GridModel

    m = GridModel(ieee39)
    op = m.operating_point()
    ctxs = [m.context([(op, topo)]) for topo in
            (Topology(), Topology(fault=Fault(branch="16-17", location=0.4)), Topology(outages=frozenset({"4-5"})))]
    rng = np.random.default_rng(0)
    x = op.x0 + 1e-2 * rng.standard_normal((3 * 5, m.n_states))
    grouped = m.grouped_context(ctxs, 5)
    dx = m.derivative(x, grouped)
    alone = np.concatenate([m.derivative(x[5 * g:5 * g + 5], c) for g, c in enumerate(ctxs)])
    np.testing.assert_allclose(dx, alone, rtol=1e-12, atol=1e-12)
    v = m.network(x, grouped)
    np.testing.assert_allclose(v, np.concatenate([m.network(x[5 * g:5 * g + 5], c) for g, c in enumerate(ctxs)]),
                               rtol=1e-12, atol=1e-14)
    f = m.pmu(x, grouped, (16, 39))
    np.testing.assert_allclose(f, np.concatenate([m.pmu(x[5 * g:5 * g + 5], c, (16, 39)) for g, c in enumerate(ctxs)]),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("t", [0.3, 0.38, 0.42], ids=["fault", "clearing inside", "after"])
def test_each_batched_process_function_equals_its_streams_own(streams, t):
    d, _, _ = streams
    procs = _procs(d.problem.grid, d.problem.layout)
    rng = np.random.default_rng(1)
    ys = [p.y0() + 1e-3 * rng.standard_normal(p.n) for p in procs]
    sig = [y + 1e-3 * rng.standard_normal((7, len(y))) for y in ys]
    batch = ProcessBatch()
    cases = {"measure": [(p, "measure", s, t) for p, s in zip(procs, sig)],
             "network": [(p, "network", s[:, :p.nx], t) for p, s in zip(procs, sig)],
             "propagate": [(p, "propagate", s, t - 0.02, t) for p, s in zip(procs, sig)],
             "jacobian_measure": [(p, "jacobian_measure", y, t) for p, y in zip(procs, ys)],
             "propagate_linearized": [(p, "propagate_linearized", y, t - 0.02, t) for p, y in zip(procs, ys)]}
    for name, reqs in cases.items():
        for (answer, error), (proc, _, *args) in zip(batch.serve(name, reqs), reqs):
            assert error is None, (name, error)
            own = getattr(proc, name)(*args)
            for a, b in zip(answer if isinstance(answer, tuple) else (answer,), own if isinstance(own, tuple) else (own,)):
                np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12, err_msg=name)


def test_a_failing_call_reaches_only_its_own_stream(streams):
    d, _, _ = streams
    procs = _procs(d.problem.grid, d.problem.layout)
    ys = [p.y0()[None] for p in procs]
    ys[2] = ys[2][:, :5]  # a malformed state: its stream's call fails, the others are served
    out = ProcessBatch().serve("measure", [(p, "measure", y, 0.1) for p, y in zip(procs, ys)])
    assert [e is None for _, e in out] == [True, True, False, True]
    np.testing.assert_allclose(out[0][0], procs[0].measure(ys[0], 0.1), rtol=1e-12)


@pytest.mark.parametrize("cls", [EKF, UKF, DAE], ids=["EKF", "UKF", "DAE"])
def test_run_streams_in_lockstep_equals_the_step_loop(streams, cls):
    """All streams of a cell advance together; each equals its own step loop to rounding, with its
    events (told breakers or the fault), a lost frame, and one stream that no state explains."""
    d, problem, Z = streams
    Z = Z.copy()
    Z[1, 20] = np.nan  # a lost frame
    Z[3, 15:, 0::3] *= 0.5  # the voltages halve: no state explains them (a stream that fails
    # diverges in lockstep as in its loop: test_kalman.py's divergence test runs two streams in lockstep)
    events = [EventInfo.from_scenario(sc, lv) for sc, lv in zip(SCENARIOS, ("breakers", "oracle", "breakers", "oracle"))]
    # the DAE's line search (search_lines) off, for time (the stream that no state explains would run
    # its 170 or so hypotheses, in the loop and in lockstep): its hypotheses are served by their own
    # process, outside the batch, as the tripped search's are, which these streams do run
    est = (cls(search_lines=False) if cls is DAE else cls()).fit(problem, d.train)
    run = est.run_streams(Z, events)
    for i in range(len(Z)):
        looped, state = est._loop(Z[i], events[i])
        np.testing.assert_allclose(run.X[i], looped, rtol=1e-7, atol=1e-9, err_msg=f"stream {i}")
        assert run.failures[i] == est.stream_failures(state)
    assert np.isfinite(run.X[:3]).all()
    np.testing.assert_allclose(est.estimate_many(Z, events), run.X, rtol=0, atol=0)


def test_a_batch_of_streams_must_fit_together(streams):
    d, _, Z = streams
    est = Mean().fit(d.problem, d.train)
    with pytest.raises(DsebenchError, match="stream 0 has 61 frames and stream 1 has 60"):
        est.run_streams([Z[0], Z[1][:-1]])
    with pytest.raises(DsebenchError, match="3 event records for 4 streams"):
        est.estimate_many(Z, [None] * 3)
    with pytest.raises(DsebenchError, match="5 channels per frame"):
        check_streams(Z[:, :, :5], None, d.problem)
    with pytest.raises(DsebenchError, match="shape"):
        check_streams(Z[0], None)


def test_ukf_predict_in_two_halves_equals_predict():
    rng = np.random.default_rng(2)
    n, F = 5, np.eye(5) + 0.1 * rng.standard_normal((5, 5))
    kfs = [BatchUKF(n, 2, 1.0, fx_batch=lambda s, dt: np.tanh(s @ F.T), hx_batch=None, points=make_points(n))
           for _ in range(2)]
    for kf in kfs:
        kf.x, kf.P, kf.Q = rng.standard_normal(n) * 0 + 0.3, np.eye(n) * 0.2, np.eye(n) * 0.01
    kfs[0].predict()
    kfs[1].predict_from(np.tanh(kfs[1].prior_sigmas() @ F.T))
    for a in ("x", "P", "sigmas_f"):
        np.testing.assert_array_equal(getattr(kfs[0], a), getattr(kfs[1], a))
