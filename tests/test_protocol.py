"""The realistic protocol: worlds (mismatch), what estimators are told (events), fit once and score
in many worlds, cells that survive a commit that changes no code."""

import dataclasses

import numpy as np
import pytest

import dsebench.bench.environment as environment
import dsebench.bench.runner as runner
from dsebench.bench.cli import main
from dsebench.bench.suite import load_suite
from dsebench.estimators.base import Estimator
from dsebench.estimators.events import EventInfo, as_event_info
from dsebench.estimators.kalman import EKF
from dsebench.estimators.testing import check_data
from dsebench.grid_models.dataset import build_dataset, preset_spec
from dsebench.grid_models.dynamics import Fault
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import PMUModel, measure
from dsebench.grid_models.simulate import Scenario, simulate

SUITE = """
[dataset]
preset = "small"
scenarios = 12
[evaluation]
test_scenarios = 1
latency_steps = 3
[[estimators]]
name = "sdn"
label = "SDN"
params = {{ epochs = 1, window_fraction = 0.2 }}
[[estimators]]
name = "ekf"
label = "EKF"
[sweep]
layout = ["16,39"]
noise = ["c37.118"]
mismatch = {mismatch}
events = {events}
"""


@pytest.fixture(autouse=True)
def data_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("DSEBENCH_DATA", str(tmp_path_factory.getbasetemp() / "datasets"))
    runner._CACHE.clear()
    runner._WORLDS.clear()


def _suite(tmp_path, name, mismatch="[0.0, 0.05]", events='["oracle", "breakers"]'):
    p = tmp_path / f"{name}.toml"
    p.write_text(SUITE.format(mismatch=mismatch, events=events))
    return p


def _walk(obj):
    """Every value inside a (nested) dataclass, tuple or frozenset."""
    yield obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _walk(getattr(obj, f.name))
    elif isinstance(obj, (tuple, list, frozenset, set)):
        for v in obj:
            yield from _walk(v)


# ---- events: what each level tells ------------------------------------------------------------
def _trip_scenario(location=0.3, z=1e-5, t_fault=0.4):
    return Scenario(outages=("26-29",), fault=Fault(branch="16-17", location=location, z_pu=z), t_fault=t_fault,
                    t_clear=0.52, trip=True)


def test_event_levels_hold_what_they_say():
    sc = _trip_scenario()
    oracle = EventInfo.from_scenario(sc, "oracle")
    assert oracle.knows_fault and oracle.segments() == sc.segments()
    breakers = EventInfo.from_scenario(sc, "breakers")
    assert not breakers.knows_fault and breakers.outages == ("26-29",)
    assert [(b.t, b.line, b.action) for b in breakers.breakers] == [(0.52, "16-17", "open")]
    assert [t for t, _ in breakers.segments()] == [0.0, 0.52]
    assert breakers.segments()[1][1].outages == frozenset({"16-17"})
    delayed = EventInfo.from_scenario(sc, "breakers", delay_frames=2, dt=0.02)
    assert delayed.breakers[0].t == pytest.approx(0.56)
    none = EventInfo.from_scenario(sc, "none")
    assert none.segments() == [(0.0, none.segments()[0][1])] and not none.knows_fault and none.outages == ("26-29",)
    # a fault cleared without opening its line changes no topology: a control centre sees no event
    cleared = dataclasses.replace(sc, trip=False)
    assert EventInfo.from_scenario(cleared, "breakers").breakers == ()
    for info in (breakers, none):  # no Fault, no fault time, anywhere inside
        values = list(_walk(info))
        assert not any(isinstance(v, Fault) for v in values)
        assert sc.t_fault not in [v for v in values if isinstance(v, float)]


def test_bad_event_input_gets_a_clear_error():
    with pytest.raises(DsebenchError, match="unknown events level 'scada'"):
        EventInfo.from_scenario(_trip_scenario(), "scada")
    with pytest.raises(DsebenchError, match="breaker delay -1"):
        EventInfo.from_scenario(_trip_scenario(), "breakers", delay_frames=-1)
    with pytest.raises(DsebenchError, match="EventInfo"):
        as_event_info("oracle")


