"""GENCLS, the classical machine: a constant |E'| behind X'd (the generator's ZSORCE X), states
delta and omega only; IEEEX1, IEEE Type 1 with a lead-lag; and the NPCC 48-machine system that
needs both. Physics checks on ieee39 with three machines made classical, the trajectory against
ANDES's own GENCLS on the exported case, and NPCC from the ANDES package's files (where ANDES is
installed)."""

import dataclasses
import shutil

import numpy as np
import pytest

from dsebench.grid_models.case import DynamicRecord
from dsebench.grid_models.dynamics import Fault, GridModel
from dsebench.grid_models.errors import CaseDataError
from dsebench.grid_models.io import load_case
from dsebench.grid_models.simulate import Scenario, simulate, variable_table

CLASSICAL = {"G03": 0.3, "G06": 0.25, "G08": 0.28}  # machine: X'd on its base (the RAW's ZX)


def mixed_case():
    """ieee39 with G03, G06 and G08 classical (their exciters dropped, governors kept)."""
    case = load_case("ieee39")
    by_name = {g.name: g for g in case.generators}
    gens = [dataclasses.replace(g, zsource_x_pu=CLASSICAL[g.name]) if g.name in CLASSICAL else g
            for g in case.generators]
    dyn = []
    for rec in case.dynamics:
        g = next(x for x in case.generators if (x.bus, x.id) == (rec.bus, rec.id))
        if g.name not in CLASSICAL:
            dyn.append(rec)
        elif rec.model == "GENROU":
            dyn.append(DynamicRecord("GENCLS", rec.bus, rec.id, {"H": rec.params["H"], "D": 2.0}, rec.source))
        elif rec.model == "TGOV1":
            dyn.append(rec)
    assert by_name
    return dataclasses.replace(case, generators=gens, dynamics=dyn)


def test_classical_machines_have_two_states_and_no_flux_variables():
    model = GridModel(mixed_case())
    full = GridModel(load_case("ieee39"))
    assert model.n_states == full.n_states - 3 * 4 - 3 * 3  # 4 fluxes and an exciter's 3 states each
    names = [r["name"] for r in variable_table(model)]
    assert "omega_G03" in names and "delta_G03" in names and "psifd_G03" not in names and "psifd_G02" in names
    assert len(names) == 177 - 3 * 4


def test_the_operating_point_is_an_equilibrium_and_the_classical_emf_sits_behind_xd():
    case = mixed_case()
    model = GridModel(case)
    op = model.operating_point()
    ctx = model.context([(op, Scenario().segments()[0][1])])
    dx = model.derivative(op.x0[None], ctx)
    assert np.abs(dx).max() < 1e-9
    k = model.gen_names.index("G06")
    j = int(np.flatnonzero(model.cls == k)[0])
    v = op.v0[model.gen_bus[k]]
    e = op.e_cls[j] * np.exp(1j * op.x0[model.idx["delta"][k]])  # |E'| at the rotor angle
    i_m = (e - v) / (1j * CLASSICAL["G06"])  # machine base
    s = v * np.conj(i_m) * model.mbase_ratio[k] * case.base_mva
    g = next(x for x in case.generators if x.name == "G06")
    # the power flow's P and Q of the machine come out of E' behind X'd
    from dsebench.grid_models.powerflow import run_powerflow

    pf = run_powerflow(case)
    pos = [x.name for x in case.generators].index("G06")
    assert s.real == pytest.approx(pf.p_gen_mw[pos], abs=1e-6) and s.imag == pytest.approx(pf.q_gen_mvar[pos], abs=1e-6)
    assert g.zsource_x_pu == CLASSICAL["G06"]


def test_a_fault_swings_the_classical_machines_and_they_settle_with_the_grid():
    model = GridModel(mixed_case())
    sc = Scenario(fault=Fault(branch="16-17", location=0.5, z_pu=1e-5), t_fault=0.5, t_clear=0.6, trip=False)
    res = simulate(model, [sc], duration=8.0)
    assert res.stable[0] and res.finite[0]
    w = res.states[0][:, model.idx["omega"]]
    assert np.abs(w[30] - 1).max() > 1e-3  # the fault moves every machine, the classical ones too
    rel = w - (w @ (model.H * model.mbase_ratio) / np.sum(model.H * model.mbase_ratio))[:, None]  # against the COI
    early, late = np.ptp(rel[35:85], axis=0), np.ptp(rel[-50:], axis=0)
    assert np.all(late < 0.5 * early)  # the swings against the centre of inertia decay (D = 2 and the dampers)


