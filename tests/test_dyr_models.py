"""GENROU saturation, GENSAL, IEEEG1, SEXS, EXST1 and ESST3A: ieee39 with some machines' DYR records replaced
by the model's, textbook parameters; the physics each model's equations promise."""

import dataclasses
import shutil

import numpy as np
import pytest

from dsebench.grid_models.case import DynamicRecord
from dsebench.grid_models.controllers import ESST3A, EXST1, SEXS, fex
from dsebench.grid_models.dynamics import Fault, GridModel, Topology
from dsebench.grid_models.errors import CaseDataError
from dsebench.grid_models.io import load_case
from dsebench.grid_models.simulate import Scenario, simulate, variable_table
from dsebench.estimators.grid_process import P0_BASE, Q_BASE, GridProcess

FAULT = Scenario(fault=Fault(branch="16-17", location=0.5, z_pu=1e-5), t_fault=0.3, t_clear=0.4)
GROUP = {"GENROU": "machine", "IEEET1": "exciter", "TGOV1": "governor"}
SEXS_P = dict(TA_TB=0.1, TB=10.0, K=100.0, TE=0.1, EMIN=-5.0, EMAX=5.0)
EXST1_P = dict(TR=0.02, VIMAX=0.2, VIMIN=-0.2, TC=1.0, TB=10.0, KA=200.0, TA=0.02, VRMAX=5.0, VRMIN=-4.0,
               KC=0.05, KF=0.0, TF=1.0)
# IEEE Std 421.5's sample ST3A data, with a 20 ms regulator lag and transducer
ST3A_P = dict(TR=0.02, VIMAX=0.2, VIMIN=-0.2, KM=7.93, TC=1.0, TB=10.0, KA=200.0, TA=0.02, VRMAX=10.0, VRMIN=-10.0,
              KG=1.0, KP=6.15, KI=0.0, VBMAX=6.9, KC=0.2, XL=0.081, VGMAX=5.8, THETAP=20.0, TM=0.4, VMMAX=1.0,
              VMMIN=0.0)
# a reheat steam unit (Kundur's fractions 0.3 HP, 0.4 IP, 0.3 LP), 5 % droop
G1_P = dict(JBUS=0, M=0, K=20.0, T1=0.1, T2=0.0, T3=0.25, UO=0.5, UC=-0.5, PMAX=3.0, PMIN=0.0, T4=0.3, K1=0.3,
            K2=0.0, T5=7.0, K3=0.4, K4=0.0, T6=0.6, K5=0.3, K6=0.0, T7=0.0, K7=0.0, K8=0.0)


def _replaced(group, make, buses=None):
    """ieee39 with the ``group`` record of the machines at ``buses`` (all: None) replaced by make(record)."""
    case = load_case("ieee39")
    dyn = [make(r) if GROUP.get(r.model) == group and (buses is None or r.bus in buses) else r
           for r in case.dynamics]
    return dataclasses.replace(case, dynamics=[r for r in dyn if r is not None])


def _with(model, group, params, buses):
    return _replaced(group, lambda r: DynamicRecord(model, r.bus, r.id, dict(params), r.source), buses)


def _rest(model):
    op = model.operating_point()
    ctx = model.context([(op, Topology())])
    return op, ctx


def _assert_equilibrium(model):
    op, ctx = _rest(model)
    assert np.abs(model.derivative(op.x0[None], ctx)).max() < 1e-9
    assert all(k in Q_BASE and k in P0_BASE for k in model.state_kinds)
    return op, ctx


# ---- GENROU saturation ------------------------------------------------------------------------------
def _saturated(s1=0.1, s12=0.4, buses=None):
    return _replaced("machine", lambda r: dataclasses.replace(r, params={**r.params, "S1": s1, "S12": s12}), buses)


def test_saturation_is_an_equilibrium_and_needs_more_field_current():
    plain = GridModel(load_case("ieee39"))
    sat = GridModel(_saturated())
    assert not sat._eqp_first and plain._eqp_first
    op, _ = _assert_equilibrium(sat)
    op0 = plain.operating_point()
    # the same power flow, the same terminal voltages: a saturated machine needs a larger Efd
    np.testing.assert_allclose(op.v0, op0.v0, atol=1e-12)
    assert np.all(op.efd0 > op0.efd0 + 1e-3)
    res = simulate(sat, [FAULT], duration=3.0)
    assert res.stable[0] and res.finite[0]


