"""PMU measurements from full-state trajectories: selection, noise and dropouts.

A PMU at a bus reports V (p.u.), theta (degrees, the synchronous frame of the simulator)
and f (p.u. of the nominal frequency), the simulator's own bus quantities at the frame
instants: f is the filtered derivative of theta (see :mod:`dsebench.grid_models.simulate`).
Measurements are laid out ``[V_b1, theta_b1, f_b1, V_b2, ...]`` in layout order, shape
``(n, T, 3k)``.

Two noise models, which may be combined (the errors add, drawn independently):

``alpha`` (as in the paper)
    s_noisy = s + N(0, (alpha * std(s))^2) per signal, where std(s) is the standard
    deviation of that signal over its own scenario's trajectory. For angles this spread
    includes the common drift of all angles after a fault (the whole system speeds up, then
    the governors pull it back), so alpha * std(theta) is far larger than what a real PMU's
    angle error is: a level, not a device.

``error_model="c37.118"`` (IEEE C37.118.1 steady-state limits)
    Independent Gaussian errors with a fixed standard deviation per channel, sized so that a
    compliant PMU stays within 1 % total vector error (TVE) and 5 mHz frequency error at
    3 sigma. With a relative magnitude error e_m and an angle error e_t (rad), both
    N(0, eps^2), the TVE is |(1 + e_m) e^{j e_t} - 1| ~ sqrt(e_m^2 + e_t^2): the radius of a
    2-D isotropic Gaussian, Rayleigh distributed with scale eps, RMS sqrt(2) * eps and
    P(TVE > r) = exp(-r^2 / (2 eps^2)). Choosing 3 * RMS = 1 % gives

        eps = 0.01 / (3 * sqrt(2)) = 2.357e-3,

    and the share of frames whose TVE exceeds 1 % is exp(-9) = 1.23e-4 (about one frame in
    8100; a 1-D 3-sigma bound would leave 0.27 %). Per channel:

    - V:     sigma_V = eps * V (relative to the true magnitude of that frame), about
      2.36e-3 p.u. at 1 p.u.;
    - theta: sigma_theta = eps rad = 0.1351 degrees;
    - f:     sigma_f = (0.005 / 3) Hz / f_nominal = 2.78e-5 p.u. at 60 Hz (3 sigma = 5 mHz).

    The c37.118 errors come from their own random stream,
    ``np.random.default_rng([seed, 0xC37])``, so results with alpha alone are unchanged
    and the two error sources are independent.

Dropouts: each frame of each PMU is lost (all three channels NaN) with probability
``dropout``. Everything is seeded; the same seed gives the same measurements.
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import DsebenchError

CHANNELS = ("V", "theta", "f")
#: the current channels' kinds (the ``vtfi`` set): the real and imaginary parts of a branch terminal's
#: current phasor, p.u. on the system base (:mod:`dsebench.grid_models.currents`)
CURRENT_KINDS = ("Ire", "Iim")
#: what a PMU reports, by the name a suite gives (the ``channels`` sweep key): the bus voltage's
#: magnitude, angle and frequency at every PMU bus; and those plus the current phasor of every
#: branch terminal at the PMU bus (a substation PMU's current channels)
CHANNEL_SETS = {"vtf": "V, theta, f", "vtfi": "V, theta, f and the branch currents at the PMU bus"}
DEFAULT_CHANNELS = "vtf"
#: a current channel meets the 1 % TVE bound from 10 % of its rating up (IEEE C37.118.1): below
#: this magnitude (p.u., system base) its error is that of a current of this magnitude
I_MIN_PU = 0.1

C37_118 = "c37.118"
ERROR_MODELS = (C37_118,)
C37_TVE_LIMIT = 0.01  # total vector error, 3 sigma
C37_FE_LIMIT_HZ = 0.005  # frequency error, 3 sigma
C37_EPS = C37_TVE_LIMIT / (3.0 * math.sqrt(2.0))  # per-component relative error (1 sigma)
C37_TVE_EXCEEDANCE = math.exp(-9.0)  # P(TVE > 1 %) for the Rayleigh radius above


def pmu_columns(variable_names, buses) -> np.ndarray:
    """Column indices of [V, theta, f] of each bus in ``buses`` within the full state."""
    pos = {n: i for i, n in enumerate(variable_names)}
    cols = []
    for b in buses:
        for ch in CHANNELS:
            name = f"{ch}_{int(b):02d}"
            if name not in pos:
                raise DsebenchError(f"no variable {name}: bus {b} is not in the dataset")
            cols.append(pos[name])
    return np.array(cols, dtype=int)


def channel_names(buses) -> list[str]:
    return [f"{ch}_{int(b):02d}" for b in buses for ch in CHANNELS]


def check_channels(value, where: str = "channels") -> str:
    """A channel set's name (:data:`CHANNEL_SETS`), or DsebenchError naming the allowed ones."""
    if not isinstance(value, str) or value not in CHANNEL_SETS:
        allowed = ", ".join(f"{k!r} ({v})" for k, v in CHANNEL_SETS.items())
        raise DsebenchError(f"{where}: {value!r} is not a PMU channel set (allowed: {allowed})")
    return value


