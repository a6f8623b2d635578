"""Model-agnostic pieces of the Kalman filters, on top of filterpy.

- :func:`guarded_sqrt`: the matrix square root for the sigma points, robust to the
  near-singular covariances that make filterpy's plain Cholesky fail (filterpy issues #62,
  #218, #296): symmetrise, then Cholesky with growing diagonal jitter, and as a last resort an
  eigen-decomposition with the negative eigenvalues clipped.
- :class:`BatchUKF`: filterpy's ``UnscentedKalmanFilter`` whose per-sigma-point Python loops
  (process, measurement, cross covariance, sigma points) are replaced by one vectorised call
  each; predict, the weights and the update's equations are filterpy's (the update is
  re-stated line for line only to measure all sigma points in one call).
- :func:`ekf_predict` / :func:`ekf_update` drive filterpy's ``ExtendedKalmanFilter`` with a
  nonlinear state propagation and a supplied transition Jacobian; the update restates filterpy's
  with the same equations in fewer matrix products (see its docstring).
- :func:`nis`: the normalised innovation squared of the last update.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter


class CovarianceError(np.linalg.LinAlgError):
    """A covariance could not be repaired into a positive-definite matrix."""


def guarded_sqrt(P: np.ndarray, max_tries: int = 8) -> np.ndarray:
    """Upper-triangular U with U.T @ U ~= P (filterpy's convention for sigma points)."""
    P = 0.5 * (P + P.T)
    if not np.all(np.isfinite(P)):
        raise CovarianceError("covariance has non-finite entries")
    scale = max(float(np.max(np.abs(np.diag(P)))), 1e-300)
    jitter = 0.0
    for _ in range(max_tries):
        try:
            return scipy.linalg.cholesky(P + jitter * np.eye(len(P)), lower=False)
        except np.linalg.LinAlgError:
            jitter = scale * 1e-12 if jitter == 0.0 else jitter * 100
    w, V = np.linalg.eigh(P)
    if w.max() <= 0:
        raise CovarianceError("covariance has no positive eigenvalue")
    w = np.clip(w, w.max() * 1e-12, None)
    # any U with U.T U = P works for sigma points; this one is the symmetric square root
    return (V * np.sqrt(w)) @ V.T


def repair_covariance(P: np.ndarray) -> np.ndarray:
    """Symmetrise and, if needed, clip eigenvalues so that P is positive definite."""
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P)
        return P
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        if not np.isfinite(w).all() or w.max() <= 0:
            raise CovarianceError("covariance cannot be repaired") from None
        w = np.clip(w, w.max() * 1e-12, None)
        return (V * w) @ V.T