def test_the_saturation_curve_passes_through_s10_and_s12():
    m = GridModel(_saturated(0.1, 0.4))
    one = np.ones(len(m.fld))
    for psi, s in ((1.0, 0.1), (1.2, 0.4)):  # on the d axis: the XadIfd term is Se(psi) psi
        sat_d, sat_q = m._saturation(psi * one, 0 * one, one)
        np.testing.assert_allclose(sat_d, s * psi, rtol=1e-12)
        np.testing.assert_allclose(sat_q, 0.0)
    _, sat_q = m._saturation(0 * one, one, one)  # on the q axis scaled by (Xq - Xl)/(Xd - Xl)
    np.testing.assert_allclose(sat_q, 0.1 * (m.Xq - m.Xl) / (m.Xd - m.Xl), rtol=1e-12)


def test_zero_saturation_keeps_the_old_path_and_bad_data_is_refused():
    m = GridModel(_saturated(0.0, 0.0))
    assert m._eqp_first
    a = simulate(m, [FAULT], duration=1.0).full_state()
    b = simulate(GridModel(load_case("ieee39")), [FAULT], duration=1.0).full_state()
    np.testing.assert_array_equal(a, b)
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: GENROU saturation.*1.2 S\(1.2\) > S\(1.0\)"):
        GridModel(_saturated(0.2, 0.0, buses=(30,)))


# ---- GENSAL -----------------------------------------------------------------------------------------
SAL_BUSES = (30, 32, 35)


def _gensal(s1=0.0, s12=0.0, buses=SAL_BUSES):
    keys = ("Tdo_p", "Tdo_pp", "Tqo_pp", "H", "D", "Xd", "Xq", "Xd_p", "Xd_pp", "Xl")
    return _replaced("machine", lambda r: DynamicRecord("GENSAL", r.bus, r.id, {**{k: r.params[k] for k in keys},
                                                                                "S1": s1, "S12": s12}, r.source),
                     buses)


def _genrou_like_gensal(buses=SAL_BUSES):
    """GENROU with X'q = Xq: no transient q winding, E'd stays 0, the one q damper as GENSAL's."""
    return _replaced("machine", lambda r: dataclasses.replace(r, params={**r.params, "Xq_p": r.params["Xq"]}), buses)


def test_gensal_has_no_psi1q_and_rests_at_its_operating_point():
    m = GridModel(_gensal(0.1, 0.3))
    assert len(m.sal) == 3 and m.n_states == GridModel(load_case("ieee39")).n_states - 3
    names = [r["name"] for r in variable_table(m)]
    g_sal, g_rou = m.gen_names[m.sal[0]], m.gen_names[m.rou[0]]
    assert f"psi1q_{g_sal}" not in names and f"psi2q_{g_sal}" in names and f"psifd_{g_sal}" in names
    assert f"psi1q_{g_rou}" in names
    assert len(names) == 177 - 3
    _assert_equilibrium(m)
    # saturation on E'q raises the field voltage the machine needs
    efd_sat = m.operating_point().efd0
    efd = GridModel(_gensal()).operating_point().efd0
    assert np.all(efd_sat[m.sal] > efd[m.sal] + 1e-3)
    np.testing.assert_allclose(np.delete(efd_sat, m.sal), np.delete(efd, m.sal), rtol=1e-12)


def test_gensal_is_genrou_without_a_transient_q_winding():
    """With X'q = Xq a GENROU's q axis is GENSAL's (the same psi''q equation): the same trajectories."""
    sal, rou = GridModel(_gensal()), GridModel(_genrou_like_gensal())
    a = simulate(sal, [FAULT], duration=2.0)
    b = simulate(rou, [FAULT], duration=2.0)
    for k in ("delta", "omega", "psifd", "psi1d"):
        np.testing.assert_allclose(a.states[0][:, sal.idx[k]], b.states[0][:, rou.idx[k]], atol=1e-9)
    np.testing.assert_allclose(a.v, b.v, atol=1e-9)


