"""The benchmark harness: suites, cells, runner (resume, failures, Dask), leaderboards, report, compare."""

import json
import re

import numpy as np
import pandas as pd
import pytest

import dsebench.bench.runner as runner
from dsebench.bench.cli import main
from dsebench.bench.compare import compare, parse_rules, read_results, relative_change
from dsebench.bench.suite import SuiteError, load_suite, shipped_suites

TINY = """
description = "tiny test suite"
[dataset]
preset = "small"
scenarios = 12
[evaluation]
test_scenarios = 1
latency_steps = 5
[[estimators]]
name = "sdn"
label = "SDN"
params = {{ epochs = 1, window_fraction = 0.2 }}
[[estimators]]
name = "ekf"
label = "EKF"
{extra}
[sweep]
layout = ["A8", "16,39"]
noise = [0.0]
mismatch = [0.0, 0.05]
seeds = [0]
"""


@pytest.fixture(autouse=True)
def data_dir(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("DSEBENCH_DATA", str(tmp_path_factory.getbasetemp() / "datasets"))
    runner._CACHE.clear()


def _suite(tmp_path, extra=""):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY.format(extra=extra))
    return p


def test_shipped_suites_load():
    names = set(shipped_suites())
    assert {"smoke", "paper-pmu-count", "paper-placement", "paper-noise", "full"} <= names
    for n in names:
        assert load_suite(n).cells()
    assert len(load_suite("paper-pmu-count").cells()) == 80  # 10 estimators (2 baselines, 3 searches) x A1..A8
    for n in names:  # every shipped suite carries the baselines
        assert {"mean", "linear"} <= {e.name for e in load_suite(n).estimators}, n


@pytest.mark.parametrize("text, message", [
    ("[dataset]\npreset='small'\n[sweep]\nlayout=['A8']\n", "key 'estimators': missing"),
    ("[dataset]\npreset='small'\nbogus=1\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\n",
     "key 'dataset.bogus': unknown key"),
    ("[dataset]\npreset='huge'\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\n", "key 'dataset.preset'"),
    ("[dataset]\n[[estimators]]\nname='nope'\n[sweep]\nlayout=['A8']\n", "key 'estimators[0].name': unknown estimator"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8','Q7']\n", "key 'sweep.layout[1]'"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\nnoise=['x']\n",
     "key 'sweep.noise[0]': noise 'x' is not allowed"),
    # the worlds and what estimators are told
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\nmismatch=[0.0, 1.0]\n",
     "key 'sweep.mismatch[1]': mismatch 1.0 must be a fraction in [0, 1)"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\nmismatch=[-0.1]\n", "key 'sweep.mismatch[0]'"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\nevents=['oracle', 'scada']\n",
     "key 'sweep.events[1]': unknown events level 'scada' (allowed: oracle, breakers, none)"),
    ("[dataset]\n[evaluation]\nbreaker_delay=-1\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\n",
     "key 'evaluation.breaker_delay'"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\ntopology_known=[false]\n",
     "key 'sweep.topology_known': this axis was retired; use events"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\nmodel_error=[0.05]\n",
     "key 'sweep.model_error': this axis was retired; use mismatch"),
    ("[dataset]\n[[estimators]]\nname='sdn'\n[sweep]\nlayout=['A8']\ndropout=[1.5]\n", "key 'sweep.dropout'"),
    ("[dataset\n", "not valid TOML"),
    # estimator hyperparameters: checked when the suite loads, not in every cell after the dataset
    ("[dataset]\n[[estimators]]\nname='sdn'\nparams={epoch=3}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.epoch': sdn has no hyperparameter 'epoch'"),
    ("[dataset]\n[[estimators]]\nname='sdn'\nparams={lr_schedule='linear'}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.lr_schedule': SDN: lr_schedule must be 'constant' or 'cosine', not 'linear'"),
    ("[dataset]\n[[estimators]]\nname='shred'\nparams={epochs=4.5}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.epochs': SHRED: epochs must be an integer >= 1, not 4.5"),
    ("[dataset]\n[[estimators]]\nname='sdn'\nparams={epochs=5, patience=8}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.patience': SDN: patience = 8 is above the cap epochs = 5"),
    ("[dataset]\n[[estimators]]\nname='residual'\nparams={correction={name='sdn', params={epochs=2, patience=5}}}\n"
     "[sweep]\nlayout=['A8']\n", "key 'estimators[0].params.correction.params.patience': Residual: correction: SDN: "
     "patience = 5 is above"),
    ("[dataset]\n[[estimators]]\nname='residual'\nparams={base={name='nope'}}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.base.name': unknown estimator 'nope'"),
    ("[dataset]\n[[estimators]]\nname='linear'\nlayout_seeds={A5=[0, 1]}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].layout_seeds.A5': layout 'A5' is not one this estimator runs"),
    ("[dataset]\n[[estimators]]\nname='linear'\nlayout_seeds={A8=[1, 1]}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].layout_seeds.A8': seeds [1, 1] must be distinct integers >= 0"),
    ("[dataset]\n[[estimators]]\nname='linear'\nlayout_seeds={A8=['x']}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].layout_seeds.A8': entry 'x' is not a int"),
    ("[dataset]\n[[estimators]]\nname='ukf'\nparams={alpha=0}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.alpha': UKF: alpha must be a number in (0, 1]"),
    ("[dataset]\n[[estimators]]\nname='ensemble'\nlayouts=['B1','B2']\nparams={members=[{name='sdn', "
     "params={dropout=1.0}}]}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.members[0].params.dropout': Ensemble: members[0]: SDN: dropout must be"),
    ("[dataset]\n[[estimators]]\nname='ensemble'\nparams={members=[{name='sdn', params={bogus=1}}]}\n"
     "[sweep]\nlayout=['A8']\n", "key 'estimators[0].params.members[0].params.bogus': sdn has no hyperparameter"),
    ("[dataset]\n[[estimators]]\nname='ensemble'\nparams={members=[{params={}}]}\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.members[0].name': missing"),
    ("[dataset]\n[[estimators]]\nname='ensemble'\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].params.members': must be a non-empty array"),
    # randomised training designs: a fraction in [0, 1), for learned estimators only
    ("[dataset]\n[[estimators]]\nname='sdn'\ntrain_mismatch=1.0\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].train_mismatch': train_mismatch 1.0 must be a fraction in [0, 1)"),
    ("[dataset]\n[[estimators]]\nname='sdn'\ntrain_mismatch='5%'\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].train_mismatch'"),
    ("[dataset]\n[[estimators]]\nname='ekf'\ntrain_mismatch=0.05\n[sweep]\nlayout=['A8']\n",
     "key 'estimators[0].train_mismatch': 'ekf' is fitted on no training data"),
])
def test_suite_errors_name_the_key(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SuiteError, match=re.escape(message)):
        load_suite(str(p))


