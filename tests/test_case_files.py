"""Parsers and writers of the case files: round trips, provenance, bad input."""

from pathlib import Path

import numpy as np
import pytest

from dsebench.grid_models.errors import CaseDataError, CaseFormatError, DsebenchError
from dsebench.grid_models.export import export_psse
from dsebench.grid_models.io import builtin_case_dir, load_case, read_dyr, read_matpower, read_raw

CASE_DIR = builtin_case_dir("ieee39")


def _net_tuple(case):
    buses = [(b.number, b.type, round(b.vm_pu, 7), round(b.va_deg, 6)) for b in case.buses]
    loads = sorted((ld.bus, ld.p_mw, ld.q_mvar) for ld in case.loads)
    gens = sorted((g.bus, g.p_mw, round(g.q_mvar, 4), g.v_set_pu, g.q_max_mvar, g.q_min_mvar, g.p_max_mw)
                  for g in case.generators)
    branches = sorted((b.from_bus, b.to_bus, b.r_pu, b.x_pu, b.b_pu, round(b.tap, 9), b.shift_deg, b.in_service)
                      for b in case.branches)
    return buses, loads, gens, branches


def test_ieee39_contents(ieee39):
    assert len(ieee39.buses) == 39
    assert len(ieee39.generators) == 10
    assert sum(b.transformer for b in ieee39.branches) == 12
    assert sum(not b.transformer for b in ieee39.branches) == 34
    at = {g.name: g.bus for g in ieee39.generators}
    assert at == {"G01": 39, "G02": 31, "G03": 32, "G04": 33, "G05": 34, "G06": 35, "G07": 36, "G08": 37,
                  "G09": 38, "G10": 30}
    mva = {g.name: g.mbase_mva for g in ieee39.generators}
    assert max(mva, key=mva.get) == "G01" and min(mva, key=mva.get) == "G05"
    hv = [b.number for b in ieee39.buses if b.hv]
    assert hv == list(range(1, 30)) + [39]
    for g in ieee39.generators:
        models = {r.model for r in ieee39.dynamics if (r.bus, r.id) == (g.bus, g.id)}
        assert models == {"GENROU", "IEEET1", "TGOV1"}, g.name


def test_raw_carries_matpower_network_unchanged(ieee39):
    """ieee39.raw is derived from MATPOWER's case39.m: same network and set point."""
    mp = read_matpower(CASE_DIR / "source" / "case39.m")
    assert _net_tuple(mp) == _net_tuple(ieee39)


def test_matpower_reader_matches_pypower_data():
    from pypower.case39 import case39

    ppc = case39()
    mp = read_matpower(CASE_DIR / "source" / "case39.m")
    assert mp.base_mva == ppc["baseMVA"]
    np.testing.assert_allclose([b.vm_pu for b in mp.buses], ppc["bus"][:, 7])
    np.testing.assert_allclose([b.x_pu for b in mp.branches], ppc["branch"][:, 3])
    np.testing.assert_allclose([g.p_mw for g in mp.generators], ppc["gen"][:, 1])


def test_export_parse_round_trip(ieee39, tmp_path):
    raw, dyr = export_psse(ieee39, tmp_path)
    back = load_case(raw)
    assert Path(back.source_files[1]) == dyr
    assert _net_tuple(back) == _net_tuple(ieee39)
    assert [(b.name, b.base_kv) for b in back.buses] == [(b.name, b.base_kv) for b in ieee39.buses]
    assert [(g.name, g.mbase_mva) for g in back.generators] == [(g.name, g.mbase_mva) for g in ieee39.generators]
    assert [(r.model, r.bus, r.id, r.params) for r in back.dynamics] == [
        (r.model, r.bus, r.id, r.params) for r in ieee39.dynamics
    ]
    # a second export of the re-read case is byte-identical: the writer is a fixed point
    raw2, dyr2 = export_psse(back, tmp_path / "again")
    assert raw2.read_text() == raw.read_text()
    assert dyr2.read_text() == dyr.read_text()


def test_case_directory_and_file_forms_agree(ieee39, tmp_path):
    export_psse(ieee39, tmp_path / "mycase", stem="grid")
    from_dir = load_case(tmp_path / "mycase")
    from_file = load_case(tmp_path / "mycase" / "grid.raw", dyr=tmp_path / "mycase" / "grid.dyr")
    assert _net_tuple(from_dir) == _net_tuple(from_file) == _net_tuple(ieee39)


def _raw_lines():
    return (CASE_DIR / "ieee39.raw").read_text().splitlines()


def _write(tmp_path, name, lines):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_raw_bad_number_names_file_line_field(tmp_path):
    lines = _raw_lines()
    lines[5] = lines[5].replace("345.0000", "abc", 1)  # bus 3's BASKV
    p = _write(tmp_path, "bad.raw", lines)
    with pytest.raises(CaseFormatError) as e:
        read_raw(p)
    msg = str(e.value)
    assert "bad.raw:6" in msg and "BASKV" in msg and "'abc'" in msg


def test_raw_wrong_revision(tmp_path):
    lines = _raw_lines()
    lines[0] = lines[0].replace(" 33,", " 36,", 1)
    with pytest.raises(CaseFormatError, match=r"bad.raw:1: field 'REV': RAW revision 36 is not supported \(29 to 35\)"):
        read_raw(_write(tmp_path, "bad.raw", lines))


