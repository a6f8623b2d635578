"""One lag window through a trained LSTM and its MLP decoder on one CPU core, compiled by numba.

Why it exists: SHRED's streaming step is a forward pass over the last L = 35 frames at batch
size 1. torch's CPU LSTM operator (oneDNN) takes about 0.2 ms for it, almost all of it fixed
cost per timestep and per call rather than arithmetic (2 x 35 products of a 256 x 64 matrix
with a vector). Here the same arithmetic is three loops that LLVM vectorises, with the input
projections of each layer done for all L frames at once as one BLAS product, and tanh/sigmoid
evaluated by a rational approximation that vectorises too (libm's tanh does not): about 0.1
ms per window (``python bench/perf/shred.py --latency-only``).

The numbers are the network's own to float32 rounding: gates in torch's order (i, f, g, o),
h0 = c0 = 0, ReLU between decoder layers, dropout the identity (eval mode). tanh is the 13/6
rational interpolant that Eigen (and from it XLA and TensorFlow) uses for float32, with its
published coefficients, clamped to [-9, 9] where tanh is +-1 in float32; its error is under
3e-7, a few float32 ulp. sigmoid(x) = (1 + tanh(x/2)) / 2 exactly.

numba is imported and the kernel compiled (or loaded from numba's on-disk cache) on first use,
so that importing the estimators does not pay for it.
"""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=1)
def _compiled():
    """The numba functions (:mod:`.window_kernel_jit`, loaded from numba's on-disk cache after the
    first compile) and a maker of typed lists of float32 arrays: forward, typed, elementwise tanh."""
    import numba
    from numba.typed import List

    from . import window_kernel_jit as kj

    def typed(arrays, ndim):
        out = List.empty_list(numba.float32[:, ::1] if ndim == 2 else numba.float32[::1])
        for a in arrays:
            out.append(np.ascontiguousarray(a, dtype=np.float32))
        return out

    return kj.forward, typed, kj.tanh_array


def tanh(x: np.ndarray) -> np.ndarray:
    """The kernel's tanh, elementwise on a float32 copy of ``x`` (for tests of its accuracy)."""
    return _compiled()[2](np.ascontiguousarray(x, dtype=np.float32).ravel()).reshape(np.shape(x))


class WindowKernel:
    """A trained ``lstm`` (torch.nn.LSTM, or None) and decoder ``linears`` (torch.nn.Linear list)
    frozen into float32 arrays; calling it maps one window (L, n_in) to the decoder output."""

    def __init__(self, lstm, linears):
        forward, typed, _ = _compiled()
        self._forward = forward
        w_ih, w_hh, bias = [], [], []
        if lstm is not None:
            for layer in range(lstm.num_layers):
                def get(name):
                    return getattr(lstm, f"{name}_l{layer}").detach().cpu().numpy()
                w_ih.append(get("weight_ih").T)
                w_hh.append(get("weight_hh"))
                bias.append(get("bias_ih") + get("bias_hh"))
        self._lstm = (typed(w_ih, 2), typed(w_hh, 2), typed(bias, 1))
        self._decoder = (typed([m.weight.detach().cpu().numpy().T for m in linears], 2),
                         typed([m.bias.detach().cpu().numpy() for m in linears], 1))

    def __call__(self, window: np.ndarray) -> np.ndarray:
        """window: (L, n_in) float32, C-contiguous, oldest frame first -> (n_out,) float32."""
        return self._forward(window, *self._lstm, *self._decoder)