def test_cells_share_one_fit_per_fit_point(tmp_path):
    cells = load_suite(str(_suite(tmp_path))).cells()
    sdn = [c for c in cells if c.estimator.name == "sdn"]
    assert len(sdn) == 4 and {c.mismatch for c in sdn} == {0.0, 0.05}  # every estimator meets the grid
    fits = {c.fit_key("h", "v") for c in sdn}
    assert len(fits) == 2  # one fit per layout, scored in both worlds
    keys = {c.key("h", "v") for c in cells}
    assert len(keys) == len(cells)
    assert cells[0].key("h", "v", {"test_scenarios": 1}) != cells[0].key("h", "v", {"test_scenarios": 2})


def _break_fit(monkeypatch, label):
    """Cells of the estimator ``label`` fail in fit (valid hyperparameters, a failure at run time)."""
    real = runner.build_estimator

    def build(cell, case):
        est = real(cell, case)
        if cell.estimator.label == label:
            def fail(*args):
                raise RuntimeError("bogus: this fit fails on purpose")
            est._fit = fail
        return est

    monkeypatch.setattr(runner, "build_estimator", build)


def test_run_report_resume_and_failures(tmp_path, monkeypatch, capsys):
    suite = _suite(tmp_path, extra='[[estimators]]\nname = "sdn"\nlabel = "broken"\nparams = { epochs = 1 }\n')
    _break_fit(monkeypatch, "broken")
    out, lb = tmp_path / "res", tmp_path / "lb"
    real = runner.run_group
    calls = []

    def flaky(cells, *a):
        calls.extend(c.identity() for c in cells)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(cells, *a)

    monkeypatch.setattr(runner, "run_group", flaky)
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(lb), "--json"]) == 130
    assert len(list((out / "cells").glob("*.json"))) == 2  # the finished fit's two worlds were kept
    calls.clear()
    monkeypatch.setattr(runner, "run_group", lambda cells, *a: calls.extend(c.identity() for c in cells)
                        or real(cells, *a))
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(lb), "--resume", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["cells"] == 12 and summary["errors"] == 4 and len(calls) == 10  # only the missing cells ran
    calls.clear()
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(lb), "--json"]) == 0
    assert calls == []  # a second run finds every cell done
    capsys.readouterr()

    df = read_results(out)
    assert (out / "results.csv").exists()
    ok = df[df["status"] == "ok"]
    assert set(ok["estimator"]) == {"SDN", "EKF", "SVD floor (η = 0.99)"} and (ok["l2rel"] > 0).all()
    floor = ok[ok["estimator_name"] == "svd_floor"]
    assert set(floor["layout"]) == set(ok["layout"]) and (floor["svd_rank"] > 0).all()
    sdn = ok[ok["estimator"] == "SDN"]
    assert (floor["l2rel"].min() < sdn["l2rel"].min()) and (sdn["svd_rank"] == floor["svd_rank"].iloc[0]).all()
    broken = df[df["estimator"] == "broken"]
    assert (broken["status"] == "error").all() and broken["error"].str.contains("bogus").all()
    for col in ("fit_s", "latency_p50_ms", "latency_p99_ms", "diverged", "lost_track", "recover_median_s",
                "obs_verdict", "env_commit", "env_version_torch", "seed", "dataset_hash", "l2rel_dx", "l2rel_theta",
                "mismatch", "events", "world_hash", "train_precision"):
        assert col in df.columns
    from dsebench.estimators.shred import native_bf16

    # the precision each cell trained in, beside code_version, and on the board's footer
    assert set(ok.loc[ok["estimator"] == "SDN", "train_precision"]) == {"bf16" if native_bf16() else "fp32"}
    assert set(ok.loc[ok["estimator"] == "EKF", "train_precision"]) == {"fp64"}
    assert df.loc[df["mismatch"] > 0, "world_hash"].str.len().min() > 0
    md = (lb / "tiny.md").read_text()
    detail = (lb / "tiny-detail.md").read_text()
    for heading in ("## Verdict", "## Mean ℓ2,rel [%]", "grid ≠ design model (mismatch 0.05)", "the paper's world",
                    "Reproduce: `dsebench run", "SVD floor (η = 0.99): floor, not an estimator",
                    "EKF (model and events known)", "Best deployable estimator per layout", "Training precision: ",
                    "(lowest; n too small to test)", "No interval where a cell has fewer than 5 test scenarios",
                    "Not tested (fewer than 5 paired scenarios)", "[tiny-detail.md](tiny-detail.md)"):
        assert heading in md, heading
    from dsebench.bench.leaderboard import measured_table

    # the measured channels against the rest: in the real grid's world (here, the 5 % world as if told
    # only the breakers), one "measured / rest" cell per estimator and layout
    real = ok.assign(events=np.where(ok["mismatch"] > 0, "breakers", ok["events"]))
    table = measured_table(real)
    sdn_a8 = real[(real["estimator"] == "SDN") & (real["layout"] == "A8") & (real["mismatch"] > 0)].iloc[0]
    assert f"{sdn_a8['l2rel_measured']:.3g} / {sdn_a8['l2rel_unmeasured']:.3g}" in table
    assert measured_table(ok) is None  # no real grid's world in these results
    for heading in ("## Mean ℓ2,rel of Δx [%]", "per variable class", "Failures: divergences, lost tracks",
                    "Observability of each layout", "Per-step latency", "Reproduce: `dsebench run", "[tiny.md](tiny.md)",
                    "## Where the run's time went", "CPU hours (one core per worker"):
        assert heading in detail, heading
    cost = detail.split("## Where the run's time went")[1]
    sdn_row = next(line for line in cost.splitlines() if line.startswith("| SDN"))
    assert [c.strip() for c in sdn_row.split("|")[2:4]] == [str(len(sdn)), "2"]  # its cells; one fit per layout
    assert len(md.split("## Verdict")[1].split("\n## ")[0].splitlines()) <= 40  # the verdict on one screen
    scores = pd.read_parquet(out / "scores.parquet")
    assert set(scores["phase"]) == {"all", "pre_fault", "fault_on", "first_second", "settled"}
    assert set(scores["key"]) == set(df.loc[df["status"] == "ok", "key"])  # every cell, floors included
    assert (lb / "tiny-heatmap.png").exists() and (lb / "tiny-reconstruction.png").exists()
    # the learning curve of each SDN fit (one per layout, shared by both worlds), its figure and table;
    # a 1-epoch fit is budget-bound, and its cells in the tables say so
    assert len(list((out / "curves").glob("*.csv"))) == 2 and (lb / "tiny-learning-curves.png").exists()
    assert "## Learned fits" in detail and "† yes" in detail and "1 / 1" in detail
    assert "† budget-bound fit" in md and sdn["budget_bound"].all() and not sdn["stopped_early"].any()

    # report rebuilds from stored results without running anything
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("report must not run cells"))
    (lb / "tiny.md").unlink()
    assert main(["report", str(out), "--leaderboards", str(lb)]) == 0
    again = (lb / "tiny.md").read_text()
    cut = lambda s: s.split("Reproduce:")[0]  # noqa: E731
    assert cut(again) == cut(md)
    # and still names the run that reproduces the numbers, beside the report that rebuilt the file
    run_line = md.split("Reproduce: ")[1].splitlines()[0]
    assert again.split("Reproduce: ")[1].startswith(run_line + " (this file rebuilt")
    assert "`dsebench report RESULTS`" in again  # this machine's folders are not part of the recipe
    assert str(out) not in again and str(lb) not in again


