"""The andes world: the test scenarios re-simulated by ANDES (a separate program), mapped onto
dsebench's variables, cached and hashed, scored beside dsebench's own worlds.

The hand-over and the mapping are tested without ANDES; the tests that run it are skipped where
ANDES is not installed (the dev extra installs it, so CI runs them)."""

import shutil
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

import dsebench.bench.runner as runner
import dsebench.grid_models.andes_world as aw
from dsebench.bench.cli import main
from dsebench.bench.leaderboard import render, row_kind, world_name
from dsebench.bench.suite import SuiteError, load_suite
from dsebench.grid_models.dataset import build_dataset, preset_spec
from dsebench.grid_models.dynamics import Fault, GridModel
from dsebench.grid_models.io import load_case
from dsebench.grid_models.simulate import Scenario, simulate, variable_table

HAVE_ANDES = shutil.which("andes") is not None
needs_andes = pytest.mark.skipif(not HAVE_ANDES, reason="ANDES is not installed (pip install 'dsebench[andes]')")

SIM = {"duration": 2.0, "rate": 50.0, "dt": 0.005, "pmu_tf": 0.05}


@pytest.fixture(autouse=True)
def data_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("DSEBENCH_DATA", str(tmp_path_factory.getbasetemp() / "datasets"))
    runner._CACHE.clear()
    runner._WORLDS.clear()


def _base():
    """A minimal ANDES JSON case: three buses, two lines (as ANDES's conversion writes them)."""
    bus = {"u": 1.0, "Vn": 345.0, "v0": 1.0, "a0": 0.0, "area": 1, "zone": 1, "owner": 1}
    line = {"u": 1.0, "Sn": 100.0, "fn": 60.0, "g": 0.0, "b1": 0.01, "g1": 0.0, "b2": 0.02, "g2": 0.0,
            "trans": 0.0, "tap": 1.0, "phi": 0.0}
    return {"_config": [{"section": "TDS", "key": "tf", "value": 20.0}],
            "Bus": [dict(bus, idx=n, name=f"Bus {n}") for n in (1, 2, 3)],
            "Line": [dict(line, idx="Line_1", name="Line_1", bus1=1, bus2=2, r=0.01, x=0.1, b=0.2),
                     dict(line, idx="Line_2", name="Line_2", bus1=2, bus2=3, r=0.02, x=0.2, b=0.4)]}


def _config(case, section, key):
    return next(c["value"] for c in case["_config"] if c["section"] == section and c["key"] == key)


# ---- the hand-over to ANDES (no ANDES needed) ----------------------------------------------------
def test_a_line_fault_becomes_a_fault_node_splitting_the_line():
    lines = {"1-2": "Line_1", "2-3": "Line_2"}
    sc = Scenario(outages=("2-3",), fault=Fault(branch="1-2", location=0.3, z_pu=0.02 + 0.05j), t_fault=1.0,
                  t_clear=1.1, trip=False)
    d = aw.scenario_case(_base(), lines, sc, SIM)
    by = {ln["idx"]: ln for ln in d["Line"]}
    assert by["Line_2"]["u"] == 0.0  # the configuration's outage
    a, b = by["Line_1_a"], by["Line_1_b"]
    assert "Line_1" not in by and (a["bus1"], a["bus2"], b["bus1"], b["bus2"]) == (1, 4, 4, 2)
    for k, total in (("r", 0.01), ("x", 0.1), ("b", 0.2)):  # the sections add up to the line
        assert a[k] == pytest.approx(0.3 * total) and b[k] == pytest.approx(0.7 * total)
        assert a[k] + b[k] == pytest.approx(total)
    assert (a["b1"], a["b2"], b["b1"], b["b2"]) == (0.01, 0.0, 0.0, 0.02)  # end shunts stay at their ends
    assert any(bus["idx"] == 4 for bus in d["Bus"])
    (f,) = d["Fault"]
    assert (f["bus"], f["tf"], f["tc"], f["rf"], f["xf"]) == (4, 1.0, 1.1, 0.02, 0.05)
    # outside the fault the sections are the single pi line: the node's charging moved to the ends
    shunts = {s["bus"]: s["b"] for s in d["Shunt"]}
    assert shunts == pytest.approx({1: 0.7 * 0.1, 2: 0.3 * 0.1, 4: -0.1})
    assert a["b"] / 2 + b["b"] / 2 + shunts[4] == pytest.approx(0.0)  # nothing left at the node
    assert a["b"] / 2 + shunts[1] == pytest.approx(0.1) and b["b"] / 2 + shunts[2] == pytest.approx(0.1)
    toggles = sorted((t["model"], t["t"]) for t in d["Toggle"])
    assert toggles == [("Shunt", 1.0)] * 3 + [("Shunt", 1.1)] * 3  # off for the fault, back after: no line opens
    assert _config(d, "TDS", "tf") == 2.0 and _config(d, "TDS", "tstep") == 0.005