def test_under_breakers_no_fault_information_reaches_the_filter():
    """The filter's estimates under `breakers` do not depend on the fault's time, place or impedance
    (only on the line and time of the breaker operation); under `oracle` they do."""
    d = check_data()
    sc = _trip_scenario()
    other = _trip_scenario(location=0.8, z=0.02, t_fault=0.45)
    res = simulate(d.problem.grid, [sc], duration=1.2)
    Z, _ = measure(res.full_state(), d.problem.variables, d.problem.layout, PMUModel())
    est = EKF().fit(d.problem, d.train)
    told = lambda s, level: EventInfo.from_scenario(s, level)  # noqa: E731
    a = est.estimate(Z[0], told(sc, "breakers"))
    b = est.estimate(Z[0], told(other, "breakers"))
    np.testing.assert_array_equal(a, b)
    assert np.isfinite(a).all()
    assert not np.array_equal(est.estimate(Z[0], told(sc, "oracle")), est.estimate(Z[0], told(other, "oracle")))


class _Spy(Estimator):
    """Records what the harness hands to streaming; predicts the training mean."""

    name = "spy"
    seen: list = []

    def _fit(self, problem, train, val, seed):
        type(self).seen.append(("fit", train.events))
        self.mean_ = train.X.mean(axis=(0, 1))

    def init_state(self, events=None):
        type(self).seen.append(("init", events))
        return None

    def step(self, state, z_t):
        return state, self.mean_.copy()

    def _fitted_arrays(self):
        return {"mean": self.mean_}

    def _restore(self, arrays, directory):
        self.mean_ = arrays["mean"]


def test_the_harness_hands_estimators_event_info_never_the_scenario(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "build_estimator", lambda cell, case: _Spy())
    _Spy.seen = []
    suite = load_suite(str(_suite(tmp_path, "spy", mismatch="[0.0]", events='["breakers", "none"]')))
    df = runner.run_suite(suite, tmp_path / "out", only="estimator=SDN", progress=False)
    assert (df["status"] == "ok").all()
    fits = [v for k, v in _Spy.seen if k == "fit"]
    told = [v for k, v in _Spy.seen if k == "init"]
    assert fits == [None]  # one fit for both worlds, told nothing of events
    assert told and all(isinstance(v, EventInfo) and not v.knows_fault for v in told)
    assert {v.level for v in told} == {"breakers", "none"}


# ---- worlds ---------------------------------------------------------------------------------------
def test_mismatch_zero_reproduces_todays_test_data_bit_for_bit():
    ds = build_dataset(preset_spec("small", n_scenarios=12), progress=False)
    test = ds.split_index("test")
    pmu = PMUModel(alpha=0.15, dropout=0.05)
    X, Z, world, _ = runner.world_test_data(ds, 0.0, 3, test, [16, 39], pmu)
    assert world is None
    np.testing.assert_array_equal(X, np.asarray(ds.X, dtype=np.float64)[test])
    np.testing.assert_array_equal(Z, ds.measurements([16, 39], pmu, seed=3)[0][test])
    X5, Z5, world5, _ = runner.world_test_data(ds, 0.05, 3, test, [16, 39], pmu)
    assert world5.world_hash and not np.array_equal(X5, X)
    # the training and validation part is shared: only the test rows differ from the nominal data
    assert np.isfinite(Z5[~np.isnan(Z5)]).all() and Z5.shape == Z.shape