def test_gensal_first_swing_is_close_to_genrou_with_its_parameters():
    sal, rou = GridModel(_gensal()), GridModel(load_case("ieee39"))
    a, b = simulate(sal, [FAULT], duration=1.5), simulate(rou, [FAULT], duration=1.5)
    d_sal = np.rad2deg(a.states[0][:, sal.idx["delta"]] - a.states[0][:1, sal.idx["delta"]])
    d_rou = np.rad2deg(b.states[0][:, rou.idx["delta"]] - b.states[0][:1, rou.idx["delta"]])
    # the rotor angles' excursions from rest agree within 10 % of the largest swing
    assert np.abs(d_sal - d_rou).max() < 0.1 * np.abs(d_rou).max()


# ---- IEEEG1 -----------------------------------------------------------------------------------------
def test_ieeeg1_rests_and_sits_on_its_droop_line():
    m = GridModel(_with("IEEEG1", "governor", G1_P, None))
    assert len(m.idx["g1_gv"]) == 10 and len(m.idx["g1_x7"]) == 0  # T7 = 0: no fourth stage state
    op, ctx = _assert_equilibrium(m)
    # a droop equilibrium by hand: omega = 1 + dw, GV = P0 - K dw and every stage at GV
    dw = -2e-3
    x = op.x0[None].copy()
    c = m.controller("IEEEG1")
    gv = op.p0 - c.K * dw
    x[0, m.idx["omega"]] = 1.0 + dw
    x[0, m.idx["g1_ll"]] = dw
    x[0, m.idx["g1_gv"]] = gv
    for s in ("g1_x4", "g1_x5", "g1_x6"):
        x[0, m.idx[s]] = gv
    dx = m.derivative(x, ctx)
    for s in ("g1_ll", "g1_gv", "g1_x4", "g1_x5", "g1_x6"):
        np.testing.assert_allclose(dx[0, m.idx[s]], 0.0, atol=1e-12)
    pm = c.derivative(x, np.empty_like(x), op.p0[None], np.full((1, 10), dw))[0]
    np.testing.assert_allclose(pm, op.pm0 - c.K * (c.K1 + c.K3 + c.K5 + c.K7) * dw, rtol=1e-12)


def test_ieeeg1_valve_is_rate_limited_and_a_trip_settles_on_the_droop():
    m = GridModel(_with("IEEEG1", "governor", G1_P, None))
    op, ctx = _rest(m)
    dx = m.derivative(op.x0[None], dataclasses.replace(ctx, p0=ctx.p0 + 1.0))  # a large reference step
    np.testing.assert_allclose(dx[0, m.idx["g1_gv"]], G1_P["UO"])  # opens at UO, not (P0 - GV)/T3 = 4 p.u./s
    scen = Scenario(fault=Fault(branch="26-29", location=0.5), t_fault=1.0, t_clear=1.08, trip=True)
    res = simulate(m, [scen], duration=40.0)
    assert res.stable[0]
    x_end = res.states[0, -1]
    w = x_end[m.idx["omega"]]
    assert np.ptp(w) < 1e-6 and abs(w.mean() - 1) > 1e-5
    c = m.controller("IEEEG1")
    pm = c.derivative(x_end[None], np.empty((1, m.n_states)), op.p0[None], w[None] - 1.0)[0]
    np.testing.assert_allclose(pm, op.pm0 - c.K * (c.K1 + c.K3 + c.K5 + c.K7) * (w - 1), atol=1e-5)


def test_ieeeg1_cross_compound_is_refused():
    bad = _with("IEEEG1", "governor", {**G1_P, "JBUS": 31, "M": 1, "K2": 0.2, "K1": 0.1}, (30,))
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: IEEEG1 of G\d+: .*second machine"):
        GridModel(bad)


