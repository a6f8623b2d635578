"""PSS/E RAW revisions 29 to 35: the same network written here in each revision's record layouts
(the PSS/E manuals' field orders) reads back to the same case; public v32/v33 files from the ANDES
package (where it is installed) read and solve to their published solutions."""

from pathlib import Path

import numpy as np
import pytest

from dsebench.grid_models.case import Shunt
from dsebench.grid_models.errors import CaseFormatError
from dsebench.grid_models.io import load_case, read_raw
from dsebench.grid_models.powerflow import run_powerflow

REVS = range(29, 36)
TAIL = ["AREA", "TWO-TERMINAL DC", "VSC DC LINE", "IMPEDANCE CORRECTION", "MULTI-TERMINAL DC", "MULTI-SECTION LINE",
        "ZONE", "INTER-AREA TRANSFER", "OWNER", "FACTS DEVICE"]


def _case():
    """ieee39 with a line shunt, a fixed shunt and a switched shunt, so every record type is exercised."""
    import dataclasses

    case = load_case("ieee39")
    br = dataclasses.replace(case.branches[0], shunt_from_pu=complex(0.0, -0.2), shunt_to_pu=complex(0.01, 0.1))
    return dataclasses.replace(case, branches=[br] + case.branches[1:],
                               shunts=[Shunt(bus=4, id="1", g_mw=1.5, b_mvar=30.0)])


SWITCHED = (8, 45.0)  # bus, BINIT [Mvar]


def _sections(rev):
    if rev <= 30:
        return ["BUS", "LOAD", "GENERATOR", "BRANCH", "TRANSFORMER", "AREA", "TWO-TERMINAL DC", "VSC DC LINE",
                "SWITCHED SHUNT"] + TAIL[3:]
    out = ["BUS", "LOAD", "FIXED SHUNT", "GENERATOR", "BRANCH"] + (["SYSTEM SWITCHING DEVICE"] if rev >= 34 else [])
    out += ["TRANSFORMER"] + TAIL + ["SWITCHED SHUNT"]
    out += ["GNE DEVICE"] if rev >= 32 else []
    out += ["INDUCTION MACHINE"] if rev >= 33 else []
    out += ["SUBSTATION"] if rev >= 34 else []
    return out


def write_revision(case, rev, path: Path) -> Path:
    """The case in revision ``rev``'s layouts (a writer for tests: the reader must not be its mirror)."""
    q = lambda s, w=12: "'" + s[:w].ljust(w) + "'"  # noqa: E731
    shunt = {s.bus: s for s in case.shunts}
    area = {b.number: b.area for b in case.buses}
    lines = (["@!IC, SBASE,REV,XFRRAT,NXFRAT,BASFRQ"] if rev >= 34 else [])
    lines += [f"0, {case.base_mva:.2f}, {rev}, 0, 1, {case.frequency_hz:.2f}     / written for a test", "title",
              "second title"]
    if rev >= 34:
        lines += ['GENERAL, THRSHZ=0.0001, PQBRAK=0.7, BLOWUP=5.0', 'NEWTON, ITMXN=20, ACCN=1.0, TOLN=0.1',
                  'RATING, 1, "RATE1 ", "RATING SET 1                    "',
                  "0 / END OF SYSTEM-WIDE DATA, BEGIN BUS DATA"]
    body = {k: [] for k in _sections(rev)}
    for b in case.buses:
        head = f"{b.number},{q(b.name)},{b.base_kv:.4f},{b.type}"
        if rev <= 30:
            s = shunt.get(b.number)
            body["BUS"].append(f"{head},{s.g_mw if s else 0.0},{s.b_mvar if s else 0.0},{b.area},{b.zone},"
                               f"{b.vm_pu:.8f},{b.va_deg:.8f},1")
        else:
            extra = f",{b.vmax_pu},{b.vmin_pu},1.1,0.9" if rev >= 33 else ""
            body["BUS"].append(f"{head},{b.area},{b.zone},1,{b.vm_pu:.8f},{b.va_deg:.8f}{extra}")
    for ld in case.loads:
        rec = f"{ld.bus},{q(ld.id, 2)},{int(ld.in_service)},{area[ld.bus]},1,{ld.p_mw},{ld.q_mvar},0,0,0,0,1"
        rec += {32: ",1", 33: ",1,0", 34: ",1,0,0.0,0.0,0", 35: ",1,0,0.0,0.0,0,'LT'"}.get(rev, "")
        body["LOAD"].append(rec)
    if rev >= 31:
        body["FIXED SHUNT"] = [f"{s.bus},{q(s.id, 2)},1,{s.g_mw},{s.b_mvar}" for s in case.shunts]
    for g in case.generators:
        pq = f"{g.bus},{q(g.id, 2)},{g.p_mw},{g.q_mvar},{g.q_max_mvar},{g.q_min_mvar},{g.v_set_pu},0"
        rest = f"{g.mbase_mva},{g.zsource_r_pu},{g.zsource_x_pu},0,0,1.0,{int(g.in_service)},100.0,{g.p_max_mw},{g.p_min_mw}"
        body["GENERATOR"].append(f"{pq},0,{rest},0.0,1,1.0" if rev == 35 else f"{pq},{rest},1,1.0")
    for br in case.branches:
        if br.transformer:
            continue
        yf, yt = br.shunt_from_pu, br.shunt_to_pu
        ends = f"{br.from_bus},{br.to_bus},{q(br.ckt, 2)},{br.r_pu},{br.x_pu},{br.b_pu}"
        shunts = f"{yf.real},{yf.imag},{yt.real},{yt.imag},{int(br.in_service)}"
        if rev >= 34:
            body["BRANCH"].append(f"{ends},{q('LINE')}," + ",".join([f"{br.rate_a_mva}"] * 12) + f",{shunts},1,0.0,1,1.0")
        else:
            rates = ",".join([f"{br.rate_a_mva}"] * 3)
            body["BRANCH"].append(f"{ends},{rates},{shunts}" + (",0.0,1,1.0" if rev <= 30 else ",1,0.0,1,1.0"))
    for br in case.branches:
        if not br.transformer:
            continue
        body["TRANSFORMER"].append(f"{br.from_bus},{br.to_bus},0,{q(br.ckt, 2)},1,1,1,0.0,0.0,2,{q('')},"
                                   f"{int(br.in_service)},1,1.0")
        body["TRANSFORMER"].append(f"{br.r_pu},{br.x_pu},{case.base_mva}")
        rate = f"{br.rate_a_mva}"
        if rev >= 34:
            rates = ",".join([rate] * 12)
            tail = "0,0,1.1,0.9,1.1,0.9,33,0,0.0,0.0,0.0,0" if rev == 34 else "0,0,0,1.1,0.9,1.1,0.9,33,0,0.0,0.0,0.0"
            body["TRANSFORMER"].append(f"{br.tap},0.0,{br.shift_deg},{rates},{tail}")
        else:
            cnxa = ",0.0" if rev >= 32 else ""
            body["TRANSFORMER"].append(f"{br.tap},0.0,{br.shift_deg},{rate},{rate},{rate},0,0,1.1,0.9,1.1,0.9,33,0,"
                                       f"0.0,0.0{cnxa}")
        body["TRANSFORMER"].append("1.0,0.0")
    bus, binit = SWITCHED
    body["SWITCHED SHUNT"] = [{
        29: f"{bus},0,1.05,0.95,0,'',{binit},1,{binit}",
        30: f"{bus},0,1.05,0.95,0,100.0,'',{binit},1,{binit}",
        31: f"{bus},0,1.05,0.95,0,100.0,'',{binit},1,{binit}",
        35: f"{bus},'1 ',0,0,1,1.05,0.95,0,0,100.0,'',{binit},1,1,{binit}",
    }.get(rev, f"{bus},0,0,1,1.05,0.95,0,100.0,'',{binit},1,{binit}")]
    for section in _sections(rev):
        if rev >= 34:
            lines.append(f"@!  columns of {section}")
        lines += body.get(section, [])
        lines.append(f"0 / END OF {section} DATA")
    lines.append("Q")
    path.write_text("\n".join(lines) + "\n")
    return path