def test_a_boards_reproduce_line_names_no_local_folder():
    from dsebench.bench.report import portable_command

    run = ("dsebench run realistic -j 2 --out /root/runs/realistic --resume --json --leaderboards=/tmp/lb "
           "--only estimator=dae,layout=A5")
    assert portable_command(run) == "dsebench run realistic -j 2 --only estimator=dae,layout=A5"
    assert portable_command("dsebench run smoke -j 1 --executor dask --scheduler tcp://10.0.0.1:8786") == \
        "dsebench run smoke -j 1 --executor dask"
    assert portable_command("dsebench report /root/runs/x --leaderboards /tmp/lb") == "dsebench report RESULTS"
    assert portable_command("dsebench report results/npcc-pmu-count") == "dsebench report results/npcc-pmu-count"
    assert portable_command("dsebench run 'my suite.toml' -j 2") == "dsebench run 'my suite.toml' -j 2"


def test_a_collected_boards_reproduce_line_is_the_whole_suite():
    """A board collected from pieces (`dsebench report --collect`) is reproduced by the whole
    suite, not by the last piece's `--only` command that its results folder recorded."""
    from dsebench.bench.report import portable_command, whole_suite_command

    piece = "dsebench run realistic -j 2 --out /root/runs/realistic --only estimator=dae,layout=A5 --plan"
    assert whole_suite_command(piece) == "dsebench run realistic -j 2 --out /root/runs/realistic"
    assert portable_command(whole_suite_command(piece)) == "dsebench run realistic -j 2"
    assert whole_suite_command("dsebench run smoke --only=estimator=ekf") == "dsebench run smoke"
    assert whole_suite_command("dsebench run 'my suite.toml'") == "dsebench run 'my suite.toml'"