def test_clearing_by_tripping_opens_both_sections_and_a_bolted_fault_gets_andes_reactance():
    sc = Scenario(fault=Fault(branch="2-3", location=0.5, z_pu=1e-5), t_fault=0.5, t_clear=0.6, trip=True)
    d = aw.scenario_case(_base(), {"1-2": "Line_1", "2-3": "Line_2"}, sc, SIM)
    lines = sorted((t["dev"], t["t"]) for t in d["Toggle"] if t["model"] == "Line")
    assert lines == [("Line_2_a", 0.6), ("Line_2_b", 0.6)]
    assert sorted(t["t"] for t in d["Toggle"] if t["model"] == "Shunt") == [0.5] * 3  # off for good
    (f,) = d["Fault"]
    assert (f["rf"], f["xf"]) == (0.0, aw.BOLTED_X_PU)


def test_a_bus_fault_sits_on_the_bus_itself():
    sc = Scenario(fault=Fault(bus=2, z_pu=0.01j), t_fault=0.5, t_clear=0.55)
    d = aw.scenario_case(_base(), {"1-2": "Line_1", "2-3": "Line_2"}, sc, SIM)
    assert [b["idx"] for b in d["Bus"]] == [1, 2, 3] and [ln["idx"] for ln in d["Line"]] == ["Line_1", "Line_2"]
    (f,) = d["Fault"]
    assert (f["bus"], f["tf"], f["tc"], f["rf"], f["xf"]) == (2, 0.5, 0.55, 0.0, 0.01)


def test_a_bolted_fault_andes_does_not_get_through_is_tried_once_more_at_a_larger_reactance(monkeypatch):
    seen = []

    def once(case, base, lines, scenario, sim, n_frames, tmp, timeout, bolted_x):
        seen.append(bolted_x)
        if bolted_x == aw.BOLTED_X_PU:
            return aw._failed("ANDES exited with 1: Time step reduced to zero.", 1.1)
        return {"status": "ok", "X": np.zeros((n_frames, 1), np.float32), "unmapped": [], "reason": "", "t_end": 2.0}

    monkeypatch.setattr(aw, "_run_once", once)
    bolted = Scenario(fault=Fault(branch="1-2", location=0.5, z_pu=1e-5), t_fault=0.5, t_clear=0.6)
    res = aw.run_scenario(None, _base(), {}, bolted, SIM, 3)
    assert seen == [aw.BOLTED_X_PU, aw.RETRY_X_PU] and res["status"] == "ok"
    assert res["fault_x_pu"] == aw.RETRY_X_PU and "Time step reduced to zero" in res["reason"]
    seen.clear()  # a fault with an impedance of its own is not changed, and not retried
    res = aw.run_scenario(None, _base(), {}, Scenario(fault=Fault(branch="1-2", location=0.5, z_pu=0.01j),
                                                      t_fault=0.5, t_clear=0.6), SIM, 3)
    assert seen == [None] and res["status"] == "ok" and res["fault_x_pu"] is None
    assert aw.scenario_case(_base(), {"1-2": "Line_1", "2-3": "Line_2"}, bolted, SIM,
                            bolted_x=aw.RETRY_X_PU)["Fault"][0]["xf"] == aw.RETRY_X_PU


def test_frames_take_the_left_limit_at_an_event_and_interpolate_between():
    # ANDES stores the pre-event state at the event time and resumes 1e-4 s after it
    t = np.array([0.0, 0.01, 0.02, 0.0201, 0.03, 0.04])
    y = np.array([[1.0], [1.0], [1.0], [0.0], [0.5], [1.0]])
    frames = np.array([0.0, 0.02, 0.03, 0.035])
    out = aw._frame_values(t, y, frames, [0.02])
    np.testing.assert_allclose(out[:, 0], [1.0, 1.0, 0.5, 0.75])


