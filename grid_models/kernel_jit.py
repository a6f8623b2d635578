"""The numba functions of :mod:`dsebench.grid_models.kernel`, at module level so that numba's on-disk cache
serves them (a jitted closure calling other jitted functions is recompiled in every process); imported,
and so numba with it, only when a model first evaluates with the compiled kernel."""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

# no fastmath: IEEE arithmetic in the numpy form's order, so that the two agree to rounding
jit = functools.partial(numba.njit, error_model="numpy", cache=True)


@jit(inline="always")
def hold(d, x, lo, hi):
    """Non-windup limit: a state at a limit does not move further out."""
    if (x >= hi and d > 0.0) or (x <= lo and d < 0.0):
        return 0.0
    return d


@jit(inline="always")
def clip(v, lo, hi):
    return min(max(v, lo), hi)


# The small helpers below take scalars only: an array argument costs a reference count at each
# call, which in these per-row loops cost more than the arithmetic (IEEET1 on 671 UKF sigma points:
# 0.50 ms with array arguments against 0.07 ms, as the session before this change measured it);
# the arithmetic and its order are those of the array forms they replaced.
@jit(inline="always")
def row(n_rows, b):
    """The row of a context vector of ``n_rows`` rows that serves batch row b (one row broadcasts)."""
    return b if n_rows > 1 else 0


@jit
def emf(x, i_delta, fld, i_psifd, i_psi1d, i_psi1q, i_psi2q, gd1, gq1, cls, e_cls):
    """(E''_net (B, n_gen) complex, psi''d, psi''q, rot) as GridModel.emf; i_psi1q is -1 at GENSAL."""
    nb, ng = x.shape[0], i_delta.shape[0]
    psi_d = np.zeros((nb, ng))
    psi_q = np.zeros((nb, ng))
    e = np.empty((nb, ng), np.complex128)
    rot = np.empty((nb, ng), np.complex128)
    half_pi = np.pi / 2
    for b in range(nb):
        for j in range(fld.shape[0]):
            k = fld[j]
            ed = x[b, i_psi1q[j]] if i_psi1q[j] >= 0 else 0.0
            psi_d[b, k] = gd1[j] * x[b, i_psifd[j]] + (1 - gd1[j]) * x[b, i_psi1d[j]]
            psi_q[b, k] = -gq1[j] * ed + (1 - gq1[j]) * x[b, i_psi2q[j]]
        r = row(e_cls.shape[0], b)
        for j in range(cls.shape[0]):
            psi_d[b, cls[j]] = e_cls[r, j]
        for k in range(ng):
            a = x[b, i_delta[k]] - half_pi
            rot[b, k] = complex(math.cos(a), math.sin(a))
            e[b, k] = complex(-psi_q[b, k], psi_d[b, k]) * rot[b, k]
    return e, psi_d, psi_q, rot


@jit
def currents(e, vt, rot, inv_jxpp, psi_d, psi_q):
    """(I_m machine base, Id, Iq, Te, |Vt|), each (B, n_gen), as GridModel.derivative forms them."""
    nb, ng = e.shape
    i_m = np.empty((nb, ng), np.complex128)
    id_, iq, te, vabs = np.empty((nb, ng)), np.empty((nb, ng)), np.empty((nb, ng)), np.empty((nb, ng))
    for b in range(nb):
        for k in range(ng):
            i_m[b, k] = (e[b, k] - vt[b, k]) * inv_jxpp[k]
            idq = i_m[b, k] * rot[b, k].conjugate()
            id_[b, k], iq[b, k] = idq.real, idq.imag
            te[b, k] = psi_d[b, k] * iq[b, k] - psi_q[b, k] * id_[b, k]
            vabs[b, k] = abs(vt[b, k])
    return i_m, id_, iq, te, vabs


@jit(inline="always")
def saturation(eqp, psi_d, psi_q, on_eqp, a, b, kq):
    """(the d-axis term added to XadIfd, the q-axis term added to E'd's equation) of a field machine
    with saturation constants ``a``, ``b``, ``kq``, on E'q where ``on_eqp``, else on |psi''|."""
    xs = eqp if on_eqp else np.sqrt(psi_d**2 + psi_q**2)
    se = b * max(xs - a, 0.0) ** 2 / max(xs, 1e-6)
    return se * (eqp if on_eqp else psi_d), se * kq * psi_q