RANDOMISED = """
description = "randomised training designs"
[dataset]
preset = "small"
scenarios = 6
[evaluation]
test_scenarios = 1
latency_steps = 2
[[estimators]]
name = "sdn"
label = "SDN"
params = { epochs = 1, window_fraction = 0.2 }
[[estimators]]
name = "sdn"
label = "SDN (randomised 5 %)"
train_mismatch = 0.05
params = { epochs = 1, window_fraction = 0.2 }
[sweep]
layout = ["A8"]
noise = [0.0]
mismatch = [0.05]
"""


def test_randomised_training_designs(tmp_path, capsys):
    from dsebench.grid_models.dataset import Dataset
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.perturb import draw_factors
    from dsebench.grid_models.worlds import build_world, world_entropy

    suite = tmp_path / "randomised.toml"
    # train_mismatch = 0 is today's fit: the same cell and fit keys (so the same fit, bit for bit)
    zero = tmp_path / "zero.toml"
    zero.write_text(RANDOMISED.replace("train_mismatch = 0.05", "train_mismatch = 0").replace("randomised 5 %", "m0"))
    plain, m0 = (load_suite(str(zero)).cells()[i] for i in (0, 1))
    assert plain.key("h", "v") == m0.key("h", "v") and plain.fit_key("h", "v") == m0.fit_key("h", "v")
    suite.write_text(RANDOMISED)
    ds = runner.dataset_for(load_suite(str(suite)).dataset)
    assert isinstance(ds, Dataset)
    for split in ("train", "val"):  # what the run builds before its cells, here on both cores
        build_world(ds, 0.05, seed=0, split=split, n_jobs=2)
    out = tmp_path / "res"
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json"]) == 0
    capsys.readouterr()
    df = read_results(out).set_index("estimator")
    rnd = df.loc["SDN (randomised 5 %)"]
    assert rnd["train_mismatch"] == 0.05 and rnd["fit_key"] != df.loc["SDN", "fit_key"]
    assert rnd["l2rel"] != df.loc["SDN", "l2rel"]  # other training data, another fit
    test = build_world(ds, 0.05, seed=0, split="test")  # built by the run: loaded, not simulated
    test_grids = {json.dumps(f, sort_keys=True) for f in test.factors}
    design = json.dumps(draw_factors(load_case("ieee39"), 0.0, [0]), sort_keys=True)  # every factor 1
    for split in ("train", "val"):
        w = build_world(ds, 0.05, seed=0, split=split)
        assert list(w.index) == list(ds.split_index(split))
        grids = [json.dumps(f, sort_keys=True) for f in w.factors]
        assert len(set(grids)) == len(grids) and design not in grids  # each scenario its own grid, off the design
        assert not set(grids) & test_grids  # and off every test grid
        assert not np.array_equal(w.X, np.asarray(ds.X)[w.index])
    # the training worlds' seeds never equal a test world's, whatever the seed, scenario and attempt
    test_seeds = {tuple(world_entropy(s, "test", k, a)) for s in range(4) for k in range(12) for a in range(3)}
    assert not test_seeds & {tuple(world_entropy(s, sp, k, a)) for s in range(4) for sp in ("train", "val")
                             for k in range(12) for a in range(3)}


def test_a_run_where_every_cell_fails_says_why_and_keeps_the_results(tmp_path, monkeypatch, capsys):
    suite = tmp_path / "bad.toml"
    suite.write_text(TINY.split("[[estimators]]")[0]
                     + '[[estimators]]\nname = "sdn"\nparams = { epochs = 1 }\n'
                     + '[sweep]\nlayout = ["A8"]\n')
    _break_fit(monkeypatch, "sdn")
    out, lb = tmp_path / "out", tmp_path / "lb"
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(lb), "--json"]) == 2
    err = capsys.readouterr().err
    assert "none of the 1 cells succeeded" in err and "fails on purpose" in err and "Traceback" not in err
    kept = read_results(out)
    assert kept.loc[kept["estimator_name"] == "sdn", "status"].tolist() == ["error"]  # the cell's record is kept
    assert not (lb / "bad.md").exists()