def test_pmu_frequency_on_andes_output_matches_the_filter_dsebench_integrates():
    # a constant frequency offset: theta a ramp; the filtered derivative settles at 1 + dtheta/dt / omega_b
    omega_b, tf, slope = 2 * np.pi * 60, 0.05, 0.3  # rad/s of angle drift
    t = np.arange(0, 1.0 + 1e-12, 0.005)
    theta = slope * t[:, None]
    f = aw._pmu_frequency(t, theta, tf, omega_b, [])
    exact = 1 + slope * (1 - np.exp(-t / tf)) / omega_b  # the exact response of s/(1 + s Tf) to a ramp
    np.testing.assert_allclose(f[:, 0], exact, atol=1e-12)


def test_output_columns_are_found_by_andes_names(tmp_path):
    (tmp_path / "o.lst").write_text("     0,   Time [s],   Time [s]\n     1,   delta GENROU 1,  x\n"
                                    "     2,   a Bus 7,  x\n")
    np.savez(tmp_path / "o.npz", data=np.array([[0.0, 0.5, 0.1], [0.1, 0.6, 0.2]]))
    t, data, names = aw.read_output(tmp_path / "o.lst", tmp_path / "o.npz")
    assert aw._column(names, "delta", "GENROU", "GENROU_1") == 1 and aw._column(names, "a", "Bus", 7) == 2
    assert aw._column(names, "a", "Bus", 8) is None
    np.testing.assert_array_equal(t, [0.0, 0.1])


def test_a_gensal_that_andes_turned_into_a_genrou_maps_without_psi1q():
    """ANDES converts GENSAL to GENROU: its output has e1d for that machine, which a dsebench GENSAL does not
    have (no psi1q). A synthetic ANDES output (every column a constant of its own) maps every variable
    dsebench has, and skips the one it does not."""
    import dataclasses

    from dsebench.grid_models.case import DynamicRecord

    case = load_case("ieee39")
    keys = ("Tdo_p", "Tdo_pp", "Tqo_pp", "H", "D", "Xd", "Xq", "Xd_p", "Xd_pp", "Xl", "S1", "S12")
    case = dataclasses.replace(case, dynamics=[
        DynamicRecord("GENSAL", r.bus, r.id, {k: r.params[k] for k in keys}, r.source)
        if r.model == "GENROU" and r.bus in (30, 35) else r for r in case.dynamics])
    model = GridModel(case)
    gens = model.gens
    andes_case = {"GENROU": [{"bus": g.bus, "idx": f"GENROU_{k + 1}"} for k, g in enumerate(gens)]}
    labels = [f"{v} Bus {b.number}" for b in case.buses for v in ("v", "a")]
    labels += [f"{s} GENROU {k + 1}" for k in range(len(gens)) for s in ("omega", "delta", "e1q", "e2d", "e1d", "e2q")]
    names = {lab: j + 1 for j, lab in enumerate(labels)}  # column 0 is the time
    t = np.linspace(0.0, 1.0, 101)
    value = 1.0 + 0.001 * np.arange(len(labels) + 1)
    data = np.tile(value, (len(t), 1))
    data[:, 0] = t
    X, unmapped = aw.map_output(case, andes_case, t, data, names, Scenario(), SIM, n_frames=51)
    assert not unmapped and np.isfinite(X).all()
    table = [r["name"] for r in variable_table(model)]
    for k, g in enumerate(gens):
        sal = model.machine_models[k] == "GENSAL"
        assert (f"psi1q_{g.name}" in table) != sal
        col = {s: value[names[f"{s} GENROU {k + 1}"]] for s in ("e1q", "e2d", "e1d", "e2q")}
        np.testing.assert_allclose(X[:, table.index(f"psifd_{g.name}")], col["e1q"], rtol=1e-6)
        np.testing.assert_allclose(X[:, table.index(f"psi2q_{g.name}")], -col["e2q"], rtol=1e-6)
        if not sal:
            np.testing.assert_allclose(X[:, table.index(f"psi1q_{g.name}")], col["e1d"], rtol=1e-6)


def test_without_andes_the_world_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DSEBENCH_ANDES", str(tmp_path / "no-andes-here"))
    with pytest.raises(aw.AndesMissing, match=r"pip install 'dsebench\[andes\]'"):
        aw.andes_version()
    assert main(["dataset", "build", "--preset", "small", "--out", str(tmp_path / "d"), "--world", "andes"]) == 2
    err = capsys.readouterr().err
    assert "dsebench[andes]" in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()  # refused before anything was simulated


