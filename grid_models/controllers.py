"""Exciters and governors beyond IEEET1/IEEEX1/TGOV1, as small batched blocks of a :class:`GridModel`.

Each class holds the devices of one DYR model (one index set, its own state blocks, named
``<model>_<state>``) and gives the model four things: its state blocks, its equilibrium from the
machine's initial field voltage or mechanical power, its derivative (writing into ``dx`` and
returning Efd or Pm of its machines), and its non-windup limited states (``limited``, which
``clamp`` and the Kalman filters' Jacobian use). The equations and
their sources are in ``docs/simulator.md``.

- :class:`SEXS`: PSS/E's simplified excitation system (lead-lag, then a non-windup K/(1 + sTE)).
- :class:`EXST1`: PSS/E's EXST1, the IEEE (1981/1992) ST1 static exciter: transducer lag, input
  limit, lead-lag, KA/(1 + sTA), the output limited to [Vt VRMIN, Vt VRMAX - KC XadIfd], rate
  feedback from Efd.
- :class:`ESST3A`: PSS/E's ESST3A, the IEEE 421.5 ST3A static exciter: transducer lag, input limit,
  lead-lag, KA/(1 + sTA), an inner field-voltage loop KM/(1 + sTM) with feedback min(KG Efd, VGMAX),
  Efd = VB VM from a potential or compound source VE through the rectifier regulation FEX.
- :class:`IEEEG1`: the IEEE Type 1 steam governor and turbine of PSS/E's IEEEG1 (the high-pressure
  outputs K1, K3, K5, K7 drive the machine; the low-pressure outputs of a cross-compound unit's
  second machine, K2, K4, K6, K8, are refused where nonzero).
"""

from __future__ import annotations

import numpy as np

from .errors import CaseDataError


def _col(recs, key):
    return np.array([r.params[key] for r in recs], dtype=float)


def _hold_at_limits(d, x, lo, hi):
    """Non-windup limit: a state at a limit does not move further out (d set to 0 in place)."""
    d[((x >= hi) & (d > 0)) | ((x <= lo) & (d < 0))] = 0.0
    return d


def _refuse_where(mask, recs, names, why):
    for k in np.flatnonzero(mask):
        r = recs[k]
        raise CaseDataError(f"{r.source}: {r.model} of {names[k]}: {why}")


