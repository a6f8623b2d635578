"""A learned correction on a base estimator's residual: x_hat = base(z) + correction(z).

The boards find the linear lag map best with many PMUs and SHRED best with few. ``Residual``
keeps both: the base (by default :class:`~dsebench.estimators.baselines.Linear`) is fitted as
it is on its own, and the correction (by default SHRED) is trained to predict what the base
gets wrong, x - base(z), from the same measurements. With many PMUs the residual is small and
the sum is the base plus a little; with few, the correction carries what the base cannot map.

The correction must learn the residual the base leaves on data it has not seen, not on the data
it was fitted to (a ridge fit's in-sample residual is smaller than its test residual, most of all
with many lags and PMUs). So the training targets are out-of-fold: the training scenarios are
split into ``folds`` groups by scenario, and each group's residual comes from a base fitted on
the other groups (the same validation split chooses each one's hyperparameters). The validation
targets are the final base's residual on the validation split, which it never saw. With
``folds = 1`` the in-sample residual is used.
"""

from __future__ import annotations

import time

import numpy as np

from dsebench.grid_models.errors import DsebenchError

from .base import DEFAULT_PRECISION, Estimator, InvalidParameter, StreamEstimates, Trajectories, in_range


class Residual(Estimator):
    """``base`` plus ``correction`` trained on the base's out-of-fold residual.

    ``base``, ``correction``: unfitted estimators (None: ``Linear()`` and ``SHRED()``, each with
    its own defaults: the correction trains to convergence as the ``shred`` row does); neither may
    need the grid model. ``folds``: how many groups of training scenarios the out-of-fold base
    residual is computed over (1: the in-sample residual).

    After ``fit``: ``base_`` and ``correction_``, the two fitted estimators; ``residual_scale_``:
    the root mean square of the out-of-fold training residual, per variable, in the state's units;
    ``base_cpu_s_``: the process CPU seconds of all base fits.

    The correction selects its epoch and stops early on its own validation error, which is that of
    the residual: per variable relative to the residual's norm, not the state's. It is the
    benchmark's metric only up to that weighting; the board scores the sum on the state.
    """

    name = "residual"

    def __init__(self, base=None, correction=None, folds=5):
        self.base = base
        self.correction = correction
        self.folds = folds

    def _parts(self):
        from .baselines import Linear
        from .shred import SHRED

        return (self.base if self.base is not None else Linear(),
                self.correction if self.correction is not None else SHRED())

    @property
    def needs(self):
        out = set()
        for m in self._parts():
            out |= set(m.needs)
        return frozenset(out)

    def check_params(self):
        for key, m in zip(("base", "correction"), (self.base, self.correction)):
            if m is None:
                continue
            if not isinstance(m, Estimator):
                raise InvalidParameter(key, f"Residual: {key} must be an Estimator or None, not {m!r}")
            if "grid_model" in m.needs:
                raise InvalidParameter(key, f"Residual: {key} = {type(m).__name__} needs the grid model; "
                                            "base and correction are learned from data only")
            try:
                m.check_params()
            except ValueError as exc:
                inner = f".params.{exc.param}" if isinstance(exc, InvalidParameter) else ""
                raise InvalidParameter(f"{key}{inner}", f"Residual: {key}: {exc}") from None
        if not in_range(self.folds, 1, integer=True):
            raise InvalidParameter("folds", f"Residual: folds must be an integer >= 1, not {self.folds!r}")

    # ---- fitting ---------------------------------------------------------------------------------
    def _fit(self, problem, train, val, seed):
        if train is None or val is None:
            raise DsebenchError("Residual needs training and validation data: fit(problem, train, val)")
        base, correction = self._parts()
        n = train.Z.shape[0]
        folds = int(self.folds)
        if folds > n:
            raise InvalidParameter("folds", f"Residual: folds = {folds} is more than the {n} training scenarios")
        X = np.asarray(train.X, dtype=np.float64)
        cpu0 = time.process_time()
        self.base_ = base.clone().fit(problem, train, val, seed=seed)  # the base the sum runs with
        if folds == 1:
            R = X - self.base_.estimate_many(train.Z)
        else:
            R = np.empty_like(X)
            group = np.random.default_rng(seed).permutation(n) % folds  # by scenario: no window crosses
            for g in range(folds):
                held = group == g
                part = Trajectories(train.Z[~held], train.X[~held], None)
                R[held] = X[held] - base.clone().fit(problem, part, val, seed=seed).estimate_many(train.Z[held])
        R_val = np.asarray(val.X, dtype=np.float64) - self.base_.estimate_many(val.Z)
        self.base_cpu_s_ = time.process_time() - cpu0  # every base fit, the out-of-fold ones included
        self.residual_scale_ = np.sqrt(np.mean(R.reshape(-1, R.shape[-1]) ** 2, axis=0))
        self.correction_ = correction.clone().fit(problem, Trajectories(train.Z, R, None),
                                                  Trajectories(val.Z, R_val, None), seed=seed)

    # ---- streaming: the two side by side --------------------------------------------------------------
    def init_state(self, events=None):
        self.check_fitted()
        return self.base_.init_state(events), self.correction_.init_state(events)

    def step(self, state, z_t):
        sb, x_b = self.base_.step(state[0], z_t)
        sc, x_c = self.correction_.step(state[1], z_t)
        return (sb, sc), x_b + x_c

    def estimate(self, Z, events=None):
        self.check_fitted()
        return self.base_.estimate(Z, events) + self.correction_.estimate(Z, events)

    def estimate_many(self, Z, events=None):
        self.check_fitted()
        return self.base_.estimate_many(Z, events) + self.correction_.estimate_many(Z, events)

    def run_streams(self, Z, events=None):
        self.check_fitted()
        b, c = self.base_.run_streams(Z, events), self.correction_.run_streams(Z, events)
        return StreamEstimates(b.X + c.X, [fb + fc for fb, fc in zip(b.failures, c.failures)])

    # ---- what the tables show ----------------------------------------------------------------------
    def fit_info(self):
        """The correction's fit (epochs, stop, budget flag, precision), the base's choices prefixed
        ``base_``, and ``fit_cpu_s``: the CPU seconds of the correction and of every base fit."""
        info = dict(self.correction_.fit_info())
        info.setdefault("train_precision", DEFAULT_PRECISION)
        info.update({f"base_{k}": v for k, v in self.base_.fit_info().items()})
        info["base_cpu_s"] = float(self.base_cpu_s_)
        if "fit_cpu_s" in info:  # the whole fit's cost: the correction's and every base fit's
            info["fit_cpu_s"] = float(info["fit_cpu_s"]) + float(self.base_cpu_s_)
        return info

    def learning_curve(self):
        """The correction's curve; its validation error is that of the residual (x - base), not of x."""
        return self.correction_.learning_curve()

    # ---- persistence -----------------------------------------------------------------------------
    def _fitted_arrays(self):
        return {"residual_scale": self.residual_scale_, "base_cpu_s": np.array(self.base_cpu_s_)}

    def _save_extra(self, directory):
        self.base_.save(directory / "base")
        self.correction_.save(directory / "correction")

    def _restore(self, arrays, directory):
        self.residual_scale_ = arrays["residual_scale"]
        self.base_cpu_s_ = float(arrays["base_cpu_s"])
        self.base_ = Estimator.load(directory / "base")
        self.correction_ = Estimator.load(directory / "correction")
