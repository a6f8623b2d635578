"""Baselines: what every estimator must beat.

- :class:`Mean`: the training mean of the state, whatever the PMUs say. The metric's zero
  point: what knowing nothing scores.
- :class:`Linear`: SHRED's linear twin. The same lag window of L frames (thinned by a stride),
  the same input standardisation, NaN handling and padding (:mod:`dsebench.estimators.lagwindow`), the
  same SVD basis of the state (:mod:`dsebench.estimators.svd`), and ridge regression in place of the
  LSTM and the decoder MLP. Fitted in closed form; the ridge strength (and eta, if given a list)
  chosen on the validation split.
"""

from __future__ import annotations

import itertools
import numbers

import numpy as np

from .base import TRAINING_DATA, Estimator, InvalidParameter, check_rules, in_range
from .lagwindow import advance_window, hold_fill, input_scaler, mean_l2rel, pad_with_first
from .svd import fit_basis

#: the ridge strengths tried on validation when none is given (per standardised feature and sample)
DEFAULT_ALPHAS = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)


class Mean(Estimator):
    """x_hat(t) = the mean of the training states (n_vars,), for every t: ignores the PMU frames."""

    name = "mean"
    needs = frozenset({TRAINING_DATA})
    uses_measurements = False

    def __init__(self):
        pass

    def _fit(self, problem, train, val, seed):
        X = np.asarray(train.X, dtype=np.float64)
        self.mean_ = X.reshape(-1, X.shape[2]).mean(axis=0)

    def init_state(self, events=None):
        self.check_fitted()
        return None

    def step(self, state, z_t):
        return state, self.mean_.copy()

    def estimate_many(self, Z, events=None):
        self.check_fitted()
        n, T = np.shape(Z)[:2]
        return np.broadcast_to(self.mean_, (n, T, len(self.mean_))).copy()

    def estimate(self, Z, events=None):
        return self.estimate_many(np.asarray(Z)[None])[0]

    def _fitted_arrays(self):
        return {"mean": self.mean_}

    def _restore(self, arrays, directory):
        self.mean_ = arrays["mean"]


def _as_grid(value) -> list:
    return list(value) if isinstance(value, (list, tuple)) else [value]


