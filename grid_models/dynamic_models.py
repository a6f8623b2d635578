"""Dynamic-model parameters declared as data (names, units, descriptions, checks).

The order of each model's parameters is the order of the PSS/E DYR record
(PSS/E 33 Program Application Guide, Vol. II). The simulator reads parameters
by name from :class:`~dsebench.grid_models.case.DynamicRecord.params`; the DYR parser and
writer use the order declared here, so the two can never disagree.
"""

from __future__ import annotations

from dataclasses import dataclass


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

    @property
    def all_params(self) -> tuple[Param, ...]:
        return self.int_params + self.params

    @property
    def n_fields(self) -> int:
        return len(self.all_params)


GENROU = ModelSpec(
    "GENROU",
    "machine",
    "Round-rotor synchronous machine, 6th order (delta, omega, psi_fd=E'q, psi_1d, psi_1q=-E'd, psi_2q)",
    (),
    (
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
    ),
)

GENSAL = ModelSpec(
    "GENSAL",
    "machine",
    "Salient-pole synchronous machine, 5th order (delta, omega, psi_fd=E'q, psi_1d, psi_2q=psi''q): "
    "GENROU's d axis, one q-axis damper, saturation on E'q",
    (),
    (
        Param("Tdo_p", "s", "d-axis transient open-circuit time constant T'd0", "pos"),
        Param("Tdo_pp", "s", "d-axis subtransient open-circuit time constant T''d0", "pos"),
        Param("Tqo_pp", "s", "q-axis subtransient open-circuit time constant T''q0", "pos"),
        Param("H", "MW s/MVA", "inertia constant on the machine base", "pos"),
        Param("D", "p.u.", "speed damping, p.u. torque per p.u. speed deviation", "nonneg"),
        Param("Xd", "p.u.", "d-axis synchronous reactance (machine base)", "pos"),
        Param("Xq", "p.u.", "q-axis synchronous reactance", "pos"),
        Param("Xd_p", "p.u.", "d-axis transient reactance X'd", "pos"),
        Param("Xd_pp", "p.u.", "subtransient reactance X''d = X''q", "pos"),
        Param("Xl", "p.u.", "stator leakage reactance", "nonneg"),
        Param("S1", "p.u.", "saturation factor S(1.0) (of E'q)", "nonneg"),
        Param("S12", "p.u.", "saturation factor S(1.2)", "nonneg"),
    ),
)

GENCLS = ModelSpec(
    "GENCLS",
    "machine",
    "Classical machine: a constant EMF |E'| behind the transient reactance X'd (the generator's source "
    "reactance ZX in the network file), 2nd order (delta, omega)",
    (),
    (
        Param("H", "MW s/MVA", "inertia constant on the machine base", "pos"),
        Param("D", "p.u.", "speed damping, p.u. torque per p.u. speed deviation", "nonneg"),
    ),
)

IEEET1 = ModelSpec(
    "IEEET1",
    "exciter",
    "IEEE Type 1 excitation system (DC commutator exciter with rate feedback)",
    (),
    (
        Param("TR", "s", "voltage transducer time constant (0: no transducer lag)", "nonneg"),
        Param("KA", "p.u.", "regulator gain", "pos"),
        Param("TA", "s", "regulator time constant", "pos"),
        Param("VRMAX", "p.u.", "regulator output upper limit", "any"),
        Param("VRMIN", "p.u.", "regulator output lower limit", "any"),
        Param("KE", "p.u.", "exciter field constant (negative: self-excited shunt field)", "any"),
        Param("TE", "s", "exciter time constant", "pos"),
        Param("KF", "p.u.", "rate feedback gain", "nonneg"),
        Param("TF", "s", "rate feedback time constant", "pos"),
        Param("SWITCH", "-", "PSS/E switch (0 = standard)", "any"),
        Param("E1", "p.u.", "exciter voltage for the first saturation point", "nonneg"),
        Param("SE1", "p.u.", "saturation function at E1", "nonneg"),
        Param("E2", "p.u.", "exciter voltage for the second saturation point", "nonneg"),
        Param("SE2", "p.u.", "saturation function at E2", "nonneg"),
    ),
)