class Controller:
    """The devices of one exciter or governor model: ``owners`` (generator positions), ``recs`` (their
    DYR records), ``names`` (their generators' names). ``ref`` is set by the GridModel: the slice of
    the context's references (vref or p0) that belongs to these devices."""

    model = ""
    group = ""  # "exciter" | "governor"
    needs_ifd = False
    needs_phasors = False  # an exciter given the terminal voltage and current phasors (vt_c, it_c)

    def __init__(self, owners, recs, names):
        self.owners = np.asarray(owners, dtype=int)
        self.recs, self.names = list(recs), list(names)
        self.n = len(self.recs)
        self.ref = slice(0, 0)
        self.sl: dict = {}

    def blocks(self) -> list[tuple[str, np.ndarray]]:
        """(block name, positions among these devices that have the state), in layout order."""
        raise NotImplementedError

    def limited(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(block name, lower limits, upper limits) of each non-windup limited block (none by default)."""
        return []

    def clamp(self, x):
        """Hold the non-windup states inside their limits (in place)."""
        for name, lo, hi in self.limited():
            v = x[:, self.sl[name]]
            np.clip(v, lo, hi, out=v)

    def _bad_init(self, mask, what, values, lo, hi):
        for k in np.flatnonzero(mask):
            raise CaseDataError(f"{self.recs[k].source}: {self.model} of {self.names[k]}: initial {what} "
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


def _lead_lag(x, u, t_lead, t_lag):
    """(y, dx/dt) of (1 + s t_lead)/(1 + s t_lag) realised as t_lag dx/dt = u - x, y = x + (t_lead/t_lag)(u - x)."""
    return x + t_lead / t_lag * (u - x), (u - x) / t_lag


# ---- exciters --------------------------------------------------------------------------------------
class SEXS(Controller):
    """u = Vref - Vt; (1 + sTA)/(1 + sTB) (TA = TA_TB TB); TE dEfd/dt = K y - Efd, EMIN <= Efd <= EMAX."""

    model, group = "SEXS", "exciter"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        self.TATB, self.TB, self.K = _col(recs, "TA_TB"), _col(recs, "TB"), _col(recs, "K")
        self.TE, self.EMIN, self.EMAX = _col(recs, "TE"), _col(recs, "EMIN"), _col(recs, "EMAX")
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

    def limited(self):
        return [("sexs_efd", self.EMIN, self.EMAX)]


class EXST1(Controller):
    """TR dVm/dt = Vt - Vm; u = clip(Vref - Vm - VF, VIMIN, VIMAX); (1 + sTC)/(1 + sTB);
    TA dVA/dt = KA y - VA; Efd = clip(VA, Vt VRMIN, Vt VRMAX - KC XadIfd); VF = sKF/(1 + sTF) Efd."""

    model, group = "EXST1", "exciter"

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        for k in ("TR", "VIMAX", "VIMIN", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KC", "KF", "TF"):
            setattr(self, k, _col(recs, k))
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


class ESST3A(Controller):
    """TR dVc/dt = Vt - Vc; u = clip(Vref - Vc, VIMIN, VIMAX); (1 + sTC)/(1 + sTB);
    TA dVR/dt = KA y - VR (non-windup VRMIN..VRMAX; VR = clip(KA y) when TA = 0);
    TM dVM/dt = KM (VR - VG) - VM (non-windup VMMIN..VMMAX); Efd = VB VM, VG = min(KG Efd, VGMAX);
    VB = min(VE FEX(KC XadIfd / VE), VBMAX), VE = |KP e^(j THETAP) Vt + j (KI + KP e^(j THETAP) XL) It|."""

    model, group = "ESST3A", "exciter"
    needs_phasors = True  # VE takes the terminal voltage and current phasors

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        for k in ("TR", "VIMAX", "VIMIN", "KM", "TC", "TB", "KA", "TA", "VRMAX", "VRMIN", "KG", "KP", "KI",
                  "VBMAX", "KC", "XL", "VGMAX", "THETAP", "TM", "VMMAX", "VMMIN"):
            setattr(self, k, _col(recs, k))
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

    def limited(self):
        return [("st3_vr", self.VRMIN[self.ta], self.VRMAX[self.ta]), ("st3_vm", self.VMMIN, self.VMMAX)]


# ---- governors -------------------------------------------------------------------------------------
class IEEEG1(Controller):
    """T1 dx/dt = dw - x, y = K (x + (T2/T1)(dw - x)) (y = K dw when T1 = 0);
    dGV/dt = clip((P0 - y - GV)/T3, UC, UO), PMIN <= GV <= PMAX (non-windup);
    four stages T_k dx_k/dt = x_(k-1) - x_k (k = 4..7, x_3 = GV; a stage with T_k = 0 passes its input);
    Pm = K1 x4 + K3 x5 + K5 x6 + K7 x7."""

    model, group = "IEEEG1", "governor"
    STAGES = ("T4", "T5", "T6", "T7")
    HP = ("K1", "K3", "K5", "K7")
    LP = ("K2", "K4", "K6", "K8")

    def __init__(self, owners, recs, names):
        super().__init__(owners, recs, names)
        for k in ("K", "T1", "T2", "T3", "UO", "UC", "PMAX", "PMIN") + self.STAGES + self.HP + self.LP:
            setattr(self, k, _col(recs, k))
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

    def limited(self):
        return [("g1_gv", self.PMIN, self.PMAX)]


#: DYR model name -> class, in the order their blocks follow IEEET1's and TGOV1's in the state vector
CONTROLLERS = {c.model: c for c in (SEXS, EXST1, ESST3A, IEEEG1)}