class Linear(Estimator):
    """Ridge regression from a lag window of PMU frames to the state, through SHRED's SVD basis.

    Features at frame t: the standardised frames t, t - s, ..., t - (m - 1) s of the last
    ``lags`` = L frames (s = ``stride``, m = ceil(L / s)), (m * 3k,), centred on their training
    mean. Targets: the standardised state projected onto the rank-r basis of energy ``energy``
    (eta; 1.0: the full state). Minimises (1/N) ||F W - Y||^2 + alpha ||W||^2 over the N training
    windows, so that alpha is per standardised feature and sample whatever N is.

    ``alpha`` and ``energy`` are a number or a list; from lists every pair is scored on the
    validation split (mean l2,rel of ``val_windows`` windows, 0: all) and the best kept, for the
    cost of one fit: the Gram matrix F'F is decomposed once, and a projection onto a smaller basis
    is a projection of the full-state solution. Without validation data the first pair is used.

    After ``fit``: ``coef_`` (m * 3k, n_vars) and ``intercept_`` (n_vars,) map a window's
    features to the state in physical units; ``alpha_``, ``energy_``, ``rank_`` the chosen
    configuration and ``search_`` its validation scores, rows (alpha, eta, rank, mean l2,rel %).
    """

    name = "linear"
    needs = frozenset({TRAINING_DATA})

    def __init__(self, lags=35, stride=5, energy=0.99, alpha=DEFAULT_ALPHAS, val_windows=8192):
        self.lags = lags
        self.stride = stride
        self.energy = energy
        self.alpha = alpha
        self.val_windows = val_windows

    def check_params(self):
        alphas, energies = _as_grid(self.alpha), _as_grid(self.energy)
        check_rules(self, [
            ("lags", in_range(self.lags, 1, integer=True), "an integer >= 1"),
            ("stride", in_range(self.stride, 1, integer=True), "an integer >= 1"),
            ("energy", bool(energies) and all(in_range(e, 0, 1, low_open=True) for e in energies),
             "a number in (0, 1] or a non-empty list of them"),
            ("alpha", bool(alphas) and all(in_range(a, 0) for a in alphas),
             "a ridge strength >= 0 or a non-empty list of them"),
            ("val_windows", in_range(self.val_windows, 0, integer=True), "an integer >= 0 (0: all)"),
        ])

    # ---- the lag window ------------------------------------------------------------------------
    @property
    def _offsets(self) -> np.ndarray:
        """Positions of the frames used inside a window of L frames (L - 1: the newest)."""
        return np.arange(int(self.lags) - 1, -1, -int(self.stride))

    def _standardise(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        return (hold_fill(Z, self.z_mean_) - self.z_mean_) / self.z_std_

    def _features(self, Zs):
        """Standardised streams (n, T, C) -> window features (n, T, m * C), not centred."""
        Zp = pad_with_first(Zs, int(self.lags))
        T = Zs.shape[1]
        return np.concatenate([Zp[:, o:o + T] for o in self._offsets], axis=-1)

    # ---- fitting -------------------------------------------------------------------------------
    def _fit(self, problem, train, val, seed):
        for name, data in (("training", train), ("validation", val)):
            if data is not None and int(self.lags) > data.Z.shape[1]:
                raise InvalidParameter("lags", f"Linear: lags = {self.lags} frames is longer than the {name} "
                                               f"scenarios ({data.Z.shape[1]} frames)")
        Z = np.asarray(train.Z, dtype=np.float64)
        self.z_mean_, self.z_std_ = input_scaler(Z)
        energies = _as_grid(self.energy)
        full = fit_basis(train.X, 1.0)  # the standardisation (and the full basis, for eta = 1)
        x_mean, x_std = full.x_mean, full.x_std
        n, T, _ = Z.shape
        # accumulate F'F and F'Y over chunks of scenarios: the whole feature matrix of the paper
        # set (238 000 windows x 820 features at 39 PMUs) would take 1.6 GB
        chunk = max(1, 20000 // T)
        p = len(self._offsets) * Z.shape[2]
        s_f, G, C = np.zeros(p), np.zeros((p, p)), np.zeros((p, len(x_mean)))
        for a in range(0, n, chunk):
            F = self._features(self._standardise(Z[a:a + chunk])).reshape(-1, p)
            Y = (np.asarray(train.X[a:a + chunk], dtype=np.float64).reshape(-1, len(x_mean)) - x_mean) / x_std
            s_f += F.sum(axis=0)
            G += _gram_upper(F)
            C += F.T @ Y  # Y has zero mean over the training windows (they are all the snapshots)
        G = np.triu(G) + np.triu(G, 1).T  # dsyrk filled the upper triangle
        N = n * T
        f_mean = s_f / N
        G = G / N - np.outer(f_mean, f_mean)  # covariance of the centred features
        C = C / N
        evals, V = np.linalg.eigh(G)
        evals = np.clip(evals, 0, None)
        Q = V.T @ C  # (p, n_vars)
        bases = {e: (full.truncate(e).basis if e < 1.0 else None) for e in energies}
        pairs = list(itertools.product(_as_grid(self.alpha), energies))
        search = []
        if val is not None and len(pairs) > 1:
            Fv, Xv = self._val_windows(val, seed)
            FvV = (Fv - f_mean) @ V
            for alpha in _as_grid(self.alpha):
                Ys = FvV @ (Q / (evals + float(alpha))[:, None] if alpha else _pinv_rows(Q, evals))
                for e in energies:
                    B = bases[e]
                    proj = Ys if B is None else (Ys @ B) @ B.T
                    score = mean_l2rel(Xv, x_mean + proj * x_std)
                    search.append((float(alpha), float(e), len(x_mean) if B is None else B.shape[1], score))
            best = min(range(len(search)), key=lambda i: search[i][3])
            alpha, energy = search[best][0], search[best][1]
        else:
            alpha, energy = (float(v) for v in pairs[0])
        W = V @ (Q / (evals + alpha)[:, None] if alpha else _pinv_rows(Q, evals))  # (p, n_vars), standardised
        B = bases[energy] if energy in bases else None
        if B is not None:
            W = (W @ B) @ B.T
        self.coef_ = W * x_std  # features -> physical state
        self.intercept_ = x_mean - f_mean @ self.coef_
        self.alpha_, self.energy_ = float(alpha), float(energy)
        self.rank_ = len(x_mean) if B is None else int(B.shape[1])
        self.search_ = np.array(search, dtype=float).reshape(-1, 4)

    def _val_windows(self, val, seed):
        """Features and true states of the validation windows that score a configuration (a seeded
        sample of ``val_windows`` of them, as SHRED's validation)."""
        F = self._features(self._standardise(val.Z))
        nv, Tv, p = F.shape
        idx = np.arange(nv * Tv)
        if self.val_windows and len(idx) > self.val_windows:
            idx = np.sort(np.random.default_rng(seed).choice(len(idx), int(self.val_windows), replace=False))
        X = np.asarray(val.X, dtype=np.float64).reshape(nv * Tv, -1)[idx]
        return F.reshape(nv * Tv, p)[idx], X

    def fit_info(self):
        return {"svd_rank": self.rank_, "selected_params": _json({"alpha": self.alpha_, "energy": self.energy_})}

    # ---- streaming -------------------------------------------------------------------------------
    def init_state(self, events=None):
        self.check_fitted()
        return {"window": None, "last": self.z_mean_.copy(), "offsets": self._offsets}

    def step(self, state, z_t):
        win, z = advance_window(state["window"], state["last"], z_t, self.z_mean_, self.z_std_, int(self.lags))
        x = win[state["offsets"]].reshape(-1) @ self.coef_ + self.intercept_
        return {"window": win, "last": z, "offsets": state["offsets"]}, x

    def estimate_many(self, Z, events=None):
        self.check_fitted()
        F = self._features(self._standardise(Z))
        return F @ self.coef_ + self.intercept_

    def estimate(self, Z, events=None):
        return self.estimate_many(np.asarray(Z)[None])[0]

    # ---- persistence -------------------------------------------------------------------------------
    def _fitted_arrays(self):
        return {"z_mean": self.z_mean_, "z_std": self.z_std_, "coef": self.coef_, "intercept": self.intercept_,
                "chosen": np.array([self.alpha_, self.energy_, self.rank_], dtype=float), "search": self.search_}

    def _restore(self, arrays, directory):
        self.z_mean_, self.z_std_ = arrays["z_mean"], arrays["z_std"]
        self.coef_, self.intercept_ = arrays["coef"], arrays["intercept"]
        alpha, energy, rank = arrays["chosen"]
        self.alpha_, self.energy_, self.rank_ = float(alpha), float(energy), int(rank)
        self.search_ = arrays["search"]


def _gram_upper(F):
    """The upper triangle of F'F (BLAS dsyrk: half the flops of F.T @ F, the fit's largest cost)."""
    from scipy.linalg.blas import dsyrk

    return dsyrk(1.0, F.T, trans=0)  # F.T of a C-ordered F is Fortran-ordered: no copy


def _pinv_rows(Q, evals):
    """alpha = 0: the least-squares solution through the pseudo-inverse (null directions dropped)."""
    keep = evals > evals.max() * 1e-12
    return np.where(keep[:, None], Q / np.where(keep, evals, 1.0)[:, None], 0.0)


def _json(d: dict) -> str:
    import json

    return json.dumps({k: (v if not isinstance(v, numbers.Number) else float(v)) for k, v in d.items()},
                      sort_keys=True)