#: IEEEX1's DYR record is IEEET1's with the lead-lag's TB, TC after TA (its TF is PSS/E's TF1)
IEEEX1 = ModelSpec(
    "IEEEX1",
    "exciter",
    "IEEE Type 1 excitation system with a lead-lag (TC, TB) ahead of the regulator (PSS/E's IEEEX1)",
    (),
    IEEET1.params[:3] + (
        Param("TB", "s", "lead-lag denominator (lag) time constant (0: no lead-lag)", "nonneg"),
        Param("TC", "s", "lead-lag numerator (lead) time constant", "nonneg"),
    ) + IEEET1.params[3:],
)

TGOV1 = ModelSpec(
    "TGOV1",
    "governor",
    "Steam turbine-governor (droop, valve lag, reheater lead-lag)",
    (),
    (
        Param("R", "p.u.", "permanent droop on the machine base", "pos"),
        Param("T1", "s", "governor (valve) time constant", "pos"),
        Param("VMAX", "p.u.", "maximum valve position (machine base)", "any"),
        Param("VMIN", "p.u.", "minimum valve position (machine base)", "any"),
        Param("T2", "s", "reheater lead time constant", "nonneg"),
        Param("T3", "s", "reheater lag time constant", "pos"),
        Param("Dt", "p.u.", "turbine damping", "nonneg"),
    ),
)

SEXS = ModelSpec(
    "SEXS",
    "exciter",
    "Simplified excitation system: a lead-lag (1 + sTA)/(1 + sTB) and a limited lag K/(1 + sTE)",
    (),
    (
        Param("TA_TB", "-", "lead-lag ratio TA/TB", "nonneg"),
        Param("TB", "s", "lead-lag denominator (lag) time constant", "pos"),
        Param("K", "p.u.", "gain", "pos"),
        Param("TE", "s", "exciter time constant", "nonneg"),
        Param("EMIN", "p.u.", "minimum field voltage", "any"),
        Param("EMAX", "p.u.", "maximum field voltage", "any"),
    ),
)

#: the voltage input, lead-lag and regulator of the static (ST) exciters, in their DYR order
_ST_INPUT = (
    Param("TR", "s", "voltage transducer time constant (0: no transducer lag)", "nonneg"),
    Param("VIMAX", "p.u.", "voltage error upper limit", "any"),
    Param("VIMIN", "p.u.", "voltage error lower limit", "any"),
)
_ST_LEAD_LAG = (
    Param("TC", "s", "lead-lag numerator (lead) time constant", "nonneg"),
    Param("TB", "s", "lead-lag denominator (lag) time constant (0: no lead-lag)", "nonneg"),
)
_ST_KA = Param("KA", "p.u.", "regulator gain", "pos")
_ST_KC = Param("KC", "p.u.", "rectifier loading factor (commutating reactance)", "nonneg")

EXST1 = ModelSpec(
    "EXST1",
    "exciter",
    "IEEE Type ST1 static (potential-source, controlled-rectifier) excitation system",
    (),
    _ST_INPUT + _ST_LEAD_LAG + (
        _ST_KA,
        Param("TA", "s", "regulator time constant", "nonneg"),
        Param("VRMAX", "p.u.", "regulator output upper limit (times Vt)", "any"),
        Param("VRMIN", "p.u.", "regulator output lower limit (times Vt)", "any"),
        _ST_KC,
        Param("KF", "p.u.", "rate feedback gain", "nonneg"),
        Param("TF", "s", "rate feedback time constant", "pos"),
    ),
)

ESST3A = ModelSpec(
    "ESST3A",
    "exciter",
    "IEEE Type ST3A static exciter (PSS/E's ESST3A): potential- or compound-source controlled rectifier "
    "with an inner field-voltage loop (KM, TM, KG)",
    (),
    _ST_INPUT + (Param("KM", "p.u.", "forward gain of the inner field-voltage loop", "pos"),) + _ST_LEAD_LAG + (
        _ST_KA,
        Param("TA", "s", "regulator time constant (0: no regulator lag)", "nonneg"),
        Param("VRMAX", "p.u.", "regulator output upper limit", "any"),
        Param("VRMIN", "p.u.", "regulator output lower limit", "any"),
        Param("KG", "p.u.", "feedback gain of the inner field-voltage loop", "nonneg"),
        Param("KP", "p.u.", "potential circuit gain (magnitude of KP at angle THETAP)", "nonneg"),
        Param("KI", "p.u.", "compound (current) circuit gain", "nonneg"),
        Param("VBMAX", "p.u.", "maximum available exciter voltage", "pos"),
        _ST_KC,
        Param("XL", "p.u.", "reactance of the potential source", "nonneg"),
        Param("VGMAX", "p.u.", "upper limit of the inner loop's feedback KG Efd", "any"),
        Param("THETAP", "deg", "potential circuit phase angle", "any"),
        Param("TM", "s", "time constant of the inner field-voltage loop", "nonneg"),
        Param("VMMAX", "p.u.", "inner loop output upper limit", "any"),
        Param("VMMIN", "p.u.", "inner loop output lower limit", "any"),
    ),
)