@jit
def field_current(x, i_psifd, i_psi1d, id_f, psi_d, psi_q, Xd, Xdp, Xl, gd2, has_sat, on_eqp, msat_a, msat_b,
                  sat_kq):
    """(XadIfd, the q-axis saturation term), each (B, n_fld), as GridModel.field_current."""
    nb, nf = id_f.shape
    xad, sat_q = np.empty((nb, nf)), np.zeros((nb, nf))
    for b in range(nb):
        for j in range(nf):
            eqp, psikd, i_d = x[b, i_psifd[j]], x[b, i_psi1d[j]], id_f[b, j]
            xad[b, j] = eqp + (Xd[j] - Xdp[j]) * (i_d - gd2[j] * (psikd + (Xdp[j] - Xl[j]) * i_d - eqp))
            if has_sat:
                sd, sq = saturation(eqp, psi_d[b, j], psi_q[b, j], on_eqp[j], msat_a[j], msat_b[j], sat_kq[j])
                xad[b, j] = xad[b, j] + sd
                sat_q[b, j] = sq
    return xad, sat_q


@jit
def field_derivative(x, dx, i_psifd, i_psi1d, i_psi1q, i_psi2q, id_f, iq_f, efd_f, xad, sat_q, eqp_first, Xd,
                     Xdp, Xl, Xq, Xqp, gd2, gq2, xq2, Td0p, Td0pp, Tq0p, Tq0pp):
    """The flux derivatives of the field machines, into dx, as GridModel._field_derivative."""
    nb, nf = id_f.shape
    rf = efd_f.shape[0]
    for b in range(nb):
        re = b if rf > 1 else 0
        for j in range(nf):
            eqp, psikd, psikq = x[b, i_psifd[j]], x[b, i_psi1d[j]], x[b, i_psi2q[j]]
            i_d, i_q = id_f[b, j], iq_f[b, j]
            if eqp_first:
                dx[b, i_psifd[j]] = (efd_f[re, j] - eqp - (Xd[j] - Xdp[j]) * (
                    i_d - gd2[j] * (psikd + (Xdp[j] - Xl[j]) * i_d - eqp))) / Td0p[j]
            else:
                dx[b, i_psifd[j]] = (efd_f[re, j] - xad[b, j]) / Td0p[j]
            dx[b, i_psi1d[j]] = (-psikd + eqp - (Xdp[j] - Xl[j]) * i_d) / Td0pp[j]
            ed = 0.0
            if i_psi1q[j] >= 0:
                ed = x[b, i_psi1q[j]]
                d_ed = -ed + (Xq[j] - Xqp[j]) * (i_q - gq2[j] * (psikq + (Xqp[j] - Xl[j]) * i_q + ed))
                if not eqp_first:
                    d_ed = d_ed + sat_q[b, j]
                dx[b, i_psi1q[j]] = d_ed / Tq0p[j]
            dx[b, i_psi2q[j]] = (-psikq - ed - xq2[j] * i_q) / Tq0pp[j]


@jit(inline="always")
def transducer(vt, vm, t_r):
    """(the measured voltage, its derivative) of a voltage transducer whose lag state is ``vm``:
    t_r dvm/dt = vt - vm. A device without the lag (no state) measures vt itself."""
    return vm, (vt - vm) / t_r


@jit(inline="always")
def lead_lag(x, u, t_lead, t_lag):
    """(y, dx/dt) of (1 + s t_lead)/(1 + s t_lag) as t_lag dx/dt = u - x, y = x + (t_lead/t_lag)(u - x)."""
    return x + t_lead / t_lag * (u - x), (u - x) / t_lag


