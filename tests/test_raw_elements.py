"""Line shunts and three-winding transformers: read from RAW files written here, solved by the
power flow against PYPOWER on the same network, kept by the dynamics and the export."""

import dataclasses

import numpy as np
import pytest
from pypower.api import ppoption, runpf

from dsebench.grid_models.dynamics import Fault, GridModel, Topology
from dsebench.grid_models.errors import CaseFormatError
from dsebench.grid_models.export import export_psse
from dsebench.grid_models.io import builtin_case_dir, load_case, read_raw
from dsebench.grid_models.powerflow import run_powerflow

CASE_DIR = builtin_case_dir("ieee39")


def _lines():
    return (CASE_DIR / "ieee39.raw").read_text().splitlines()


def _write(tmp_path, name, lines, dyr=True):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    if dyr:
        (tmp_path / (p.stem + ".dyr")).write_text((CASE_DIR / "ieee39.dyr").read_text())
    return p


def _to_ppc(case):
    """The case as a PYPOWER case (bus, gen, branch matrices): the independent solver's input."""
    bus = []
    load = {}
    for ld in case.loads:
        if ld.in_service:
            p, q = load.get(ld.bus, (0.0, 0.0))
            load[ld.bus] = (p + ld.p_mw, q + ld.q_mvar)
    shunt = {}
    for s in case.shunts:
        if s.in_service:
            g, b = shunt.get(s.bus, (0.0, 0.0))
            shunt[s.bus] = (g + s.g_mw, b + s.b_mvar)
    for b in case.buses:
        p, q = load.get(b.number, (0.0, 0.0))
        g, bs = shunt.get(b.number, (0.0, 0.0))
        bus.append([b.number, b.type, p, q, g, bs, 1, b.vm_pu, b.va_deg, b.base_kv, 1, 1.1, 0.9])
    gen = [[g.bus, g.p_mw, g.q_mvar, g.q_max_mvar, g.q_min_mvar, g.v_set_pu, g.mbase_mva, int(g.in_service),
            g.p_max_mw, g.p_min_mw] + [0] * 11 for g in case.generators]
    branch = [[br.from_bus, br.to_bus, br.r_pu, br.x_pu, br.b_pu, 0, 0, 0, br.ratio, br.shift_deg,
               int(br.in_service), -360, 360] for br in case.branches]
    return {"version": "2", "baseMVA": case.base_mva, "bus": np.array(bus, float), "gen": np.array(gen, float),
            "branch": np.array(branch, float)}


def _solve(ppc):
    res, ok = runpf(ppc, ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-12))
    assert ok
    return res


# ---- line shunts ----------------------------------------------------------------------------
def _with_line_shunts(tmp_path):
    lines = _lines()
    k = next(i for i, s in enumerate(lines) if "BEGIN BRANCH DATA" in s) + 1  # branch 1-2
    f = lines[k].split(",")
    f[9:13] = ["0.01", "-0.5", "0.02", "0.3"]  # GI, BI, GJ, BJ: a reactor at bus 1, a capacitor at 2
    lines[k] = ",".join(f)
    return _write(tmp_path, "shunts.raw", lines)


def test_line_shunts_are_read_solved_and_exported(tmp_path):
    case = load_case(_with_line_shunts(tmp_path))
    br = case.branches[0]
    assert (br.from_bus, br.to_bus) == (1, 2)
    assert br.shunt_from_pu == complex(0.01, -0.5) and br.shunt_to_pu == complex(0.02, 0.3)
    # PYPOWER has no line shunts: an in-service line's shunts are bus shunts there (MW/Mvar at 1 p.u.)
    ppc = _to_ppc(case)
    for bus, y in ((1, br.shunt_from_pu), (2, br.shunt_to_pu)):
        row = np.flatnonzero(ppc["bus"][:, 0] == bus)[0]
        ppc["bus"][row, 4] += y.real * case.base_mva
        ppc["bus"][row, 5] += y.imag * case.base_mva
    ref = _solve(ppc)
    res = run_powerflow(case)
    np.testing.assert_allclose(res.vm_pu, ref["bus"][:, 7], atol=1e-8)
    np.testing.assert_allclose(res.va_deg, ref["bus"][:, 8], atol=1e-6)
    assert np.abs(res.vm_pu - run_powerflow(load_case("ieee39")).vm_pu).max() > 1e-3  # they do something
    raw, _ = export_psse(case, tmp_path / "out")
    again = read_raw(raw)
    assert again.branches[0].shunt_from_pu == br.shunt_from_pu and again.branches[0].shunt_to_pu == br.shunt_to_pu


