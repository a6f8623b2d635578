"""The mean of several estimators: over PMU clusters (the paper's "mean reconstruction") or over seeds."""

from __future__ import annotations

import dataclasses

import numpy as np

from dsebench.grid_models.errors import DsebenchError

from .base import DEFAULT_PRECISION, Estimator, InvalidParameter, StreamEstimates


def member_view(problem, layout):
    """(the sub-problem, its channels' indices in the problem's) of the PMUs at the buses ``layout``:
    each bus's V, theta, f (:meth:`Problem.sub_problem`'s), then the current channels of those
    buses (the ``vtfi`` set's, which follow all V, theta, f), in the problem's order."""
    sub, idx = problem.sub_problem(layout), problem.channel_index(layout)
    buses = {int(b) for b in layout}
    extra = [j for j in range(3 * len(problem.layout), problem.n_channels)
             if int(str(problem.channels[j]).split("_")[1]) in buses]
    if not extra:
        return sub, idx
    return (dataclasses.replace(sub, channels=sub.channels + tuple(problem.channels[j] for j in extra)),
            np.concatenate([idx, np.asarray(extra, dtype=int)]))


class Ensemble(Estimator):
    """Averages the estimates of ``members``.

    ``members``: unfitted estimators (they are cloned at fit, so the ensemble stays reusable);
    ``layouts``: one bus list per member (a subset of the problem's PMU buses), e.g. the paper's
    clusters B1..B3 (the problem's layout is then their union); None gives every member the
    whole layout. Member i is fitted with seed ``seed + i`` (an ensemble over seeds when the
    members are the same estimator).
    """

    name = "ensemble"

    def __init__(self, members=(), layouts=None):
        self.members = members
        self.layouts = layouts

    @property
    def needs(self):  # what any member needs
        out = set()
        for m in self.members:
            out |= set(m.needs)
        return frozenset(out)

    def skip_reason(self, problem):
        for m, lay in zip(self.members, self._layouts(problem)):
            why = m.skip_reason(member_view(problem, lay)[0])
            if why:
                return why
        return None

    def _layouts(self, problem):
        if self.layouts is None:
            return [tuple(problem.layout)] * len(self.members)
        if len(self.layouts) != len(self.members):
            raise DsebenchError(f"ensemble: {len(self.layouts)} layouts for {len(self.members)} members")
        return [tuple(int(b) for b in lay) for lay in self.layouts]

    def check_params(self):
        if not isinstance(self.members, (list, tuple)) or not self.members:
            raise InvalidParameter("members", f"Ensemble: members must be a non-empty list of estimators, "
                                              f"not {self.members!r}")
        for i, m in enumerate(self.members):
            if not isinstance(m, Estimator):
                raise InvalidParameter(f"members[{i}]", f"Ensemble: members[{i}] must be an Estimator, not {m!r}")
            try:
                m.check_params()
            except ValueError as exc:
                inner = f".params.{exc.param}" if isinstance(exc, InvalidParameter) else ""
                raise InvalidParameter(f"members[{i}]{inner}", f"Ensemble: members[{i}]: {exc}") from None
        if self.layouts is not None and len(self.layouts) != len(self.members):
            raise InvalidParameter("layouts", f"Ensemble: layouts gives {len(self.layouts)} bus lists for "
                                              f"{len(self.members)} members")

    def _fit(self, problem, train, val, seed):
        self.fitted_members_, self.channel_index_ = [], []
        for i, (m, lay) in enumerate(zip(self.members, self._layouts(problem))):
            sub, idx = member_view(problem, lay)
            tr = None if train is None else type(train)(train.Z[:, :, idx], train.X, train.events)
            va = None if val is None else type(val)(val.Z[:, :, idx], val.X, val.events)
            self.fitted_members_.append(m.clone().fit(sub, tr, va, seed=seed + i))
            self.channel_index_.append(idx)

    def init_state(self, events=None):
        self.check_fitted()
        return [m.init_state(events) for m in self.fitted_members_]

    def step(self, state, z_t):
        z_t = np.asarray(z_t, dtype=float)
        new, outs = [], []
        for m, s, idx in zip(self.fitted_members_, state, self.channel_index_):
            s, x = m.step(s, z_t[idx])
            new.append(s)
            outs.append(x)
        return new, np.mean(outs, axis=0)

    def estimate(self, Z, events=None):
        self.check_fitted()
        Z = np.asarray(Z, dtype=float)
        return np.mean([m.estimate(Z[:, idx], events)
                        for m, idx in zip(self.fitted_members_, self.channel_index_)], axis=0)

    def estimate_many(self, Z, events=None):
        self.check_fitted()
        Z = np.asarray(Z, dtype=float)
        return np.mean([m.estimate_many(Z[:, :, idx], events)
                        for m, idx in zip(self.fitted_members_, self.channel_index_)], axis=0)

    def run_streams(self, Z, events=None):
        """The members' mean, and each stream's failures of every member."""
        self.check_fitted()
        Z = np.asarray(Z, dtype=float)
        runs = [m.run_streams(Z[:, :, idx], events) for m, idx in zip(self.fitted_members_, self.channel_index_)]
        return StreamEstimates(np.mean([r.X for r in runs], axis=0),
                               [[f for r in runs for f in r.failures[i]] for i in range(len(Z))])

    def fit_info(self):
        """The members' training precisions ("fp32", "bf16"; "+"-joined where they differ) and, where
        members train in epochs, their fits summed up: the most epochs any ran (``epochs_run``)
        against the largest cap, ``stopped_early`` if early stopping ended every one,
        ``budget_bound`` if any was cut short (how many: ``members_budget_bound``), and
        ``fit_cpu_s``, their CPU seconds together."""
        used = sorted({m.fit_info().get("train_precision", DEFAULT_PRECISION) for m in self.fitted_members_})
        info = {"train_precision": "+".join(used)}
        curves = [c for _, c in self.member_curves() if c is not None]
        if curves:
            bound = sum(bool(c.budget_bound) for c in curves)
            info.update(epochs_run=max(len(c.epoch) for c in curves), epochs_cap=max(int(c.cap) for c in curves),
                        stopped_early=all(bool(c.stopped_early) for c in curves), budget_bound=bound > 0,
                        members_budget_bound=bound,
                        fit_cpu_s=float(sum(c.cpu_s[-1] if len(c.cpu_s) else 0.0 for c in curves)))
        return info

    def member_curves(self):
        """(member index, its :class:`~dsebench.estimators.learning.LearningCurve` or None) per
        member: an ensemble has one curve per member, not one of its own (``learning_curve`` is
        None), and the runner keeps them all."""
        self.check_fitted()
        return [(i, m.learning_curve()) for i, m in enumerate(self.fitted_members_)]

    def _save_extra(self, directory):
        for i, m in enumerate(self.fitted_members_):
            m.save(directory / f"member_{i}")

    def _restore(self, arrays, directory):
        self.fitted_members_ = [Estimator.load(directory / f"member_{i}", self.problem_.grid)
                                for i in range(len(self.members))]
        self.channel_index_ = [member_view(self.problem_, lay)[1] for lay in self._layouts(self.problem_)]