def _network(case):
    sh: dict = {}
    for s in case.shunts:
        g, b = sh.get(s.bus, (0.0, 0.0))
        sh[s.bus] = (round(g + s.g_mw, 9), round(b + s.b_mvar, 9))
    return ([(b.number, b.name, b.base_kv, b.type, round(b.vm_pu, 8), round(b.va_deg, 8)) for b in case.buses],
            sorted((ld.bus, ld.p_mw, ld.q_mvar) for ld in case.loads), sorted(sh.items()),
            [(g.bus, g.id, g.p_mw, g.q_mvar, g.v_set_pu, g.mbase_mva, g.q_max_mvar, g.q_min_mvar) for g in case.generators],
            [(b.from_bus, b.to_bus, b.r_pu, b.x_pu, b.b_pu, b.tap, b.shift_deg, b.transformer, b.shunt_from_pu,
              b.shunt_to_pu) for b in case.branches])


@pytest.mark.parametrize("rev", REVS)
def test_every_revision_reads_back_the_same_network(tmp_path, rev):
    case = _case()
    got = read_raw(write_revision(case, rev, tmp_path / f"r{rev}.raw")).validate()
    expected = _network(case)
    expected[2].append((SWITCHED[0], (0.0, SWITCHED[1])))
    expected[2].sort()
    assert _network(got) == tuple(expected)
    np.testing.assert_allclose(run_powerflow(got).vm_pu, run_powerflow(read_raw(
        write_revision(case, 33, tmp_path / "ref.raw"))).vm_pu, atol=1e-12)


def test_a_section_dsebench_cannot_model_is_named_in_every_revision(tmp_path):
    p = write_revision(_case(), 34, tmp_path / "r34.raw")
    lines = p.read_text().splitlines()
    k = lines.index("0 / END OF SYSTEM SWITCHING DEVICE DATA")
    lines.insert(k, "1,2,'1 ',0.0001," + ",".join(["0.0"] * 12) + ",1,1,1,1,'SW'")
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(CaseFormatError, match=rf"r34.raw:{k + 1}: system switching device data are not supported"):
        read_raw(p)


@pytest.mark.parametrize("name, buses, gens", [("npcc/npcc.raw", 140, 48), ("wecc/wecc.raw", 179, 29),
                                               ("wscc9/wscc9.raw", 9, 3)])
def test_public_v32_and_v33_cases_solve_to_their_published_solution(name, buses, gens, andes_case):
    case = read_raw(andes_case(name)).validate()
    assert (len(case.buses), len(case.generators)) == (buses, gens)
    res = run_powerflow(case)
    vm = np.array([b.vm_pu for b in case.buses])
    va = np.array([b.va_deg for b in case.buses])
    slack = [b.type for b in case.buses].index(3)
    np.testing.assert_allclose(res.vm_pu, vm, atol=2e-5)  # the files store 4 to 5 decimals
    np.testing.assert_allclose(res.va_deg, va - va[slack], atol=2e-3)
