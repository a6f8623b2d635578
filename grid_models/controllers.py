"""Exciters and governors, as small batched blocks of a :class:`GridModel`, each with its DYR declaration.

Each class holds the devices of its DYR models (one index set, its own state blocks), declares
their parameters (``specs``: :class:`~dsebench.grid_models.model_specs.ModelSpec`, in DYR order) and
reads them only through :meth:`Controller.param`, which refuses an undeclared name. It gives the
model four things: its state blocks, its equilibrium from the machine's initial field voltage or
mechanical power, its derivative (writing into ``dx`` and returning Efd or Pm of its machines), and
its non-windup limited states (``limited``, which ``clamp`` and the Kalman filters' Jacobian use).
The equations and their sources are in ``docs/simulator.md``.

- :class:`IEEET1`: the IEEE Type 1 exciter (PSS/E's IEEET1) and, with a lead-lag ahead of the
  regulator, PSS/E's IEEEX1: transducer lag, KA/(1 + sTA) with non-windup limits, the DC exciter
  with saturation, rate feedback.
- :class:`SEXS`: PSS/E's simplified excitation system (lead-lag, then a non-windup K/(1 + sTE)).
- :class:`EXST1`: PSS/E's EXST1, the IEEE (1981/1992) ST1 static exciter: transducer lag, input
  limit, lead-lag, KA/(1 + sTA), the output limited to [Vt VRMIN, Vt VRMAX - KC XadIfd], rate
  feedback from Efd.
- :class:`ESST3A`: PSS/E's ESST3A, the IEEE 421.5 ST3A static exciter: transducer lag, input limit,
  lead-lag, KA/(1 + sTA), an inner field-voltage loop KM/(1 + sTM) with feedback min(KG Efd, VGMAX),
  Efd = VB VM from a potential or compound source VE through the rectifier regulation FEX.
- :class:`TGOV1`: the steam turbine-governor of PSS/E's TGOV1 (droop, non-windup valve lag, reheater
  lead-lag).
- :class:`IEEEG1`: the IEEE Type 1 steam governor and turbine of PSS/E's IEEEG1 (the high-pressure
  outputs K1, K3, K5, K7 drive the machine; the low-pressure outputs of a cross-compound unit's
  second machine, K2, K4, K6, K8, are refused where nonzero).

:data:`CONTROLLERS` lists the classes in the order their blocks and references follow one another
in the state vector; :data:`BY_MODEL` finds the class of a DYR model name.
"""

from __future__ import annotations

import numpy as np

from . import kernel as _kernel
from .errors import CaseDataError
from .model_specs import ModelSpec, Param, column


def _hold_at_limits(d, x, lo, hi):
    """Non-windup limit: a state at a limit does not move further out (d set to 0 in place)."""
    d[((x >= hi) & (d > 0)) | ((x <= lo) & (d < 0))] = 0.0
    return d


def _refuse_where(mask, recs, names, why):
    for k in np.flatnonzero(mask):
        r = recs[k]
        raise CaseDataError(f"{r.source}: {r.model} of {names[k]}: {why}")


