"""The IEEE C37.118.1 PMU error model, parse_noise, and alpha-only results unchanged."""

import math

import numpy as np
import pytest

from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import (C37_EPS, C37_TVE_EXCEEDANCE, CHANNELS, PMUModel, c37_118_sigma, channel_names,
                             measure, parse_noise)

BUSES = [3, 16, 39]


def synthetic(n=6, T=4000, seed=7):
    """Trajectories shaped like the dataset's PMU signals: V near 1 p.u., drifting angles (deg), f near 1."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 50.0
    names = [f"{ch}_{b:02d}" for b in BUSES for ch in CHANNELS] + ["omega_G01"]
    X = np.empty((n, T, len(names)))
    for j, b in enumerate(BUSES):
        X[:, :, 3 * j] = 0.95 + 0.05 * rng.random((n, 1)) + 0.03 * np.sin(2 * np.pi * 0.7 * t)
        X[:, :, 3 * j + 1] = -10.0 * j + 20.0 * (1 - np.exp(-t / 3.0)) + 5 * np.sin(2 * np.pi * 1.1 * t)
        X[:, :, 3 * j + 2] = 1.0 + 1e-3 * np.exp(-t / 2.0) * np.sin(2 * np.pi * 1.1 * t)
    X[:, :, -1] = 1.0
    return X, names


def old_measure(X, names, buses, alpha, dropout, seed):
    """The alpha-only algorithm before error models existed, verbatim."""
    idx = [names.index(c) for c in channel_names(buses)]
    z = X[:, :, idx].astype(np.float64)
    rng = np.random.default_rng(seed)
    sigma = alpha * np.nanstd(z, axis=1)
    if alpha > 0:
        z = z + rng.standard_normal(z.shape) * sigma[:, None, :]
    if dropout > 0:
        lost = rng.random((z.shape[0], z.shape[1], len(buses))) < dropout
        z[np.repeat(lost, 3, axis=2)] = np.nan
    return z, sigma


def test_sigma_numbers():
    assert C37_EPS == pytest.approx(0.01 / (3 * math.sqrt(2)))
    s = c37_118_sigma(["V_16", "theta_16", "f_16"])
    np.testing.assert_allclose(s, [2.357022603955158e-3, 0.13504744742356593, 0.005 / 3 / 60], rtol=1e-12)
    assert c37_118_sigma(["f_01"], f_nominal_hz=50.0)[0] == pytest.approx(0.005 / 3 / 50)
    assert c37_118_sigma(["V_01", "theta_01"], v=1.05)[0] == pytest.approx(1.05 * C37_EPS)
    assert C37_TVE_EXCEEDANCE == pytest.approx(1.234e-4, rel=1e-3)
    with pytest.raises(DsebenchError, match="omega_G01"):
        c37_118_sigma(["omega_G01"])


def test_empirical_std_matches_sigma():
    X, names = synthetic()
    clean, zero = measure(X, names, BUSES)
    assert np.all(zero == 0)
    z, sigma = measure(X, names, BUSES, PMUModel(error_model="c37.118"), seed=2)
    err = z - clean
    # V errors are relative to each frame's true magnitude
    kinds = np.array([c.split("_")[0] for c in channel_names(BUSES)])
    rel_v = err[:, :, kinds == "V"] / clean[:, :, kinds == "V"]
    assert rel_v.std() == pytest.approx(C37_EPS, rel=0.02)
    expected = c37_118_sigma(channel_names(BUSES), v=np.abs(clean).mean(axis=1))
    np.testing.assert_allclose(sigma, expected, rtol=1e-12)
    np.testing.assert_allclose(err.std(axis=1), sigma, rtol=0.05)  # 4000 frames: ~1.1 % per channel
    assert abs(err.mean(axis=1) / sigma).max() < 0.1
    # theta in degrees, f in p.u. of 60 Hz
    assert err[:, :, kinds == "theta"].std() == pytest.approx(math.degrees(C37_EPS), rel=0.02)
    assert err[:, :, kinds == "f"].std() == pytest.approx(0.005 / 3 / 60, rel=0.02)


def test_tve_three_sigma_bound():
    """TVE = |measured phasor - true| / |true|: Rayleigh radius, P(TVE > 1 %) = exp(-9)."""
    n, T = 50, 40000  # 2e6 phasors per channel kind: ~250 expected above 1 %
    V = np.full((n, T), 1.02)
    theta = np.linspace(-30, 30, T)[None].repeat(n, 0)
    X = np.stack([V, theta, np.ones((n, T))], axis=2)
    z, _ = measure(X, ["V_05", "theta_05", "f_05"], [5], PMUModel(error_model="c37.118"), seed=11)
    true = V * np.exp(1j * np.radians(theta))
    meas = z[:, :, 0] * np.exp(1j * np.radians(z[:, :, 1]))
    tve = np.abs(meas - true) / np.abs(true)
    share = (tve > 0.01).mean()
    assert share == pytest.approx(math.exp(-9), rel=0.25)  # Poisson: ~6 % std on ~250 counts
    assert np.sqrt(np.mean(tve**2)) == pytest.approx(math.sqrt(2) * C37_EPS, rel=0.01)  # 3 RMS = 1 %
    assert np.quantile(tve, 0.99) < 0.01  # far within 1 % for all but a rare frame
    # the frequency error: 3 sigma = 5 mHz
    fe_hz = (z[:, :, 2] - 1.0) * 60.0
    assert 3 * fe_hz.std() == pytest.approx(0.005, rel=0.01)
    assert (np.abs(fe_hz) > 0.005).mean() == pytest.approx(0.0027, rel=0.1)


def test_f_nominal_scales_frequency_noise():
    X, names = synthetic(n=2, T=20000)
    clean, _ = measure(X, names, BUSES)
    z50, s50 = measure(X, names, BUSES, PMUModel(error_model="c37.118"), seed=0, f_nominal_hz=50.0)
    z60, s60 = measure(X, names, BUSES, PMUModel(error_model="c37.118"), seed=0)
    f = slice(2, None, 3)
    np.testing.assert_allclose(s50[:, f], 0.005 / 3 / 50)
    np.testing.assert_allclose((z50 - clean)[:, :, f], (z60 - clean)[:, :, f] * 60 / 50, rtol=1e-6, atol=1e-15)


def test_alpha_only_unchanged_bit_for_bit():
    X, names = synthetic(n=3, T=500)
    X[1, 300:] = np.nan  # a frozen scenario
    for alpha, dropout in [(0.0, 0.0), (0.15, 0.0), (0.05, 0.2), (0.0, 0.3)]:
        old_z, old_s = old_measure(X, names, BUSES, alpha, dropout, seed=5)
        z, s = measure(X, names, BUSES, PMUModel(alpha=alpha, dropout=dropout), seed=5)
        z2, s2 = measure(X, names, BUSES, PMUModel(alpha=alpha, dropout=dropout, error_model=None), seed=5)
        for a in (z, z2):
            np.testing.assert_array_equal(a, old_z)
        for a in (s, s2):
            np.testing.assert_array_equal(a, old_s)


def test_alpha_and_c37_add_independently():
    X, names = synthetic(n=4, T=5000)
    clean, _ = measure(X, names, BUSES)
    za, sa = measure(X, names, BUSES, PMUModel(alpha=0.05), seed=3)
    zc, sc = measure(X, names, BUSES, PMUModel(error_model="c37.118"), seed=3)
    zb, sb = measure(X, names, BUSES, PMUModel(alpha=0.05, error_model="c37.118"), seed=3)
    # the same draws: both error sources add, each from its own stream
    np.testing.assert_allclose(zb - clean, (za - clean) + (zc - clean), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sb, np.sqrt(sa**2 + sc**2), rtol=1e-12)
    ea, ec = (za - clean).ravel(), (zc - clean).ravel() / np.repeat(sc[:, None, :], 5000, 1).ravel()
    assert abs(np.corrcoef(ea / np.repeat(sa[:, None, :], 5000, 1).ravel(), ec)[0, 1]) < 0.01
    # the same seed gives the same numbers, another seed others
    again, _ = measure(X, names, BUSES, PMUModel(alpha=0.05, error_model="c37.118"), seed=3)
    np.testing.assert_array_equal(zb, again)
    other, _ = measure(X, names, BUSES, PMUModel(alpha=0.05, error_model="c37.118"), seed=4)
    assert not np.array_equal(zb, other)
    # dropouts still lose whole frames, at the same frames as without the error model
    zd, _ = measure(X, names, BUSES, PMUModel(dropout=0.2, error_model="c37.118"), seed=3)
    zd0, _ = measure(X, names, BUSES, PMUModel(dropout=0.2), seed=3)
    np.testing.assert_array_equal(np.isnan(zd), np.isnan(zd0))


def test_unknown_error_model_refused():
    with pytest.raises(DsebenchError, match="'c37.118'"):
        PMUModel(error_model="ieee1344")


def test_parse_noise():
    assert parse_noise(0) == (0.0, None)
    assert parse_noise(0.15) == (0.15, None)
    assert parse_noise(np.float64(0.05)) == (0.05, None)
    assert parse_noise("c37.118") == (0.0, "c37.118")
    for bad in (-0.1, float("nan"), float("inf"), "C37", "0.15", True, None, [0.1]):
        with pytest.raises(DsebenchError) as info:
            parse_noise(bad)
        msg = str(info.value)
        assert repr(bad) in msg and "number >= 0" in msg and "'c37.118'" in msg
