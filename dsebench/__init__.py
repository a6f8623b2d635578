"""dsebench: an open benchmark suite for power-system dynamic state estimation.

The distribution owns one import name, ``dsebench``; its three layers are its subpackages, kept
in the project's top-level folders and mapped in ``pyproject.toml``:

- :mod:`dsebench.grid_models` (``grid_models/``): the physics, knowing nothing of estimators;
- :mod:`dsebench.estimators` (``estimators/``): the estimator interface and the estimators, which
  know the grid only through the model interface;
- :mod:`dsebench.bench` (``bench/``): suites, the runner, metrics, leaderboards and the CLI.
"""

from importlib.metadata import PackageNotFoundError, version

from dsebench import numerics as _numerics

# before anything imports numpy: one float64 code path on every AVX2 CPU (dsebench/numerics.py)
_numerics.pin()

try:
    __version__ = version("dsebench")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