def _channel_kind(name: str) -> str:
    kind = str(name).split("_", 1)[0]
    if kind not in CHANNELS and kind not in CURRENT_KINDS:
        raise DsebenchError(f"channel {name!r} is not a PMU channel (V_.., theta_.., f_.., Ire_.. or Iim_..)")
    return kind


def c37_118_sigma(channels, f_nominal_hz: float = 60.0, v=1.0, i=0.0) -> np.ndarray:
    """Standard deviation of the IEEE C37.118.1 error model for each channel name.

    ``channels`` are names such as ``"V_16"``, ``"theta_16"``, ``"f_16"``, ``"Ire_16_16-17"``.
    V: ``eps * |v|`` p.u. (``v`` the magnitude, a scalar or an array broadcasting against the
    channels); theta: ``eps`` rad in degrees; f: ``(0.005 / 3) / f_nominal_hz`` p.u. of nominal
    frequency; a current component (Ire, Iim): ``eps * max(|i|, I_MIN_PU)`` p.u. (``i`` the
    terminal current's magnitude, broadcasting as ``v``); ``eps = 0.01 / (3 sqrt 2)``. Other
    channels ignore ``v`` and ``i``.
    """
    if not f_nominal_hz > 0:
        raise DsebenchError(f"nominal frequency {f_nominal_hz} Hz must be > 0")
    kinds = [_channel_kind(c) for c in channels]
    fixed = {"V": 0.0, "theta": math.degrees(C37_EPS), "f": C37_FE_LIMIT_HZ / 3.0 / f_nominal_hz,
             "Ire": 0.0, "Iim": 0.0}
    base = np.array([fixed[k] for k in kinds], dtype=np.float64)
    is_v = np.array([k == "V" for k in kinds], dtype=bool)
    is_i = np.array([k in CURRENT_KINDS for k in kinds], dtype=bool)
    out = np.where(is_v, C37_EPS * np.abs(np.asarray(v, dtype=np.float64)), base)
    return np.where(is_i, C37_EPS * np.maximum(np.abs(np.asarray(i, dtype=np.float64)), I_MIN_PU), out)


def parse_noise(value) -> tuple[float, str | None]:
    """A noise setting -> ``(alpha, error_model)``.

    A number >= 0 is the level alpha (``(alpha, None)``); the string ``"c37.118"`` is the
    IEEE C37.118.1 error model (``(0.0, "c37.118")``). Anything else raises DsebenchError.
    """
    allowed = f"a number >= 0 (the noise level alpha) or the string {C37_118!r} (IEEE C37.118.1 errors)"
    if isinstance(value, str):
        if value == C37_118:
            return 0.0, C37_118
        raise DsebenchError(f"noise {value!r} is not allowed: give {allowed}")
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        alpha = float(value)
        if math.isfinite(alpha) and alpha >= 0:
            return alpha, None
    raise DsebenchError(f"noise {value!r} is not allowed: give {allowed}")


