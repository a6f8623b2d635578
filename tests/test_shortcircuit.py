"""Short-circuit power and the PMU layouts built on its ranking."""

import dataclasses

import numpy as np
import pytest

from dsebench.grid_models.case import Branch, Bus, DynamicRecord, Generator, GridCase
from dsebench.grid_models.layouts import B_CLUSTERS, named_layouts, resolve_layout
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.shortcircuit import short_circuit_power


def _genrou(xpp):
    p = dict(Tdo_p=6, Tdo_pp=0.05, Tqo_p=1, Tqo_pp=0.05, H=4, D=0, Xd=2, Xq=1.9, Xd_p=0.4, Xq_p=0.6,
             Xd_pp=xpp, Xl=0.1, S1=0, S12=0)
    return DynamicRecord("GENROU", 1, "1", p)


def _two_bus(mbase=200.0, xpp=0.25, xline=0.1):
    buses = [Bus(1, "A", 20.0, 3), Bus(2, "B", 345.0, 1)]
    gen = Generator(1, "1", "G01", 100, 0, 100, -100, 1.0, mbase, 200)
    line = Branch(1, 2, "1", 0.0, xline, 0.3)  # the charging must be neglected
    return GridCase("two", 100.0, 60.0, buses, generators=[gen], branches=[line], dynamics=[_genrou(xpp)])


def test_analytic_two_bus():
    sc = short_circuit_power(_two_bus())
    xg = 0.25 * 100 / 200  # X''d converted to the 100 MVA system base
    assert sc.scc_mva[0] == pytest.approx(1.1 * 100 / xg)
    assert sc.scc_mva[1] == pytest.approx(1.1 * 100 / (xg + 0.1))
    assert sc.ranking() == [1, 2]


def test_falls_back_to_source_impedance():
    case = _two_bus()
    case = dataclasses.replace(case, dynamics=[], generators=[dataclasses.replace(case.generators[0],
                                                                                  zsource_x_pu=0.25)])
    assert short_circuit_power(case).scc_mva[0] == pytest.approx(1.1 * 100 / 0.125)


def test_ieee39_scc(ieee39):
    sc = short_circuit_power(ieee39)
    assert sc.scc_mva.shape == (39,)
    assert (sc.scc_mva > 0).all()
    ranking = sc.ranking()
    # bus 39 carries the 10000 MVA equivalent: by far the strongest bus; as in the paper,
    # 39 and 16 are among the strongest and 12 and 28 the weakest
    assert ranking[0] == 39 and sc.scc_mva[38] > 2 * np.sort(sc.scc_mva)[-2]
    assert 16 in ranking[:3]
    assert set(ranking[-2:]) == {12, 28}
    # loads are neglected: changing them changes nothing
    heavier = dataclasses.replace(ieee39, loads=[dataclasses.replace(ld, p_mw=2 * ld.p_mw) for ld in ieee39.loads])
    np.testing.assert_allclose(short_circuit_power(heavier).scc_mva, sc.scc_mva)


def test_layouts(ieee39):
    lay = named_layouts(ieee39)
    assert [len(lay[f"A{i}"]) for i in range(1, 9)] == [39, 30, 20, 10, 5, 3, 2, 1]
    ranking = short_circuit_power(ieee39).ranking()
    assert lay["A8"] == [ranking[0]] and set(lay["A5"]) == set(ranking[:5])
    for i in range(1, 8):  # nested: each A-layout contains the next smaller one
        assert set(lay[f"A{i + 1}"]) <= set(lay[f"A{i}"])
    assert lay["B1"] == [1, 4, 8, 11, 12, 16, 18, 19, 20, 25]
    assert {k: lay[k] for k in B_CLUSTERS} == B_CLUSTERS
    assert resolve_layout("a5", ieee39) == lay["A5"]
    assert resolve_layout("16, 39", ieee39) == [16, 39]
    with pytest.raises(DsebenchError, match="layout bus 40 is not a bus"):
        resolve_layout("16,40", ieee39)
    with pytest.raises(DsebenchError, match="neither a layout name"):
        resolve_layout("C3", ieee39)