# ---- fit once, score in many worlds ------------------------------------------------------------------
def test_scoring_several_worlds_from_one_fit_equals_separate_cells(tmp_path, monkeypatch):
    fits = []
    real = runner._fit_now
    monkeypatch.setattr(runner, "_fit_now", lambda *a: fits.append(a[0].estimator.label) or real(*a))
    together = runner.run_suite(load_suite(str(_suite(tmp_path, "all"))), tmp_path / "all", progress=False)
    assert sorted(fits) == ["EKF", "SDN"]  # one fit per estimator for its four worlds
    floors = together[together["estimator_name"] == "svd_floor"]
    together = together[together["estimator_name"] != "svd_floor"]
    assert len(together) == 8 and (together["status"] == "ok").all()
    # the floor depends on the world's grid, not on what estimators are told
    for m in (0.0, 0.05):
        at = floors[floors["mismatch"] == m]
        assert set(at["events"]) == {"oracle", "breakers"} and at["l2rel"].nunique() == 1
    assert floors.loc[floors["mismatch"] > 0, "l2rel"].iloc[0] != floors.loc[floors["mismatch"] == 0, "l2rel"].iloc[0]
    cols = ["l2rel", "l2rel_dx", "diverged", "lost_track"]
    for m in (0.0, 0.05):
        for ev in ("oracle", "breakers"):
            runner._CACHE.clear()
            alone = runner.run_suite(load_suite(str(_suite(tmp_path, f"one{m}{ev}", f"[{m}]", f'["{ev}"]'))),
                                     tmp_path / f"one-{m}-{ev}", progress=False)
            alone = alone[alone["estimator_name"] != "svd_floor"]
            part = together[(together["mismatch"] == m) & (together["events"] == ev)]
            np.testing.assert_array_equal(part[cols].to_numpy(float), alone[cols].to_numpy(float))


def test_a_later_run_that_adds_a_world_reuses_the_saved_fits(tmp_path, monkeypatch):
    out = tmp_path / "out"
    first = runner.run_suite(load_suite(str(_suite(tmp_path, "w1", "[0.0]", '["oracle"]'))), out, progress=False)
    first = first[first["estimator_name"] != "svd_floor"]
    assert (first["status"] == "ok").all() and len(list((out / "fits").iterdir())) == 2
    real = runner.build_estimator

    def unfittable(cell, case):
        est = real(cell, case)
        est._fit = lambda *a: pytest.fail("the saved fit must be loaded, not redone")
        return est

    monkeypatch.setattr(runner, "build_estimator", unfittable)
    runner._CACHE.clear()
    both = runner.run_suite(load_suite(str(_suite(tmp_path, "w2", "[0.0]", '["oracle", "breakers"]'))), out,
                            progress=False)
    both = both[both["estimator_name"] != "svd_floor"]
    assert len(both) == 4 and (both["status"] == "ok").all()
    old = both[both["events"] == "oracle"].set_index("estimator")["l2rel"]
    assert (old == first.set_index("estimator")["l2rel"]).all()


def test_a_code_change_a_fit_does_not_import_keeps_its_saved_fit(tmp_path, monkeypatch):
    suite = load_suite(str(_suite(tmp_path, "w1", "[0.0]", '["oracle"]')))
    out = tmp_path / "out"
    first = runner.run_suite(suite, out, progress=False)
    first = first[first["estimator_name"] != "svd_floor"].set_index("estimator")
    assert (first["fit_code_version"] == first["code_version"]).all()
    real = runner.build_estimator

    def unfittable(cell, case):
        est = real(cell, case)
        est._fit = lambda *a: pytest.fail("the saved fit must be loaded, not redone")
        return est

    # another source tree (say, the scoring changed): every cell reruns, on the fits already saved
    monkeypatch.setattr(runner, "code_version", lambda: "0+src.elsewhere")
    monkeypatch.setattr(runner, "cell_code_version", lambda cell, case: "0+cell.elsewhere")
    monkeypatch.setattr(runner, "build_estimator", unfittable)
    runner._CACHE.clear()
    again = runner.run_suite(suite, out, progress=False)
    again = again[again["estimator_name"] != "svd_floor"].set_index("estimator")
    assert (again["status"] == "ok").all() and (again["code_version"] == "0+src.elsewhere").all()
    assert (again["fit_code_version"] == first["code_version"]).all()  # what made the fit, not what scored it
    assert (again["l2rel"] == first["l2rel"]).all() and (again["fit_store_key"] == first["fit_store_key"]).all()
    # a change to code the fit imports, or to one byte of its data, is another fit
    from dsebench.bench import environment
    from dsebench.estimators.base import Trajectories

    ds = runner.dataset_for(suite.dataset)
    cell = next(c for c in suite.cells() if c.estimator.label == "SDN")
    st = runner._fit_now(cell, ds, "k", suite.evaluation, out, {})  # (loads the saved fit)
    train = val = Trajectories(np.asarray(ds.X[:2]), np.asarray(ds.X[:2]), None)
    key = runner.fit_store_key(cell, st["est"], st["problem"], train, val)
    assert key == runner.fit_store_key(cell, st["est"], st["problem"], train, val)
    changed = np.array(val.X, copy=True)
    changed[0, 0, 0] += 1e-3
    assert key != runner.fit_store_key(cell, st["est"], st["problem"], train, Trajectories(changed, val.X, None))
    monkeypatch.setattr(environment, "files_hash", lambda files: "edited")
    assert key != runner.fit_store_key(cell, st["est"], st["problem"], train, val)