# ---- SEXS -------------------------------------------------------------------------------------------
def _block_response(ctrl, vt, vref, t_end, dt=1e-4, xad=2.0):
    """Integrate one exciter block alone (RK4) at a constant terminal voltage and field current XadIfd,
    from rest at Efd = 2; returns its Efd(t)."""
    names = [n for n, _ in ctrl.blocks()]
    sizes = [len(h) for _, h in ctrl.blocks()]
    pos = np.cumsum([0] + sizes)
    ctrl.sl = {n: slice(int(a), int(b)) for n, a, b in zip(names, pos[:-1], pos[1:])}
    idx = {n: np.arange(a, b) for n, a, b in zip(names, pos[:-1], pos[1:])}
    x = np.zeros((1, pos[-1]))
    vref0 = ctrl.init(x[0], idx, np.full(ctrl.n, 2.0), np.full(ctrl.n, vt), np.full(ctrl.n, xad))
    vt_b, xad = np.full((1, ctrl.n), vt), np.full((1, ctrl.n), xad)

    def f(y):
        d = np.empty_like(y)
        ctrl.derivative(y, d, vref0 + vref, vt_b, xad)
        return d

    out = []
    for _ in range(int(round(t_end / dt))):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ctrl.clamp(x)
        d = np.empty_like(x)
        out.append(ctrl.derivative(x, d, vref0 + vref, vt_b, xad)[0, 0])
    return vref0, np.array(out)


def _one(cls, params):
    return cls([0], [DynamicRecord(cls.model, 1, "1", dict(params), "test:1")], ["G"])


def test_sexs_step_response_follows_lead_lag_and_lag():
    m = GridModel(_with("SEXS", "exciter", SEXS_P, (30, 32, 35)))
    assert len(m.idx["sexs_efd"]) == 3 and m.n_exc == 10 and m.controller("IEEET1").n == 7
    _assert_equilibrium(m)
    res = simulate(m, [FAULT], duration=3.0)
    assert res.stable[0] and res.finite[0]
    # a 1e-3 reference step: the lead-lag passes TA/TB of it at once, then K/(1 + sTE) lags it by TE
    ctrl = _one(SEXS, SEXS_P)
    _, efd = _block_response(ctrl, 1.0, 1e-3, 0.5)
    k, te, tb = SEXS_P["K"], SEXS_P["TE"], SEXS_P["TB"]
    ta = SEXS_P["TA_TB"] * tb
    t = 1e-4 * np.arange(1, len(efd) + 1)
    # K (1 + sTA)/((1 + sTB)(1 + sTE)) on a step: the fast TE mode carries (TA - TE)/(TB - TE) of it
    exact = k * 1e-3 * (1 - (tb - ta) / (tb - te) * np.exp(-t / tb) - (ta - te) / (tb - te) * np.exp(-t / te))
    np.testing.assert_allclose(efd - 2.0, exact, rtol=1e-6, atol=1e-9)
    # and in the end all of K times the step (TB = 10 s: the lead-lag's slow part)
    _, efd_long = _block_response(ctrl, 1.0, 1e-3, 60.0, dt=5e-3)
    assert efd_long[-1] - 2.0 == pytest.approx(k * 1e-3, rel=0.01)
    # a large step rests on EMAX
    _, efd_hi = _block_response(ctrl, 1.0, 0.5, 1.0, dt=1e-3)
    assert efd_hi[-1] == SEXS_P["EMAX"]


def test_sexs_with_te_zero_is_refused():
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: SEXS of G\d+: TE = 0"):
        GridModel(_with("SEXS", "exciter", {**SEXS_P, "TE": 0.0}, (30,)))


# ---- EXST1 ------------------------------------------------------------------------------------------
def test_exst1_rests_and_its_regulator_lags_by_ta():
    m = GridModel(_with("EXST1", "exciter", EXST1_P, (31, 33, 36)))
    assert len(m.idx["st1_va"]) == 3 and len(m.idx["st1_vm"]) == 3
    _assert_equilibrium(m)
    res = simulate(m, [FAULT], duration=3.0)
    assert res.stable[0] and res.finite[0]
    # no lead-lag, no feedback: Efd = VA follows KA times the error with the time constant TA
    p = {**EXST1_P, "TB": 0.0, "TC": 0.0, "TR": 0.0, "KC": 0.0}
    _, efd = _block_response(_one(EXST1, p), 1.0, 1e-3, 0.2, dt=1e-4)
    j = int(round(p["TA"] / 1e-4)) - 1
    assert efd[j] - 2.0 == pytest.approx(p["KA"] * 1e-3 * (1 - np.exp(-1)), rel=1e-3)
    assert efd[-1] - 2.0 == pytest.approx(p["KA"] * 1e-3, rel=1e-3)


