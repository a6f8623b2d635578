"""Process-level tuning of glibc's allocator for the filters' large, short-lived arrays.

A UKF frame on npcc allocates and frees dozens of arrays of 0.5 to 5 MB (sigma points, their
derivatives, the unscented transforms' products). glibc hands such a block back to the kernel when
it is freed (``munmap``, or a trim of the heap's top), so the next frame's array of the same size
is fresh pages again: a page fault and a zeroed page per 4 KB. Measured on npcc at one PMU
(`docs/kalman.md`, Speed), that is half of a UKF step: 27.3 ms p50 with glibc's defaults, 14.0 ms
with the heap kept.

:func:`tune_allocator` asks glibc (``mallopt``) to keep freed memory: blocks up to
``mmap_threshold`` come from the heap, and the heap's free top is trimmed only past
``trim_threshold``. It changes where arrays live, not what is computed: the filters' estimates are
bit for bit the same (checked on ieee39 and npcc, EKF, UKF and DAE). The cost is memory that stays
resident, at most about the process's peak.

The entry points call it (``dsebench`` and ``bench/perf/kalman.py``); a library user may call it
once at start. Not glibc (macOS, musl, Windows): nothing is done, and it says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util

#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: blocks below this come from the heap (glibc's largest allowed value on 64-bit is 32 MiB)
MMAP_THRESHOLD = 32 * 1024**2
#: free memory at the heap's top is returned to the kernel only past this
TRIM_THRESHOLD = 1024**3

_state: dict = {}


def mallopt():
    """glibc's ``mallopt`` as a ctypes function, or None where the C library is not glibc."""
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc
        return None
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return fn


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Keep freed memory in the process (glibc ``mallopt``); True where it was set. Idempotent."""
    if "done" in _state:
        return _state["done"]
    fn = mallopt()
    # mallopt returns 1 on success; the mmap threshold first (setting it fixes glibc's otherwise
    # sliding thresholds, which the trim threshold then overrides)
    ok = fn is not None and bool(fn(M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(
        fn(M_TRIM_THRESHOLD, int(trim_threshold)))
    _state.update(done=ok, mmap_threshold=int(mmap_threshold), trim_threshold=int(trim_threshold))
    return ok


def _mib(n: int) -> str:
    return f"{n // 1024**3} GiB" if n % 1024**3 == 0 else f"{n / 1024**2:g} MiB"


def allocator_note() -> str:
    """One line for results and benchmark headers: whether the allocator was tuned, and how."""
    if "done" not in _state:
        return "allocator: glibc defaults"
    if not _state["done"]:
        return "allocator: defaults (not glibc: no tuning)"
    return (f"allocator: glibc, freed memory kept (mmap threshold {_mib(_state['mmap_threshold'])}, "
            f"trim threshold {_mib(_state['trim_threshold'])})")