class Controller:
    """The devices of one exciter or governor class: ``owners`` (generator positions), ``recs`` (their
    DYR records), ``names`` (their generators' names). Set by the GridModel: ``ref``, the slice of the
    context's references (vref or p0) that belongs to these devices; ``sl``, the state blocks;
    ``all_machines``, whether the devices are every machine in order (their outputs then are the
    machines' without a scatter)."""

    #: the DYR models this class simulates, their parameters declared in DYR order
    specs: tuple[ModelSpec, ...] = ()
    group = ""  # "exciter" | "governor"
    needs_ifd = False
    needs_phasors = False  # an exciter given the terminal voltage and current phasors (vt_c, it_c)

    def __init__(self, owners, recs, names):
        self.owners = np.asarray(owners, dtype=int)
        self.recs, self.names = list(recs), list(names)
        self.n = len(self.recs)
        self.ref = slice(0, 0)
        self.sl: dict = {}
        self.all_machines = False

    @property
    def model(self) -> str:
        """The class's (first) DYR model name, for messages."""
        return self.specs[0].name

    @classmethod
    def models(cls) -> tuple[str, ...]:
        return tuple(s.name for s in cls.specs)

    def param(self, key: str, default=None) -> np.ndarray:
        """Parameter ``key`` of every device (an undeclared name is refused; ``default`` for a
        device whose model lacks it, as IEEET1 lacks IEEEX1's TB, TC)."""
        return column(self.recs, key, self.specs, default)

    def params(self, *keys) -> None:
        """Set each of ``keys`` as an attribute: its :meth:`param` column."""
        for k in keys:
            setattr(self, k, self.param(k))

    def blocks(self) -> list[tuple[str, np.ndarray]]:
        """(block name, positions among these devices that have the state), in layout order."""
        raise NotImplementedError

    def limited(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(block name, lower limits, upper limits) of each non-windup limited block (none by default)."""
        return []

    def compiled(self, x, dx, ref, u, xad=None, **phasors):
        """:meth:`derivative` by the compiled kernel (:mod:`dsebench.grid_models.kernel`), the same numbers
        to rounding: an exciter's ``u`` is every machine's |Vt| (B, n_gen), a governor's the state index
        of every machine's speed; the kernel reads its devices' own through ``owners``."""
        raise NotImplementedError

    def state_cols(self, name: str, have=None) -> np.ndarray:
        """The state index of block ``name`` for each device (-1 where a device has no such state), as
        the compiled kernel reads it; ``have``: the devices with the state (default all)."""
        cache = self.__dict__.setdefault("_kernel_cols", {})
        if name not in cache:  # a block's devices are fixed (blocks()), so its name is the key
            s = self.sl[name]
            cols = np.full(self.n, -1, dtype=np.int64)
            cols[np.arange(self.n) if have is None else have] = np.arange(s.start, s.stop)
            cache[name] = cols
        return cache[name]

    def clamp(self, x):
        """Hold the non-windup states inside their limits (in place)."""
        for name, lo, hi in self.limited():
            v = x[:, self.sl[name]]
            np.clip(v, lo, hi, out=v)

    def _bad_init(self, mask, what, values, lo, hi):
        for k in np.flatnonzero(mask):
            raise CaseDataError(f"{self.recs[k].source}: {self.recs[k].model} of {self.names[k]}: initial {what} "
                                f"{values[k]:.4f} lies outside [{np.broadcast_to(lo, values.shape)[k]:.4f}, "
                                f"{np.broadcast_to(hi, values.shape)[k]:.4f}]")


def transducer(x, dx, block, vt, tr, t_r):
    """The measured voltage (B, n) of devices with a transducer lag T_R dVm/dt = Vt - Vm: the state
    ``x[:, block]`` where the device has one (positions ``tr``, time constants ``t_r[tr]``), Vt
    itself elsewhere; writes the lag's derivative into ``dx[:, block]``."""
    if not tr.size:
        return vt
    vm = vt.copy()
    vm[:, tr] = x[:, block]
    dx[:, block] = (vt[:, tr] - x[:, block]) / t_r[tr]
    return vm


def _by_device(xad):
    """XadIfd (B, n) of a controller's devices for the kernel (a placeholder where it is not used)."""
    return np.zeros((1, 1)) if xad is None else np.ascontiguousarray(xad)


def _lead_lag(x, u, t_lead, t_lag):
    """(y, dx/dt) of (1 + s t_lead)/(1 + s t_lag) realised as t_lag dx/dt = u - x, y = x + (t_lead/t_lag)(u - x)."""
    return x + t_lead / t_lag * (u - x), (u - x) / t_lag


# ---- exciters --------------------------------------------------------------------------------------
IEEET1_SPEC = ModelSpec(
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
IEEEX1_SPEC = ModelSpec(
    "IEEEX1",
    "exciter",
    "IEEE Type 1 excitation system with a lead-lag (TC, TB) ahead of the regulator (PSS/E's IEEEX1)",
    (),
    IEEET1_SPEC.params[:3] + (
        Param("TB", "s", "lead-lag denominator (lag) time constant (0: no lead-lag)", "nonneg"),
        Param("TC", "s", "lead-lag numerator (lead) time constant", "nonneg"),
    ) + IEEET1_SPEC.params[3:],
)


class IEEET1(Controller):
    """TR dVm/dt = Vt - Vm; TA dVR/dt = KA e - VR (non-windup VRMIN..VRMAX), e = Vref - Vm - VF
    (IEEEX1: e through the lead-lag (1 + sTC)/(1 + sTB) first); TE dEfd/dt = VR - (KE + SE(Efd)) Efd;
    VF = sKF/(1 + sTF) Efd. IEEET1 and IEEEX1 devices share one block set, in generator order."""

    specs, group = (IEEET1_SPEC, IEEEX1_SPEC), "exciter"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.params("TR", "KA", "TA", "VRMAX", "VRMIN", "KE", "TE", "KF", "TF")
        # IEEEX1's lead-lag ahead of the regulator (IEEET1: none, TB = 0)
        self.TB, self.TC = self.param("TB", 0.0), self.param("TC", 0.0)
        self.ll = np.flatnonzero(self.TB > 0)  # devices with a lead-lag state
        self.tr = np.flatnonzero(self.TR > 0)  # devices with a transducer state
        self.sat_a, self.sat_b = _exciter_saturation(recs)
        self._has_sat = bool(np.any(self.sat_b > 0))

    def blocks(self):
        every = np.arange(self.n)
        return [("vr", every), ("efd", every), ("xf", every), ("vm", self.tr), ("ll", self.ll)]

    def saturation(self, efd):
        """SE(Efd) = B (Efd - A)^2 / Efd above A (PSS/E's quadratic form)."""
        if not self._has_sat:
            return 0.0
        a, b = self.sat_a, self.sat_b
        e = np.maximum(efd, 1e-6)
        return np.where((b > 0) & (efd > a), b * (efd - a) ** 2 / e, 0.0)

    def init(self, x0, idx, efd0, vt0, xad0=None):
        vr = (self.KE + self.saturation(efd0)) * efd0
        for k in np.flatnonzero((vr > self.VRMAX + 1e-9) | (vr < self.VRMIN - 1e-9)):
            raise CaseDataError(f"{self.names[k]}: initial exciter output VR = {vr[k]:.3f} "
                                f"lies outside [VRMIN, VRMAX] = [{self.VRMIN[k]}, {self.VRMAX[k]}]")
        x0[idx["vr"]] = vr
        x0[idx["efd"]] = efd0
        x0[idx["xf"]] = self.KF / self.TF * efd0
        x0[idx["vm"]] = vt0[self.tr]
        x0[idx["ll"]] = (vr / self.KA)[self.ll]  # the lead-lag's input and output at rest: VR/KA
        return vt0 + vr / self.KA

    def derivative(self, x, dx, vref, vt, xad=None):
        sl = self.sl
        vr, efd, xf = x[:, sl["vr"]], x[:, sl["efd"]], x[:, sl["xf"]]
        vm = transducer(x, dx, sl["vm"], vt, self.tr, self.TR)
        kf_tf = self.KF / self.TF
        vf = kf_tf * efd - xf
        err = vref - vm - vf
        if self.ll.size:  # TB dx/dt = u - x, y = x + (TC/TB)(u - x)
            ll = x[:, sl["ll"]]
            u = err[:, self.ll]
            dx[:, sl["ll"]] = (u - ll) / self.TB[self.ll]
            err = err.copy()
            err[:, self.ll] = ll + self.TC[self.ll] / self.TB[self.ll] * (u - ll)
        dvr = (self.KA * err - vr) / self.TA
        dx[:, sl["vr"]] = _hold_at_limits(dvr, vr, self.VRMIN, self.VRMAX)
        dx[:, sl["efd"]] = (np.clip(vr, self.VRMIN, self.VRMAX) - (self.KE + self.saturation(efd)) * efd) / self.TE
        dx[:, sl["xf"]] = (kf_tf * efd - xf) / self.TF
        return efd

    def compiled(self, x, dx, vref, vabs, xad=None):
        c = self.state_cols
        return _kernel.compiled().ieeet1(
            x, dx, np.ascontiguousarray(vref), vabs, self.owners, c("vr"), c("efd"), c("xf"), c("vm", self.tr),
            c("ll", self.ll), self.TR, self.KA, self.TA, self.VRMIN, self.VRMAX, self.KE, self.TE, self.KF, self.TF,
            self.TB, self.TC, self._has_sat, self.sat_a, self.sat_b)

    def limited(self):
        return [("vr", self.VRMIN, self.VRMAX)]


def _exciter_saturation(recs):
    """(A, B) of SE(E) = B (E - A)^2 / E from the two points (E1, SE1), (E2, SE2) of each exciter."""
    a = np.zeros(len(recs))
    b = np.zeros(len(recs))
    for k, r in enumerate(recs):
        e1, s1, e2, s2 = (r.params[n] for n in ("E1", "SE1", "E2", "SE2"))
        if s1 <= 0 or s2 <= 0 or e1 <= 0 or e2 <= 0 or e1 == e2:
            continue
        a[k], b[k] = quadratic_fit(e1, s1, e2, s2)
    return a, b


def quadratic_fit(e1, s1, e2, s2):
    """(A, B) of PSS/E's quadratic saturation S(E) = B (E - A)^2 / E through (E1, S1) and (E2, S2)."""
    r = np.sqrt(s1 * e1 / (s2 * e2))
    a = (e1 - r * e2) / (1 - r)
    return a, s2 * e2 / (e2 - a) ** 2


SEXS_SPEC = ModelSpec(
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

class SEXS(Controller):
    """u = Vref - Vt; (1 + sTA)/(1 + sTB) (TA = TA_TB TB); TE dEfd/dt = K y - Efd, EMIN <= Efd <= EMAX."""

    specs, group = (SEXS_SPEC,), "exciter"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.TATB = self.param("TA_TB")
        self.params("TB", "K", "TE", "EMIN", "EMAX")
        _refuse_where(~(self.TE > 0), recs, names, "TE = 0 (an algebraic exciter) is not simulated; give TE > 0")

    def blocks(self):
        every = np.arange(self.n)
        return [("sexs_ll", every), ("sexs_efd", every)]

    def init(self, x0, idx, efd0, vt0, xad0=None):
        self._bad_init((efd0 < self.EMIN - 1e-9) | (efd0 > self.EMAX + 1e-9), "field voltage", efd0,
                       self.EMIN, self.EMAX)
        u0 = efd0 / self.K  # the lead-lag passes its input at rest
        x0[idx["sexs_ll"]] = u0
        x0[idx["sexs_efd"]] = efd0
        return vt0 + u0

    def derivative(self, x, dx, vref, vt, xad=None):
        ll, efd = x[:, self.sl["sexs_ll"]], x[:, self.sl["sexs_efd"]]
        y, dx[:, self.sl["sexs_ll"]] = _lead_lag(ll, vref - vt, self.TATB * self.TB, self.TB)
        d = (self.K * y - efd) / self.TE
        dx[:, self.sl["sexs_efd"]] = _hold_at_limits(d, efd, self.EMIN, self.EMAX)
        return np.clip(efd, self.EMIN, self.EMAX)

    def compiled(self, x, dx, vref, vabs, xad=None):
        c = self.state_cols
        return _kernel.compiled().sexs(x, dx, np.ascontiguousarray(vref), vabs, self.owners, c("sexs_ll"),
                                       c("sexs_efd"), self.TATB, self.TB, self.K, self.TE, self.EMIN, self.EMAX)

    def limited(self):
        return [("sexs_efd", self.EMIN, self.EMAX)]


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

EXST1_SPEC = ModelSpec(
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


class EXST1(Controller):
    """TR dVm/dt = Vt - Vm; u = clip(Vref - Vm - VF, VIMIN, VIMAX); (1 + sTC)/(1 + sTB);
    TA dVA/dt = KA y - VA; Efd = clip(VA, Vt VRMIN, Vt VRMAX - KC XadIfd); VF = sKF/(1 + sTF) Efd."""

    specs, group = (EXST1_SPEC,), "exciter"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.params("TR", "VIMAX", "VIMIN", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KC", "KF", "TF")
        _refuse_where(~(self.TA > 0), recs, names, "TA = 0 is not simulated; give TA > 0")
        self.tr = np.flatnonzero(self.TR > 0)  # devices with a transducer lag
        self.ll = np.flatnonzero(self.TB > 0)  # devices with a lead-lag
        self.needs_ifd = bool(np.any(self.KC > 0))

    def blocks(self):
        every = np.arange(self.n)
        return [("st1_vm", self.tr), ("st1_ll", self.ll), ("st1_va", every), ("st1_xf", every)]

    def _limits(self, vt, xad):
        hi = vt * self.VRMAX
        if xad is not None:
            hi = hi - self.KC * xad  # the rectifier's commutating drop at field current XadIfd
        return vt * self.VRMIN, hi

    def init(self, x0, idx, efd0, vt0, xad0=None):
        lo, hi = self._limits(vt0, xad0 if self.needs_ifd else None)
        self._bad_init((efd0 < lo - 1e-9) | (efd0 > hi + 1e-9), "field voltage", efd0, lo, hi)
        u0 = efd0 / self.KA
        self._bad_init((u0 < self.VIMIN - 1e-9) | (u0 > self.VIMAX + 1e-9), "voltage error Efd/KA", u0,
                       self.VIMIN, self.VIMAX)
        x0[idx["st1_vm"]] = vt0[self.tr]
        x0[idx["st1_ll"]] = u0[self.ll]
        x0[idx["st1_va"]] = efd0
        x0[idx["st1_xf"]] = self.KF / self.TF * efd0  # VF = 0 at rest
        return vt0 + u0

    def derivative(self, x, dx, vref, vt, xad=None):
        sl = self.sl
        vm = transducer(x, dx, sl["st1_vm"], vt, self.tr, self.TR)
        va, xf = x[:, sl["st1_va"]], x[:, sl["st1_xf"]]
        lo, hi = self._limits(vt, xad)
        efd = np.minimum(np.maximum(va, lo), hi)  # the output limit (VA itself is not limited)
        kf_tf = self.KF / self.TF
        vf = kf_tf * efd - xf
        y = np.clip(vref - vm - vf, self.VIMIN, self.VIMAX)
        if self.ll.size:
            y = y.copy()
            y[:, self.ll], dx[:, sl["st1_ll"]] = _lead_lag(x[:, sl["st1_ll"]], y[:, self.ll], self.TC[self.ll],
                                                           self.TB[self.ll])
        dx[:, sl["st1_va"]] = (self.KA * y - va) / self.TA
        dx[:, sl["st1_xf"]] = (kf_tf * efd - xf) / self.TF
        return efd

    def compiled(self, x, dx, vref, vabs, xad=None):
        c = self.state_cols
        return _kernel.compiled().exst1(
            x, dx, np.ascontiguousarray(vref), vabs, self.owners, _by_device(xad), c("st1_vm", self.tr),
            c("st1_ll", self.ll), c("st1_va"), c("st1_xf"), xad is not None, self.TR, self.VIMAX, self.VIMIN, self.TC,
            self.TB, self.KA, self.TA, self.VRMAX, self.VRMIN, self.KC, self.KF, self.TF)

    def limited(self):
        return []  # no non-windup state: the limit acts on the output


def fex(i_n):
    """The rectifier regulation FEX(IN) of IEEE Std 421.5 Annex D (IN = KC Ifd / VE): 1 for IN <= 0,
    1 - 0.577 IN up to 0.433, sqrt(0.75 - IN^2) up to 0.75, 1.732 (1 - IN) up to 1, and 0 beyond."""
    i_n = np.asarray(i_n, dtype=float)
    return np.where(i_n <= 0.0, 1.0,
                    np.where(i_n <= 0.433, 1.0 - 0.577 * i_n,
                             np.where(i_n < 0.75, np.sqrt(np.maximum(0.75 - i_n**2, 0.0)),
                                      np.where(i_n <= 1.0, 1.732 * (1.0 - i_n), 0.0))))


ESST3A_SPEC = ModelSpec(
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


class ESST3A(Controller):
    """TR dVc/dt = Vt - Vc; u = clip(Vref - Vc, VIMIN, VIMAX); (1 + sTC)/(1 + sTB);
    TA dVR/dt = KA y - VR (non-windup VRMIN..VRMAX; VR = clip(KA y) when TA = 0);
    TM dVM/dt = KM (VR - VG) - VM (non-windup VMMIN..VMMAX); Efd = VB VM, VG = min(KG Efd, VGMAX);
    VB = min(VE FEX(KC XadIfd / VE), VBMAX), VE = |KP e^(j THETAP) Vt + j (KI + KP e^(j THETAP) XL) It|."""

    specs, group = (ESST3A_SPEC,), "exciter"
    needs_phasors = True  # VE takes the terminal voltage and current phasors

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.params("TR", "VIMAX", "VIMIN", "KM", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KG", "KP", "KI",
                    "VBMAX", "KC", "XL", "VGMAX", "THETAP", "TM", "VMMAX", "VMMIN")
        _refuse_where(~(self.TM > 0), recs, names, "TM = 0 closes the inner loop algebraically (VM = KM (VR - KG "
                      "VB VM)), which is not simulated; give TM > 0")
        _refuse_where(~(self.KP > 0) & ~(self.KI > 0), recs, names, "KP = KI = 0: the rectifier has no power source")
        for lo, hi in (("VIMIN", "VIMAX"), ("VRMIN", "VRMAX"), ("VMMIN", "VMMAX")):
            _refuse_where(getattr(self, lo) > getattr(self, hi), recs, names, f"{lo} > {hi}")
        self.kp_c = self.KP * np.exp(1j * np.deg2rad(self.THETAP))  # KP at angle THETAP (degrees in the DYR)
        self.ki_c = 1j * (self.KI + self.kp_c * self.XL)
        self.tr = np.flatnonzero(self.TR > 0)  # devices with a transducer lag
        self.ll = np.flatnonzero(self.TB > 0)  # devices with a lead-lag
        self.ta = np.flatnonzero(self.TA > 0)  # devices with a regulator lag (else VR = clip(KA y))
        self.needs_ifd = bool(np.any(self.KC > 0))

    def blocks(self):
        return [("st3_vc", self.tr), ("st3_ll", self.ll), ("st3_vr", self.ta), ("st3_vm", np.arange(self.n))]

    def ve(self, vt_c, it_c):
        """The power source's voltage VE = |KP Vt + j (KI + KP XL) It| (machine base phasors)."""
        return np.abs(self.kp_c * vt_c + self.ki_c * it_c)

    def vb(self, ve, xad):
        """The rectifier's available voltage VB = min(VE FEX(KC XadIfd / VE), VBMAX)."""
        if xad is None:
            f = 1.0
        else:
            f = fex(self.KC * xad / np.maximum(ve, 1e-12))
        return np.minimum(ve * f, self.VBMAX)

    @staticmethod
    def _phasors(vt, vt_c, it_c):
        if vt_c is None:  # a potential source at the terminal voltage alone (no current)
            return vt, np.zeros_like(vt)
        return vt_c, it_c

    def init(self, x0, idx, efd0, vt0, xad0=None, vt_c=None, it_c=None):
        vt_c, it_c = self._phasors(vt0, vt_c, it_c)
        ve0 = self.ve(vt_c, it_c)
        vb0 = self.vb(ve0, xad0 if self.needs_ifd else None)
        for k in np.flatnonzero(~(vb0 > 0)):
            raise CaseDataError(f"{self.recs[k].source}: {self.model} of {self.names[k]}: the rectifier delivers "
                                f"no voltage at the initial field current (VE = {ve0[k]:.4f}, KC XadIfd / VE = "
                                f"{self.KC[k] * (xad0[k] if xad0 is not None else 0.0) / max(ve0[k], 1e-12):.4f})")
        vm0 = efd0 / vb0  # Efd = VB VM with VB known at rest: no iteration needed
        self._bad_init((vm0 < self.VMMIN - 1e-9) | (vm0 > self.VMMAX + 1e-9), "inner loop output VM = Efd/VB",
                       vm0, self.VMMIN, self.VMMAX)
        vg0 = np.minimum(self.KG * efd0, self.VGMAX)
        vr0 = vm0 / self.KM + vg0
        self._bad_init((vr0 < self.VRMIN - 1e-9) | (vr0 > self.VRMAX + 1e-9), "regulator output VR", vr0,
                       self.VRMIN, self.VRMAX)
        u0 = vr0 / self.KA
        self._bad_init((u0 < self.VIMIN - 1e-9) | (u0 > self.VIMAX + 1e-9), "voltage error VR/KA", u0,
                       self.VIMIN, self.VIMAX)
        x0[idx["st3_vc"]] = vt0[self.tr]
        x0[idx["st3_ll"]] = u0[self.ll]
        x0[idx["st3_vr"]] = vr0[self.ta]
        x0[idx["st3_vm"]] = vm0
        return vt0 + u0

    def derivative(self, x, dx, vref, vt, xad=None, vt_c=None, it_c=None):
        sl = self.sl
        vc = transducer(x, dx, sl["st3_vc"], vt, self.tr, self.TR)
        y = np.clip(vref - vc, self.VIMIN, self.VIMAX)
        if self.ll.size:
            y = y.copy()
            y[:, self.ll], dx[:, sl["st3_ll"]] = _lead_lag(x[:, sl["st3_ll"]], y[:, self.ll], self.TC[self.ll],
                                                           self.TB[self.ll])
        vr = self.KA * y  # TA = 0: the regulator's output is its limited input times KA
        if self.ta.size:
            xr = x[:, sl["st3_vr"]]
            d = (vr[:, self.ta] - xr) / self.TA[self.ta]
            dx[:, sl["st3_vr"]] = _hold_at_limits(d, xr, self.VRMIN[self.ta], self.VRMAX[self.ta])
            vr = vr.copy()
            vr[:, self.ta] = xr
        vr = np.clip(vr, self.VRMIN, self.VRMAX)
        vm = x[:, sl["st3_vm"]]
        vt_c, it_c = self._phasors(vt, vt_c, it_c)
        efd = self.vb(self.ve(vt_c, it_c), xad) * np.clip(vm, self.VMMIN, self.VMMAX)
        vg = np.minimum(self.KG * efd, self.VGMAX)
        d = (self.KM * (vr - vg) - vm) / self.TM
        dx[:, sl["st3_vm"]] = _hold_at_limits(d, vm, self.VMMIN, self.VMMAX)
        return efd

    def compiled(self, x, dx, vref, vabs, xad=None, vt_c=None, it_c=None):
        c = self.state_cols
        if vt_c is None:  # a potential source at the terminal voltage alone (no current), as _phasors
            vt_c = vabs[:, self.owners].astype(complex)
            it_c = np.zeros_like(vt_c)
        return _kernel.compiled().esst3a(
            x, dx, np.ascontiguousarray(vref), vabs, self.owners, _by_device(xad), np.ascontiguousarray(vt_c),
            np.ascontiguousarray(it_c), c("st3_vc", self.tr), c("st3_ll", self.ll), c("st3_vr", self.ta), c("st3_vm"),
            xad is not None, self.TR, self.VIMAX, self.VIMIN, self.KM, self.TC, self.TB, self.KA, self.TA, self.VRMAX,
            self.VRMIN, self.KG, self.VBMAX, self.KC, self.VGMAX, self.TM, self.VMMAX, self.VMMIN, self.kp_c, self.ki_c)

    def limited(self):
        return [("st3_vr", self.VRMIN[self.ta], self.VRMAX[self.ta]), ("st3_vm", self.VMMIN, self.VMMAX)]


# ---- governors -------------------------------------------------------------------------------------
TGOV1_SPEC = ModelSpec(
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


class TGOV1(Controller):
    """T1 dP1/dt = P0 - (omega - 1)/R - P1 (non-windup VMIN..VMAX), T3 dx2/dt = P1 - x2,
    Pm = x2 + (T2/T3)(P1 - x2) - Dt (omega - 1)."""

    specs, group = (TGOV1_SPEC,), "governor"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.params("R", "T1", "VMAX", "VMIN", "T2", "T3", "Dt")

    def blocks(self):
        every = np.arange(self.n)
        return [("p1", every), ("x2", every)]

    def init(self, x0, idx, pm0):
        for k in np.flatnonzero((pm0 > self.VMAX + 1e-9) | (pm0 < self.VMIN - 1e-9)):
            raise CaseDataError(f"{self.names[k]}: initial mechanical power {pm0[k]:.3f} p.u. "
                                f"lies outside the governor's [VMIN, VMAX] = [{self.VMIN[k]}, {self.VMAX[k]}]")
        x0[idx["p1"]] = pm0
        x0[idx["x2"]] = pm0
        return pm0.copy()

    def derivative(self, x, dx, p0, dw):
        sl = self.sl
        p1, x2 = x[:, sl["p1"]], x[:, sl["x2"]]
        dp1 = (p0 - dw / self.R - p1) / self.T1
        dx[:, sl["p1"]] = _hold_at_limits(dp1, p1, self.VMIN, self.VMAX)
        dx[:, sl["x2"]] = (p1 - x2) / self.T3
        return x2 + self.T2 / self.T3 * (np.clip(p1, self.VMIN, self.VMAX) - x2) - self.Dt * dw

    def compiled(self, x, dx, p0, i_omega):
        c = self.state_cols
        return _kernel.compiled().tgov1(x, dx, np.ascontiguousarray(p0), i_omega, self.owners, c("p1"), c("x2"),
                                        self.R, self.T1, self.VMAX, self.VMIN, self.T2, self.T3, self.Dt)

    def limited(self):
        return [("p1", self.VMIN, self.VMAX)]


IEEEG1_SPEC = ModelSpec(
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


class IEEEG1(Controller):
    """T1 dx/dt = dw - x, y = K (x + (T2/T1)(dw - x)) (y = K dw when T1 = 0);
    dGV/dt = clip((P0 - y - GV)/T3, UC, UO), PMIN <= GV <= PMAX (non-windup);
    four stages T_k dx_k/dt = x_(k-1) - x_k (k = 4..7, x_3 = GV; a stage with T_k = 0 passes its input);
    Pm = K1 x4 + K3 x5 + K5 x6 + K7 x7."""

    specs, group = (IEEEG1_SPEC,), "governor"
    STAGES = ("T4", "T5", "T6", "T7")
    HP = ("K1", "K3", "K5", "K7")
    LP = ("K2", "K4", "K6", "K8")

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.params("K", "T1", "T2", "T3", "UO", "UC", "PMAX", "PMIN", *self.STAGES, *self.HP, *self.LP)
        lp = np.stack([getattr(self, k) for k in self.LP]).any(axis=0)
        jbus = np.array([r.params["JBUS"] for r in recs])
        _refuse_where(lp & (jbus != 0), recs, names, "the low-pressure outputs K2, K4, K6, K8 drive a second "
                      "machine (cross-compound, JBUS != 0), which is not simulated")
        _refuse_where(lp & (jbus == 0), recs, names, "nonzero low-pressure outputs K2, K4, K6, K8 without a "
                      "second machine (JBUS = 0): put a single-shaft unit's fractions on K1, K3, K5, K7")
        self.k_hp = np.stack([getattr(self, k) for k in self.HP])  # (4, n)
        _refuse_where(~(self.k_hp.sum(axis=0) > 0), recs, names, "K1 + K3 + K5 + K7 must be > 0")
        _refuse_where((self.T1 == 0) & (self.T2 > 0), recs, names, "T2 > 0 with T1 = 0 is an improper lead")
        self.lag = np.flatnonzero(self.T1 > 0)  # devices with a speed lead-lag state
        self.t_stage = np.stack([getattr(self, k) for k in self.STAGES])  # (4, n)
        self.stage = [np.flatnonzero(t > 0) for t in self.t_stage]  # devices with each stage's state

    def blocks(self):
        return ([("g1_ll", self.lag), ("g1_gv", np.arange(self.n))]
                + [(f"g1_x{4 + s}", self.stage[s]) for s in range(4)])

    def init(self, x0, idx, pm0):
        gv0 = pm0 / self.k_hp.sum(axis=0)  # every stage passes GV at rest
        self._bad_init((gv0 < self.PMIN - 1e-9) | (gv0 > self.PMAX + 1e-9), "valve position", gv0, self.PMIN,
                       self.PMAX)
        x0[idx["g1_ll"]] = 0.0
        x0[idx["g1_gv"]] = gv0
        for s in range(4):
            x0[idx[f"g1_x{4 + s}"]] = gv0[self.stage[s]]
        return gv0.copy()  # P0: the servo's input is zero at rest

    def derivative(self, x, dx, p0, dw):
        sl = self.sl
        y = self.K * dw
        if self.lag.size:  # K (1 + sT2)/(1 + sT1) on the speed deviation
            ll = x[:, sl["g1_ll"]]
            out, dx[:, sl["g1_ll"]] = _lead_lag(ll, dw[:, self.lag], self.T2[self.lag], self.T1[self.lag])
            y = y.copy()
            y[:, self.lag] = self.K[self.lag] * out
        gv = x[:, sl["g1_gv"]]
        rate = np.clip((p0 - y - gv) / self.T3, self.UC, self.UO)
        dx[:, sl["g1_gv"]] = _hold_at_limits(rate, gv, self.PMIN, self.PMAX)
        u = np.clip(gv, self.PMIN, self.PMAX)
        pm = 0.0
        for s in range(4):
            have, name = self.stage[s], f"g1_x{4 + s}"
            if have.size:
                xs = x[:, sl[name]]
                dx[:, sl[name]] = (u[:, have] - xs) / self.t_stage[s][have]
                u = u.copy()
                u[:, have] = xs
            pm = pm + self.k_hp[s] * u
        return pm

    def compiled(self, x, dx, p0, i_omega):
        c = self.state_cols
        stages = np.stack([c(f"g1_x{4 + s}", self.stage[s]) for s in range(4)])
        return _kernel.compiled().ieeeg1(x, dx, np.ascontiguousarray(p0), i_omega, self.owners, c("g1_ll", self.lag),
                                         c("g1_gv"), stages, self.K, self.T1, self.T2, self.T3, self.UO, self.UC,
                                         self.PMAX, self.PMIN, np.ascontiguousarray(self.t_stage),
                                         np.ascontiguousarray(self.k_hp))

    def limited(self):
        return [("g1_gv", self.PMIN, self.PMAX)]


#: every exciter and governor class, in the order of their blocks in the state vector and of their
#: references in vref and p0 (IEEET1's and TGOV1's first, as the simulator has always laid them out)
CONTROLLERS = (IEEET1, TGOV1, SEXS, EXST1, ESST3A, IEEEG1)
#: DYR model name -> its class
BY_MODEL = {name: c for c in CONTROLLERS for name in c.models()}
#: every exciter and governor model's declaration
SPECS = tuple(spec for c in CONTROLLERS for spec in c.specs)