def test_an_exciter_on_a_classical_machine_is_refused():
    case = mixed_case()
    g = next(x for x in case.generators if x.name == "G03")
    ieeet1 = next(r for r in load_case("ieee39").dynamics if r.model == "IEEET1" and r.bus == g.bus)
    with pytest.raises(CaseDataError, match="GENCLS"):
        GridModel(dataclasses.replace(case, dynamics=case.dynamics + [ieeet1]))
    no_x = dataclasses.replace(case, generators=[dataclasses.replace(x, zsource_x_pu=0.0) if x.name == "G03" else x
                                                 for x in case.generators])
    with pytest.raises(CaseDataError, match="ZX > 0"):
        GridModel(no_x)


@pytest.mark.skipif(shutil.which("andes") is None, reason="ANDES is not installed (pip install 'dsebench[andes]')")
def test_classical_machines_swing_as_andes_swings_them(swings_as_andes):
    base = swings_as_andes(mixed_case(), CLASSICAL, 4.0)  # their swings, within the two simulators' gap
    assert len(base.get("GENCLS", [])) == 3


# ---- IEEEX1 -------------------------------------------------------------------------------------
def _with_ieeex1(tb, tc):
    """ieee39 with every IEEET1 replaced by an IEEEX1 of the same parameters and the lead-lag TC/TB."""
    case = load_case("ieee39")
    dyn = [DynamicRecord("IEEEX1", r.bus, r.id, {**r.params, "TB": tb, "TC": tc}, r.source) if r.model == "IEEET1"
           else r for r in case.dynamics]
    return dataclasses.replace(case, dynamics=dyn)


FAULT = Scenario(fault=Fault(branch="16-17", location=0.5, z_pu=1e-5), t_fault=0.3, t_clear=0.4)


def test_ieeex1_without_its_lead_lag_is_ieeet1_exactly():
    a = simulate(GridModel(load_case("ieee39")), [FAULT], duration=2.0).full_state()
    b = simulate(GridModel(_with_ieeex1(0.0, 0.0)), [FAULT], duration=2.0).full_state()
    np.testing.assert_array_equal(a, b)


def test_ieeex1_lead_lag_rests_at_the_operating_point_and_shapes_the_response():
    model = GridModel(_with_ieeex1(tb=2.0, tc=0.5))
    assert len(model.idx["ll"]) == model.n_exc == 10
    op = model.operating_point()
    ctx = model.context([(op, Scenario().segments()[0][1])])
    assert np.abs(model.derivative(op.x0[None], ctx)).max() < 1e-9
    # a step in the regulator's error: the lead-lag passes TC/TB of it at once, all of it in the end
    x = op.x0[None].copy()
    ref = dataclasses.replace(ctx, vref=ctx.vref + 0.01)
    dx = model.derivative(x, ref)
    np.testing.assert_allclose(dx[0, model.idx["ll"]], 0.01 / 2.0, rtol=1e-9)  # TB dx/dt = u - x
    dvr_ll = dx[0, model.idx["vr"]]
    dvr_t1 = GridModel(load_case("ieee39")).derivative(
        op.x0[None], dataclasses.replace(ctx, vref=ctx.vref + 0.01))[0, model.idx["vr"]]
    np.testing.assert_allclose(dvr_ll, dvr_t1 * 0.5 / 2.0, rtol=1e-9)  # KA (TC/TB) 0.01 / TA against KA 0.01 / TA
    res = simulate(model, [FAULT], duration=4.0)
    assert res.stable[0] and res.finite[0]


# ---- the NPCC 48-machine system, from the ANDES package's files where they are installed ------------
def test_npcc_48_machines_simulate_from_their_equilibrium(andes_case):
    case = load_case(andes_case("npcc/npcc.raw"), dyr=andes_case("npcc/npcc_full.dyr"))
    model = GridModel(case)
    assert (model.n_gen, len(model.rou), len(model.cls), model.n_exc, model.n_gov) == (48, 27, 21, 24, 29)
    assert model.n_states == 334 and len(variable_table(model)) == 140 * 3 + 27 * 6 + 21 * 2
    op = model.operating_point()
    ctx = model.context([(op, Scenario().segments()[0][1])])
    assert np.abs(model.derivative(op.x0[None], ctx)).max() < 1e-9
    res = simulate(model, [Scenario(fault=Fault(branch="7-15", location=0.5, z_pu=1e-5), t_fault=0.2,
                                    t_clear=0.3)], duration=2.0)
    assert res.stable[0] and res.finite[0]