@jit
def ieeet1(x, dx, vref, vabs, owners, i_vr, i_efd, i_xf, i_vm, i_ll, TR, KA, TA, VRMIN, VRMAX, KE, TE, KF, TF,
           TB, TC, has_sat, sat_a, sat_b):
    """IEEET1/IEEEX1 (controllers.IEEET1.derivative): dx in place, returns Efd (B, n)."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rv = row(vref.shape[0], b)
        for j in range(n):
            vr, efd, xf = x[b, i_vr[j]], x[b, i_efd[j]], x[b, i_xf[j]]
            vm, k = vabs[b, owners[j]], i_vm[j]
            if k >= 0:
                vm, dx[b, k] = transducer(vm, x[b, k], TR[j])
            kf_tf = KF[j] / TF[j]
            vf = kf_tf * efd - xf
            err = vref[rv, j] - vm - vf
            if i_ll[j] >= 0:  # IEEEX1's lead-lag ahead of the regulator
                err, dx[b, i_ll[j]] = lead_lag(x[b, i_ll[j]], err, TC[j], TB[j])
            dx[b, i_vr[j]] = hold((KA[j] * err - vr) / TA[j], vr, VRMIN[j], VRMAX[j])
            se = 0.0
            if has_sat and sat_b[j] > 0 and efd > sat_a[j]:
                se = sat_b[j] * (efd - sat_a[j]) ** 2 / max(efd, 1e-6)
            dx[b, i_efd[j]] = (clip(vr, VRMIN[j], VRMAX[j]) - (KE[j] + se) * efd) / TE[j]
            dx[b, i_xf[j]] = (kf_tf * efd - xf) / TF[j]
            out[b, j] = efd
    return out


@jit
def sexs(x, dx, vref, vabs, owners, i_ll, i_efd, TATB, TB, K, TE, EMIN, EMAX):
    """SEXS (controllers.SEXS.derivative): dx in place, returns Efd (B, n)."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rv = row(vref.shape[0], b)
        for j in range(n):
            ll, efd = x[b, i_ll[j]], x[b, i_efd[j]]
            y, dx[b, i_ll[j]] = lead_lag(ll, vref[rv, j] - vabs[b, owners[j]], TATB[j] * TB[j], TB[j])
            dx[b, i_efd[j]] = hold((K[j] * y - efd) / TE[j], efd, EMIN[j], EMAX[j])
            out[b, j] = clip(efd, EMIN[j], EMAX[j])
    return out


@jit
def exst1(x, dx, vref, vabs, owners, xad, i_vm, i_ll, i_va, i_xf, use_xad, TR, VIMAX, VIMIN, TC, TB, KA, TA,
          VRMAX, VRMIN, KC, KF, TF):
    """EXST1 (controllers.EXST1.derivative): dx in place, returns Efd (B, n); xad (B, n) by device."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rv = row(vref.shape[0], b)
        for j in range(n):
            vt = vabs[b, owners[j]]
            vm, k = vt, i_vm[j]
            if k >= 0:
                vm, dx[b, k] = transducer(vt, x[b, k], TR[j])
            va, xf = x[b, i_va[j]], x[b, i_xf[j]]
            lo, hi = vt * VRMIN[j], vt * VRMAX[j]
            if use_xad:
                hi = hi - KC[j] * xad[b, j]
            efd = min(max(va, lo), hi)
            kf_tf = KF[j] / TF[j]
            vf = kf_tf * efd - xf
            y = clip(vref[rv, j] - vm - vf, VIMIN[j], VIMAX[j])
            if i_ll[j] >= 0:
                y, dx[b, i_ll[j]] = lead_lag(x[b, i_ll[j]], y, TC[j], TB[j])
            dx[b, i_va[j]] = (KA[j] * y - va) / TA[j]
            dx[b, i_xf[j]] = (kf_tf * efd - xf) / TF[j]
            out[b, j] = efd
    return out


@jit(inline="always")
def fex(i_n):
    """The rectifier regulation FEX(IN) of IEEE Std 421.5 Annex D (controllers.fex)."""
    if i_n <= 0.0:
        return 1.0
    if i_n <= 0.433:
        return 1.0 - 0.577 * i_n
    if i_n < 0.75:
        return np.sqrt(max(0.75 - i_n**2, 0.0))
    if i_n <= 1.0:
        return 1.732 * (1.0 - i_n)
    return 0.0


@jit
def esst3a(x, dx, vref, vabs, owners, xad, vt_c, it_c, i_vc, i_ll, i_vr, i_vm, use_xad, TR, VIMAX, VIMIN, KM,
           TC, TB, KA, TA, VRMAX, VRMIN, KG, VBMAX, KC, VGMAX, TM, VMMAX, VMMIN, kp_c, ki_c):
    """ESST3A (controllers.ESST3A.derivative): dx in place, returns Efd (B, n); vt_c, it_c (B, n) by device."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rv = row(vref.shape[0], b)
        for j in range(n):
            vc, k = vabs[b, owners[j]], i_vc[j]
            if k >= 0:
                vc, dx[b, k] = transducer(vc, x[b, k], TR[j])
            y = clip(vref[rv, j] - vc, VIMIN[j], VIMAX[j])
            if i_ll[j] >= 0:
                y, dx[b, i_ll[j]] = lead_lag(x[b, i_ll[j]], y, TC[j], TB[j])
            vr = KA[j] * y
            if i_vr[j] >= 0:
                xr = x[b, i_vr[j]]
                dx[b, i_vr[j]] = hold((vr - xr) / TA[j], xr, VRMIN[j], VRMAX[j])
                vr = xr
            vr = clip(vr, VRMIN[j], VRMAX[j])
            vm = x[b, i_vm[j]]
            ve = abs(kp_c[j] * vt_c[b, j] + ki_c[j] * it_c[b, j])
            f = fex(KC[j] * xad[b, j] / max(ve, 1e-12)) if use_xad else 1.0
            efd = min(ve * f, VBMAX[j]) * clip(vm, VMMIN[j], VMMAX[j])
            vg = min(KG[j] * efd, VGMAX[j])
            dx[b, i_vm[j]] = hold((KM[j] * (vr - vg) - vm) / TM[j], vm, VMMIN[j], VMMAX[j])
            out[b, j] = efd
    return out