def test_a_finished_cell_outlives_changes_to_code_it_does_not_run(tmp_path, monkeypatch):
    suite = load_suite(str(_suite(tmp_path, "w3", "[0.0]", '["oracle"]')))
    out = tmp_path / "out"
    first = runner.run_suite(suite, out, progress=False)
    # the tree changed elsewhere (another estimator's file, a table's layout): no cell reruns
    monkeypatch.setattr(runner, "code_version", lambda: "0+src.elsewhere")
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("no cell may rerun"))
    again = runner.run_suite(suite, out, progress=False)
    assert (again["l2rel"].to_numpy() == first["l2rel"].to_numpy()).all()
    # what each cell's key covers: the scoring code every cell runs, and its own estimator's closure
    from dsebench.grid_models.io import load_case

    case = load_case("ieee39")
    sdn, ekf = (next(c for c in suite.cells() if c.estimator.label == lab) for lab in ("SDN", "EKF"))
    files = {name: {f.relative_to(environment.ROOT).as_posix()
                    for f in runner._estimator_files(runner.build_estimator(c, case))} for name, c in
             (("SDN", sdn), ("EKF", ekf))}
    scoring = {f.relative_to(environment.ROOT).as_posix() for f in environment.scoring_files()}
    assert {"bench/metrics.py", "bench/runner.py", "grid_models/pmu.py", "grid_models/worlds.py",
            "estimators/base.py"} <= scoring and "estimators/registry.py" not in scoring
    assert "estimators/shred.py" in files["SDN"] and "estimators/kalman.py" not in files["SDN"] | scoring
    assert "estimators/kalman.py" in files["EKF"] and "estimators/shred.py" not in files["EKF"] | scoring
    before = runner.cell_code_version(sdn, case)
    assert before != runner.cell_code_version(ekf, case)
    monkeypatch.setattr(runner, "_CELL_CODE", {})  # (restored after the test, as the patch below is)
    monkeypatch.setattr(environment, "files_hash", lambda files: "edited")  # a change to any file it runs
    assert runner.cell_code_version(sdn, case) != before


def test_a_commit_that_changes_no_code_keeps_every_finished_cell(tmp_path, monkeypatch):
    suite = _suite(tmp_path, "keep", "[0.0]", '["oracle"]')
    out = tmp_path / "out"
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json"]) == 0
    env = dict(environment.environment())
    env["commit"] = "f" * 40  # a new commit (docs, tests or leaderboards only: the source hash is the same)
    monkeypatch.setattr(runner, "environment", lambda: env)
    monkeypatch.setattr(environment, "environment", lambda: env)
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("no cell may rerun"))
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json"]) == 0


def test_dataset_build_refuses_a_bad_mismatch_before_simulating(tmp_path, capsys):
    assert main(["dataset", "build", "--preset", "small", "--out", str(tmp_path / "d"), "--mismatch", "1.5"]) == 2
    err = capsys.readouterr().err
    assert "mismatch 1.5 must be a fraction in [0, 1)" in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()