def test_raw_truncated(tmp_path):
    lines = _raw_lines()[:20]
    with pytest.raises(CaseFormatError, match="file ends inside BUS data"):
        read_raw(_write(tmp_path, "cut.raw", lines))


def test_raw_unknown_bus_reference(tmp_path):
    lines = _raw_lines()
    k = next(i for i, s in enumerate(lines) if "BEGIN LOAD DATA" in s) + 1
    lines[k] = "   99" + lines[k][lines[k].index(","):]
    p = _write(tmp_path, "bad.raw", lines)
    (tmp_path / "bad.dyr").write_text((CASE_DIR / "ieee39.dyr").read_text())
    with pytest.raises(CaseDataError, match="load .* bus 99"):
        load_case(p)


def _dyr(tmp_path, text):
    p = tmp_path / "x.dyr"
    p.write_text(text)
    return p


def test_dyr_errors(tmp_path):
    good = "   39 'TGOV1'   1  0.05 0.5 0.11 0.0 2.1 7.0 0.0 /\n"
    assert read_dyr(_dyr(tmp_path, good))[0].params["R"] == 0.05
    with pytest.raises(CaseFormatError, match=r"x.dyr:2: field 'MODEL': unsupported dynamic model 'ESAC1A'"):
        read_dyr(_dyr(tmp_path, good + "  31 'ESAC1A' 1 1 2 3 /\n"))
    with pytest.raises(CaseFormatError, match=r"x.dyr:1: TGOV1 record for bus 39 has 6 parameters, needs 7"):
        read_dyr(_dyr(tmp_path, "   39 'TGOV1'   1  0.05 0.5 0.11 0.0 2.1 7.0 /\n"))
    with pytest.raises(CaseFormatError, match=r"x.dyr:1: field 'T1': TGOV1 record: 'x' is not a number"):
        read_dyr(_dyr(tmp_path, "   39 'TGOV1'   1  0.05 x 0.11 0.0 2.1 7.0 0.0 /\n"))
    with pytest.raises(CaseFormatError, match=r"x.dyr:2: record is not terminated"):
        read_dyr(_dyr(tmp_path, good + "   39 'TGOV1'   1  0.05 0.5\n"))
    with pytest.raises(CaseFormatError, match=r"R must be > 0"):
        read_dyr(_dyr(tmp_path, "   39 'TGOV1'   1  0.0 0.5 0.11 0.0 2.1 7.0 0.0 /\n"))
    bad_x = "39 'GENROU' 1 7.0 0.05 0.7 0.035 5.0 0.0 2.0 1.9 0.3 0.8 0.4 0.3 0.0 0.0 /\n"
    with pytest.raises(CaseFormatError, match=r"Xd >= Xd_p > Xd_pp > Xl"):
        read_dyr(_dyr(tmp_path, bad_x))


def test_dyr_multiline_record(tmp_path):
    text = "   39 'GENROU'  1  7.0 0.05 0.7 0.035\n  5.0 0.0 2.0 1.9 0.6 0.8\n 0.4 0.3 0.0 0.0 / comment\n"
    rec = read_dyr(_dyr(tmp_path, text))[0]
    assert rec.params["H"] == 5.0 and rec.params["Xl"] == 0.3 and rec.source.endswith("x.dyr:1")


def test_dyr_record_for_missing_generator(tmp_path, ieee39):
    export_psse(ieee39, tmp_path, stem="c")
    (tmp_path / "c.dyr").write_text((tmp_path / "c.dyr").read_text() + "   12 'TGOV1'  1  0.05 0.5 1 0 2 7 0 /\n")
    with pytest.raises(CaseDataError, match=r"c.dyr:\d+: TGOV1 record for bus 12 machine '1' has no generator"):
        load_case(tmp_path / "c.raw")


def test_matpower_errors(tmp_path):
    text = (CASE_DIR / "source" / "case39.m").read_text().splitlines()
    k = next(i for i, s in enumerate(text) if s.startswith("mpc.branch")) + 2
    text[k] = "\t1\t39\t0.001\tzzz\t0.75\t1000\t1000\t1000\t0\t0\t1\t-360\t360;"
    p = tmp_path / "c.m"
    p.write_text("\n".join(text))
    with pytest.raises(CaseFormatError, match=rf"c.m:{k + 1}: field 'BR_X': mpc.branch: 'zzz' is not a number"):
        read_matpower(p)
    text[k] = "\t1\t39\t0.001;"
    p.write_text("\n".join(text))
    with pytest.raises(CaseFormatError, match=rf"c.m:{k + 1}: field 'BR_X': mpc.branch row has 3 columns"):
        read_matpower(p)
    p.write_text("function mpc = x\nmpc.baseMVA = 100;\n")
    with pytest.raises(CaseFormatError, match="mpc.bus is missing"):
        read_matpower(p)


def test_unknown_case_and_format(tmp_path):
    with pytest.raises(DsebenchError, match="not found"):
        load_case("no-such-case")
    p = tmp_path / "net.xml"
    p.write_text("<x/>")
    with pytest.raises(DsebenchError, match="unknown network format '.xml'"):
        load_case(p)