def test_exst1_ceiling_is_vt_vrmax_less_the_commutating_drop():
    p = {**EXST1_P, "TB": 0.0, "TC": 0.0}
    ctrl = _one(EXST1, p)
    _, efd = _block_response(ctrl, 0.9, 0.15, 0.3)  # a step to VIMAX-limited error: VA heads to KA VIMAX
    assert efd[-1] == pytest.approx(0.9 * p["VRMAX"] - p["KC"] * 2.0, rel=1e-12)


# ---- ESST3A -----------------------------------------------------------------------------------------
def test_esst3a_rests_on_ieee39_with_potential_and_compound_sources():
    for p in (ST3A_P, {**ST3A_P, "TA": 0.0, "TR": 0.0, "TB": 0.0, "KI": 0.5}):
        m = GridModel(_with("ESST3A", "exciter", p, (31, 33, 36)))
        assert len(m.idx["st3_vm"]) == 3 and len(m.idx["st3_vr"]) == (3 if p["TA"] > 0 else 0)
        op, ctx = _assert_equilibrium(m)
        c = m.controller("ESST3A")
        # at rest Efd = VB VM, VB = min(VE FEX(KC Efd / VE), VBMAX), VE from the terminal's V and I phasors
        _, (vt, (e, *_)) = m.derivative(op.x0[None], ctx, return_aux=True)
        o = c.owners
        i_m = (e[0, o] - vt[0, o]) / (1j * m.Xpp[o])
        ve = np.abs(c.kp_c * vt[0, o] + 1j * (c.KI + c.kp_c * c.XL) * i_m)
        vb = np.minimum(ve * fex(c.KC * op.efd0[o] / ve), c.VBMAX)
        vm0 = op.x0[m.idx["st3_vm"]]
        np.testing.assert_allclose(vb * vm0, op.efd0[o], rtol=1e-12)
        assert np.all((vm0 > p["VMMIN"]) & (vm0 < p["VMMAX"]))
        res = simulate(m, [FAULT], duration=3.0)
        assert res.stable[0] and res.finite[0]


def test_esst3a_compound_source_and_rectifier_regulation():
    c = _one(ESST3A, {**ST3A_P, "KP": 1.0, "THETAP": 0.0, "KI": 1.0, "XL": 0.0})
    assert c.ve(np.array([1.0]), np.array([1.0]))[0] == pytest.approx(np.sqrt(2.0), rel=1e-14)  # |V + jI|
    c = _one(ESST3A, {**ST3A_P, "KP": 1.0, "THETAP": 90.0, "KI": 0.0, "XL": 0.5})
    # KP at 90 degrees: |j V + j (j 0.5) I| = |j - 0.5| at V = I = 1
    assert c.ve(np.array([1.0 + 0j]), np.array([1.0 + 0j]))[0] == pytest.approx(np.sqrt(1.25), rel=1e-14)
    # FEX, IEEE 421.5 Annex D, segment by segment
    i_n = np.array([-0.1, 0.0, 0.2, 0.433, 0.5, 0.75, 0.9, 1.0, 1.3])
    want = [1.0, 1.0, 1 - 0.577 * 0.2, 1 - 0.577 * 0.433, np.sqrt(0.75 - 0.25), 1.732 * 0.25, 1.732 * 0.1, 0.0, 0.0]
    np.testing.assert_allclose(fex(i_n), want, rtol=1e-12, atol=1e-15)


def test_esst3a_step_in_vref_gives_the_regulator_and_inner_loop_response():
    """No transducer, no lead-lag, no commutating drop: VR = KA/(1 + sTA) on the step and the inner loop
    KM/(1 + sTM) closed through KG Efd = KG VB VM is a lag of time constant TM/(1 + KM KG VB) and gain
    KM/(1 + KM KG VB): Efd follows the two lags exactly."""
    p = {**ST3A_P, "TR": 0.0, "TB": 0.0, "TC": 0.0, "KC": 0.0, "XL": 0.0, "THETAP": 0.0}
    step = 1e-4
    _, efd = _block_response(_one(ESST3A, p), 1.0, step, 0.3)
    vb = p["KP"] * 1.0  # VE at Vt = 1, no current; below VBMAX
    t1, t2 = p["TA"], p["TM"] / (1 + p["KM"] * p["KG"] * vb)
    gain = vb * p["KM"] / (1 + p["KM"] * p["KG"] * vb) * p["KA"] * step
    t = 1e-4 * np.arange(1, len(efd) + 1)
    exact = gain * (1 - (t1 * np.exp(-t / t1) - t2 * np.exp(-t / t2)) / (t1 - t2))
    np.testing.assert_allclose(efd - 2.0, exact, rtol=1e-6, atol=1e-10)
    # with the feedback held at VGMAX the inner loop is open: Efd rises by VB KM KA step
    q = {**p, "VGMAX": 1.0}
    _, efd = _block_response(_one(ESST3A, q), 1.0, 1e-5, 8.0, dt=2e-3)
    assert efd[-1] - 2.0 == pytest.approx(vb * q["KM"] * q["KA"] * 1e-5, rel=1e-4)


