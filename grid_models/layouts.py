"""Named PMU layouts: the paper's A1..A8 (by short-circuit power) and B1..B9 (fixed clusters).

A layout is a list of bus numbers; every PMU reports V, theta and f of its bus. Each built-in
case has its own A counts and B clusters (``A_COUNTS_BY_CASE``, ``B_CLUSTERS_BY_CASE``); any
other case gets ieee39's A counts (capped at its number of buses) and no B clusters.
"""

from __future__ import annotations

from .case import GridCase
from .errors import DsebenchError
from .shortcircuit import short_circuit_power

#: A1..A8: how many of the buses with the highest S_cc get a PMU (A1: all 39).
A_COUNTS = {"A1": 39, "A2": 30, "A3": 20, "A4": 10, "A5": 5, "A6": 3, "A7": 2, "A8": 1}
#: NPCC 140-bus: every bus, then about halving down to one PMU
A_COUNTS_NPCC = {"A1": 140, "A2": 70, "A3": 35, "A4": 16, "A5": 8, "A6": 4, "A7": 2, "A8": 1}

#: B1..B9: the paper's placement clusters (Table "locationPMUs").
B_CLUSTERS = {
    "B1": [1, 4, 8, 11, 12, 16, 18, 19, 20, 25],
    "B2": [2, 3, 5, 9, 13, 14, 22, 23, 27, 28],
    "B3": [6, 7, 10, 15, 17, 21, 24, 26, 29, 39],
    "B4": [1, 12, 13, 14, 16],
    "B5": [2, 9, 11, 18, 28],
    "B6": [8, 19, 20, 24, 39],
    "B7": [5, 7, 10, 17, 27],
    "B8": [3, 4, 22, 23, 29],
    "B9": [6, 15, 21, 25, 26],
}

#: NPCC 140-bus, in the spirit of the paper's: B1..B3 are 15 buses spread over the whole system
#: (every 9th bus by number, from bus 1, 4 and 7: the numbering follows the six areas); B4..B9 are
#: 8 buses concentrated in one area each (area 1 New England, 2 New York, then areas 3 to 6),
#: evenly spaced through the area's bus numbers. Neither looks at S_cc.
B_CLUSTERS_NPCC = {
    "B1": [1, 10, 19, 28, 37, 46, 55, 64, 73, 82, 91, 100, 109, 118, 127],
    "B2": [4, 13, 22, 31, 40, 49, 58, 67, 76, 85, 94, 103, 112, 121, 130],
    "B3": [7, 16, 25, 34, 43, 52, 61, 70, 79, 88, 97, 106, 115, 124, 133],
    "B4": [1, 5, 10, 14, 19, 23, 28, 32],
    "B5": [37, 41, 46, 50, 55, 59, 64, 68],
    "B6": [73, 74, 75, 76, 78, 79, 80, 81],
    "B7": [83, 86, 90, 94, 98, 102, 106, 110],
    "B8": [114, 115, 116, 117, 119, 120, 121, 122],
    "B9": [124, 126, 128, 130, 132, 134, 136, 138],
}

A_COUNTS_BY_CASE = {"ieee39": A_COUNTS, "npcc": A_COUNTS_NPCC}
B_CLUSTERS_BY_CASE = {"ieee39": B_CLUSTERS, "npcc": B_CLUSTERS_NPCC}

LAYOUT_NAMES = tuple(A_COUNTS) + tuple(B_CLUSTERS)


def named_layouts(case: GridCase) -> dict[str, list[int]]:
    """All named layouts of ``case``: A-layouts from its S_cc ranking, B-clusters as given.

    The tables are chosen by the case's name (a case loaded from a file keeps its file's name, so
    it gets the default: ieee39's A counts, and ieee39's B clusters where it has those buses)."""
    ranking = short_circuit_power(case).ranking()
    counts = A_COUNTS_BY_CASE.get(case.name, A_COUNTS)
    out = {name: sorted(ranking[: min(k, len(ranking))]) for name, k in counts.items()}
    buses = set(case.bus_index())
    for name, cluster in B_CLUSTERS_BY_CASE.get(case.name, B_CLUSTERS).items():
        if set(cluster) <= buses:
            out[name] = list(cluster)
    return out


def resolve_layout(spec, case: GridCase) -> list[int]:
    """A layout name (``A5``), a comma-separated bus list (``"1,4,39"``) or a list of ints -> bus numbers."""
    if isinstance(spec, str) and spec.upper() in LAYOUT_NAMES:
        layouts = named_layouts(case)
        if spec.upper() not in layouts:
            raise DsebenchError(f"layout {spec} names buses that case {case.name!r} does not have")
        return layouts[spec.upper()]
    if isinstance(spec, str):
        try:
            buses = [int(s) for s in spec.replace(" ", "").split(",") if s]
        except ValueError:
            raise DsebenchError(f"layout {spec!r} is neither a layout name ({', '.join(LAYOUT_NAMES)}) "
                                "nor a comma-separated list of bus numbers") from None
    else:
        buses = [int(b) for b in spec]
    known = case.bus_index()
    for b in buses:
        if b not in known:
            raise DsebenchError(f"layout bus {b} is not a bus of case {case.name!r}")
    if not buses or len(set(buses)) != len(buses):
        raise DsebenchError(f"layout {spec!r} must list distinct buses, at least one")
    return buses
