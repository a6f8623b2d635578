"""The metrics every estimator is scored with."""

import numpy as np
import pytest

from dsebench.bench.metrics import per_variable, summary


def test_l2rel_definitions():
    X = np.ones((2, 4, 2))
    X[:, 2:, 0] = 3.0  # variable 0 deviates from its pre-fault value 1 by 2 in half the samples
    X_hat = X.copy()
    X_hat[:, :, 0] += 0.5
    pv = per_variable(X, X_hat, ["V_01", "omega_G01"], ["V", "omega"])
    err = np.sqrt(8 * 0.25)
    assert pv.loc[0, "l2rel"] == pytest.approx(100 * err / np.sqrt(4 * 1 + 4 * 9))
    assert pv.loc[0, "l2rel_dx"] == pytest.approx(100 * err / np.sqrt(4 * 4))
    assert pv.loc[0, "rmse"] == pytest.approx(0.5)
    assert pv.loc[1, "l2rel"] == 0.0
    s = summary(X, X_hat, ["V_01", "omega_G01"], ["V", "omega"])
    assert s["l2rel"] == pytest.approx(pv["l2rel"].mean())
    assert s["l2rel_V"] == pytest.approx(pv.loc[0, "l2rel"]) and s["coverage"] == 1.0
    assert "l2rel_measured" not in s
    # split by what the PMUs measure: V_01 is a channel (of bus 1's PMU), the machine's speed is not
    s = summary(X, X_hat, ["V_01", "omega_G01"], ["V", "omega"], measured=("V_01", "theta_01", "f_01"))
    assert s["l2rel_measured"] == pv.loc[0, "l2rel"] and s["l2rel_unmeasured"] == 0.0


def test_omega_flatters_plain_metric_not_dx():
    """A constant estimate omega = 1 scores a tiny l2rel but a 100 % Delta-x error."""
    t = np.linspace(0, 1, 50)
    omega = 1 + 0.01 * np.sin(6 * t) * (t > 0.2)
    X = omega[None, :, None]
    s = summary(X, np.ones_like(X), ["omega_G01"], ["omega"])
    assert s["l2rel"] < 1.0 and s["l2rel_dx"] == pytest.approx(100.0)


def test_non_finite_estimates_are_left_out_and_counted():
    X = np.ones((1, 10, 3))
    X_hat = X.copy()
    X_hat[0, 5:] = np.nan
    s = summary(X, X_hat, ["a", "b", "c"], ["V", "V", "V"])
    assert s["coverage"] == 0.5 and s["l2rel"] == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        per_variable(X, X_hat[:, :5], ["a", "b", "c"], ["V"] * 3)
