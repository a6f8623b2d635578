"""Power flow and Y-bus against an independent oracle (PYPOWER, the Python port of MATPOWER)."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from pypower.api import makeYbus, ppoption, runpf
from pypower.case39 import case39
from pypower.ext2int import ext2int

from dsebench.grid_models.io import builtin_case_dir, read_matpower
from dsebench.grid_models.network import make_ybus
from dsebench.grid_models.powerflow import PowerFlowError, run_powerflow


@pytest.fixture(scope="module")
def oracle():
    res, ok = runpf(case39(), ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-12))
    assert ok
    return res


@pytest.mark.parametrize("flat", [False, True])
def test_matches_matpower_solution(ieee39, oracle, flat):
    res = run_powerflow(ieee39, flat_start=flat)
    assert np.max(np.abs(res.vm_pu - oracle["bus"][:, 7])) < 1e-6
    assert np.max(np.abs(res.va_deg - oracle["bus"][:, 8])) < 1e-4
    # MATPOWER's published solution, as stored in case39.m's bus data
    published = case39()["bus"]
    assert np.max(np.abs(res.vm_pu - published[:, 7])) < 1e-6
    assert np.max(np.abs(res.va_deg - published[:, 8])) < 1e-4
    by_bus = {int(r[0]): r for r in oracle["gen"]}
    for g, p, q in zip(ieee39.generators, res.p_gen_mw, res.q_gen_mvar):
        assert p == pytest.approx(by_bus[g.bus][1], abs=1e-4)
        assert q == pytest.approx(by_bus[g.bus][2], abs=1e-4)


def test_slack_is_angle_reference_and_power_balances(ieee39):
    res = run_powerflow(ieee39, flat_start=True)
    slack = [i for i, b in enumerate(ieee39.buses) if b.type == 3]
    assert res.va_deg[slack[0]] == pytest.approx(0.0, abs=1e-12)
    y = make_ybus(ieee39)
    v = res.v
    losses = np.sum(v * np.conj(y @ v)).real * ieee39.base_mva
    assert res.p_gen_mw.sum() - sum(ld.p_mw for ld in ieee39.loads) == pytest.approx(losses, abs=1e-6)
    assert losses > 0


def test_q_limits_match_pypower(ieee39):
    """MATPOWER's case39 violates Qmin at bus 37; with limits enforced that generator sits at its limit."""
    res = run_powerflow(ieee39, enforce_q_limits=True)
    # oracle: PYPOWER's own Q-limit loop fails on current numpy, so hand it the case with bus 37
    # turned PQ and its generator's Q held at Qmin = 0, which is what the limit means
    ppc = case39()
    ppc["bus"][36, 1] = 1
    ppc["gen"][7, 2] = ppc["gen"][7, 4]
    ora, ok = runpf(ppc, ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-12))
    assert ok
    assert np.max(np.abs(res.vm_pu - ora["bus"][:, 7])) < 1e-6
    assert np.max(np.abs(res.va_deg - ora["bus"][:, 8])) < 1e-4
    g08 = ieee39.generator("G08")
    q08 = res.q_gen_mvar[ieee39.generators.index(g08)]
    assert q08 == pytest.approx(g08.q_min_mvar, abs=1e-6)
    for g, q in zip(ieee39.generators, res.q_gen_mvar):
        if g.name != "G02":  # the slack machine has no limit
            assert g.q_min_mvar - 1e-6 <= q <= g.q_max_mvar + 1e-6


def test_ybus_matches_pypower_and_is_symmetric(ieee39):
    ppc = ext2int(case39())
    y_ref, _, _ = makeYbus(ppc["baseMVA"], ppc["bus"], ppc["branch"])
    y = make_ybus(ieee39)
    assert abs(y - y_ref).max() < 1e-12
    assert abs(y - y.T).max() == 0.0  # no phase shifters: reciprocal network


def test_ybus_known_properties():
    """Without taps, the row sums of Y are the shunt admittances (charging b/2 at each end)."""
    mp = read_matpower(builtin_case_dir("ieee39") / "source" / "case39.m")
    plain = dataclasses.replace(mp, branches=[dataclasses.replace(b, ratio=0.0) for b in mp.branches])
    y = make_ybus(plain)
    shunt = np.zeros(len(plain.buses), complex)
    idx = plain.bus_index()
    for b in plain.branches:
        shunt[idx[b.from_bus]] += 0.5j * b.b_pu
        shunt[idx[b.to_bus]] += 0.5j * b.b_pu
    np.testing.assert_allclose(np.asarray(y.sum(axis=1)).ravel(), shunt, atol=1e-9)
    # passive network: diagonal conductances >= 0 (0 behind lossless transformers), susceptances
    # inductive; off-diagonal conductances <= 0
    assert (y.diagonal().real >= 0).all() and (y.diagonal().imag < 0).all()
    off = y - sp.diags(y.diagonal())
    assert (off.data.real <= 1e-12).all()


def test_outage_changes_flow_and_islanding_is_reported(ieee39):
    """Taking a line out changes the solution; cutting a generator's only link is reported as an island."""
    base = run_powerflow(ieee39)
    names = ieee39.branch_names()
    out = dataclasses.replace(ieee39, branches=[dataclasses.replace(b, in_service=n != "16-17")
                                                for n, b in zip(names, ieee39.branches)])
    res = run_powerflow(out)
    assert np.max(np.abs(res.va_deg - base.va_deg)) > 1.0
    island = dataclasses.replace(ieee39, branches=[dataclasses.replace(b, in_service=n != "20-34")
                                                   for n, b in zip(names, ieee39.branches)])
    with pytest.raises(PowerFlowError, match=r"split into 2 islands; buses \[34\] have no path"):
        run_powerflow(island)
