"""The SVD basis of the full state, shared by SHRED, SDN, the linear baseline and the SVD floor.

The state is standardised per variable with training-split statistics, and the basis is the
leading right singular vectors of the standardised training snapshot matrix (through the
n_vars x n_vars Gram matrix: 177 x 177 on the IEEE 39-bus case, whatever the number of
snapshots), truncated at the smallest rank r whose cumulative energy (sum of squared singular
values) reaches eta. eta = 1 keeps all n_vars directions: no truncation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import in_range


def svd_rank(eigenvalues: np.ndarray, energy: float) -> int:
    """Smallest r with sum(sigma_1..r^2) >= energy * sum(sigma^2); eigenvalues in decreasing order."""
    cum = np.cumsum(eigenvalues) / np.sum(eigenvalues)
    return int(min(np.searchsorted(cum, energy - 1e-12) + 1, len(eigenvalues)))


def check_energy(energy) -> None:
    """Raise ValueError unless eta lies in (0, 1]."""
    if not in_range(energy, 0, 1, low_open=True):
        raise ValueError(f"the SVD energy eta must be a number in (0, 1], not {energy!r}")


@dataclass(frozen=True)
class SVDBasis:
    """``x_mean``, ``x_std``: (n_vars,) training statistics [physical units]; ``basis``: (n_vars, r)
    orthonormal columns in standardised units; ``singular_values``: (r,)."""

    x_mean: np.ndarray
    x_std: np.ndarray
    basis: np.ndarray
    singular_values: np.ndarray

    @property
    def rank(self) -> int:
        return int(self.basis.shape[1])

    def encode(self, X: np.ndarray) -> np.ndarray:
        """States (..., n_vars) [physical] -> coefficients (..., r)."""
        return ((np.asarray(X, dtype=np.float64) - self.x_mean) / self.x_std) @ self.basis

    def decode(self, coeffs: np.ndarray) -> np.ndarray:
        """Coefficients (..., r) -> states (..., n_vars) [physical]."""
        return self.x_mean + (np.asarray(coeffs, dtype=np.float64) @ self.basis.T) * self.x_std

    def truncate(self, energy: float) -> "SVDBasis":
        """The basis at a smaller energy, from a fit at eta = 1 (which keeps every singular value):
        the same columns ``fit_basis`` at ``energy`` would give, without a second decomposition."""
        check_energy(energy)
        if energy >= 1.0:
            return self
        r = svd_rank(self.singular_values**2, energy)
        return SVDBasis(self.x_mean, self.x_std, self.basis[:, :r], self.singular_values[:r])

    def project(self, X: np.ndarray) -> np.ndarray:
        """The orthogonal projection of states onto the basis (in standardised units): the best any
        decoder to these r coefficients can do."""
        return self.decode(self.encode(X))


def standardisation(flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-variable mean and std of (samples, n_vars); a constant variable gets std 1."""
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def fit_basis(X: np.ndarray, energy: float) -> SVDBasis:
    """The basis of training states ``X`` (..., n_vars) at energy eta (see the module docstring)."""
    check_energy(energy)
    flat = np.asarray(X, dtype=np.float64).reshape(-1, np.shape(X)[-1])
    mean, std = standardisation(flat)
    xs = (flat - mean) / std
    evals, evecs = np.linalg.eigh(xs.T @ xs)  # Gram matrix: the SVD's right factor and sigma^2
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    # eta = 1: no truncation, the whole orthonormal basis (the projection is the identity, also for
    # a test state with a component the training states never had)
    r = len(evals) if energy >= 1.0 else svd_rank(evals, energy)
    return SVDBasis(mean, std, evecs[:, :r], np.sqrt(evals[:r]))
