"""Learning curves of iterative fits, and the "budget-bound" flag.

A learned estimator that trains in epochs (SHRED, SDN, or a plugin) reports its curve through
:meth:`dsebench.estimators.base.Estimator.learning_curve`: per epoch the training loss, the
validation loss (the early-stopping criterion), the validation error in the benchmark's metric
and the CPU seconds spent so far. The boards plot it and flag a fit that its budget, not its
data, ended.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the share of a fit's last epochs in which a still-falling validation loss flags it budget-bound
TAIL_SHARE = 0.1


def budget_bound(val_loss, cap: int, stopped_early: bool, tail: float = TAIL_SHARE) -> bool:
    """Whether a fit was cut short by its budget: it ran all ``cap`` epochs (early stopping did
    not end it) and its validation loss reached a new low in its last ``tail`` share of epochs
    (at least one), i.e. it was still falling when the cap stopped it.

    ``val_loss``: (epochs,) the validation loss per epoch (NaN where not validated; a fit
    without validation data cannot be judged and is never flagged). The loss, not the metric,
    since the loss is what early stopping watches: a new low in the tail means early stopping
    would have gone on."""
    v = np.asarray(val_loss, dtype=float)
    n = len(v)
    if stopped_early or n < int(cap) or n == 0 or not np.isfinite(v).any():
        return False
    k = max(1, math.ceil(tail * n))
    if n <= k:  # nothing before the tail to compare with: a fit this short is its budget's
        return True
    head, last = v[:-k], v[-k:]
    if not np.isfinite(head).any():
        return bool(np.isfinite(last).any())
    return bool(np.nanmin(last) < np.nanmin(head))


@dataclass(frozen=True)
class LearningCurve:
    """One fit's curve: arrays of shape (epochs,), in the order the epochs ran.

    ``epoch``: 0-based epoch; ``train_loss``, ``val_loss``: the loss the fit minimises (SHRED:
    the mean squared error of the standardised SVD coefficients); ``val_error``: mean ℓ2,rel [%]
    on the validation windows of the weights that could be kept that epoch (the best candidate);
    ``cpu_s``: process CPU seconds (all threads) since the fit began, at the epoch's end;
    ``selected_epoch``: the epoch whose weights the fit kept; ``cap``: the epoch budget;
    ``stopped_early``: whether early stopping ended it."""

    epoch: np.ndarray
    train_loss: np.ndarray
    val_loss: np.ndarray
    val_error: np.ndarray
    cpu_s: np.ndarray
    selected_epoch: int
    cap: int
    stopped_early: bool

    @property
    def budget_bound(self) -> bool:
        return budget_bound(self.val_loss, self.cap, self.stopped_early)

    def to_frame(self):
        """A tidy table, one row per epoch (the columns above; the scalars repeated)."""
        import pandas as pd

        return pd.DataFrame({"epoch": self.epoch, "train_loss": self.train_loss, "val_loss": self.val_loss,
                             "val_error": self.val_error, "cpu_s": self.cpu_s,
                             "selected": self.epoch == self.selected_epoch, "cap": int(self.cap),
                             "stopped_early": bool(self.stopped_early), "budget_bound": self.budget_bound})
