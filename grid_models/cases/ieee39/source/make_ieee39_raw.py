"""Derive ``ieee39.raw`` (PSS/E v33) from MATPOWER's ``case39.m``.

The network, the loads and the power-flow set point are MATPOWER's, unchanged.
What the RAW adds is the naming and the ratings of the model the paper simulated
(DIgSILENT PowerFactory's "39 Bus New England System"): bus names ``Bus 01``..,
nominal voltages (generator terminals 30..38 at 16.5 kV, bus 12 at 138 kV, bus 20
at 230 kV, the rest 345 kV), generator machine ids 1..10 (so G01 is at bus 39,
G02..G09 at 31..38, G10 at 30) with their rated MVA as MBASE, and each
machine's subtransient reactance as its source impedance ZX.

Run from the project root:  python grid_models/cases/ieee39/source/make_ieee39_raw.py
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from dsebench.grid_models.io import read_dyr, read_matpower, write_raw

HERE = Path(__file__).resolve().parent
CASE_DIR = HERE.parent

#: bus -> (machine id, rated MVA): DIgSILENT's ratings; G01 is the 10000 MVA equivalent of the rest of the grid
MACHINES = {39: ("1", 10000.0), 31: ("2", 700.0), 32: ("3", 800.0), 33: ("4", 800.0), 34: ("5", 300.0),
            35: ("6", 800.0), 36: ("7", 700.0), 37: ("8", 700.0), 38: ("9", 1000.0), 30: ("10", 1000.0)}
BASE_KV = {**{n: 16.5 for n in range(30, 39)}, 12: 138.0, 20: 230.0}


def main() -> None:
    mp = read_matpower(HERE / "case39.m")
    xpp = {r.bus: r.params["Xd_pp"] for r in read_dyr(CASE_DIR / "ieee39.dyr") if r.model == "GENROU"}
    buses = [replace(b, name=f"Bus {b.number:02d}", base_kv=BASE_KV.get(b.number, 345.0)) for b in mp.buses]
    gens = []
    for g in mp.generators:
        mid, mva = MACHINES[g.bus]
        gens.append(replace(g, id=mid, name=f"G{int(mid):02d}", mbase_mva=mva, zsource_x_pu=xpp[g.bus]))
    gens.sort(key=lambda g: int(g.id))
    case = replace(mp, name="ieee39", buses=buses, generators=gens,
                   title="IEEE 39-bus New England (MATPOWER case39, DIgSILENT names)")
    write_raw(case, CASE_DIR / "ieee39.raw")


if __name__ == "__main__":
    main()