def test_a_wrong_hyperparameter_stops_the_run_before_any_cell(tmp_path, monkeypatch, capsys):
    suite = _suite(tmp_path, extra='[[estimators]]\nname = "shred"\nparams = { lr_schedule = "linear" }\n')
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("no cell may run"))
    out = tmp_path / "out"
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json"]) == 2
    err = capsys.readouterr().err
    assert f"{suite}: key 'estimators[2].params.lr_schedule': SHRED: lr_schedule must be" in err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize("params, key", [
    ('name = "shred"\nparams = { train_precision = "bf16" }', "estimators[2].params.train_precision"),
    ('name = "tuned"\nparams = { estimator = { name = "sdn" }, grid = { train_precision = ["fp32", "bf16"] } }',
     "estimators[2].params.grid.train_precision"),
    ('name = "ensemble"\nparams = { members = [{ name = "sdn", params = { train_precision = "bf16" } }] }',
     "estimators[2].params.members[0].params.train_precision"),
])
def test_explicit_bf16_without_native_bf16_stops_the_run_at_suite_load(tmp_path, monkeypatch, capsys, no_native_bf16,
                                                                      params, key):
    suite = _suite(tmp_path, extra=f"[[estimators]]\n{params}\n")
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("no cell may run"))
    monkeypatch.setattr("dsebench.grid_models.dataset.build_dataset", lambda *a, **k: pytest.fail("nothing may be built"))
    out = tmp_path / "out"
    assert main(["run", str(suite), "--out", str(out), "--leaderboards", str(tmp_path / "lb")]) == 2
    err = capsys.readouterr().err
    assert f"{suite}: key '{key}'" in err and "train_precision = 'bf16' needs native bfloat16" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_only_selects_cells(tmp_path):
    cells = load_suite(str(_suite(tmp_path))).cells()
    assert len(runner.select(cells, "estimator=EKF,layout=A8")) == 2
    assert len(runner.select(cells, "estimator=sdn")) == 4
    assert len(runner.select(cells, "estimator=sdn,mismatch=0.05")) == 2
    with pytest.raises(Exception, match="selects no cell"):
        runner.select(cells, "layout=B9")
    with pytest.raises(Exception, match="unknown key"):
        runner.select(cells, "colour=red")


def test_plan_says_what_is_done_and_prices_the_rest_from_the_done_cells(tmp_path, monkeypatch, capsys):
    from dsebench.bench import plan

    suite_path, out = _suite(tmp_path), tmp_path / "res"
    assert main(["run", str(suite_path), "--plan", "--out", str(out)]) != 0  # no such folder: says so
    assert str(out) in capsys.readouterr().err
    for only in ("estimator=EKF,layout=A8", "estimator=SDN,layout=A8,mismatch=0.05"):
        assert main(["run", str(suite_path), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json",
                     "--only", only]) == 0
    capsys.readouterr()
    monkeypatch.setattr(runner, "run_group", lambda *a: pytest.fail("--plan must not run cells"))
    cells = plan.plan(load_suite(str(suite_path)), out)
    assert len(cells) == 8 and cells["done"].sum() == 3
    done = cells[cells["done"]]
    ekf, sdn = cells[cells["estimator"] == "EKF"], cells[cells["estimator"] == "SDN"]
    # EKF's cells left, on the other layout, are priced at its done cells' median scoring time
    assert np.allclose(ekf.loc[~ekf["done"], "estimate_s_left"], ekf.loc[ekf["done"], "estimate_s"].median())
    # SDN's other world at A8 reuses the fit; its other layout's fit is charged once, to one cell
    sdn_fit = done.loc[done["estimator"] == "SDN", "fit_s"].iloc[0]
    assert sdn.loc[(sdn["layout"] == "A8") & ~sdn["done"], "fit_s_left"].tolist() == [0.0]
    assert sorted(sdn.loc[sdn["layout"] != "A8", "fit_s_left"]) == [0.0, sdn_fit]
    table = plan.summary(cells).set_index("estimator")
    assert table.loc["SDN", "cells done"] == "1 / 4" and table.loc["SDN", "fits done"] == "1 / 2"
    assert np.isclose(table.loc["SDN", "CPU h spent"] * 3600, sdn_fit + done.loc[done["estimator"] == "SDN",
                                                                                   "estimate_s"].sum())
    left = cells.loc[cells["estimator"] == "SDN", ["estimate_s_left", "fit_s_left"]].to_numpy().sum() / 3600
    assert np.isclose(table.loc["SDN", "CPU h left"], left)
    assert main(["run", str(suite_path), "--plan", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 of 8 cells done" in text and "| m0.05 breakers" not in text and "| m0.05 oracle" in text
    # a cell left with no unit cost (its estimator has no done cell) is "?", not a printed nan
    unpriced = cells.copy()
    unpriced.loc[~unpriced["done"], "estimate_s_left"] = np.nan
    shown = plan.render(unpriced, "tiny", out)
    assert "| ?" in shown and "nan" not in shown and "marked ?" in shown
    # cells of another dataset (built on a machine whose numpy or OpenBLAS took other code paths) are
    # named, not silently ignored
    alien = json.loads(sorted((out / "cells").glob("*.json"))[0].read_text())
    (out / "cells" / "alien.json").write_text(json.dumps({**alien, "dataset_hash": "f" * 64}))
    shown = plan.render(plan.plan(load_suite(str(suite_path)), out), "tiny", out)
    assert "Not reused: 1 cell in" in shown and "ffffffffffff" in shown
    (out / "cells" / "alien.json").unlink()
    # a cell done with other code is left: the plan keys cells as the run does
    monkeypatch.setattr(runner, "cell_code_version", lambda cell, case: "other code")
    assert not plan.plan(load_suite(str(suite_path)), out)["done"].any()


def test_a_partial_run_keeps_its_board_beside_its_cells(tmp_path, monkeypatch, capsys):
    """run --only without --leaderboards must not overwrite the suite's board in leaderboards/ with
    a board of a few cells: it goes to OUT/leaderboards."""
    suite_path, out = _suite(tmp_path), tmp_path / "res"
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(suite_path), "--out", str(out), "--json", "--only", "estimator=EKF,layout=A8"]) == 0
    assert json.loads(capsys.readouterr().out)["leaderboard"] == str(out / "leaderboards" / "tiny.md")
    assert (out / "leaderboards" / "tiny.md").exists() and not (tmp_path / "leaderboards").exists()


