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


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Keep freed memory in the process (glibc ``mallopt``); True where it was set. Idempotent."""
    if "done" in _state:
        return _state["done"]
    ok = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        mallopt = None
    if mallopt is not None:
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        # mallopt returns 1 on success; the mmap threshold first (setting it fixes glibc's
        # otherwise sliding thresholds, which the trim threshold then overrides)
        ok = bool(mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(mallopt(M_TRIM_THRESHOLD,
                                                                                   int(trim_threshold)))
    _state["done"] = ok
    return ok


def allocator_note() -> str:
    """One line for results and benchmark headers: whether the allocator was tuned."""
    if "done" not in _state:
        return "allocator: glibc defaults"
    return ("allocator: glibc, freed memory kept (mmap threshold 32 MiB, trim threshold 1 GiB)" if _state["done"]
            else "allocator: defaults (not glibc: no tuning)")
