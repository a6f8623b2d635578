"""One floating-point code path on every x86-64 CPU with AVX2, so that a dataset and a cell computed on
one machine kind are the bytes another kind computes.

Why: numpy dispatches its loops (sums, sin, cos, exp) to the widest SIMD the CPU has, and OpenBLAS
picks its kernels by CPU model. On an AVX-512 CPU both take other code paths than on an AVX2 one, and
the float64 results differ in their last bits. A simulation amplifies those bits, so the same dataset
spec built on the two kinds had two content hashes (the paper preset's: ``d2a027...`` on a 2-core AMD
EPYC with AVX-512, ``1698a0...`` on one with AVX2 only), and a board's cells, keyed by that hash,
could not be continued on the other kind.

:func:`pin` (called by ``import dsebench`` before anything imports numpy) therefore asks both
libraries for the AVX2 path (x86-64-v3) where the CPU has it:

- ``NPY_DISABLE_CPU_FEATURES``: numpy's AVX-512 dispatch targets (names of numpy >= 2.4, and of the
  older releases);
- ``OPENBLAS_CORETYPE=Haswell``: the AVX2 kernels of OpenBLAS (numpy's and scipy's copies).

numba compiles without fastmath (``grid_models/kernel_jit.py``), so its vector width does not change
its results, and its sin/cos are glibc's, which picks the same FMA variant on both kinds; torch is
left alone (SHRED's training precision is its own choice, recorded in every cell).

A variable the user has set is never overridden; ``DSEBENCH_NUMERICS=native`` turns the pin off.
:func:`label` says what a process really runs (what numpy enabled, OpenBLAS's core), which is what a
dataset's cache key and every cell carry: a process where numpy was imported before dsebench, or
``native`` on an AVX-512 CPU, gets another label and so never shares a cache entry with a pinned one.
"""

from __future__ import annotations

import functools
import os
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

# numpy >= 2.4 groups its x86 targets (X86_V4 = AVX-512 of Skylake-X); older releases name them one by one
_NUMPY_AVX512 = {"new": "X86_V4 AVX512_ICL AVX512_SPR",
                 "old": "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"}
MODES = ("portable", "native")
PINNED = {}  # the variables pin() set in this process (empty: none)


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _numpy_names() -> str:
    try:
        major, minor = (int(p) for p in version("numpy").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return _NUMPY_AVX512["new"]
    return _NUMPY_AVX512["new" if (major, minor) >= (2, 4) else "old"]


def mode() -> str:
    """``DSEBENCH_NUMERICS``: ``portable`` (default) or ``native``; any other value is returned as
    given (and pins nothing), for :func:`check_mode` to refuse."""
    return os.environ.get("DSEBENCH_NUMERICS", "portable").strip().lower()


def check_mode() -> str | None:
    """The error message for an unknown ``DSEBENCH_NUMERICS``, else None (the CLI refuses to run)."""
    m = mode()
    if m in MODES:
        return None
    return f"the environment variable DSEBENCH_NUMERICS is {m!r}: expected one of {', '.join(MODES)}"


def pin() -> dict:
    """Ask numpy and OpenBLAS for their AVX2 code path, where the CPU has AVX2 and FMA, numpy is not
    yet imported, the mode is ``portable`` and the user set neither variable. Returns what it set.
    Child processes (workers, the ANDES program) inherit it through the environment."""
    if mode() != "portable" or "numpy" in sys.modules or not {"avx2", "fma"} <= _cpu_flags():
        return {}
    wanted = {"NPY_DISABLE_CPU_FEATURES": _numpy_names(), "OPENBLAS_CORETYPE": "Haswell"}
    for var, value in wanted.items():
        if var not in os.environ:
            os.environ[var] = value
            PINNED[var] = value
    return dict(PINNED)


def _openblas_core() -> str:
    """The core OpenBLAS runs (``OPENBLAS_CORETYPE`` where set, which it obeys; else numpy's copy's own
    answer, through threadpoolctl)."""
    if os.environ.get("OPENBLAS_CORETYPE"):
        return os.environ["OPENBLAS_CORETYPE"]
    try:
        import numpy  # noqa: F401  (loads its OpenBLAS, which threadpoolctl then finds)
        from threadpoolctl import threadpool_info

        cores = sorted({i.get("architecture") or "?" for i in threadpool_info() if i.get("internal_api") == "openblas"})
    except Exception:  # threadpoolctl missing or a BLAS it cannot read: say so, do not fail
        return "unknown"
    return "+".join(cores) or "none"


def _numpy_top() -> str:
    """The widest of numpy's dispatch targets this process enabled (its baseline where none)."""
    import numpy as np

    try:
        from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
    on = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    del np
    return on[-1] if on else (__cpu_baseline__[-1] if __cpu_baseline__ else "none")


@functools.lru_cache(maxsize=1)  # fixed once numpy and OpenBLAS are loaded
def label() -> str:
    """What this process computes with, e.g. ``numpy X86_V3, openblas Haswell``: equal labels, equal
    float64 code paths."""
    return f"numpy {_numpy_top()}, openblas {_openblas_core()}"


def describe() -> dict:
    """For a run's metadata: the label, the mode, what the pin set."""
    return {"numerics": label(), "numerics_mode": mode(),
            "numerics_pinned": " ".join(f"{k}={v}" for k, v in PINNED.items()) or "nothing"}
