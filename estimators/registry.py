"""Estimators by name: the built-ins, and plugins through the ``dsebench.estimators`` entry-point group.

A plugin package declares, in its pyproject.toml::

    [project.entry-points."dsebench.estimators"]
    myest = "mypackage.module:MyEstimator"

and after ``pip install`` it appears in ``dsebench list estimators``. An estimator whose import
fails is listed with its real error, never hidden.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib.metadata import entry_points

from grid_models.errors import DsebenchError

ENTRY_POINT_GROUP = "dsebench.estimators"

BUILTINS = {
    "shred": "estimators.shred:SHRED",
    "sdn": "estimators.shred:SDN",
    "ensemble": "estimators.ensemble:Ensemble",
    "ekf": "estimators.kalman:EKF",
    "ukf": "estimators.kalman:UKF",
    "mean": "estimators.baselines:Mean",
    "linear": "estimators.baselines:Linear",
    "tuned": "estimators.tuned:Tuned",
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


def get_estimator_class(name: str):
    entries = available()
    if name not in entries:
        raise DsebenchError(f"unknown estimator {name!r} (available: {', '.join(sorted(entries))})")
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
