"""The compiled model kernel: the per-row arithmetic of :meth:`GridModel.derivative`, compiled by numba.

Why it exists: the model's numpy form evaluates each equation as a whole-array operation on
(batch, devices) arrays, a few hundred of them per call. At one row (the EKF's mean) that is
250 us of call overhead; at 300 rows (the UKF's sigma points) 5 us per row of temporaries. Here
each model's equations are one loop over rows and devices, in the same order of operations as
the numpy form, so the numbers are the same to rounding (``tests/test_kernel.py`` holds each
model, npcc and ZIP loads, to 1e-12 of each quantity's scale).

What is compiled, one function per model:

- :func:`emf`: the machines' subtransient EMFs (GENROU, GENSAL; GENCLS's constant |E'|);
- :func:`currents`: the machine currents, their dq components, the electrical torque, |Vt|;
- :func:`field_current` and :func:`field_derivative`: XadIfd with saturation, and the flux
  derivatives of GENROU (saturated or not) and GENSAL;
- one per exciter and governor class: IEEET1/IEEEX1, SEXS, EXST1, ESST3A, TGOV1, IEEEG1.

The network product V = M E'' stays a BLAS call (numpy), as does the ZIP loads' fixed-point solve;
the model's Python orchestration (which controller writes which machine's Efd) is unchanged, so
the compiled and numpy forms share every line but the arithmetic. Per row, the vectors of a
context (vref, p0, E'cls) are read from row b when they have one row per batch row, else row 0.

The functions are given C-ordered arrays only (the model copies a view of the state once per call,
and writes a C-ordered derivative back into a caller's view): numba compiles one form of each
function per array layout it meets, and one form each keeps a fresh checkout's first compilation to
about 16 s (22 s with a form per layout, measured on test_kernel).

numba is imported and the functions compiled (or loaded from numba's on-disk cache) on first use,
so that importing the grid models does not pay for it; ``DSEBENCH_KERNEL=numpy`` (or
``GridModel(case, kernel="numpy")``) keeps the numpy form, whose ieee39 trajectories are bit for bit
those of earlier versions.
"""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def compiled():
    """The numba functions (:mod:`dsebench.grid_models.kernel_jit`), imported, and compiled or loaded from
    numba's on-disk cache, on first use."""
    from . import kernel_jit

    return kernel_jit