@jit
def tgov1(x, dx, p0, i_omega, owners, i_p1, i_x2, R, T1, VMAX, VMIN, T2, T3, Dt):
    """TGOV1 (controllers.TGOV1.derivative): dx in place, returns Pm (B, n)."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rp = row(p0.shape[0], b)
        for j in range(n):
            dw = x[b, i_omega[owners[j]]] - 1.0
            p1, x2 = x[b, i_p1[j]], x[b, i_x2[j]]
            dx[b, i_p1[j]] = hold((p0[rp, j] - dw / R[j] - p1) / T1[j], p1, VMIN[j], VMAX[j])
            dx[b, i_x2[j]] = (p1 - x2) / T3[j]
            out[b, j] = x2 + T2[j] / T3[j] * (clip(p1, VMIN[j], VMAX[j]) - x2) - Dt[j] * dw
    return out


@jit
def ieeeg1(x, dx, p0, i_omega, owners, i_ll, i_gv, i_stage, K, T1, T2, T3, UO, UC, PMAX, PMIN, t_stage, k_hp):
    """IEEEG1 (controllers.IEEEG1.derivative): dx in place, returns Pm (B, n); i_stage (4, n), -1: no stage."""
    nb, n = x.shape[0], owners.shape[0]
    out = np.empty((nb, n))
    for b in range(nb):
        rp = row(p0.shape[0], b)
        for j in range(n):
            dw = x[b, i_omega[owners[j]]] - 1.0
            y = K[j] * dw
            if i_ll[j] >= 0:
                o, dx[b, i_ll[j]] = lead_lag(x[b, i_ll[j]], dw, T2[j], T1[j])
                y = K[j] * o
            gv = x[b, i_gv[j]]
            dx[b, i_gv[j]] = hold(clip((p0[rp, j] - y - gv) / T3[j], UC[j], UO[j]), gv, PMIN[j], PMAX[j])
            u = clip(gv, PMIN[j], PMAX[j])
            pm = 0.0
            for s in range(4):
                if i_stage[s, j] >= 0:
                    xs = x[b, i_stage[s, j]]
                    dx[b, i_stage[s, j]] = (u - xs) / t_stage[s, j]
                    u = xs
                pm = pm + k_hp[s, j] * u
            out[b, j] = pm
    return out


@jit
def lag_rate(v, z, tf):
    """(wrap(angle(V) - z)) / Tf (B, k): the PMU filter's lag rate, its angle difference wrapped to +-pi
    (GridModel.lag_rate)."""
    nb, k = v.shape
    out = np.empty((nb, k))
    two_pi = 2 * np.pi
    for b in range(nb):
        for j in range(k):
            a = math.atan2(v[b, j].imag, v[b, j].real) - z[b, j]
            out[b, j] = (a - two_pi * np.rint(a / two_pi)) / tf
    return out
