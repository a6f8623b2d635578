"""dsebench.bench: composition of grid models and estimators: CLI, suites, metrics, leaderboards.

``from dsebench.bench import load_suite, run_suite, read_results`` (imported on first use: the CLI
must not pay for the runner's imports to print its help)."""

if not __name__.startswith("dsebench."):  # this folder imported by its own name, from a source tree
    raise ImportError(f"{__name__!r} is not an import name: dsebench's layers are imported as "
                      f"'dsebench.{__name__}' (after `python -m pip install -e .`)")

_LAZY = {"load_suite": "suite", "Suite": "suite", "SuiteError": "suite", "run_suite": "runner",
         "read_results": "compare"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = list(_LAZY)