def test_a_packed_run_unpacks_into_the_same_board(tmp_path, capsys):
    """runs/SUITE, the form a repository keeps of a board run across sessions: the cells byte for
    byte, the scores and sums in float32; unpacked, the runner's own files and the same board."""
    suite_path, out, packed, back = _suite(tmp_path), tmp_path / "res", tmp_path / "runs" / "tiny", tmp_path / "back"
    assert main(["archive", "pack", str(out), "--into", str(packed)]) == 2  # nothing there: says so
    assert str(out) in capsys.readouterr().err and not packed.exists()
    assert main(["run", str(suite_path), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json",
                 "--only", "estimator=EKF"]) == 0
    capsys.readouterr()
    cells = sorted((out / "cells").glob("*.json"))
    assert main(["archive", "pack", str(out), "--into", str(packed)]) == 0
    assert f"{len(cells)} cells packed" in capsys.readouterr().out
    assert main(["archive", "pack", str(out), "--into", str(packed)]) == 0  # only what is missing is added
    assert "0 cells packed" in capsys.readouterr().out
    scored = [c.stem for c in cells if (out / "scores" / f"{c.stem}.npz").exists()]
    assert scored and not list(packed.glob("**/fits"))
    assert main(["archive", "unpack", str(packed), "--out", str(back)]) == 0
    for c in cells:
        assert (back / "cells" / c.name).read_bytes() == c.read_bytes()
    for key in scored:
        a, b = runner.read_scenario_sums(out, key), runner.read_scenario_sums(back, key)
        assert set(a) == set(b) and np.array_equal(a["ids"], b["ids"]) and list(a["kinds"]) == list(b["kinds"])
        for k in ("e2", "x2", "dx2"):
            assert b[k].dtype == np.float64 and np.allclose(a[k], b[k], rtol=1e-6, atol=0)
        ta, tb = (pd.read_parquet(d / "scores" / f"{key}.parquet") for d in (out, back))
        assert list(ta.columns) == list(tb.columns) and (ta.dtypes == tb.dtypes).all()
        pd.testing.assert_frame_equal(ta, tb, rtol=1e-6)
    (out / "run_command.txt").unlink()  # a piece's command is not packed: the board of pieces names the suite's
    assert main(["report", str(out), "--leaderboards", str(tmp_path / "lb1")]) == 0
    assert main(["report", str(back), "--leaderboards", str(tmp_path / "lb2")]) == 0
    assert (tmp_path / "lb1" / "tiny.md").read_text() == (tmp_path / "lb2" / "tiny.md").read_text()
    # a packed cell whose sums are missing is named, not a traceback
    for f in (packed / "sums").glob("a-*.npz"):
        f.unlink()
    assert main(["archive", "unpack", str(packed), "--out", str(tmp_path / "again")]) == 2
    err = capsys.readouterr().err
    assert "its sums e2" in err and "Traceback" not in err


def test_a_board_from_cells_of_two_runs_is_refused_with_the_cells_named(tmp_path, capsys):
    import shutil

    suite_path, out = _suite(tmp_path), tmp_path / "res"
    assert main(["run", str(suite_path), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json",
                 "--only", "estimator=EKF,layout=A8"]) == 0
    capsys.readouterr()
    # a stale cell beside the new one: the same estimator, layout, world and seed under another key
    # (what OUT/cells keeps after a code change), and report collecting every cell file
    cell = sorted((out / "cells").glob("*.json"))[0]
    row = json.loads(cell.read_text())
    stale = "0" * 20
    (out / "cells" / f"{stale}.json").write_text(json.dumps({**row, "key": stale}))
    for ext in ("npz", "parquet"):
        shutil.copy(out / "scores" / f"{row['key']}.{ext}", out / "scores" / f"{stale}.{ext}")
    scores = pd.read_parquet(out / "scores" / f"{stale}.parquet")
    scores.assign(key=stale).to_parquet(out / "scores" / f"{stale}.parquet", index=False)
    (out / "results.parquet").unlink()
    assert main(["report", str(out), "--leaderboards", str(tmp_path / "lb2")]) != 0
    err = capsys.readouterr().err
    assert "EKF at A8" in err and "cells of different runs" in err and "Traceback" not in err
    assert not (tmp_path / "lb2" / "tiny.md").exists()


