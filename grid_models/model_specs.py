"""Dynamic-model parameters declared as data (names, units, descriptions, checks), and the machines'.

The order of each model's parameters is the order of the PSS/E DYR record
(PSS/E 33 Program Application Guide, Vol. II). The DYR parser and writer use the order declared
here, so the two can never disagree; the simulator reads parameters by name through
:func:`column`, which refuses a name the model does not declare. The machines' declarations
(GENROU, GENSAL, GENCLS) are here; each exciter's and governor's lives with its class in
:mod:`dsebench.grid_models.controllers`; :mod:`dsebench.grid_models.dyr_models` lists them all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    description: str
    #: "pos": > 0; "nonneg": >= 0; "any": no check; "int": an integer flag
    check: str = "any"


@dataclass(frozen=True)
class ModelSpec:
    name: str
    group: str  # machine | exciter | governor | pss
    description: str
    #: integer fields between the machine id and the real parameters (IEEEST's ICS, IB)
    int_params: tuple[Param, ...]
    params: tuple[Param, ...]
    #: consistency rules between parameters: (predicate of the values, message when it is false)
    rules: tuple = ()

    @property
    def all_params(self) -> tuple[Param, ...]:
        return self.int_params + self.params

    @property
    def n_fields(self) -> int:
        return len(self.all_params)

    def declares(self, name: str) -> bool:
        return any(p.name == name for p in self.all_params)


def column(recs, key: str, specs, default=None) -> np.ndarray:
    """Parameter ``key`` of the DYR records ``recs`` as a float array. ``key`` must be declared by
    one of ``specs`` (the models the caller simulates): a name no model declares is a mistake in
    the simulator, refused here rather than read as a KeyError of one record. A record whose model
    does not have it (GENSAL's Xq_p) takes ``default`` where one is given."""
    if not any(s.declares(key) for s in specs):
        raise KeyError(f"{key!r} is not a parameter of {', '.join(s.name for s in specs)}")
    if default is None:
        return np.array([r.params[key] for r in recs], dtype=float)
    return np.array([r.params.get(key, default) for r in recs], dtype=float)


#: the round-rotor machine's parameters in DYR order; GENSAL's and GENCLS's are subsets of them
_GENROU_PARAMS = (
    Param("Tdo_p", "s", "d-axis transient open-circuit time constant T'd0", "pos"),
    Param("Tdo_pp", "s", "d-axis subtransient open-circuit time constant T''d0", "pos"),
    Param("Tqo_p", "s", "q-axis transient open-circuit time constant T'q0", "pos"),
    Param("Tqo_pp", "s", "q-axis subtransient open-circuit time constant T''q0", "pos"),
    Param("H", "MW s/MVA", "inertia constant on the machine base", "pos"),
    Param("D", "p.u.", "speed damping, p.u. torque per p.u. speed deviation", "nonneg"),
    Param("Xd", "p.u.", "d-axis synchronous reactance (machine base)", "pos"),
    Param("Xq", "p.u.", "q-axis synchronous reactance", "pos"),
    Param("Xd_p", "p.u.", "d-axis transient reactance X'd", "pos"),
    Param("Xq_p", "p.u.", "q-axis transient reactance X'q", "pos"),
    Param("Xd_pp", "p.u.", "subtransient reactance X''d = X''q", "pos"),
    Param("Xl", "p.u.", "stator leakage reactance", "nonneg"),
    Param("S1", "p.u.", "saturation factor S(1.0)", "nonneg"),
    Param("S12", "p.u.", "saturation factor S(1.2)", "nonneg"),
)


def _subset(*names):
    return tuple(p for p in _GENROU_PARAMS if p.name in names)


def _d_axis(v):
    return v["Xd"] >= v["Xd_p"] > v["Xd_pp"] > v["Xl"]


def _rou_q_axis(v):
    return v["Xq"] >= v["Xq_p"] > v["Xd_pp"]


def _rou_time_constants(v):
    return v["Tdo_p"] > v["Tdo_pp"] and v["Tqo_p"] > v["Tqo_pp"]


def _sal_q_axis(v):
    return v["Xq"] > v["Xd_pp"]


def _sal_time_constants(v):
    return v["Tdo_p"] > v["Tdo_pp"]


_D_AXIS_RULE = (_d_axis, "needs Xd >= Xd_p > Xd_pp > Xl")

GENROU = ModelSpec(
    "GENROU",
    "machine",
    "Round-rotor synchronous machine, 6th order (delta, omega, psi_fd=E'q, psi_1d, psi_1q=-E'd, psi_2q)",
    (),
    _GENROU_PARAMS,
    (_D_AXIS_RULE, (_rou_q_axis, "needs Xq >= Xq_p > Xd_pp (Xq_pp = Xd_pp)"),
     (_rou_time_constants, "needs Tdo_p > Tdo_pp and Tqo_p > Tqo_pp")),
)

#: GENROU's record without the transient q winding (Tqo_p, Xq_p)
GENSAL = ModelSpec(
    "GENSAL",
    "machine",
    "Salient-pole synchronous machine, 5th order (delta, omega, psi_fd=E'q, psi_1d, psi_2q=psi''q): "
    "GENROU's d axis, one q-axis damper, saturation on E'q",
    (),
    tuple(p for p in _GENROU_PARAMS if p.name not in ("Tqo_p", "Xq_p")),
    (_D_AXIS_RULE, (_sal_q_axis, "needs Xq > Xd_pp (Xq_pp = Xd_pp)"),
     (_sal_time_constants, "needs Tdo_p > Tdo_pp")),
)

GENCLS = ModelSpec(
    "GENCLS",
    "machine",
    "Classical machine: a constant EMF |E'| behind the transient reactance X'd (the generator's source "
    "reactance ZX in the network file), 2nd order (delta, omega)",
    (),
    _subset("H", "D"),
)

MACHINES = (GENROU, GENSAL, GENCLS)

IEEEST = ModelSpec(
    "IEEEST",
    "pss",
    "IEEE standard power system stabiliser",
    (
        Param("ICS", "-", "input signal code (1 speed, 3 electrical power, ...)", "int"),
        Param("IB", "-", "remote bus number (0 for local)", "int"),
    ),
    tuple(Param(n, "p.u.", f"filter coefficient {n}") for n in ("A1", "A2", "A3", "A4", "A5", "A6"))
    + tuple(Param(n, "s", f"time constant {n}", "nonneg") for n in ("T1", "T2", "T3", "T4", "T5", "T6"))
    + (
        Param("KS", "p.u.", "stabiliser gain"),
        Param("LSMAX", "p.u.", "output upper limit"),
        Param("LSMIN", "p.u.", "output lower limit"),
        Param("VCU", "p.u.", "terminal-voltage cut-off upper (0: none)"),
        Param("VCL", "p.u.", "terminal-voltage cut-off lower (0: none)"),
    ),
)

def check_params(spec: ModelSpec, values: dict) -> str | None:
    """Return a message naming the first parameter that breaks its check, or rule it breaks, or None."""
    for p in spec.all_params:
        v = values[p.name]
        if p.check == "pos" and not v > 0:
            return f"{spec.name} parameter {p.name} must be > 0, got {v}"
        if p.check == "nonneg" and not v >= 0:
            return f"{spec.name} parameter {p.name} must be >= 0, got {v}"
    for holds, message in spec.rules:
        if not holds(values):
            return f"{spec.name} {message}"
    return None