IEEEG1 = ModelSpec(
    "IEEEG1",
    "governor",
    "IEEE Type 1 steam turbine-governor: speed lead-lag, rate- and position-limited valve servo, "
    "four turbine stages (the even K's drive a second, low-pressure machine)",
    (
        Param("JBUS", "-", "bus of the low-pressure machine of a cross-compound unit (0: none)", "int"),
        Param("M", "-", "machine id of the low-pressure machine", "int"),
    ),
    (
        Param("K", "p.u.", "governor gain 1/R (machine base)", "nonneg"),
        Param("T1", "s", "governor lag time constant", "nonneg"),
        Param("T2", "s", "governor lead time constant", "nonneg"),
        Param("T3", "s", "valve positioner time constant", "pos"),
        Param("UO", "p.u./s", "maximum valve opening rate", "any"),
        Param("UC", "p.u./s", "maximum valve closing rate (< 0)", "any"),
        Param("PMAX", "p.u.", "maximum valve position (machine base)", "any"),
        Param("PMIN", "p.u.", "minimum valve position", "any"),
        Param("T4", "s", "inlet piping / steam bowl time constant (0: none)", "nonneg"),
        Param("K1", "p.u.", "high-pressure fraction after T4", "any"),
        Param("K2", "p.u.", "low-pressure fraction after T4", "any"),
        Param("T5", "s", "second stage (reheater) time constant (0: none)", "nonneg"),
        Param("K3", "p.u.", "high-pressure fraction after T5", "any"),
        Param("K4", "p.u.", "low-pressure fraction after T5", "any"),
        Param("T6", "s", "third stage time constant (0: none)", "nonneg"),
        Param("K5", "p.u.", "high-pressure fraction after T6", "any"),
        Param("K6", "p.u.", "low-pressure fraction after T6", "any"),
        Param("T7", "s", "fourth stage (second reheater) time constant (0: none)", "nonneg"),
        Param("K7", "p.u.", "high-pressure fraction after T7", "any"),
        Param("K8", "p.u.", "low-pressure fraction after T7", "any"),
    ),
)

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

MODELS: dict[str, ModelSpec] = {m.name: m for m in (GENROU, GENSAL, GENCLS, IEEET1, IEEEX1, SEXS, EXST1, ESST3A,
                                                     TGOV1, IEEEG1, IEEEST)}
MODEL_GROUP: dict[str, str] = {m.name: m.group for m in MODELS.values()}


def check_params(spec: ModelSpec, values: dict) -> str | None:
    """Return a message naming the first parameter that breaks its check, or None."""
    for p in spec.all_params:
        v = values[p.name]
        if p.check == "pos" and not v > 0:
            return f"{spec.name} parameter {p.name} must be > 0, got {v}"
        if p.check == "nonneg" and not v >= 0:
            return f"{spec.name} parameter {p.name} must be >= 0, got {v}"
    if spec is GENROU:
        v = values
        if not (v["Xd"] >= v["Xd_p"] > v["Xd_pp"] > v["Xl"]):
            return "GENROU needs Xd >= Xd_p > Xd_pp > Xl"
        if not (v["Xq"] >= v["Xq_p"] > v["Xd_pp"]):
            return "GENROU needs Xq >= Xq_p > Xd_pp (Xq_pp = Xd_pp)"
        if not (v["Tdo_p"] > v["Tdo_pp"] and v["Tqo_p"] > v["Tqo_pp"]):
            return "GENROU needs Tdo_p > Tdo_pp and Tqo_p > Tqo_pp"
    if spec is GENSAL:
        v = values
        if not (v["Xd"] >= v["Xd_p"] > v["Xd_pp"] > v["Xl"]):
            return "GENSAL needs Xd >= Xd_p > Xd_pp > Xl"
        if not v["Xq"] > v["Xd_pp"]:
            return "GENSAL needs Xq > Xd_pp (Xq_pp = Xd_pp)"
        if not v["Tdo_p"] > v["Tdo_pp"]:
            return "GENSAL needs Tdo_p > Tdo_pp"
    return None