def test_floors_written_again_by_other_code_are_one_row_and_disagreeing_ones_are_refused(tmp_path, capsys):
    """A results folder continued by a piece run with other code holds each SVD floor twice (its
    key names the package's code version): one row on the board where they agree."""
    import shutil

    from dsebench.bench.report import _one_reference_per_point

    suite_path, out = _suite(tmp_path), tmp_path / "res"
    assert main(["run", str(suite_path), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json",
                 "--only", "estimator=EKF,layout=A8"]) == 0
    capsys.readouterr()
    floors = sorted((out / "cells").glob("floor-*.json"))
    assert floors
    for i, f in enumerate(floors):  # the same floors under the keys another code version gives them
        row = json.loads(f.read_text())
        other = f"floor-{i:020d}"
        (out / "cells" / f"{other}.json").write_text(json.dumps({**row, "key": other, "code_version": "other"}))
        shutil.copy(out / "scores" / f"{row['key']}.npz", out / "scores" / f"{other}.npz")
        pd.read_parquet(out / "scores" / f"{row['key']}.parquet").assign(key=other).to_parquet(
            out / "scores" / f"{other}.parquet", index=False)
    (out / "results.parquet").unlink()
    assert main(["report", str(out), "--leaderboards", str(tmp_path / "lb2")]) == 0
    df = _one_reference_per_point(read_results(out))
    assert (df["estimator_name"] == "svd_floor").sum() == len(floors)
    row = json.loads((out / "cells" / "floor-00000000000000000000.json").read_text())
    (out / "cells" / "floor-00000000000000000000.json").write_text(json.dumps({**row, "l2rel": row["l2rel"] + 1}))
    (out / "results.parquet").unlink()
    capsys.readouterr()
    assert main(["report", str(out), "--leaderboards", str(tmp_path / "lb3")]) != 0
    assert "cells of different runs" in capsys.readouterr().err


def test_report_collect_builds_the_board_of_every_piece_run_into_a_folder(tmp_path, capsys):
    suite_path, out = _suite(tmp_path), tmp_path / "res"
    for only in ("estimator=EKF,layout=A8,mismatch=0", "estimator=EKF,layout=A8,mismatch=0.05"):  # two pieces
        assert main(["run", str(suite_path), "--out", str(out), "--leaderboards", str(tmp_path / "lb"), "--json",
                     "--only", only]) == 0
    capsys.readouterr()
    worlds = lambda: set(read_results(out).query("estimator == 'EKF'")["mismatch"])  # noqa: E731
    assert worlds() == {0.05}  # results.parquet: the last piece's cells
    assert main(["report", str(out), "--collect", "--leaderboards", str(tmp_path / "lb2")]) == 0
    assert worlds() == {0.0, 0.05}
    board = (tmp_path / "lb2" / "tiny.md").read_text()
    assert "the paper's world" in board and "mismatch 0.05" in board
    # reproduced by the whole suite, not by the last piece's --only command the folder recorded
    reproduce = board.split("Reproduce: `")[1].split("`")[0]
    assert "--only" not in reproduce and reproduce.startswith("dsebench run ")


def _blas_threads():
    from threadpoolctl import threadpool_info

    return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})


def test_each_worker_gets_its_share_of_blas_threads():
    """`-j N`: each forked worker's BLAS pool is cut to its share of the cores. numpy is loaded before
    the CLI reads -j, so an environment variable set then reaches no forked worker; with the
    parent's pool of 2 threads, -j 2 on 2 cores ran 4 busy threads."""
    import os
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from threadpoolctl import threadpool_limits

    jobs = os.cpu_count() or 1  # a share of one thread each, whatever the machine
    with threadpool_limits(limits=2, user_api="blas"):  # the parent's pool as dsebench run has it on 2 cores
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("fork"), initializer=runner._share_cores,
                                 initargs=(jobs,)) as pool:
            assert pool.submit(_blas_threads).result() == [1]


def test_dask_gives_the_same_results_as_local(tmp_path):
    pytest.importorskip("distributed")
    suite = load_suite(str(_suite(tmp_path)))
    only = "estimator=SDN,layout=A8"  # one fit, scored in both worlds
    local = runner.run_suite(suite, tmp_path / "local", only=only, progress=False)
    dask = runner.run_suite(suite, tmp_path / "dask", only=only, executor="dask", jobs=1, progress=False)
    cols = ["estimator", "layout", "l2rel", "l2rel_dx", "l2rel_V", "l2rel_theta"]
    pd.testing.assert_frame_equal(local[cols].reset_index(drop=True), dask[cols].reset_index(drop=True))