def test_line_shunts_stay_at_the_line_ends_in_a_fault_and_go_out_with_the_line(tmp_path):
    from dsebench.grid_models.case import Shunt

    case = load_case(_with_line_shunts(tmp_path))
    br = case.branches[0]
    # the same admittances as bus shunts at the line's ends, on a line without line shunts
    as_bus = dataclasses.replace(
        case, branches=[dataclasses.replace(br, shunt_from_pu=0j, shunt_to_pu=0j)] + case.branches[1:],
        shunts=case.shunts + [Shunt(bus=n, id="L", g_mw=y.real * case.base_mva, b_mvar=y.imag * case.base_mva)
                              for n, y in ((1, br.shunt_from_pu), (2, br.shunt_to_pu))])
    line, bus = GridModel(case), GridModel(as_bus)
    op_l, op_b = line.operating_point(), bus.operating_point()
    np.testing.assert_allclose(op_l.v0, op_b.v0, atol=1e-10)  # in service: the same network
    fault = Topology(fault=Fault(branch="1-2", location=0.3, z_pu=1e-3))
    np.testing.assert_allclose(line.network_solution(op_l, fault).m_bus, bus.network_solution(op_b, fault).m_bus,
                               atol=1e-10)  # the split line keeps its shunts at its ends
    tripped = Topology(outages=frozenset({"1-2"}))
    gap = np.abs(line.network_solution(op_l, tripped).m_bus - bus.network_solution(op_b, tripped).m_bus).max()
    assert gap > 1e-4  # opened, the line takes its shunts with it; bus shunts stay


# ---- three-winding transformers ----------------------------------------------------------------
THREE_W = ["    12,    11,    13,'1 ',1,2,1,0.0,0.0,2,'T12-11-13   ',1,   1,1.0",
           "0.0016,0.0435,100.00,0.0024,0.0870,200.00,0.0020,0.0600,100.00,1.01,-5.0",
           "1.006,0.0,0,500.00,500.00,500.00,0,0,1.1,0.9,1.1,0.9,33,0,0.0,0.0",
           "1.000,0.0,0,500.00,500.00,500.00,0,0,1.1,0.9,1.1,0.9,33,0,0.0,0.0",
           "0.990,0.0,2.5,500.00,500.00,500.00,0,0,1.1,0.9,1.1,0.9,33,0,0.0,0.0"]


def _three_winding(tmp_path, stat=1):
    """ieee39 with its transformers 12-11 and 12-13 replaced by one three-winding transformer."""
    lines = _lines()
    start = next(i for i, s in enumerate(lines) if "BEGIN TRANSFORMER DATA" in s) + 1
    out, i = lines[:start], start
    while not lines[i].startswith("0 "):
        rec = lines[i:i + 4]
        ij = tuple(int(x) for x in rec[0].split(",")[:2])
        if ij not in ((12, 11), (12, 13)):
            out += rec
        i += 4
    t = list(THREE_W)
    t[0] = t[0].replace(",1,   1,1.0", f",{stat},   1,1.0")
    return _write(tmp_path, f"t3w{stat}.raw", out + t + lines[i:])


def test_three_winding_transformer_is_its_star_equivalent(tmp_path):
    case = read_raw(_three_winding(tmp_path))
    star = case.buses[-1]
    assert star.number == 40 and star.vm_pu == 1.01 and star.va_deg == -5.0
    w = [b for b in case.branches if b.to_bus == star.number]
    assert [b.from_bus for b in w] == [12, 11, 13] and all(b.transformer for b in w)
    z = [complex(b.r_pu, b.x_pu) for b in w]
    # the star impedances add up pairwise to the winding-to-winding ones (CZ = 2: on SBASE1-2 etc.)
    z12, z23, z31 = complex(0.0016, 0.0435), complex(0.0024, 0.0870) * 100 / 200, complex(0.0020, 0.0600)
    np.testing.assert_allclose([z[0] + z[1], z[1] + z[2], z[2] + z[0]], [z12, z23, z31], atol=1e-15)
    assert [b.ratio for b in w] == [1.006, 1.0, 0.99] and [b.shift_deg for b in w] == [0.0, 0.0, 2.5]


def test_three_winding_power_flow_matches_pypower(tmp_path):
    case = load_case(_three_winding(tmp_path))
    ref = _solve(_to_ppc(case))
    res = run_powerflow(case)
    np.testing.assert_allclose(res.vm_pu, ref["bus"][:, 7], atol=1e-8)
    np.testing.assert_allclose(res.va_deg, ref["bus"][:, 8], atol=1e-6)
    # and the export writes the star equivalent, which reads back to the same network
    raw, _ = export_psse(case, tmp_path / "out")
    np.testing.assert_allclose(run_powerflow(load_case(raw)).vm_pu, res.vm_pu, atol=1e-10)


@pytest.mark.parametrize("stat, out", [(0, {12, 11, 13}), (2, {11}), (3, {13}), (4, {12})])
def test_three_winding_status_takes_windings_out(tmp_path, stat, out):
    case = read_raw(_three_winding(tmp_path, stat))
    star = case.buses[-1].number
    off = {b.from_bus for b in case.branches if b.to_bus == star and not b.in_service}
    assert off == out


def test_three_winding_bad_status_and_unknown_bus_are_named(tmp_path):
    with pytest.raises(CaseFormatError, match=r"field 'STAT'"):
        read_raw(_three_winding(tmp_path, 7))
    lines = (tmp_path / "t3w7.raw").read_text().splitlines()
    k = next(i for i, s in enumerate(lines) if s.startswith("    12,    11,    13"))
    lines[k] = lines[k].replace("    13,'1 '", "    99,'1 '")
    with pytest.raises(CaseFormatError, match=rf"bad.raw:{k + 1}: field 'K': .*bus 99"):
        read_raw(_write(tmp_path, "bad.raw", lines, dyr=False))