def test_esst3a_ceiling_falls_with_the_field_current_through_fex():
    """A large step drives VR to VRMAX and VM to VMMAX: Efd = VMMAX VE FEX(KC XadIfd / VE), lower the more
    field current the rectifier commutates, and never above VMMAX VBMAX."""
    p = {**ST3A_P, "TB": 0.0, "TC": 0.0, "THETAP": 0.0, "XL": 0.0}
    ve = p["KP"] * 1.0
    top = []
    for xad in (2.0, 8.0, 20.0):
        _, efd = _block_response(_one(ESST3A, p), 1.0, 0.15, 1.0, dt=5e-4, xad=xad)
        i_n = p["KC"] * xad / ve
        assert efd[-1] == pytest.approx(p["VMMAX"] * ve * fex(i_n), rel=1e-12)
        top.append(efd[-1])
    assert top[0] > top[1] > top[2]
    q = {**p, "KP": 9.0}  # VE FEX above VBMAX: the ceiling is VMMAX VBMAX
    _, efd = _block_response(_one(ESST3A, q), 1.0, 0.15, 1.0, dt=5e-4)
    assert efd[-1] == pytest.approx(q["VMMAX"] * q["VBMAX"], rel=1e-12)


def test_esst3a_bad_data_is_refused():
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: ESST3A of G\d+: TM = 0"):
        GridModel(_with("ESST3A", "exciter", {**ST3A_P, "TM": 0.0}, (31,)))
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: ESST3A of G\d+: KP = KI = 0"):
        GridModel(_with("ESST3A", "exciter", {**ST3A_P, "KP": 0.0}, (31,)))
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: ESST3A of G\d+: initial inner loop output"):
        GridModel(_with("ESST3A", "exciter", {**ST3A_P, "VMMAX": 0.2}, (31,))).operating_point()
    with pytest.raises(CaseDataError, match=r"ieee39\.dyr:\d+: ESST3A of G\d+: the rectifier delivers no"):
        GridModel(_with("ESST3A", "exciter", {**ST3A_P, "KC": 5.0}, (31,))).operating_point()


# ---- the non-windup states in clamp and in the Kalman filters' Jacobian -------------------------------
def _limited_case():
    case = _with("SEXS", "exciter", SEXS_P, (30,))
    case = dataclasses.replace(case, dynamics=[
        DynamicRecord("ESST3A", r.bus, r.id, dict(ST3A_P), r.source) if r.model == "IEEET1" and r.bus == 31 else
        DynamicRecord("IEEEG1", r.bus, r.id, dict(G1_P), r.source) if r.model == "TGOV1" and r.bus in (32, 33) else r
        for r in case.dynamics])
    return GridModel(case)


def test_limited_states_lists_every_non_windup_state_and_clamp_holds_them():
    m = _limited_case()
    blocks = [m.state_kinds[idx[0]] for idx, _, _ in m.limited_states()]
    assert blocks == ["vr", "p1", "sexs_efd", "st3_vr", "st3_vm", "g1_gv"]
    plain = GridModel(load_case("ieee39"))
    assert [idx.tolist() for idx, _, _ in plain.limited_states()] == [plain.idx["vr"].tolist(), plain.idx["p1"].tolist()]
    x = m.operating_point().x0[None].copy()
    for idx, lo, hi in m.limited_states():
        x[0, idx] = hi + 1.0
    m.clamp(x)
    for idx, lo, hi in m.limited_states():
        np.testing.assert_array_equal(x[0, idx], hi)