def test_compare_gates_on_regressions(tmp_path):
    base = {"estimator": ["SHRED", "SDN"], "layout": ["A8", "A8"], "noise": [0.0, 0.0], "dropout": [0.0, 0.0],
            "mismatch": [0.0, 0.0], "events": ["oracle", "oracle"], "seed": [0, 0], "status": ["ok", "ok"],
            "l2rel": [2.0, 3.0], "latency_p50_ms": [0.3, 0.1]}
    old = pd.DataFrame(base)
    new = old.copy()
    new.loc[0, "l2rel"] = 2.2  # +10 %
    _, bad = compare(old, new, parse_rules("l2rel:+5%"))
    assert len(bad) == 1 and "SHRED" in bad[0]
    _, fine = compare(old, new, parse_rules("l2rel:+15%,latency_p50_ms:+0.5"))
    assert fine == []
    old.to_csv(tmp_path / "old.csv", index=False)
    new.to_csv(tmp_path / "new.csv", index=False)
    assert main(["compare", str(tmp_path / "old.csv"), str(tmp_path / "new.csv"), "--fail-on", "l2rel:+5%"]) == 1
    assert main(["compare", str(tmp_path / "old.csv"), str(tmp_path / "new.csv"), "--fail-on", "l2rel:+20%"]) == 0
    with pytest.raises(Exception, match="METRIC:"):
        parse_rules("l2rel>5")


def test_compare_names_the_sweep_point_and_handles_a_zero_baseline():
    ident = {"estimator": ["EKF", "EKF"], "layout": ["A5", "A5"], "noise": [0.0, 0.0], "dropout": [0.0, 0.1],
             "mismatch": [0.05, 0.05], "events": ["breakers", "oracle"], "seed": [0, 1], "status": ["ok", "ok"]}
    old = pd.DataFrame({**ident, "diverged": [0.0, 2.0]})
    new = pd.DataFrame({**ident, "diverged": [1.0, 2.0]})
    table, bad = compare(old, new, parse_rules("diverged:+10%"))
    assert bad == ["diverged of EKF on A5 (α=0, mismatch 0.05, events breakers, seed 0) rose by inf % "
                   "(0 -> 1), above +10 %"]
    assert "α=0, dropout 0.1, mismatch 0.05, seed 1" in table and "+inf %" in table
    assert relative_change(0.0, 0.0) == 0.0 and relative_change(0.0, -1.0) == -float("inf")
    assert relative_change(2.0, 1.0) == -50.0


def test_every_row_records_the_environment_the_run_started_with(tmp_path, monkeypatch):
    """A commit made while a long run goes on must not relabel its later rows: the environment is
    taken once, when the run starts, and handed to every group and to the floors."""
    calls = []

    def env():
        calls.append(1)
        return {"commit": f"commit{len(calls)}", "dirty": False}

    monkeypatch.setattr(runner, "environment", env)
    df = runner.run_suite(load_suite(str(_suite(tmp_path))), tmp_path / "out", progress=False)
    assert set(df["env_commit"]) == {"commit1"} and len(df) > 2


def test_the_realistic_suite_runs_three_seeds_of_the_learned_rows_at_a1_a5_a8_on_every_test_scenario():
    suite = load_suite("realistic")
    assert suite.evaluation["test_scenarios"] == 0  # all 68
    seeds = {}
    for c in suite.cells():
        seeds.setdefault((c.estimator.label, c.layout), set()).add(c.seed)
    for label in ("SHRED", "SDN", "Linear", "Mean"):
        assert all(seeds[(label, lay)] == ({0, 1, 2} if lay in ("A1", "A5", "A8") else {0})
                   for lay in suite.sweep["layout"])
    assert all(seeds[("EKF", lay)] == {0} for lay in suite.sweep["layout"])


def test_a_board_of_a_partial_run_says_which_cells_it_lacks():
    """A board rebuilt from a run not yet finished (a long board run in pieces) opens by saying so,
    and names the missing cells by estimator, world, seed and layouts; a complete one says nothing."""
    from dsebench.bench.leaderboard import _layout_runs, partial_note
    from dsebench.bench.report import missing_cells

    assert _layout_runs(["A3", "A1", "A2", "A5", "B4+B5"]) == "A1–A3, A5, B4+B5"
    cells = load_suite("smoke").cells()
    df = pd.DataFrame([c.identity() for c in cells])
    assert missing_cells(df, "smoke").empty
    assert missing_cells(df, "not-a-shipped-suite") is None  # a user's suite file: its cells are not known here
    gone = [c for c in cells if c.estimator.label == cells[0].estimator.label and c.layout in ("A5", "A8")]
    assert gone
    keep = df[[c not in gone for c in cells]]
    missing = missing_cells(keep, "smoke")
    assert len(missing) == len(gone) and set(missing["layout"]) == {"A5", "A8"}
    note = "\n".join(partial_note(missing, "smoke"))
    assert f"{len(cells) - len(gone)} of the suite's {len(cells)} cells" in note
    assert f"- {cells[0].estimator.label}, " in note and ": A5, A8" in note
