"""The built-in npcc case: found where its (GPL-3, not shipped) files are, its layouts, preset and suite."""

import shutil

import numpy as np
import pytest

from dsebench.grid_models.dataset import PRESETS, preset_spec
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.io import loader
from dsebench.grid_models.io.loader import BUILTIN_CASES, external_case_files, load_case, resolve_case


@pytest.fixture
def npcc_dir(tmp_path, monkeypatch, andes_case):
    """A user's directory of the npcc files, named by $DSEBENCH_NPCC_DIR."""
    d = tmp_path / "npcc_files"
    d.mkdir()
    for f in ("npcc.raw", "npcc_full.dyr"):
        shutil.copy(andes_case(f"npcc/{f}"), d / f)
    monkeypatch.setenv("DSEBENCH_NPCC_DIR", str(d))
    return d


def test_npcc_is_built_in_but_ships_no_data():
    assert "npcc" in BUILTIN_CASES
    shipped = {p.name for p in loader.builtin_case_dir("npcc").iterdir()}
    assert not {n for n in shipped if n.endswith((".raw", ".dyr", ".m"))}, "GPL-3 data must not be shipped"


def test_npcc_is_read_from_the_env_directory_first(npcc_dir):
    net, dyr = resolve_case("npcc")
    assert (net, dyr) == (npcc_dir / "npcc.raw", npcc_dir / "npcc_full.dyr")
    case = load_case("npcc")
    assert case.name == "npcc" and (len(case.buses), len(case.generators)) == (140, 48)


def test_npcc_missing_files_and_missing_package_say_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("DSEBENCH_NPCC_DIR", str(tmp_path))
    with pytest.raises(DsebenchError, match=r"npcc.raw, npcc_full.dyr not found in .*DSEBENCH_NPCC_DIR"):
        resolve_case("npcc")
    monkeypatch.delenv("DSEBENCH_NPCC_DIR")
    monkeypatch.setattr(loader.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(DsebenchError, match=r"not shipped .*GPL-3.*pip install 'dsebench\[andes\]'.*DSEBENCH_NPCC_DIR"):
        external_case_files("npcc")


def test_npcc_without_its_files_is_a_clean_cli_error(tmp_path, monkeypatch, capsys):
    from dsebench.bench.cli import main

    monkeypatch.setenv("DSEBENCH_NPCC_DIR", str(tmp_path))
    assert main(["grid", "info", "--case", "npcc"]) == 2
    err = capsys.readouterr().err
    assert "DSEBENCH_NPCC_DIR" in err and "Traceback" not in err


def test_list_suites_without_npcc_files_lists_the_rest_and_says_why(tmp_path, monkeypatch, capsys):
    """A plain install (no ANDES) still lists every suite: npcc's as not runnable here, with the reason."""
    import json

    from dsebench.bench.cli import main

    monkeypatch.setenv("DSEBENCH_NPCC_DIR", str(tmp_path))  # a directory without npcc's files
    assert main(["list", "suites", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["npcc-pmu-count"]["cells"] is None and "DSEBENCH_NPCC_DIR" in rows["npcc-pmu-count"]["description"]
    assert rows["smoke"]["cells"] > 0


def test_npcc_layouts_follow_its_own_tables(npcc_dir):
    from dsebench.grid_models.layouts import A_COUNTS_NPCC, B_CLUSTERS_NPCC, named_layouts
    from dsebench.grid_models.shortcircuit import short_circuit_power

    case = load_case("npcc")
    lay = named_layouts(case)
    assert [len(lay[f"A{k}"]) for k in range(1, 9)] == [140, 70, 35, 16, 8, 4, 2, 1] == list(A_COUNTS_NPCC.values())
    ranking = short_circuit_power(case).ranking()
    assert lay["A8"] == [ranking[0]] and set(lay["A5"]) == set(ranking[:8])
    numbers = sorted(b.number for b in case.buses)
    for name, start in (("B1", 0), ("B2", 3), ("B3", 6)):  # every 9th bus, spread over all areas
        assert lay[name] == numbers[start::9][:15]
    area = {b.number: b.area for b in case.buses}
    for k, name in enumerate(("B4", "B5", "B6", "B7", "B8", "B9")):  # one area each
        assert len(lay[name]) == 8 and {area[b] for b in lay[name]} == {k + 1}
    assert {k: lay[k] for k in B_CLUSTERS_NPCC} == B_CLUSTERS_NPCC


def test_npcc_preset_is_the_paper_drawing_on_npcc():
    spec = preset_spec("npcc")
    paper = PRESETS["paper"]
    assert spec.case == "npcc" and spec.n_scenarios == 340
    for k in ("duration", "n_configurations", "clear_min", "clear_max", "trip_probability", "rate", "dt"):
        assert getattr(spec, k) == getattr(paper, k), k


def test_npcc_suite_expands_on_the_npcc_case(npcc_dir):
    from dsebench.bench.suite import load_suite

    suite = load_suite("npcc-pmu-count")
    cells = suite.cells()
    assert len(cells) == 8 * 7 * 2 and {c.layout for c in cells} == {f"A{k}" for k in range(1, 9)}
    assert {c.events for c in cells} == {"breakers"} and {c.mismatch for c in cells} == {0.0, 0.05}


def test_a_suite_checks_explicit_buses_against_its_own_case(npcc_dir, tmp_path):
    from dsebench.bench.suite import SuiteError, load_suite

    text = (open(loader.CASES_DIR.parent.parent / "bench" / "suites" / "npcc-pmu-count.toml").read()
            .replace('layout = ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "A8"]', 'layout = ["101,140"]'))
    p = tmp_path / "ok.toml"
    p.write_text(text)
    assert load_suite(str(p)).cells()[0].layout == "101,140"  # bus 140 exists on npcc, not on ieee39
    p.write_text(text.replace("101,140", "101,141"))
    with pytest.raises(SuiteError, match="141"):
        load_suite(str(p))


def test_mismatch_worlds_perturb_gencls_and_ieeex1(npcc_dir):
    from dsebench.grid_models.perturb import apply_factors, draw_factors

    case = load_case("npcc")
    f = draw_factors(case, 0.1, 7)
    models = {(r.bus, r.id, r.model) for r in case.dynamics}
    cls = [g for g in case.generators if (g.bus, g.id, "GENCLS") in models]
    x1 = [g for g in case.generators if (g.bus, g.id, "IEEEX1") in models]
    assert cls and x1
    assert all({"H", "D"} <= set(f[g.name]) for g in cls)
    assert all({"KA", "TA", "KE", "TE"} <= set(f[g.name]) for g in x1)
    out = apply_factors(case, f)
    g = cls[0]
    nom = case.dynamic(g, "machine").params["H"]
    assert np.isclose(out.dynamic(out.generator(g.name), "machine").params["H"], nom * f[g.name]["H"])


def test_simulate_npcc_from_the_cli(npcc_dir, tmp_path):
    import pandas as pd

    from dsebench.bench.cli import main

    out = tmp_path / "traj.csv"
    assert main(["simulate", "--case", "npcc", "--fault-line", "7-15", "--fault-location", "0.5", "--clear", "0.1",
                 "--trip", "--duration", "2", "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert df.shape == (101, 1 + 624) and np.isfinite(df.to_numpy()).all()
    assert df["V_140"].iloc[0] > 0.9 and df["V_07"].min() < df["V_07"].iloc[0]  # the fault's sag at bus 7