@dataclass(frozen=True)
class PMUModel:
    """How PMUs report: noise level alpha, dropout probability, reporting rate (frames/s)
    and a named error model (``None`` or ``"c37.118"``), which adds to alpha."""

    alpha: float = 0.0
    dropout: float = 0.0
    rate: float | None = None  # None: the dataset's frame rate
    error_model: str | None = None  # None: no device error; "c37.118": IEEE C37.118.1 limits

    def __post_init__(self):
        if self.alpha < 0:
            raise DsebenchError(f"noise level alpha = {self.alpha} must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise DsebenchError(f"dropout probability {self.dropout} must lie in [0, 1)")
        if self.error_model is not None and self.error_model not in ERROR_MODELS:
            raise DsebenchError(f"PMU error model {self.error_model!r} is unknown: use None or {C37_118!r}")


def decimation(dataset_rate: float, pmu_rate: float | None) -> int:
    if pmu_rate is None:
        return 1
    k = dataset_rate / pmu_rate
    if pmu_rate <= 0 or abs(k - round(k)) > 1e-9:
        raise DsebenchError(f"PMU rate {pmu_rate} frames/s must divide the data rate {dataset_rate} frames/s")
    return int(round(k))


def measure(X, variable_names, buses, model: PMUModel = PMUModel(), *, seed: int = 0, dataset_rate: float = 50.0,
            f_nominal_hz: float = 60.0):
    """PMU measurements ``Z`` (n, T', 3k) and the noise standard deviation ``sigma`` (n, 3k).

    ``X`` is (n, T, n_vars) or (T, n_vars); a PMU rate below the data rate keeps every
    k-th frame (starting with the first). ``sigma`` is the total standard deviation per
    scenario and channel, sqrt(sigma_alpha^2 + sigma_c37^2), with the c37.118 sigma of a V
    channel taken at that channel's mean magnitude (its errors follow each frame's V).
    ``f_nominal_hz`` converts the 5 mHz frequency limit to p.u. (60 Hz for ieee39).
    """
    X = np.asarray(X)
    squeeze = X.ndim == 2
    if squeeze:
        X = X[None]
    cols = pmu_columns(variable_names, buses)
    step = decimation(dataset_rate, model.rate)
    z = X[:, ::step, :][:, :, cols].astype(np.float64)
    rng = np.random.default_rng(seed)
    sigma_alpha = model.alpha * np.nanstd(z, axis=1)  # (n, 3k): per scenario and signal
    sigma = sigma_alpha
    c37 = None
    if model.error_model == C37_118:
        # an independent stream, so alpha-only measurements are unchanged by this model
        names = channel_names(buses)
        per_frame = c37_118_sigma(names, f_nominal_hz, v=z)  # V errors relative to each frame's true V
        c37 = np.random.default_rng([seed, 0xC37]).standard_normal(z.shape) * per_frame
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN channel: NaN, as nanstd gives
            mean_v = np.nanmean(np.abs(z), axis=1)
        sigma = np.sqrt(sigma_alpha**2 + c37_118_sigma(names, f_nominal_hz, v=mean_v) ** 2)
    if model.alpha > 0:
        z = z + rng.standard_normal(z.shape) * sigma_alpha[:, None, :]
    if c37 is not None:
        z = z + c37
    if model.dropout > 0:
        lost = rng.random((z.shape[0], z.shape[1], len(buses))) < model.dropout
        z[np.repeat(lost, len(CHANNELS), axis=2)] = np.nan
    if squeeze:
        return z[0], sigma[0]
    return z, sigma