@pytest.mark.parametrize("block", ["sexs_efd", "g1_gv", "st3_vm"])
def test_a_controller_state_held_at_its_limit_has_a_zero_jacobian_row(block):
    """SEXS's Efd at EMAX, IEEEG1's valve at PMIN and ESST3A's VM at VMMAX, each a few 1e-9 inside its limit
    and pushed out: the filter's Jacobian row is 0 (held), not the gate's jump over eps; pushed in, it is
    the one-sided slope from inside."""
    m = _limited_case()
    proc = GridProcess(m, (16, 39), 0.02, 2, 0.05)
    ctx = proc.ctx_after(0.0)
    lim = {m.state_kinds[idx[0]]: (idx, lo, hi) for idx, lo, hi in m.limited_states()}
    idx, lo, hi = lim[block]
    j = idx[0]
    for out in (True, False):
        y = proc.y0()
        if block == "g1_gv":  # the valve at PMIN; a large speed rise closes it further, a small one lets it open
            y[j] = lo[0] + 3e-9
            g1 = m.controller("IEEEG1")
            # K dw = 4 above any P0 (closing), or 0.1 below this valve's P0 (opening at 0.4 p.u./s < UO)
            dw = 0.2 if out else (ctx.p0[0, g1.ref.start] - 0.1) / G1_P["K"]
            y[m.idx["omega"][g1.owners[0]]] = 1.0 + dw
            y[m.idx["g1_ll"][0]] = dw  # the speed lag's state (T2 = 0: y = K x)
        else:  # at the upper limit; the state feeding it, far up, pushes it out, far down pulls it in
            y[j] = hi[0] - 3e-9
            up = {"sexs_efd": "sexs_ll", "st3_vm": "st3_vr"}[block]
            y[m.idx[up][0]] += 0.1 if out else -0.1
            if block == "st3_vm":  # VR to a limit: KM (VR - VG) far from VM either way
                y[m.idx[up][0]] = ST3A_P["VRMAX"] if out else ST3A_P["VRMIN"]
        f0 = proc.rhs(y[None], ctx)[0]
        A = proc.jacobian_rhs(y, ctx)
        if out:
            assert (f0[j] < 0) if block == "g1_gv" else (f0[j] > 0)
            assert not A[j].any()
        else:
            assert (f0[j] > 0) if block == "g1_gv" else (f0[j] < 0)
            sign = 1.0 if block == "g1_gv" else -1.0  # differenced into the interior
            yj = y.copy()
            yj[j] += sign * 1e-4
            slope = (proc.rhs(yj[None], ctx)[0] - f0) / (sign * 1e-4)
            np.testing.assert_allclose(A[:, j], slope, atol=1e-3 * np.abs(slope).max())
            assert A[j].any()


@pytest.mark.skipif(shutil.which("andes") is None, reason="ANDES is not installed (pip install 'dsebench[andes]')")
def test_saturated_genrou_and_ieeeg1_swing_as_andes_swings_them(swings_as_andes):
    case = _replaced("governor", lambda r: DynamicRecord("IEEEG1", r.bus, r.id, dict(G1_P), r.source),
                     (30, 34, 37))
    sat = dict(S1=0.1, S12=0.4)
    case = dataclasses.replace(case, dynamics=[dataclasses.replace(r, params={**r.params, **sat})
                                               if r.model == "GENROU" else r for r in case.dynamics])
    swings_as_andes(case, ("G01", "G05", "G08"), 3.0)


