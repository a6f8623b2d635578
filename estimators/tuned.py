"""A hyperparameter search selected on the validation split only: ``Tuned(SHRED(), grid, budget)``.

Every configuration of ``grid`` (the product of its lists) is a candidate. Without a ``budget``
each is fitted once and the best on validation kept. With a ``budget`` ({name: rungs}, e.g.
``{"epochs": [15, 45, 90]}``) the search is successive halving (Jamieson & Talwalkar 2016, the
inner loop of Hyperband): all candidates are trained to the first rung, the better
``keep`` share of them (by the validation score) continues to the next, and so on; the best at
the last rung wins. Candidates that can train in stages (SHRED and SDN under the constant
learning-rate schedule: :meth:`dsebench.estimators.shred.SHRED.start_training`) continue where they
stopped, which gives exactly the fit a fresh run to that rung would; others are refitted with
the rung's value. A candidate that early stopping ended stays at its score.

With ``cpu_minutes`` the search has a CPU budget (process time, all threads): once it is spent,
no further candidate or rung is trained, and the winner is the best of the candidates that
reached the deepest rung reached (their scores compare: the same budget each). A candidate's
training in progress is finished, so the spend passes the budget by at most one candidate's rung.
The same budget for every learned estimator's search (SHRED, SDN, linear) makes their searches
equal in cost, whatever their grids.

The score is the benchmark's mean l2,rel on validation windows (physical units, so candidates of
different SVD ranks compare fairly). No test data is seen. ``search_`` records every evaluation;
``best_params_`` the winner's configuration; ``search_cpu_s_`` the search's CPU time (process
time, all threads), its cost; ``budget_exhausted_`` whether the CPU budget cut it short.
"""

from __future__ import annotations

import itertools
import json
import math
import time

import numpy as np

from dsebench.grid_models.errors import DsebenchError

from .base import Estimator, InvalidParameter, Resumable
from .lagwindow import mean_l2rel


