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

# tanh(x) ~ x P(x^2) / Q(x^2) on [-9, 9]: P's coefficients from x^13 down to x^1, Q's from x^6 to x^0
_P = (-2.76076847742355e-16, 2.00018790482477e-13, -8.60467152213735e-11, 5.12229709037114e-08,
      1.48572235717979e-05, 6.37261928875436e-04, 4.89352455891786e-03)
_Q = (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03)
_CLAMP = 9.0

# reassociation (vectorised reductions), contraction (FMA), reciprocal approximation of the
# division allowed; no "nnan"/"ninf": a non-finite input must stay visible, not be optimised on
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


@functools.lru_cache(maxsize=1)
def _compiled():
    """The numba functions: forward, a maker of typed lists of float32 arrays, elementwise tanh."""
    import numba
    from numba.typed import List

    f32 = np.float32
    p13, p11, p9, p7, p5, p3, p1 = (f32(c) for c in _P)
    q6, q4, q2, q0 = (f32(c) for c in _Q)
    lim = f32(_CLAMP)
    jit = functools.partial(numba.njit, fastmath=_FASTMATH, error_model="numpy", cache=True)

    @jit(inline="always")
    def tanh(x):
        x = lim if x > lim else x
        x = -lim if x < -lim else x
        x2 = x * x
        p = ((((((p13 * x2 + p11) * x2 + p9) * x2 + p7) * x2 + p5) * x2 + p3) * x2 + p1) * x
        q = ((q6 * x2 + q4) * x2 + q2) * x2 + q0
        return p / q

    @jit
    def forward(window, w_ih, w_hh, bias, dec_w, dec_b):
        """window (L, n_in) oldest first -> decoder output (n_out,), all float32.

        w_ih[l] (n_in_l, 4H) and w_hh[l] (4H, H): layer l's input and recurrent weights (the
        first transposed, the second as torch stores it); bias[l] (4H,) = b_ih + b_hh.
        dec_w[k] (n_k, n_k+1), dec_b[k] (n_k+1,): the decoder's linear layers. No LSTM layers:
        the decoder reads the last frame (SDN)."""
        L = window.shape[0]
        if len(w_ih) == 0:
            y = window[L - 1].copy()
        else:
            G = w_hh[0].shape[0]
            H = G // 4
            # gate = scale * tanh(scale * pre) + offset: sigmoid for i, f, o; tanh for g
            scale = np.full(G, f32(0.5))
            scale[2 * H:3 * H] = 1.0
            offset = np.full(G, f32(0.5))
            offset[2 * H:3 * H] = 0.0
            gates = np.empty(G, f32)
            seq = window
            h = np.zeros(H, f32)
            for layer in range(len(w_ih)):
                pre = np.dot(seq, w_ih[layer])  # the input projections of all L frames, one product
                pre += bias[layer]
                U = w_hh[layer]
                h = np.zeros(H, f32)
                c = np.zeros(H, f32)
                out = np.empty((L, H), f32)
                for t in range(L):
                    for j in range(G):
                        s = pre[t, j]
                        for k in range(H):
                            s += U[j, k] * h[k]
                        gates[j] = s
                    for j in range(G):
                        gates[j] = scale[j] * tanh(scale[j] * gates[j]) + offset[j]
                    for j in range(H):
                        c[j] = gates[H + j] * c[j] + gates[j] * gates[2 * H + j]
                    for j in range(H):
                        h[j] = gates[3 * H + j] * tanh(c[j])
                    out[t] = h
                seq = out
            y = h
        last = len(dec_w) - 1
        for k in range(last + 1):
            z = np.dot(y, dec_w[k])
            z += dec_b[k]
            if k < last:  # ReLU that keeps NaN (as torch's does) rather than max(), which drops it
                for j in range(z.shape[0]):
                    if z[j] < 0:
                        z[j] = 0
            y = z
        return y

    def typed(arrays, ndim):
        out = List.empty_list(numba.float32[:, ::1] if ndim == 2 else numba.float32[::1])
        for a in arrays:
            out.append(np.ascontiguousarray(a, dtype=np.float32))
        return out

    @jit
    def tanh_array(x):
        out = np.empty_like(x)
        for j in range(x.shape[0]):
            out[j] = tanh(x[j])
        return out

    return forward, typed, tanh_array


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
