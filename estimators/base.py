"""The common estimator interface.

Every estimator, learned or model-based, built-in or a plugin, is run the same way:

1. ``est = SomeEstimator(**hyperparameters)`` stores the hyperparameters and nothing else
   (scikit-learn's rule), so ``get_params()`` and ``clone()`` work for every estimator;
2. ``est.fit(problem, train, val, seed=...)`` learns from training trajectories and/or the
   grid model, as the class declares in ``needs``, and returns ``est``;
3. ``state = est.init_state(events)`` then ``state, x_hat = est.step(state, z_t)`` for each
   PMU frame (diffrax's explicit per-step state, so streaming and per-step latency are
   measured the same way for every estimator); ``est.estimate(Z)`` runs a whole stream and by
   default loops ``step`` (override it to vectorise; it must give the same numbers).

Shapes and units: ``z_t`` is ``(3k,)``, the V [p.u.], theta [deg], f [p.u.] of each of the
``k`` PMU buses of ``problem.layout`` in that order (``problem.channels``); entries may be
NaN (a PMU dropout). ``x_hat`` is ``(n_vars,)`` float64 in the order and units of
``problem.variables`` (177 for the IEEE 39-bus case: V, theta, f per bus, then omega, delta,
psi1d, psi1q, psi2q, psifd per generator).
"""

from __future__ import annotations

import abc
import inspect
import json
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dsebench.grid_models.errors import DsebenchError

TRAINING_DATA = "training_data"
GRID_MODEL = "grid_model"
#: the training precision recorded for an estimator whose ``fit_info`` names none: numpy's float64,
#: in which every estimator here but the torch networks fits
DEFAULT_PRECISION = "fp64"


class NotFittedError(DsebenchError):
    """``step``/``estimate``/``save`` called before ``fit``."""


def in_range(value, low=None, high=None, *, integer=False, low_open=False, high_open=False) -> bool:
    """Whether ``value`` is a real number (an integer if ``integer``; never a bool or a string)
    within [low, high], the ends open where asked; None leaves that side unbounded."""
    kind = numbers.Integral if integer else numbers.Real
    if not isinstance(value, kind) or isinstance(value, bool) or value != value:  # value != value: NaN
        return False
    if low is not None and (value <= low if low_open else value < low):
        return False
    return not (high is not None and (value >= high if high_open else value > high))


