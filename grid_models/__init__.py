"""dsebench.grid_models: the physics layer of dsebench (case data, network, power flow, short circuit).

It knows nothing of estimators or benchmarks.
"""

if not __name__.startswith("dsebench."):  # this folder imported by its own name, from a source tree
    raise ImportError(f"{__name__!r} is not an import name: dsebench's layers are imported as "
                      f"'dsebench.{__name__}' (after `python -m pip install -e .`)")

from .errors import DsebenchError
from .io import load_case

__all__ = ["DsebenchError", "load_case"]