# ---- suites and leaderboards (no ANDES needed) -------------------------------------------------
SUITE = """
[dataset]
preset = "small"
scenarios = 20
[evaluation]
test_scenarios = 2
latency_steps = 2
[[estimators]]
name = "mean"
label = "Mean"
[[estimators]]
name = "linear"
label = "Linear"
params = {{ lags = 5, energy = 0.999 }}
[sweep]
layout = ["16,39"]
mismatch = {mismatch}
simulator = {simulator}
events = ["breakers"]
"""


def _suite(tmp_path, mismatch="[0.0, 0.05]", simulator='["dsebench", "andes"]'):
    p = tmp_path / "s.toml"
    p.write_text(SUITE.format(mismatch=mismatch, simulator=simulator))
    return p


def test_suite_axis_simulator_pairs_andes_with_the_design_case_only(tmp_path):
    cells = load_suite(str(_suite(tmp_path))).cells()
    worlds = {(c.simulator, c.mismatch) for c in cells}
    assert worlds == {("dsebench", 0.0), ("dsebench", 0.05), ("andes", 0.0)}
    own = [c for c in cells if c.simulator == "dsebench" and c.mismatch == 0]
    other = [c for c in cells if c.simulator == "andes"]
    assert own[0].fit_key("h", "v") == other[0].fit_key("h", "v")  # one fit, scored in both simulators' worlds
    assert own[0].key("h", "v") != other[0].key("h", "v")
    with pytest.raises(SuiteError, match=r"sweep\.simulator\[1\].*'pscad'"):
        load_suite(str(_suite(tmp_path, simulator='["dsebench", "pscad"]')))
    with pytest.raises(SuiteError, match=r"sweep\.simulator.*mismatch 0"):
        load_suite(str(_suite(tmp_path, mismatch="[0.05]")))


def test_shipped_realistic_suite_has_the_andes_world():
    cells = load_suite("realistic").cells()
    andes = [c for c in cells if c.simulator == "andes"]
    assert andes and {c.mismatch for c in andes} == {0.0} and "breakers" in {c.events for c in andes}


def test_leaderboard_names_the_andes_world_and_labels_the_gap_row():
    assert "ANDES" in world_name(0.0, "breakers", "andes") and "real grid" in world_name(0.0, "breakers", "andes")
    assert "paper" not in world_name(0.0, "oracle", "andes")
    assert row_kind({"estimator_name": "sim_gap"}) == "gap"
    # a filter told everything is a reference in its own simulator's world only
    assert row_kind({"estimator_name": "ekf", "uses_grid_model": True, "mismatch": 0.0, "events": "oracle",
                     "simulator": "andes"}) == "estimator"


# ---- with ANDES ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    case = load_case("ieee39")
    base = aw.convert_case(case, tmp_path_factory.mktemp("andes-case"))
    return case, base, aw.line_index(case, base)


@needs_andes
def test_andes_pre_fault_state_equals_the_power_flow_and_the_angles_share_one_reference(converted):
    case, base, lines = converted
    sc = Scenario(outages=("26-29",), fault=Fault(branch="16-17", location=0.4, z_pu=1e-5), t_fault=0.5,
                  t_clear=0.6, trip=True)
    res = aw.run_scenario(case, base, lines, sc, SIM, n_frames=101)
    assert res["status"] == "ok", res["reason"]
    assert res["unmapped"] == []  # GENROU: every flux maps exactly
    X = res["X"].astype(np.float64)
    model = GridModel(case)
    own = simulate(model, [sc], duration=SIM["duration"], rate=SIM["rate"], dt=SIM["dt"]).full_state()[0]
    op = model.operating_point(sc.outages)
    table = variable_table(model)
    kinds, names = [r["kind"] for r in table], [r["name"] for r in table]
    pre = slice(0, 25)  # t = 0 .. 0.48 s, before the fault at 0.5 s
    for j, kind in enumerate(kinds):
        scale = np.pi / 180 if kind in ("theta", "delta") else 1.0  # compare angles in radians (p.u.)
        np.testing.assert_allclose(X[pre, j] * scale, own[0, j] * scale, atol=1e-4, err_msg=kind)
    # one angle reference: 0 at the slack bus in both
    slack = next(b.number for b in case.buses if b.type == 3)
    assert abs(X[0, names.index(f"theta_{slack:02d}")]) < 1e-6
    np.testing.assert_allclose(X[0, [names.index(f"V_{b.number:02d}") for b in case.buses]], np.abs(op.v0),
                               atol=1e-4)
    # and after the fault the two simulators differ, but not by much: this is a world, not noise
    post = X[30:] - own[30:]
    assert 0 < np.abs(post[:, [i for i, k in enumerate(kinds) if k == "V"]]).max() < 0.1


