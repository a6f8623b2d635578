"""dsebench.estimators: the common estimator interface and the built-in estimators.

The public API, as a user or a plugin author reaches for it::

    from dsebench.estimators import Estimator, check_estimator
"""

if not __name__.startswith("dsebench."):  # this folder imported by its own name, from a source tree
    raise ImportError(f"{__name__!r} is not an import name: dsebench's layers are imported as "
                      f"'dsebench.{__name__}' (after `python -m pip install -e .`)")

from .base import (GRID_MODEL, TRAINING_DATA, Estimator, InvalidParameter, NotFittedError, Problem, Trajectories,
                   check_rules, check_streams, in_range)
from .events import EventInfo
from .registry import get_estimator_class, make_estimator
from .testing import check_estimator, parametrize_with_checks

__all__ = ["Estimator", "Problem", "Trajectories", "EventInfo", "InvalidParameter", "NotFittedError", "TRAINING_DATA",
           "GRID_MODEL", "check_rules", "check_streams", "in_range", "check_estimator", "parametrize_with_checks", "make_estimator",
           "get_estimator_class"]
