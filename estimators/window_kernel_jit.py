"""The numba functions of :mod:`dsebench.estimators.window_kernel`, at module level so that numba's
on-disk cache serves them. As closures inside a function (their form before) they were compiled
anew in every process, 7 to 15 s each time: numba keys a closure's cache entry by its pickled
cells, and a jitted function among them (tanh) pickles differently in every process, so no entry
was ever found and one more was written each time. The arithmetic is unchanged. Imported, and numba
with it, only when a kernel is first built (:func:`dsebench.estimators.window_kernel._compiled`).
"""

from __future__ import annotations

import functools

import numba
import numpy as np

# tanh(x) ~ x P(x^2) / Q(x^2) on [-9, 9]: P's coefficients from x^13 down to x^1, Q's from x^6 to x^0
# (Eigen's float32 rational interpolant; see window_kernel's docstring)
_P = (-2.76076847742355e-16, 2.00018790482477e-13, -8.60467152213735e-11, 5.12229709037114e-08,
      1.48572235717979e-05, 6.37261928875436e-04, 4.89352455891786e-03)
_Q = (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03)
_CLAMP = 9.0

# reassociation (vectorised reductions), contraction (FMA), reciprocal approximation of the
# division allowed; no "nnan"/"ninf": a non-finite input must stay visible, not be optimised on
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}

f32 = np.float32
# module globals: numba freezes them into the compiled code as constants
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


@jit
def tanh_array(x):
    out = np.empty_like(x)
    for j in range(x.shape[0]):
        out[j] = tanh(x[j])
    return out
