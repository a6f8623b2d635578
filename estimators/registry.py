"""Estimators by name: the built-ins, plugins through the ``dsebench.estimators`` entry-point
group, and any class named by where it is.

A plugin package declares, in its pyproject.toml::

    [project.entry-points."dsebench.estimators"]
    myest = "mypackage.module:MyEstimator"

and after ``pip install`` it appears in ``dsebench list estimators``. An estimator whose import
fails is listed with its real error, never hidden.

With no packaging at all, a suite (or :func:`make_estimator`) names an estimator by a target:
``path/to/file.py:ClassName`` (a file, relative to ``base_dir``: the suite file's folder) or
``module:ClassName`` (an importable module). Registered names win over targets.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

from dsebench.grid_models.errors import DsebenchError

ENTRY_POINT_GROUP = "dsebench.estimators"

BUILTINS = {
    "shred": "dsebench.estimators.shred:SHRED",
    "sdn": "dsebench.estimators.shred:SDN",
    "ensemble": "dsebench.estimators.ensemble:Ensemble",
    "ekf": "dsebench.estimators.kalman:EKF",
    "ukf": "dsebench.estimators.kalman:UKF",
    "dae": "dsebench.estimators.dae:DAE",
    "mean": "dsebench.estimators.baselines:Mean",
    "linear": "dsebench.estimators.baselines:Linear",
    "tuned": "dsebench.estimators.tuned:Tuned",
    "residual": "dsebench.estimators.residual:Residual",
}


@dataclass
class EstimatorEntry:
    name: str
    target: str  # "module:Class"
    origin: str  # "built-in" or the distribution of a plugin
    error: str | None = None  # the import error, if any

    def load(self):
        module, _, attr = self.target.partition(":")
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj


def available() -> dict[str, EstimatorEntry]:
    """Every known estimator (not imported yet)."""
    out = {n: EstimatorEntry(n, t, "built-in") for n, t in BUILTINS.items()}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in out:
            continue  # built-ins win; a plugin cannot shadow them
        dist = getattr(getattr(ep, "dist", None), "name", None) or "plugin"
        out[ep.name] = EstimatorEntry(ep.name, ep.value, dist)
    return out


def check_all() -> list[EstimatorEntry]:
    """Import every estimator; entries carry the error text of those that fail."""
    entries = list(available().values())
    for e in entries:
        try:
            e.load()
        except Exception as exc:  # report the real error of a broken plugin
            e.error = f"{type(exc).__name__}: {exc}"
    return entries


def is_target(name: str) -> bool:
    """Whether ``name`` is a target (``file.py:Class`` or ``module:Class``), not a registered name."""
    return ":" in name


def is_file_target(name: str) -> bool:
    return is_target(name) and name.rpartition(":")[0].endswith(".py")


def resolve_target(name: str, base_dir=None) -> str:
    """``name`` with a relative file made absolute against ``base_dir`` (a registered name or a
    module target unchanged): what the runner loads in any process, whatever its working folder."""
    if not is_file_target(name):
        return name
    file, _, cls = name.rpartition(":")
    path = Path(file).expanduser()
    if not path.is_absolute():
        path = Path(base_dir or ".") / path
    return f"{path.resolve()}:{cls}"


def _load_file(path: Path):
    """Import ``path`` as a module of its own, once per process, under a name made from its
    absolute path: its classes pickle and save by that name, and loading it again finds it."""
    name = f"_dsebench_file_{path.stem}_{hashlib.sha256(str(path).encode()).hexdigest()[:12]}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[name]
            raise
    return sys.modules[name]


def _load_target(name: str, shown: str):
    from .base import Estimator

    where, _, attr = name.rpartition(":")
    name = shown
    if not where or not attr:
        raise DsebenchError(f"estimator {name!r}: a target is 'path/to/file.py:ClassName' or 'module:ClassName'")
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise DsebenchError(f"estimator {name!r}: file {where} not found")
        load = lambda: _load_file(path)  # noqa: E731
    else:
        load = lambda: importlib.import_module(where)  # noqa: E731
    try:
        module = load()
    except Exception as exc:  # the plugin's own error, named
        raise DsebenchError(f"estimator {name!r}: {where} failed to import: {type(exc).__name__}: {exc}") from None
    cls = getattr(module, attr, None)
    if cls is None:
        raise DsebenchError(f"estimator {name!r}: {where} has no class {attr!r}")
    if not (isinstance(cls, type) and issubclass(cls, Estimator)):
        raise DsebenchError(f"estimator {name!r}: {attr} is not a subclass of dsebench.estimators.Estimator")
    return cls


def get_estimator_class(name: str, *, as_written: str | None = None):
    """The class of a registered name, or of a target (``file.py:Class``, ``module:Class``; a
    relative file is taken from the working folder: :func:`resolve_target` first for another).
    Errors name the estimator ``as_written`` (the suite's text) where given."""
    entries = available()
    if name not in entries:
        if is_target(name):
            return _load_target(name, as_written or name)
        raise DsebenchError(f"unknown estimator {name!r} (available: {', '.join(sorted(entries))}; or a class "
                            "named as 'path/to/file.py:ClassName' or 'module:ClassName')")
    try:
        return entries[name].load()
    except Exception as exc:
        raise DsebenchError(f"estimator {name!r} ({entries[name].target}) failed to import: "
                            f"{type(exc).__name__}: {exc}") from None


def make_estimator(name: str, **params):
    cls = get_estimator_class(name)
    try:
        return cls(**params)
    except TypeError as exc:
        raise DsebenchError(f"estimator {name!r}: {exc}") from None