class InvalidParameter(ValueError):
    """A hyperparameter has an invalid value; ``param`` names it (a dotted path inside members)."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


def check_rules(est, rules) -> None:
    """Raise :class:`InvalidParameter` ("<name> must be <what>, not <value>") for the first of
    ``rules``, (name, ok, what) triples, whose ``ok`` is false: the helper of
    :meth:`Estimator.check_params`."""
    for name, ok, what in rules:
        if not ok:
            raise InvalidParameter(name, f"{type(est).__name__}: {name} must be {what}, not {getattr(est, name)!r}")


@dataclass(frozen=True)
class Problem:
    """What every estimator is told about the task.

    ``layout``: PMU bus numbers; ``channels``: names of the ``3k`` measurement channels;
    ``variables``: names of the ``n_vars`` outputs, ``units`` theirs; ``dt``: frame period [s];
    ``noise_alpha``/``dropout``: the PMU noise level and frame-loss probability; ``noise_model``:
    a named PMU error model on top (``"c37.118"``: a compliant PMU's errors, see
    :mod:`dsebench.grid_models.pmu`; None: none); ``grid``: the design model, a
    :class:`dsebench.grid_models.dynamics.GridModel` (for estimators that need it, else None).
    """

    layout: tuple
    channels: tuple
    variables: tuple
    units: tuple
    dt: float
    noise_alpha: float = 0.0
    dropout: float = 0.0
    grid: Any = field(default=None, compare=False, repr=False)
    noise_model: str | None = None

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def n_vars(self) -> int:
        return len(self.variables)

    def to_json(self) -> dict:
        return {"layout": list(self.layout), "channels": list(self.channels), "variables": list(self.variables),
                "units": list(self.units), "dt": self.dt, "noise_alpha": self.noise_alpha, "dropout": self.dropout,
                "noise_model": self.noise_model}

    @classmethod
    def from_json(cls, d: dict, grid=None) -> "Problem":
        return cls(tuple(d["layout"]), tuple(d["channels"]), tuple(d["variables"]), tuple(d["units"]), d["dt"],
                   d.get("noise_alpha", 0.0), d.get("dropout", 0.0), grid, d.get("noise_model"))

    def sub_problem(self, layout) -> "Problem":
        """The same problem seen through a subset of the PMUs (for ensembles over clusters)."""
        missing = [b for b in layout if b not in self.layout]
        if missing:
            raise DsebenchError(f"buses {missing} are not PMU buses of this problem")
        chans = tuple(c for b in layout for c in self.channels[3 * self.layout.index(b): 3 * self.layout.index(b) + 3])
        return Problem(tuple(layout), chans, self.variables, self.units, self.dt, self.noise_alpha, self.dropout,
                       self.grid, self.noise_model)

    def channel_index(self, layout) -> np.ndarray:
        return np.array([3 * self.layout.index(b) + j for b in layout for j in range(3)], dtype=int)


@dataclass
class Trajectories:
    """Training or validation data: PMU measurements ``Z`` (n, T, 3k) and true states ``X`` (n, T, n_vars).

    Each of the n rows is one scenario; estimators must never build a lag window across rows.
    ``events`` optionally carries what the estimator is told of each row's events (an
    :class:`dsebench.estimators.events.EventInfo`); never the true scenario.
    """

    Z: np.ndarray
    X: np.ndarray
    events: list | None = None

    def __post_init__(self):
        if self.Z.ndim != 3 or self.X.ndim != 3 or self.Z.shape[:2] != self.X.shape[:2]:
            raise DsebenchError(f"Trajectories need Z (n, T, 3k) and X (n, T, n_vars) with the same n, T; got "
                                f"{self.Z.shape} and {self.X.shape}")


@dataclass
class StreamEstimates:
    """What :meth:`Estimator.run_streams` returns: the estimates and what failed, per stream.

    ``X``: (n, T, n_vars) estimates (NaN where an estimator gave none: after a divergence);
    ``failures``: one list per stream of its failures, each a dict with ``kind`` ("diverged"),
    ``t`` [s] and ``reason``. The failures travel with the estimates: nothing is kept on the
    estimator, so one fitted estimator scores any number of worlds without a reset."""

    X: np.ndarray
    failures: list


class Estimator(abc.ABC):
    """Base class of every dynamic state estimator. Subclass it to add one.

    Subclasses declare ``name`` and ``needs`` (a subset of {"training_data", "grid_model"}),
    take their hyperparameters as explicit keyword arguments of ``__init__`` and store them
    unchanged as attributes of the same name, and implement ``_fit``, ``init_state`` and
    ``step`` (required), and ``_fitted_arrays``/``_restore`` for ``save``/``load`` (required as
    soon as ``_fit`` sets a fitted attribute: the contract suite checks the round trip). Fitted
    attributes end with an underscore (``basis_``), as in scikit-learn. ``fit`` itself is not
    overridden (a class that defines it is refused): it checks the parameters and the data,
    records ``problem_`` and ``seed_``, then calls ``_fit``.
    """

    name: ClassVar[str] = "estimator"
    needs: ClassVar[frozenset] = frozenset({TRAINING_DATA})
    #: False for a baseline that ignores the PMU frames (the training mean): the contract suite
    #: then checks that it really does, instead of that it reacts to them
    uses_measurements: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs):
        """Refuse a subclass that overrides ``fit`` (its ``problem_`` would never be set, and every
        later call would fail with NotFittedError without saying why); guard every subclass's
        streaming methods: before fit they raise NotFittedError."""
        super().__init_subclass__(**kwargs)
        if "fit" in cls.__dict__:
            raise TypeError(f"{cls.__qualname__} overrides fit(): override _fit(self, problem, train, val, seed) "
                            "instead. Estimator.fit checks the hyperparameters and the data, records problem_ and "
                            "seed_, then calls _fit, and returns self")
        for meth in ("init_state", "step", "estimate", "estimate_many", "run_streams"):
            fn = cls.__dict__.get(meth)
            if fn is not None and not getattr(fn, "_fit_guarded", False):
                setattr(cls, meth, _guarded(fn, batch=meth in ("estimate_many", "run_streams")))

    # ---- hyperparameters --------------------------------------------------------------------
    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p.name for p in sig.parameters.values()
                if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in self._param_names()}

    def set_params(self, **params) -> "Estimator":
        for k, v in params.items():
            if k not in self._param_names():
                raise DsebenchError(f"{type(self).__name__} has no hyperparameter {k!r} "
                                    f"(it has: {', '.join(self._param_names())})")
            setattr(self, k, v)
        return self

    def clone(self) -> "Estimator":
        """An unfitted copy with the same hyperparameters."""
        return type(self)(**{k: (v.clone() if isinstance(v, Estimator) else
                                 [m.clone() if isinstance(m, Estimator) else m for m in v] if isinstance(v, list)
                                 else v)
                             for k, v in self.get_params().items()})

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def check_params(self) -> None:
        """Raise ``ValueError`` (best :class:`InvalidParameter`, via :func:`check_rules`) naming the
        hyperparameter if one has an invalid value.

        ``fit`` calls it before computing anything, and the harness calls it when a suite is
        loaded, so that a wrong value in a suite file fails at once, with the file and key, instead
        of in every cell after the dataset is built. Override it in a subclass whose
        hyperparameters can be wrong; it must be cheap and must not change the estimator. The
        default checks nothing.
        """

    # ---- what a cell may ask of it -----------------------------------------------------------
    def skip_reason(self, problem: Problem) -> str | None:
        """Why this estimator cannot run on ``problem`` (None if it can). Override to declare limits."""
        if GRID_MODEL in self.needs and problem.grid is None:
            return f"{self.name} needs the grid model"
        return None

    # ---- fitting ---------------------------------------------------------------------------------
    def fit(self, problem: Problem, train: Trajectories | None = None, val: Trajectories | None = None, *,
            seed: int = 0) -> "Estimator":
        """Learn from ``train`` (and ``val`` for early stopping) and/or ``problem.grid``; return self."""
        self.check_params()
        if TRAINING_DATA in self.needs and train is None:
            raise DsebenchError(f"{self.name} needs training data")
        if GRID_MODEL in self.needs and problem.grid is None:
            raise DsebenchError(f"{self.name} needs the grid model (problem.grid)")
        for data in (train, val):
            if data is not None and (data.Z.shape[2] != problem.n_channels or data.X.shape[2] != problem.n_vars):
                raise DsebenchError(f"data with {data.Z.shape[2]} channels and {data.X.shape[2]} variables do not "
                                    f"match the problem ({problem.n_channels}, {problem.n_vars})")
        self.problem_ = problem
        self.seed_ = int(seed)
        self._fit(problem, train, val, int(seed))
        return self

    @abc.abstractmethod
    def _fit(self, problem: Problem, train, val, seed: int) -> None:
        ...

    def is_fitted(self) -> bool:
        return hasattr(self, "problem_")

    def check_fitted(self) -> None:
        if not self.is_fitted():
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet: call fit(problem, train, val) first")

    # ---- streaming -------------------------------------------------------------------------------
    @abc.abstractmethod
    def init_state(self, events=None) -> Any:
        """The state before the first frame. ``events`` (an :class:`dsebench.estimators.events.EventInfo`, or
        None) is all the estimator is told about the scenario: its configuration and, by the cell's
        event level, the fault (``oracle``), the breaker operations (``breakers``) or nothing."""

    @abc.abstractmethod
    def step(self, state, z_t: np.ndarray) -> tuple[Any, np.ndarray]:
        """Consume one frame ``z_t`` (3k,) (NaN allowed); return (new state, x_hat (n_vars,))."""

    def _loop(self, Z, events):
        """(estimates (T, n_vars), final state) of ``step`` looped over one stream."""
        Z = np.asarray(Z, dtype=float)
        state = self.init_state(events)
        out = np.empty((Z.shape[0], self.problem_.n_vars))
        for t in range(Z.shape[0]):
            state, out[t] = self.step(state, Z[t])
        return out, state

    def estimate(self, Z: np.ndarray, events=None) -> np.ndarray:
        """Estimate a stream: ``Z`` (T, 3k) -> (T, n_vars). Default: loop ``step``."""
        self.check_fitted()
        return self._loop(Z, events)[0]

    def estimate_many(self, Z: np.ndarray, events=None) -> np.ndarray:
        """Several independent streams: ``Z`` (n, T, 3k) -> (n, T, n_vars); ``events`` one per stream.
        Every override gets ``Z`` as a float array and ``events`` as a list, checked by
        :func:`check_streams` (a batch of streams of one length and one event record each)."""
        Z, events = check_streams(Z, events, self.problem_)
        return np.stack([self.estimate(z, e) for z, e in zip(Z, events)])

    def stream_failures(self, state) -> list[dict]:
        """The failures that a stream's state carries after its last ``step`` (dicts with ``kind``,
        ``t`` [s] and ``reason``). Default: none. An estimator that can fail (a filter that
        diverges) keeps them in its per-stream state and overrides this; nothing is kept on the
        estimator itself."""
        return []

    def run_streams(self, Z: np.ndarray, events=None) -> StreamEstimates:
        """What the harness scores: the estimates of ``estimate_many`` and each stream's failures.
        Default: ``estimate_many`` where ``stream_failures`` is not overridden (nothing can fail),
        else the ``step`` loop of each stream, with its final state's failures."""
        Z, events = check_streams(Z, events, self.problem_)
        if type(self).stream_failures is Estimator.stream_failures:
            return StreamEstimates(self.estimate_many(Z, events), [[] for _ in range(len(Z))])
        outs, failures = [], []
        for z, e in zip(Z, events):
            out, state = self._loop(z, e)
            outs.append(out)
            failures.append(list(self.stream_failures(state)))
        return StreamEstimates(np.stack(outs), failures)

    def fit_info(self) -> dict:
        """Facts about the fit for the results table (the chosen configuration, the SVD rank, a
        search's cost): flat, JSON-serialisable values. Default: none.

        An estimator that trains in a precision other than float64 names the one it actually used
        as ``train_precision`` ("fp32", "bf16"): the results record it beside the code version
        (:data:`DEFAULT_PRECISION` where it is not given), since such numbers reproduce only on
        the same kind of CPU."""
        return {}

    def learning_curve(self):
        """The fit's :class:`~dsebench.estimators.learning.LearningCurve` (per epoch: losses,
        validation error, CPU seconds), for an estimator that trains in epochs; None (the default)
        for one that does not (a closed-form fit, a filter)."""
        return None

    def layout_diagnostics(self) -> dict:
        """Facts about the PMU layout the estimator found in fit (e.g. observability), for the tables."""
        return {}

    # ---- persistence -----------------------------------------------------------------------------
    def _fitted_arrays(self) -> dict[str, np.ndarray]:
        """Numpy arrays that define the fitted estimator (override; saved without pickle)."""
        return {}

    def _restore(self, arrays: dict[str, np.ndarray], directory: Path) -> None:
        """Rebuild fitted attributes from ``_fitted_arrays`` output (override)."""

    def _save_extra(self, directory: Path) -> None:
        """Write anything else (e.g. torch weights) into ``directory`` (override)."""

    def save(self, path) -> Path:
        """Save into directory ``path``: ``estimator.json`` + ``arrays.npz`` (+ extras). No pickle."""
        self.check_fitted()
        d = Path(path)
        d.mkdir(parents=True, exist_ok=True)
        params = self.get_params()
        meta = {"class": f"{type(self).__module__}:{type(self).__qualname__}", "name": self.name,
                "params": _jsonable(params), "problem": self.problem_.to_json(), "seed": self.seed_}
        np.savez(d / "arrays.npz", **self._fitted_arrays())
        self._save_extra(d)
        (d / "estimator.json").write_text(json.dumps(meta, indent=2))
        return d

    @classmethod
    def load(cls, path, grid=None) -> "Estimator":
        d = Path(path)
        meta = json.loads((d / "estimator.json").read_text())
        module, _, qual = meta["class"].partition(":")
        if meta["class"] == f"{cls.__module__}:{cls.__qualname__}":
            klass = cls  # also works for a class that no module exposes (a notebook, a test)
        else:
            import importlib

            klass = getattr(importlib.import_module(module), qual)
        if not issubclass(klass, cls):
            raise DsebenchError(f"{d}: holds a {meta['class']}, not a {cls.__name__}")
        est = klass(**_from_jsonable(meta["params"]))
        est.problem_ = Problem.from_json(meta["problem"], grid)
        est.seed_ = meta["seed"]
        with np.load(d / "arrays.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        est._restore(arrays, d)
        return est


class Resumable(abc.ABC):
    """The resumable-training protocol: a fit that runs in stages, which the successive-halving
    search (:mod:`dsebench.estimators.tuned`) trains to a small budget, keeps the better share of
    and continues. Mix it into an :class:`Estimator` to claim it; the contract suite then checks
    that starting, training to a budget in two stages and finishing equals one fit to that budget.

    ``budget_param`` names the hyperparameter that ``train_more`` counts in (SHRED's ``epochs``)."""

    budget_param: ClassVar[str] = "epochs"

    @abc.abstractmethod
    def resumable(self) -> bool:
        """Whether, with these hyperparameters, training in stages gives what one fit gives (SHRED:
        not under the cosine schedule, whose rate depends on the total budget)."""

    @abc.abstractmethod
    def start_training(self, problem: Problem, train: Trajectories, val: Trajectories | None = None, *,
                       seed: int = 0):
        """Check the hyperparameters and data as ``fit`` does and begin a run; return self."""

    @abc.abstractmethod
    def train_more(self, until: int) -> float:
        """Train until ``until`` units of ``budget_param`` have run in all (or early stopping ends
        the run); return the best validation score so far (lower is better)."""

    @abc.abstractmethod
    def training_stopped(self) -> bool:
        """Early stopping ended the run: more budget would change nothing."""

    @abc.abstractmethod
    def in_training(self) -> bool:
        """A run was started and neither finished nor abandoned."""

    @abc.abstractmethod
    def finish_training(self):
        """Keep the run's best state and free its training data: the estimator is fitted; return self."""

    @abc.abstractmethod
    def abandon_training(self) -> None:
        """Free an unfinished run's training data without keeping anything (a search's losers)."""


def check_streams(Z, events=None, problem: Problem | None = None):
    """(Z (n, T, 3k) float array, events: a list of one record per stream) of a batch of streams,
    or a DsebenchError that names what does not fit: streams of different lengths, a shape other
    than (streams, frames, channels), channels other than the problem's, or another number of
    event records than streams."""
    if not isinstance(Z, np.ndarray):
        streams = list(Z)
        lengths = [len(z) for z in streams]
        odd = next((i for i, n in enumerate(lengths) if n != lengths[0]), None)
        if odd is not None:
            raise DsebenchError(f"a batch of streams needs one length: stream 0 has {lengths[0]} frames and stream "
                                f"{odd} has {lengths[odd]}; run streams of other lengths apart (estimate)")
        try:
            Z = np.asarray(streams, dtype=float)
        except ValueError:
            raise DsebenchError("a batch of streams needs one number of channels in every frame") from None
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 3:
        raise DsebenchError(f"a batch of streams is (streams, frames, channels); got an array of shape {Z.shape}")
    if problem is not None and Z.shape[2] != problem.n_channels:
        raise DsebenchError(f"the streams have {Z.shape[2]} channels per frame; the problem's "
                            f"{len(problem.layout)} PMUs give {problem.n_channels}")
    events = [None] * len(Z) if events is None else list(events)
    if len(events) != len(Z):
        raise DsebenchError(f"{len(events)} event records for {len(Z)} streams: give one (an EventInfo or None) "
                            "per stream, in the streams' order")
    return Z, events


def _guarded(fn, batch: bool = False):
    """``fn`` refusing an unfitted estimator; with ``batch`` (estimate_many, run_streams) also
    checking its streams and events (:func:`check_streams`) before ``fn`` sees them."""
    import functools

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        if not hasattr(self, "problem_"):
            self.check_fitted()
        if batch:
            Z, events = check_streams(args[0] if args else kwargs.pop("Z"),
                                      args[1] if len(args) > 1 else kwargs.pop("events", None), self.problem_)
            args = (Z, events) + tuple(args[2:])
        return fn(self, *args, **kwargs)

    wrapper._fit_guarded = True
    return wrapper


def _jsonable(params: dict) -> dict:
    out = {}
    for k, v in params.items():
        if isinstance(v, Estimator):
            out[k] = {"__estimator__": f"{type(v).__module__}:{type(v).__qualname__}", "params": _jsonable(v.get_params())}
        elif isinstance(v, (list, tuple)):
            out[k] = [_jsonable({"x": m})["x"] for m in v]
        else:
            out[k] = v
    return out


def _from_jsonable(params: dict) -> dict:
    import importlib

    def conv(v):
        if isinstance(v, dict) and "__estimator__" in v:
            module, _, qual = v["__estimator__"].partition(":")
            return getattr(importlib.import_module(module), qual)(**_from_jsonable(v["params"]))
        if isinstance(v, list):
            return [conv(m) for m in v]
        return v

    return {k: conv(v) for k, v in params.items()}
