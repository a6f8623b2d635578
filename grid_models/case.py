"""The case: plain dataclasses of buses, loads, shunts, generators, branches
and dynamic-model records, as read from the case files.

Units are in the field names (``_mw``, ``_mvar``, ``_kv``, ``_deg``, ``_pu``).
Impedances of branches are in per unit on the system base (``GridCase.base_mva``
and the bus base voltage); generator dynamic data are on the machine base
(``Generator.mbase_mva``), as in PSS/E.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .errors import CaseDataError

#: Bus types, PSS/E IDE codes (1 PQ, 2 PV, 3 slack, 4 isolated); MATPOWER uses the same codes.
PQ, PV, SLACK, ISOLATED = 1, 2, 3, 4

#: Buses at or above this base voltage are "high voltage" (the paper's 30 HV buses).
HV_THRESHOLD_KV = 100.0


@dataclass(frozen=True)
class Bus:
    number: int
    name: str
    base_kv: float
    type: int  # PQ, PV, SLACK or ISOLATED
    vm_pu: float = 1.0  # voltage magnitude (power-flow start or solution)
    va_deg: float = 0.0  # voltage angle, degrees
    area: int = 1
    zone: int = 1
    vmax_pu: float = 1.1
    vmin_pu: float = 0.9

    @property
    def hv(self) -> bool:
        return self.base_kv >= HV_THRESHOLD_KV


@dataclass(frozen=True)
class Load:
    bus: int
    id: str
    p_mw: float
    q_mvar: float
    in_service: bool = True


@dataclass(frozen=True)
class Shunt:
    """Fixed shunt admittance at nominal voltage: G in MW, B in Mvar (B > 0 capacitive)."""

    bus: int
    id: str
    g_mw: float
    b_mvar: float
    in_service: bool = True


@dataclass(frozen=True)
class Generator:
    bus: int
    id: str
    name: str
    p_mw: float
    q_mvar: float
    q_max_mvar: float
    q_min_mvar: float
    v_set_pu: float
    mbase_mva: float
    p_max_mw: float
    p_min_mw: float = 0.0
    in_service: bool = True
    #: source impedance on the machine base (PSS/E ZSORCE), used for short circuit
    #: when the dynamic data give no subtransient reactance
    zsource_r_pu: float = 0.0
    zsource_x_pu: float = 0.0


@dataclass(frozen=True)
class Branch:
    """A line or a two-winding transformer (pi model, MATPOWER convention).

    ``ratio`` is the off-nominal turns ratio at the from side (0 means a line,
    i.e. ratio 1 without a transformer); ``shift_deg`` the phase shift.
    ``shunt_from_pu`` / ``shunt_to_pu``: line-connected shunt admittances G + jB at the
    from and to ends (PSS/E's GI + jBI, GJ + jBJ; p.u. on the system base), switched
    with the branch; a winding of a three-winding transformer is a branch to its star bus.
    """

    from_bus: int
    to_bus: int
    ckt: str
    r_pu: float
    x_pu: float
    b_pu: float
    rate_a_mva: float = 0.0
    ratio: float = 0.0
    shift_deg: float = 0.0
    in_service: bool = True
    transformer: bool = False
    shunt_from_pu: complex = 0j
    shunt_to_pu: complex = 0j

    @property
    def tap(self) -> float:
        return self.ratio if self.ratio != 0.0 else 1.0


@dataclass(frozen=True)
class DynamicRecord:
    """One record of a DYR file: a model attached to a generator (bus, machine id)."""

    model: str
    bus: int
    id: str
    params: dict
    source: str = ""  # "file:line" where the record starts


@dataclass
class GridCase:
    name: str
    base_mva: float
    frequency_hz: float
    buses: list[Bus]
    loads: list[Load] = field(default_factory=list)
    shunts: list[Shunt] = field(default_factory=list)
    generators: list[Generator] = field(default_factory=list)
    branches: list[Branch] = field(default_factory=list)
    dynamics: list[DynamicRecord] = field(default_factory=list)
    title: str = ""
    source_files: tuple[str, ...] = ()

    # ---- look-ups -------------------------------------------------------
    def bus_index(self) -> dict[int, int]:
        """Bus number -> position in ``buses``."""
        return {b.number: i for i, b in enumerate(self.buses)}

    def generator(self, name: str) -> Generator:
        for g in self.generators:
            if g.name == name:
                return g
        raise CaseDataError(f"case {self.name!r} has no generator {name!r}")

    def dynamic(self, gen: Generator, group: str) -> DynamicRecord | None:
        """The record of one model group ('machine', 'exciter', 'governor', 'pss') for a generator."""
        from .dyr_models import MODEL_GROUP

        for rec in self.dynamics:
            if rec.bus == gen.bus and rec.id == gen.id and MODEL_GROUP.get(rec.model) == group:
                return rec
        return None

    def branch_names(self) -> list[str]:
        return branch_names(self.branches)

    def validate(self) -> "GridCase":
        """Check cross-references; raise :class:`CaseDataError` naming the offender."""
        numbers = self.bus_index()
        if len(numbers) != len(self.buses):
            seen = set()
            for b in self.buses:
                if b.number in seen:
                    raise CaseDataError(f"case {self.name!r}: bus {b.number} is defined twice")
                seen.add(b.number)
        for kind, items, attrs in (
            ("load", self.loads, ("bus",)),
            ("shunt", self.shunts, ("bus",)),
            ("generator", self.generators, ("bus",)),
            ("branch", self.branches, ("from_bus", "to_bus")),
            ("dynamic record", self.dynamics, ("bus",)),
        ):
            for item in items:
                for a in attrs:
                    if getattr(item, a) not in numbers:
                        label = getattr(item, "name", None) or getattr(item, "model", None) or kind
                        raise CaseDataError(
                            f"case {self.name!r}: {kind} {label} refers to bus {getattr(item, a)}, "
                            "which is not in the bus data"
                        )
        if sum(b.type == SLACK for b in self.buses) < 1:
            raise CaseDataError(f"case {self.name!r}: no slack bus (type 3)")
        names = [g.name for g in self.generators]
        if len(set(names)) != len(names):
            raise CaseDataError(f"case {self.name!r}: generator names are not unique: {names}")
        gens = {(g.bus, g.id) for g in self.generators}
        for rec in self.dynamics:
            if (rec.bus, rec.id) not in gens:
                raise CaseDataError(
                    f"{rec.source or self.name}: {rec.model} record for bus {rec.bus} machine "
                    f"'{rec.id}' has no generator in the network data"
                )
        for b in self.branches:
            if b.x_pu == 0.0 and b.r_pu == 0.0:
                raise CaseDataError(f"case {self.name!r}: branch {b.from_bus}-{b.to_bus} has zero impedance")
        return self

    def replace(self, **changes) -> "GridCase":
        return dataclasses.replace(self, **changes)


def branch_names(branches) -> list[str]:
    """Names by end buses, ``16-17``; a second circuit between the same buses gets ``#2``."""
    count: dict[tuple[int, int], int] = {}
    names = []
    for br in branches:
        key = (min(br.from_bus, br.to_bus), max(br.from_bus, br.to_bus))
        count[key] = count.get(key, 0) + 1
        base = f"{br.from_bus}-{br.to_bus}"
        names.append(base if count[key] == 1 else f"{base}#{count[key]}")
    return names


def generator_name(machine_id: str, bus: int, numeric_ids_unique: bool) -> str:
    """Generator naming rule: numeric machine ids give ``G01``..; otherwise ``G<bus>_<id>``."""
    mid = machine_id.strip()
    if numeric_ids_unique and mid.isdigit():
        return f"G{int(mid):02d}"
    return f"G{bus}_{mid}"