# ---- the Kalman filters on a case with every model --------------------------------------------------
def _every_model_case():
    """ieee39 with one machine of every other kind: GENSAL (bus 32), saturated GENROU (33), GENCLS (38,
    its exciter dropped), and the exciters SEXS (34), EXST1 (35), ESST3A (36), the governor IEEEG1 (37)."""
    case = load_case("ieee39")
    keys = ("Tdo_p", "Tdo_pp", "Tqo_pp", "H", "D", "Xd", "Xq", "Xd_p", "Xd_pp", "Xl")
    swap = {("machine", 32): lambda r: DynamicRecord("GENSAL", r.bus, r.id, {**{k: r.params[k] for k in keys},
                                                                              "S1": 0.0, "S12": 0.0}, r.source),
            ("machine", 33): lambda r: dataclasses.replace(r, params={**r.params, "S1": 0.1, "S12": 0.4}),
            ("machine", 38): lambda r: DynamicRecord("GENCLS", r.bus, r.id, {"H": r.params["H"], "D": 2.0}, r.source),
            ("exciter", 38): lambda r: None,
            ("exciter", 34): lambda r: DynamicRecord("SEXS", r.bus, r.id, dict(SEXS_P), r.source),
            ("exciter", 35): lambda r: DynamicRecord("EXST1", r.bus, r.id, dict(EXST1_P), r.source),
            ("exciter", 36): lambda r: DynamicRecord("ESST3A", r.bus, r.id, dict(ST3A_P), r.source),
            ("governor", 37): lambda r: DynamicRecord("IEEEG1", r.bus, r.id, dict(G1_P), r.source)}
    dyn = [swap.get((GROUP.get(r.model), r.bus), lambda r: r)(r) for r in case.dynamics]
    gens = [dataclasses.replace(g, zsource_x_pu=0.3) if g.bus == 38 else g for g in case.generators]
    return dataclasses.replace(case, generators=gens, dynamics=[r for r in dyn if r is not None])


@pytest.mark.parametrize("cls_name", ["EKF", "UKF", "DAE"])
def test_kalman_filters_track_a_fault_on_a_case_with_every_model(cls_name):
    """39 PMUs, the exact model, the fault told: the filters see the new models' states as well as
    IEEET1's and TGOV1's (l2,rel of the whole state, as the ieee39 test asks)."""
    from dsebench.bench.metrics import summary
    from dsebench.estimators.base import Problem
    from dsebench.estimators.events import EventInfo
    from dsebench.estimators.dae import DAE
    from dsebench.estimators.kalman import EKF, UKF
    from dsebench.grid_models.pmu import PMUModel, channel_names, measure

    model = GridModel(_every_model_case())
    assert set(model.machine_models) == {"GENROU", "GENSAL", "GENCLS"}
    _assert_equilibrium(model)
    res = simulate(model, [FAULT], duration=2.0)
    vt = variable_table(model)
    names = [v["name"] for v in vt]
    layout = tuple(b.number for b in model.case.buses)
    Z, _ = measure(res.full_state(), names, layout, PMUModel(alpha=0.01), seed=1)
    problem = Problem(layout, tuple(channel_names(layout)), tuple(names), tuple(v["unit"] for v in vt), 0.02,
                      noise_alpha=0.01, grid=model)
    est = {"EKF": EKF, "UKF": UKF, "DAE": DAE}[cls_name]().fit(problem)
    run = est.run_streams(Z[:1], [EventInfo.from_scenario(FAULT, "oracle")])
    s = summary(res.full_state()[:1], run.X, names, [v["kind"] for v in vt])
    assert s["coverage"] == 1.0 and run.failures == [[]]
    assert s["l2rel"] < 0.3, s


def test_grouped_jacobian_equals_one_row_per_column():
    """The Kalman Jacobian perturbs the local states (speeds, controllers) a group at a time: on a
    case with every model, during a fault, it equals plain forward differences, one row per state."""
    from dsebench.estimators.events import EventInfo
    from dsebench.estimators.grid_process import _wrap_rad

    model = GridModel(_every_model_case())
    layout = (4, 16, 30, 39)
    proc = GridProcess(model, layout, 0.02, 2, 0.05, EventInfo.from_scenario(FAULT, "oracle"))
    y = proc.y0()
    y = y + 1e-3 * np.random.default_rng(3).standard_normal(len(y)) * np.abs(y).clip(1e-2)
    ctx = proc.ctx_after(FAULT.t_fault)  # the fault on
    A = proc.jacobian_rhs(y, ctx)
    eps = 1e-6 * (1 + np.abs(y))
    f = proc.rhs(np.concatenate([y + np.diag(eps), y[None]]), ctx)
    d = f[:-1] - f[-1]
    d[:, proc.nx:] = _wrap_rad(d[:, proc.nx:] * proc.tf) / proc.tf
    A_plain = (d / eps[:, None]).T
    assert proc._jac[1].shape[0] < 0.7 * len(y)  # fewer model rows than columns
    np.testing.assert_allclose(A, A_plain, rtol=0, atol=1e-9 * np.abs(A_plain).max())