class BatchUKF(UnscentedKalmanFilter):
    """filterpy's UKF with the sigma points propagated and measured as one batch.

    ``fx_batch(sigmas (N, n), dt) -> (N, n)`` and ``hx_batch(sigmas (N, n)) -> (N, m)``.
    ``residual_z_batch(a, b)`` (broadcasting) gives measurement residuals (e.g. angle wrapping).
    """

    def __init__(self, dim_x, dim_z, dt, fx_batch, hx_batch, points, residual_z_batch=np.subtract):
        self._fx_batch, self._hx_batch = fx_batch, hx_batch
        self._res_batch = residual_z_batch
        super().__init__(dim_x, dim_z, dt, hx=self._hx_row, fx=lambda x, dt: x, points=points,
                         residual_z=lambda a, b: residual_z_batch(np.asarray(a), np.asarray(b)))

    def predict(self, dt=None, UT=None, fx=None, **fx_args):
        """filterpy's predict, with the state's unscented transform vectorised by default."""
        return super().predict(dt, self._ut_state if UT is None else UT, fx, **fx_args)

    @staticmethod
    def _ut_state(sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
        """filterpy's ``unscented_transform`` for states (plain differences): the same sums, without
        its (2n+1) x (2n+1) diagonal weight matrix product (0.9 ms of a 9 ms step at n = 149)."""
        x = Wm @ sigmas
        y = sigmas - x[None, :]
        P = (y * Wc[:, None]).T @ y
        return x, (P if noise_cov is None else P + noise_cov)

    def prior_sigmas(self):
        """The sigma points of (x, P) that :meth:`predict` propagates: its part before the model."""
        return self.points_fn.sigma_points(self.x, self.P)

    def predict_from(self, sigmas_f):
        """:meth:`predict`'s part after the model, from the propagated sigma points ``sigmas_f``
        (N, n): the prior (x, P) by the unscented transform plus Q, and its new sigma points, as
        filterpy's predict. A caller that batches the model over many filters (one frame of many
        streams in lockstep) calls :meth:`prior_sigmas`, the model, then this."""
        self.sigmas_f = np.asarray(sigmas_f, dtype=float)
        self.x, self.P = self._ut_state(self.sigmas_f, self.Wm, self.Wc, self.Q)
        self.sigmas_f = self.points_fn.sigma_points(self.x, self.P)
        self.x_prior, self.P_prior = np.copy(self.x), np.copy(self.P)

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = np.asarray(self._fx_batch(sigmas, dt), dtype=float)

    def update(self, z, R=None, UT=None, hx=None, **hx_args):
        """filterpy's UKF update, step for step, with the sigma points measured in one batched call
        (filterpy calls hx once per sigma point in a Python loop), and the gain applied through S's
        Cholesky factor (a non-positive-definite S raises ``LinAlgError``: the filter has diverged)."""
        if z is None:
            return super().update(z, R, UT, hx, **hx_args)
        R = self.R if R is None else (np.eye(self._dim_z) * R if np.isscalar(R) else R)
        UT = self._ut if UT is None else UT
        self.sigmas_h = np.atleast_2d(self._hx_batch(self.sigmas_f))
        zp, self.S = UT(self.sigmas_h, self.Wm, self.Wc, R, self.z_mean, self.residual_z)
        Pxz = self.cross_variance(self.x, zp, self.sigmas_f, self.sigmas_h)
        self.y = self.residual_z(z, zp)
        # filterpy's K = Pxz S^-1, x += K y, P -= K S K', through S = L L' (as ekf_update): with
        # W = L^-1 Pxz' (m, n), K y = W' (L^-1 y) and K S K' = W' W; S is never inverted, K never formed
        L = scipy.linalg.cholesky(self.S, lower=True, check_finite=False)
        W = scipy.linalg.solve_triangular(L, Pxz.T, lower=True, check_finite=False)
        self.x = self.state_add(self.x, W.T @ scipy.linalg.solve_triangular(L, self.y, lower=True,
                                                                              check_finite=False))
        self.P = self.P - W.T @ W
        self.SI = self.K = None  # not formed (see above); nothing reads them
        self.z = np.array(z, copy=True)
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        self._log_likelihood = self._likelihood = self._mahalanobis = None

    def _hx_row(self, x, **kw):  # only filterpy's own code paths (never used by update above)
        return self._hx_batch(np.atleast_2d(x))[0]

    def cross_variance(self, x, z, sigmas_f, sigmas_h):
        dx = sigmas_f - x[None, :]
        dz = self._res_batch(sigmas_h, z[None, :])
        return (dx * self.Wc[:, None]).T @ dz

    def update_subset(self, z, R, keep, hx_batch_full):
        """Update with the measurement channels ``keep`` only (dropouts): hx and R restricted."""
        full = self._hx_batch
        self._hx_batch = lambda s: hx_batch_full(s)[:, keep]
        try:
            self.update(z[keep], R=R[np.ix_(keep, keep)], UT=self._ut)
        finally:
            self._hx_batch = full

    def _ut(self, sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
        """The unscented transform of the measurement sigmas, vectorised, with the residual function."""
        # a residual-aware mean (angles): shift by the weighted mean residual from the first sigma point
        x = sigmas[0] + Wm @ self._res_batch(sigmas, sigmas[0][None, :])
        y = self._res_batch(sigmas, x[None, :])
        P = (y * Wc[:, None]).T @ y
        if noise_cov is not None:
            P = P + noise_cov
        return x, P


class BatchSigmaPoints(MerweScaledSigmaPoints):
    """Van der Merwe's scaled sigma points (filterpy's weights), built without a Python loop."""

    def sigma_points(self, x, P):
        n = self.n
        x = np.asarray(x, dtype=float).reshape(n)
        lambda_ = self.alpha**2 * (n + self.kappa) - n
        U = self.sqrt((lambda_ + n) * np.atleast_2d(P))
        return np.vstack([x[None, :], x[None, :] + U, x[None, :] - U])


def make_points(n: int, alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0):
    return BatchSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa, sqrt_method=guarded_sqrt)


def make_ekf(dim_x: int, dim_z: int) -> ExtendedKalmanFilter:
    return ExtendedKalmanFilter(dim_x, dim_z)


def ekf_predict(ekf: ExtendedKalmanFilter, x_next: np.ndarray, F: np.ndarray, Q: np.ndarray) -> None:
    """filterpy's EKF predict with a nonlinear mean: x = f(x) given, P = F P F' + Q."""
    ekf.F = F
    ekf.Q = Q
    ekf.predict_x = lambda u=0: None  # the mean was propagated by the caller
    ekf.x = x_next
    ekf.predict()


def ekf_update(ekf: ExtendedKalmanFilter, z, H: np.ndarray, hx: np.ndarray, R: np.ndarray, residual=np.subtract,
               PHT: np.ndarray | None = None, S: np.ndarray | None = None, S_cho=None):
    """The update of filterpy's ``ExtendedKalmanFilter.update`` with the measurement Jacobian H
    (m, n) and prediction hx (m,) at the prior, restated for the sizes of a full-system EKF
    (n = 149 states, m = 117 channels with 39 PMUs; n = 474, m = 420 on npcc), where its matrix
    products are the cost:

    - ``PHT`` = P H' (n, m) and ``S`` = H P H' + R (m, m) may be passed in (the caller's innovation
      gate already formed them), and ``S_cho`` its Cholesky factor (``scipy.linalg.cho_factor``);
    - the gain is applied through S's Cholesky factor, never formed, and S is never inverted;
    - the covariance is P - K (P H')', symmetrised: for the optimal gain K = P H' S^-1 this equals
      filterpy's Joseph form (I - K H) P (I - K H)' + K R K' in exact arithmetic, with one n x m x n
      product instead of four (the caller repairs the rounding with :func:`repair_covariance`).

    Sets ``x``, ``P``, ``S``, ``y``, ``z``, ``x_post``, ``P_post`` as filterpy does (``K`` to None)."""
    PHT = ekf.P @ H.T if PHT is None else PHT
    ekf.S = H @ PHT + R if S is None else S
    ekf.y = residual(z, hx)
    if S_cho is None:
        S_cho = scipy.linalg.cho_factor(ekf.S, lower=True, check_finite=False)
    # with S = L L': W = L^-1 (P H')' (m, n), K = W' L^-1, K y = W' (L^-1 y) and K (P H')' = W' W:
    # one triangular solve and one n x m x n product; the gain K itself is never formed
    L = S_cho[0] if S_cho[1] else S_cho[0].T
    W = scipy.linalg.solve_triangular(L, PHT.T, lower=True, check_finite=False)
    ekf.x = ekf.x + W.T @ scipy.linalg.solve_triangular(L, ekf.y, lower=True, check_finite=False)
    P = ekf.P - W.T @ W
    ekf.P = 0.5 * (P + P.T)
    ekf.K = None  # not formed (see above); nothing reads it
    ekf._log_likelihood = ekf._likelihood = ekf._mahalanobis = None
    ekf.z = np.array(z, copy=True)
    ekf.x_post, ekf.P_post = ekf.x.copy(), ekf.P.copy()


def cho_nis(y: np.ndarray, S: np.ndarray):
    """(y' S^-1 y, the Cholesky factor of S), or (inf, None) where S is not positive definite."""
    try:
        cho = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return float("inf"), None
    w = scipy.linalg.solve_triangular(cho[0], y, lower=True, check_finite=False)
    return float(w @ w), cho


def nis(y: np.ndarray, S: np.ndarray) -> float:
    """Normalised innovation squared y' S^-1 y."""
    try:
        return float(y @ np.linalg.solve(S, y))
    except np.linalg.LinAlgError:
        return float("inf")