class Tuned(Estimator):
    """The best configuration of ``estimator`` over ``grid`` on the validation split.

    ``estimator``: an unfitted estimator (its other hyperparameters are kept); ``grid``:
    {hyperparameter: [values]}; ``budget``: None, or {hyperparameter: increasing rungs} searched
    by successive halving; ``keep``: the share of candidates that goes on to the next rung;
    ``cpu_minutes``: None (no limit) or the search's CPU budget [min].
    """

    name = "tuned"

    def __init__(self, estimator=None, grid=None, budget=None, keep=0.5, cpu_minutes=None):
        self.estimator = estimator
        self.grid = grid
        self.budget = budget
        self.keep = keep
        self.cpu_minutes = cpu_minutes

    @property
    def needs(self):
        return self.estimator.needs if isinstance(self.estimator, Estimator) else frozenset()

    @property
    def uses_measurements(self):
        return getattr(self.estimator, "uses_measurements", True)

    def skip_reason(self, problem):
        return self.estimator.skip_reason(problem)

    # ---- the search space ------------------------------------------------------------------------
    def _budget(self):
        if not self.budget:
            return None, [None]
        (name, rungs), = self.budget.items()
        return name, list(rungs)

    def candidates(self) -> list[dict]:
        """The configurations of ``grid``, in the order of its keys and values."""
        grid = self.grid or {}
        keys = list(grid)
        return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]

    def check_params(self):
        if not isinstance(self.estimator, Estimator):
            raise InvalidParameter("estimator", f"Tuned: estimator must be an Estimator, not {self.estimator!r}")
        names = self.estimator._param_names()
        if not isinstance(self.grid, dict) or not self.grid:
            raise InvalidParameter("grid", f"Tuned: grid must be a non-empty table {{hyperparameter: [values]}}, "
                                           f"not {self.grid!r}")
        for k, values in self.grid.items():
            if k not in names:
                raise InvalidParameter(f"grid.{k}", f"Tuned: {type(self.estimator).__name__} has no hyperparameter "
                                                    f"{k!r} (it has: {', '.join(names)})")
            if not isinstance(values, (list, tuple)) or not values:
                raise InvalidParameter(f"grid.{k}", f"Tuned: grid.{k} must be a non-empty list, not {values!r}")
        if self.budget is not None:
            if not isinstance(self.budget, dict) or len(self.budget) != 1:
                raise InvalidParameter("budget", f"Tuned: budget must be one {{hyperparameter: [rungs]}}, "
                                                 f"not {self.budget!r}")
            (k, rungs), = self.budget.items()
            if k not in names or k in self.grid:
                raise InvalidParameter(f"budget.{k}", f"Tuned: budget.{k} must be a hyperparameter of "
                                                      f"{type(self.estimator).__name__} that grid does not sweep")
            if (not isinstance(rungs, (list, tuple)) or not rungs
                    or any(not isinstance(r, (int, float)) or isinstance(r, bool) for r in rungs)
                    or list(rungs) != sorted(set(rungs))):
                raise InvalidParameter(f"budget.{k}", f"Tuned: budget.{k} must be a strictly increasing list of "
                                                      f"numbers, not {rungs!r}")
        if not isinstance(self.keep, (int, float)) or isinstance(self.keep, bool) or not 0 < self.keep <= 1:
            raise InvalidParameter("keep", f"Tuned: keep must be a share in (0, 1], not {self.keep!r}")
        cpu = self.cpu_minutes
        if cpu is not None and (not isinstance(cpu, (int, float)) or isinstance(cpu, bool) or not cpu > 0):
            raise InvalidParameter("cpu_minutes", f"Tuned: cpu_minutes must be None or a number > 0, not {cpu!r}")
        name, rungs = self._budget()
        for cfg in self.candidates():  # every candidate's values are valid (eta in (0, 1], ...)
            for rung in rungs:
                e = self.estimator.clone().set_params(**cfg, **({name: rung} if name else {}))
                try:
                    e.check_params()
                except InvalidParameter as exc:
                    if exc.param != name and rung != rungs[-1] and self._staged(cfg, name):
                        # a rung below, say, the patience is a stage of one run whose cap is the last
                        # rung (_train), not a fit's cap: only the last rung must satisfy such rules
                        try:
                            self.estimator.clone().set_params(**cfg, **{name: rungs[-1]}).check_params()
                            continue
                        except InvalidParameter:
                            pass
                    where = f"grid.{exc.param}" if exc.param in cfg else (f"budget.{exc.param}" if exc.param == name
                                                                          else f"estimator.params.{exc.param}")
                    raise InvalidParameter(where, f"Tuned: {exc}") from None

    # ---- fitting ---------------------------------------------------------------------------------
    def _fit(self, problem, train, val, seed):
        if val is None:
            raise DsebenchError("Tuned selects on the validation split: fit(problem, train, val) needs val")
        cpu0 = time.process_time()
        limit = np.inf if self.cpu_minutes is None else 60.0 * float(self.cpu_minutes)
        name, rungs = self._budget()
        alive = [{"params": cfg, "est": None, "score": np.inf, "stopped": False, "rung": -1}
                 for cfg in self.candidates()]
        search = []
        exhausted = False
        for r, rung in enumerate(rungs):
            for c in alive:
                if time.process_time() - cpu0 >= limit:
                    exhausted = True  # the budget is spent: the candidates at the deepest rung reached compete
                    break
                params = {**c["params"], **({name: rung} if name else {})}
                c["score"], c["stopped"], c["est"] = self._train(c, params, problem, train, val, seed, name, rung)
                c["reached"], c["rung"] = params, r
                search.append({"params": params, "val_l2rel": float(c["score"]),
                               "cpu_s": time.process_time() - cpu0})
            if exhausted:
                deepest = max(c["rung"] for c in alive)  # >= 0: the first candidate always trains
                cut = [c for c in alive if c["rung"] < deepest]
                alive = [c for c in alive if c["rung"] == deepest]
                for c in cut:
                    if isinstance(c["est"], Resumable):
                        c["est"].abandon_training()
                break
            if r < len(rungs) - 1:  # successive halving: the better share goes on
                alive.sort(key=lambda c: c["score"])
                n_keep = max(1, math.ceil(self.keep * len(alive)))
                for c in alive[n_keep:]:  # the cut candidates' training data go now
                    if isinstance(c["est"], Resumable):
                        c["est"].abandon_training()
                alive = alive[:n_keep]
        best = min(alive, key=lambda c: c["score"])
        est = best["est"]
        if isinstance(est, Resumable) and est.in_training():
            est.finish_training()
        for c in alive:  # the other finalists' training data go now, not at the next collection
            if c is not best and isinstance(c["est"], Resumable):
                c["est"].abandon_training()
        self.best_ = est
        self.best_params_ = dict(best["reached"])
        self.search_ = search
        self.search_cpu_s_ = time.process_time() - cpu0
        self.budget_exhausted_ = exhausted

    def _staged(self, params, name) -> bool:
        """Whether candidate ``params`` trains in stages, one run to the last rung (train_more)."""
        return (name is not None and isinstance(self.estimator, Resumable) and name == self.estimator.budget_param
                and self.estimator.clone().set_params(**params).resumable())

    def _train(self, c, params, problem, train, val, seed, name, rung):
        """(validation score, stopped, estimator) of candidate ``c`` trained to ``params``."""
        est = c["est"]
        if self._staged(params, name):
            if est is None:  # the run's total budget: the last rung (what a fresh fit would be given)
                est = self.estimator.clone().set_params(**{**params, name: self._budget()[1][-1]})
                est.start_training(problem, train, val, seed=seed)
            if c["stopped"]:
                return c["score"], True, est
            score = est.train_more(int(rung))
            est.set_params(**{name: rung})  # its hyperparameters say what it was trained to
            return score, est.training_stopped(), est
        est = self.estimator.clone().set_params(**params).fit(problem, train, val, seed=seed)
        X_hat = est.estimate_many(val.Z, val.events)
        n, T = val.X.shape[:2]
        return mean_l2rel(val.X.reshape(n * T, -1), X_hat.reshape(n * T, -1)), False, est

    # ---- streaming: the winner's -------------------------------------------------------------------
    def init_state(self, events=None):
        self.check_fitted()
        return self.best_.init_state(events)

    def step(self, state, z_t):
        return self.best_.step(state, z_t)

    def estimate(self, Z, events=None):
        self.check_fitted()
        return self.best_.estimate(Z, events)

    def estimate_many(self, Z, events=None):
        self.check_fitted()
        return self.best_.estimate_many(Z, events)

    def run_streams(self, Z, events=None):
        self.check_fitted()
        return self.best_.run_streams(Z, events)

    def layout_diagnostics(self):
        return self.best_.layout_diagnostics()

    def learning_curve(self):
        """The winner's curve, up to the rung it reached."""
        self.check_fitted()
        return self.best_.learning_curve()

    def fit_info(self):
        return {**self.best_.fit_info(), "selected_params": json.dumps(self.best_params_, sort_keys=True),
                "search_cpu_s": float(self.search_cpu_s_), "search_evaluations": len(self.search_),
                "search_budget_cpu_s": np.nan if self.cpu_minutes is None else 60.0 * float(self.cpu_minutes),
                "search_budget_exhausted": bool(self.budget_exhausted_)}

    # ---- persistence ----------------------------------------------------------------------------------
    def _save_extra(self, directory):
        self.best_.save(directory / "best")
        (directory / "search.json").write_text(json.dumps({"best_params": self.best_params_, "search": self.search_,
                                                           "search_cpu_s": self.search_cpu_s_,
                                                           "budget_exhausted": self.budget_exhausted_}, indent=1))

    def _restore(self, arrays, directory):
        self.best_ = Estimator.load(directory / "best", self.problem_.grid)
        meta = json.loads((directory / "search.json").read_text())
        self.best_params_, self.search_, self.search_cpu_s_ = meta["best_params"], meta["search"], meta["search_cpu_s"]
        self.budget_exhausted_ = bool(meta.get("budget_exhausted", False))