@needs_andes
def test_the_andes_world_is_cached_hashed_resumable_and_counts_failures(tmp_path, monkeypatch):
    ds = build_dataset(preset_spec("small", n_scenarios=20), progress=False)
    assert len(ds.split_index("test")) >= 2
    calls = []
    real = aw.run_scenario

    def flaky(case, base, lines, scenario, sim, n_frames, **kw):
        calls.append(scenario)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the build is stopped after its first scenario
        return real(case, base, lines, scenario, sim, n_frames, **kw)

    monkeypatch.setattr(aw, "run_scenario", flaky)
    with pytest.raises(KeyboardInterrupt):
        aw.build_andes_world(ds, limit=2, n_jobs=1)
    assert len(list((aw.andes_world_dir(ds, "test2") / "chunks").glob("*.json"))) == 1  # the first is kept

    def fail_second(case, base, lines, scenario, sim, n_frames, **kw):
        calls.append(scenario)
        return aw._failed("ANDES exited with 1: test", 0.0)

    monkeypatch.setattr(aw, "run_scenario", fail_second)
    calls.clear()
    w = aw.build_andes_world(ds, limit=2, n_jobs=1)
    assert len(calls) == 1  # resumed: only the scenario that was not finished ran
    assert w.n_failed == 1 and w.failed.tolist() == [False, True] and np.isnan(w.X[1]).all()
    assert np.isfinite(w.X[0]).all() and w.manifest["failed"][0]["reason"].startswith("ANDES exited")
    assert w.manifest["andes_version"] and (w.path / "case" / "case.json").exists()
    again = aw.build_andes_world(ds, limit=2, n_jobs=1)  # cached: nothing runs
    assert len(calls) == 1 and again.world_hash == w.world_hash
    with open(w.path / "X.npy", "r+b") as f:  # a corrupt file is detected
        f.seek(-8, 2)
        f.write(b"\x00" * 8)
    with pytest.raises(aw.AndesWorldCorrupt, match="X.npy"):
        aw.load_andes_world(w.path)


@needs_andes
def test_a_suite_scores_the_andes_world_beside_dsebench_with_the_gap_row(tmp_path, monkeypatch):
    suite = load_suite(str(_suite(tmp_path, mismatch="[0.0]")))
    df = runner.run_suite(suite, tmp_path / "out", jobs=1, progress=False)
    assert (df["status"] == "ok").all(), df[["estimator", "error"]]
    andes = df[df["simulator"] == "andes"]
    own = df[df["simulator"] == "dsebench"]
    assert set(andes["estimator_name"]) == {"mean", "linear", "svd_floor", "sim_gap"}
    assert "sim_gap" not in set(own["estimator_name"])
    gap = andes[andes["estimator_name"] == "sim_gap"].iloc[0]
    assert 0 < gap["l2rel"] < 10  # the two simulators differ, a little
    lin = lambda part: part[part["estimator_name"] == "linear"].iloc[0]  # noqa: E731
    assert lin(andes)["l2rel"] != lin(own)["l2rel"] and lin(andes)["fit_key"] == lin(own)["fit_key"]
    assert (andes["world_failed"].fillna(0) == 0).all()
    md = render(df, suite.name, "dsebench run s.toml")
    assert "simulated by ANDES" in md and "sim-to-sim gap" in md


@needs_andes
def test_andes_is_never_imported_into_dsebench():
    code = ("import sys, dsebench.bench.cli, dsebench.bench.runner, dsebench.grid_models.andes_world, dsebench.estimators.registry; "
            "print(any(m == 'andes' or m.startswith('andes.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_another_andes_version_is_another_world():
    ds = SimpleNamespace(manifest={"content_hash": "h", "spec": {"case": "ieee39"}})
    assert aw.andes_world_key(ds, "test", "2.0.0") == aw.andes_world_key(ds, "test", "2.0.0")
    assert aw.andes_world_key(ds, "test", "2.0.0") != aw.andes_world_key(ds, "test", "2.0.1")
    assert aw.andes_world_key(ds, "test", "2.0.0") != aw.andes_world_key(ds, "test2", "2.0.0")
