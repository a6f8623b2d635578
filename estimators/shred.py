"""SHRED (SHallow REcurrent Decoder) and the shallow decoder network (SDN), in torch.

As in the paper (Pomarico, Berizzi, Kutz) and the original SHRED (Williams, Zahn, Kutz 2024):

- the full state, standardised with training-split statistics, is compressed by the SVD of
  the training snapshot matrix (computed through the 177 x 177 Gram matrix), keeping the
  smallest rank r whose cumulative energy (sum of squared singular values) reaches ``energy``
  (:mod:`dsebench.estimators.svd`, shared with the linear baseline and the SVD floor);
- SHRED: an LSTM (``num_layers`` x ``hidden_size``) reads the last ``lags`` PMU frames; its last
  hidden state goes through a shallow decoder MLP (``decoder_sizes``, ReLU, dropout) to the r
  SVD coefficients; the SVD basis maps them back to the full state;
- SDN (Erichson et al. 2020): the same decoder fed only the current PMU frame.

Inputs are standardised per channel with training statistics. A lag window never spans two
scenarios: windows are cut per scenario, and the first ``lags - 1`` frames of a scenario are
padded with its first frame (the pre-fault steady state), which is causal. A missing
measurement (NaN, a PMU dropout) is replaced by the channel's last valid value in that stream
(zero-order hold; the training mean before any valid value), in training and in streaming
(:mod:`dsebench.estimators.lagwindow`, shared with the linear baseline).

Training: Adam(W), shuffled mini-batches of windows (a seeded random ``window_fraction`` of all
training windows is drawn anew each epoch), early stopping on the validation loss, and the
weights (a moving average over the optimiser's steps, or early in training the raw ones) of the
epoch with the lowest validation l2,rel (the benchmark's metric) restored from a copy (not a
reference to the live tensors), in bfloat16 autocast where
the device computes it natively (inference is float32). Deterministic on CPU for a given seed
and thread count. Uses a GPU when one is present (``device="auto"``). A fit can also run in
stages (``start_training``, ``train_more``, ``finish_training``: the successive-halving search of
:mod:`dsebench.estimators.tuned`), which under the constant learning rate gives the same weights bit for
bit as one fit to the final number of epochs.
"""

from __future__ import annotations

import copy
import functools
import time
from pathlib import Path

import numpy as np

from .base import TRAINING_DATA, Estimator, InvalidParameter, Resumable, check_rules, in_range
from .lagwindow import advance_window, hold_fill, input_scaler, mean_l2rel, pad_with_first
from .learning import LearningCurve
from .svd import fit_basis, svd_rank  # noqa: F401  (svd_rank: re-exported, tests import it from here)
from .window_kernel import WindowKernel

_TORCH = None

#: epochs without a lower validation loss after which training stops, where ``patience`` is None
DEFAULT_PATIENCE = 10


def _torch():
    """Import torch on first use: building a problem or listing estimators must not pay for it."""
    global _TORCH
    if _TORCH is None:
        import torch

        _TORCH = torch
    return _TORCH


def native_bf16(device="cpu") -> bool:
    """Whether ``device`` (a torch device or its name) trains in bfloat16 natively: the check that
    ``train_precision="bf16"`` must pass and that "auto" follows. Tests that force bf16 are skipped
    where it is false."""
    torch = _torch()
    return _native_bf16(torch.device(device) if isinstance(device, str) else device)


def _native_bf16(device) -> bool:
    """Whether ``device`` computes bfloat16 natively (CPU: AVX512-BF16 or AMX through oneDNN; CUDA:
    Ampere or newer). Elsewhere bf16 autocast is emulated and slower than float32 and, on a CPU,
    oneDNN has no bf16 LSTM at all (its forward primitive cannot be created: torch 2.13 on an AVX2
    CPU), so an explicit "bf16" is refused there (:meth:`SHRED.check_params`). The one place the
    capability is asked: tests patch it to play a CPU without bf16 on any host."""
    torch = _torch()
    if device.type == "cuda":
        return torch.cuda.is_available() and bool(torch.cuda.is_bf16_supported(including_emulation=False))
    if device.type != "cpu":
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a private probe: absent from some builds
        return False


def _build_net(n_in, n_out, lags, hidden, layers, sizes, dropout, recurrent):
    return _net_class()(n_in, n_out, hidden, layers, sizes, dropout, recurrent)


@functools.lru_cache(maxsize=1)
def _net_class():
    """The torch module, defined on first use so that importing this file does not import torch."""
    nn = _torch().nn

    class ShallowRecurrentDecoder(nn.Module):
        """LSTM (if recurrent) -> shallow decoder MLP -> SVD coefficients."""

        def __init__(self, n_in, n_out, hidden, layers, sizes, dropout, recurrent):
            super().__init__()
            self.recurrent = recurrent
            if recurrent:
                self.lstm = nn.LSTM(n_in, hidden, layers, batch_first=True)
                width = hidden
            else:
                width = n_in
            mods = []
            for s in sizes:
                mods += [nn.Linear(width, s), nn.ReLU(), nn.Dropout(dropout)]
                width = s
            mods.append(nn.Linear(width, n_out))
            self.decoder = nn.Sequential(*mods)

        def forward(self, x):  # x: (B, lags, n_in)
            if self.recurrent:
                _, (h, _) = self.lstm(x)
                return self.decoder(h[-1])
            return self.decoder(x[:, -1])

    # pickle finds the class by its qualified name in this module
    ShallowRecurrentDecoder.__qualname__ = "ShallowRecurrentDecoder"
    globals()["ShallowRecurrentDecoder"] = ShallowRecurrentDecoder
    return ShallowRecurrentDecoder


def _window_kernel(net) -> WindowKernel:
    """A trained ShallowRecurrentDecoder frozen into the numba streaming kernel."""
    linears = [m for m in net.decoder if isinstance(m, _torch().nn.Linear)]
    return WindowKernel(net.lstm if net.recurrent else None, linears)


class SHRED(Estimator, Resumable):
    """SHallow REcurrent Decoder: LSTM over the last ``lags`` frames + shallow decoder to SVD coefficients.

    Parameters (all stored as given): ``lags`` L; ``hidden_size``, ``num_layers`` of the LSTM;
    ``decoder_sizes`` and ``dropout`` of the MLP; ``energy`` eta of the SVD truncation; ``epochs``
    (the cap: 1000 by default, so that early stopping, not the cap, ends a fit on the paper
    dataset; the paper's 45 epochs left the validation loss falling), ``patience`` (early
    stopping: None for 10; a patience given above the cap is an error, since early stopping could
    then never end a fit), ``batch_size``, ``lr``, ``weight_decay`` of AdamW;
    ``window_fraction``: share of all training windows drawn each epoch; ``val_windows``: how
    many validation windows score each epoch (0: all); ``lr_schedule``: "constant" or "cosine"
    (annealed to 0 over all steps); ``train_precision``: "auto" (bfloat16 autocast where the
    device computes bf16 natively, else float32), "fp32" or "bf16", for training only;
    ``ema_decay``: an exponential moving average of the weights over the optimiser's steps with
    this decay is validated each epoch, beside the raw weights during the first 5 / (1 - decay)
    optimiser steps, and the better kept (0: the raw weights only, as in the original SHRED);
    ``select_on``: which epoch's weights are kept, the one with the lowest validation "l2rel"
    (the benchmark's metric, in physical units) or "loss" (the coefficient MSE); training stops
    after ``patience`` epochs without a lower validation loss either way;
    ``device``: "auto", "cpu" or "cuda"; ``threads``: torch CPU threads (None: leave as is).

    After ``fit``: ``history_``, one row per epoch: epoch, training loss, validation loss and
    mean l2,rel [%] of the averaged weights, the same two of the raw weights (NaN without
    averaging and once they are no longer validated); ``epoch_cpu_s_``: the process CPU seconds
    (all threads) spent by the end of each epoch, validation included; ``stopped_early_``: whether
    early stopping (not the ``epochs`` cap) ended it; ``selected_``: the epoch and the weights
    ("average" or "raw") kept. :meth:`learning_curve` gives all of it as one curve.
    """

    name = "shred"
    needs = frozenset({TRAINING_DATA})
    recurrent = True

    def __init__(self, lags=35, hidden_size=64, num_layers=2, decoder_sizes=(350, 400), dropout=0.1, energy=0.99,
                 epochs=1000, patience=None, batch_size=256, lr=1e-3, weight_decay=0.0, window_fraction=0.08,
                 val_windows=8192, lr_schedule="constant", train_precision="auto", ema_decay=0.995,
                 select_on="l2rel", device="auto", threads=None):
        self.lags = lags
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.decoder_sizes = decoder_sizes
        self.dropout = dropout
        self.energy = energy
        self.epochs = epochs
        self.patience = patience
        self.batch_size = batch_size
        self.lr = lr
        self.weight_decay = weight_decay
        self.window_fraction = window_fraction
        self.val_windows = val_windows
        self.lr_schedule = lr_schedule
        self.train_precision = train_precision
        self.ema_decay = ema_decay
        self.select_on = select_on
        self.device = device
        self.threads = threads

    @property
    def _lags(self) -> int:
        return int(self.lags) if self.recurrent else 1

    # ---- fitting --------------------------------------------------------------------------------
    def _device(self):
        torch = _torch()
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    def _prepare_inputs(self, Z):
        """Hold-fill NaN, standardise, pad each scenario with its first frame: (n, T + L - 1, C) float32."""
        Zs = (hold_fill(Z, self.z_mean_) - self.z_mean_) / self.z_std_
        return pad_with_first(Zs, self._lags).astype(np.float32)

    def _targets(self, X):
        Xs = (np.asarray(X, dtype=np.float64) - self.x_mean_) / self.x_std_
        return (Xs @ self.basis_).astype(np.float32)  # (n, T, r)

    @property
    def _patience(self) -> int:
        return DEFAULT_PATIENCE if self.patience is None else int(self.patience)

    def check_params(self):
        sizes = self.decoder_sizes
        check_rules(self, [
            ("lags", in_range(self.lags, 1, integer=True), "an integer >= 1"),
            ("hidden_size", in_range(self.hidden_size, 1, integer=True), "an integer >= 1"),
            ("num_layers", in_range(self.num_layers, 1, integer=True), "an integer >= 1"),
            ("decoder_sizes", isinstance(sizes, (list, tuple)) and all(in_range(v, 1, integer=True) for v in sizes),
             "a list of layer widths (integers >= 1)"),
            ("dropout", in_range(self.dropout, 0, 1, high_open=True), "a number in [0, 1)"),
            ("energy", in_range(self.energy, 0, 1, low_open=True), "a number in (0, 1]"),
            ("epochs", in_range(self.epochs, 1, integer=True), "an integer >= 1"),
            ("patience", self.patience is None or in_range(self.patience, 1, integer=True),
             f"None ({DEFAULT_PATIENCE}) or an integer >= 1"),
            ("batch_size", in_range(self.batch_size, 1, integer=True), "an integer >= 1"),
            ("lr", in_range(self.lr, 0, low_open=True), "a number > 0"),
            ("weight_decay", in_range(self.weight_decay, 0), "a number >= 0"),
            ("window_fraction", in_range(self.window_fraction, 0, 1, low_open=True), "a number in (0, 1]"),
            ("val_windows", in_range(self.val_windows, 0, integer=True), "an integer >= 0 (0: all)"),
            ("lr_schedule", self.lr_schedule in ("constant", "cosine"), "'constant' or 'cosine'"),
            ("train_precision", self.train_precision in ("auto", "fp32", "bf16"), "'auto', 'fp32' or 'bf16'"),
            ("ema_decay", in_range(self.ema_decay, 0, 1, high_open=True), "a number in [0, 1) (0: no averaging)"),
            ("select_on", self.select_on in ("l2rel", "loss"), "'l2rel' or 'loss'"),
            ("device", isinstance(self.device, str) and (self.device in ("auto", "cpu", "cuda")
                                                         or self.device.startswith("cuda:")),
             "'auto', 'cpu', 'cuda' or 'cuda:N'"),
            ("threads", self.threads is None or in_range(self.threads, 1, integer=True), "None or an integer >= 1"),
        ])
        if self.patience is not None and self.patience > self.epochs:
            # early stopping needs patience + 1 epochs to end a fit: under such a cap it never can, and
            # every fit would end at the cap, budget-bound by construction
            raise InvalidParameter("patience", (
                f"{type(self).__name__}: patience = {self.patience} is above the cap epochs = {self.epochs}, so "
                "early stopping could never end a fit; give epochs >= patience (or a smaller patience)"))
        if self.train_precision == "bf16":  # the device is asked only here: "auto" and "fp32" import no torch
            device = self._device()
            if not _native_bf16(device):
                where = ("this CPU has neither AVX512-BF16 nor AMX" if device.type == "cpu" else
                         f"device {device} does not compute it")
                raise InvalidParameter("train_precision", (
                    f"{type(self).__name__}: train_precision = 'bf16' needs native bfloat16, and {where}; "
                    "use 'auto' (bf16 where native, float32 elsewhere) or 'fp32'"))

    def _check_data(self, train, val):
        """A lag window must fit in a scenario (else every window would be padding)."""
        for name, data in (("training", train), ("validation", val)):
            if data is not None and self._lags > data.Z.shape[1]:
                raise InvalidParameter("lags", f"{type(self).__name__}: lags = {self._lags} frames is longer than "
                                               f"the {name} scenarios ({data.Z.shape[1]} frames)")

    def _fit(self, problem, train, val, seed):
        self._check_data(train, val)
        self._training = _Training(self, train, val, seed)
        self._training.advance(int(self.epochs))
        self._training.finish()

    # ---- training in stages (the tuning search's budget rungs) -------------------------------
    def start_training(self, problem, train, val=None, *, seed: int = 0) -> "SHRED":
        """Begin a fit that :meth:`train_more` continues and :meth:`finish_training` ends: the
        successive-halving search (``dsebench.estimators.tuned``) trains its candidates to a small budget,
        keeps the better half and continues those. With the constant learning-rate schedule,
        starting, training to ``e1`` epochs, then to ``e2``, and finishing gives exactly what
        ``fit`` with ``epochs = e2`` gives (the same windows, steps and early stopping)."""
        self.check_params()
        self.problem_ = problem
        self.seed_ = int(seed)
        self._check_data(train, val)
        self._training = _Training(self, train, val, int(seed))
        return self

    def resumable(self) -> bool:
        """Whether :meth:`train_more` reproduces a longer fit (not under the cosine schedule,
        whose rate depends on the total number of epochs)."""
        return self.lr_schedule == "constant"

    def train_more(self, until_epoch: int) -> float:
        """Train up to ``until_epoch`` epochs in all (or until early stopping); return the best
        validation score so far (mean l2,rel [%], or the loss with ``select_on="loss"``)."""
        return self._training.advance(int(until_epoch))

    def finish_training(self) -> "SHRED":
        """Keep the best weights of the run and free its training data."""
        self._training.finish()
        return self

    def training_stopped(self) -> bool:
        """Early stopping ended the run: more epochs would change nothing."""
        return self._training.stopped

    def in_training(self) -> bool:
        return "_training" in self.__dict__

    def abandon_training(self) -> None:
        self.__dict__.pop("_training", None)  # its tensors and optimiser go now, not at the next collection

    def fit_info(self):
        curve = self.learning_curve()
        return {"svd_rank": int(self.rank_), "epochs_run": int(len(self.history_)), "epochs_cap": curve.cap,
                "selected_epoch": int(self.selected_["epoch"]), "stopped_early": curve.stopped_early,
                "budget_bound": curve.budget_bound,
                "fit_cpu_s": float(curve.cpu_s[-1]) if len(curve.cpu_s) else 0.0,
                "train_precision": self.train_precision_used_}

    def learning_curve(self) -> LearningCurve:
        """Per epoch: the training and validation loss (the averaged weights'), the validation
        mean l2,rel [%] of the better candidate (the averaged or, early on, the raw weights) and
        the CPU seconds so far; the cap is ``epochs`` (in a staged search: the rung reached)."""
        self.check_fitted()
        h = self.history_
        with np.errstate(invalid="ignore"):
            error = np.fmin(h[:, 3], h[:, 5]) if len(h) else np.zeros(0)
        return LearningCurve(epoch=h[:, 0].astype(int), train_loss=h[:, 1], val_loss=h[:, 2], val_error=error,
                             cpu_s=np.asarray(self.epoch_cpu_s_, dtype=float),
                             selected_epoch=int(self.selected_["epoch"]), cap=int(self.epochs),
                             stopped_early=bool(self.stopped_early_))

    # ---- inference --------------------------------------------------------------------------------
    def _decode(self, coeffs: np.ndarray) -> np.ndarray:
        return self.x_mean_ + (coeffs @ self.basis_.T) * self.x_std_

    def init_state(self, events=None):
        self.check_fitted()
        return {"window": None, "last": self.z_mean_.copy(), "kernel": self._streaming_kernel()}

    def _streaming_kernel(self):
        """The fitted network as a numba :class:`WindowKernel` (built once per fit, not pickled): one
        window in 0.1 ms on a CPU core where torch's LSTM operator alone takes 0.2 ms."""
        cached = self.__dict__.get("_kernel")
        if cached is None or cached[0] is not self.net_:  # a refit (or load) made a new network
            cached = self._kernel = (self.net_, _window_kernel(self.net_))
        return cached[1]

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_kernel", None)  # numba typed lists do not pickle; rebuilt on the next init_state
        state.pop("_training", None)  # an unfinished run's tensors and optimiser are not the fit
        return state

    def step(self, state, z_t):
        win, z = advance_window(state["window"], state["last"], z_t, self.z_mean_, self.z_std_, self._lags,
                                np.float32)
        coeffs = state["kernel"](win).astype(np.float64)
        return {"window": win, "last": z, "kernel": state["kernel"]}, self._decode(coeffs)

    def estimate(self, Z, events=None):
        return self.estimate_many(np.asarray(Z)[None])[0]

    def estimate_many(self, Z, events=None, batch: int = 4096):
        """All windows of all streams in large batches (the same numbers as the step loop)."""
        torch = _torch()
        self.check_fitted()
        Z = np.asarray(Z, dtype=np.float64)
        n, T, _ = Z.shape
        zp = torch.from_numpy(self._prepare_inputs(Z))
        L = self._lags
        offsets = torch.arange(L)
        flat = torch.arange(n * T)
        out = np.empty((n * T, self.rank_))
        with torch.inference_mode():
            for k in range(0, n * T, batch):
                idx = flat[k:k + batch]
                s, t = idx // T, idx % T
                out[k:k + batch] = self.net_(zp[s[:, None], t[:, None] + offsets]).numpy()
        return self._decode(out).reshape(n, T, -1)

    # ---- persistence ------------------------------------------------------------------------------
    def _fitted_arrays(self):
        return {"z_mean": self.z_mean_, "z_std": self.z_std_, "x_mean": self.x_mean_, "x_std": self.x_std_,
                "basis": self.basis_, "singular_values": self.singular_values_, "history": self.history_,
                "selected": np.array([self.selected_["epoch"], self.selected_["weights"] == "raw"], dtype=np.int64),
                "epoch_cpu_s": np.asarray(self.epoch_cpu_s_, dtype=float),
                "stopped_early": np.array(bool(self.stopped_early_)),
                "train_precision": np.array(self.train_precision_used_)}

    def _save_extra(self, directory: Path):
        torch = _torch()
        torch.save(self.net_.state_dict(), directory / "weights.pt")

    def _restore(self, arrays, directory: Path):
        torch = _torch()
        self.z_mean_, self.z_std_ = arrays["z_mean"], arrays["z_std"]
        self.x_mean_, self.x_std_ = arrays["x_mean"], arrays["x_std"]
        self.basis_, self.singular_values_ = arrays["basis"], arrays["singular_values"]
        self.history_ = arrays["history"]
        # fits saved before the CPU time and the stopping reason were recorded: unknown (NaN), not stopped
        self.epoch_cpu_s_ = arrays.get("epoch_cpu_s", np.full(len(self.history_), np.nan))
        self.stopped_early_ = bool(arrays["stopped_early"]) if "stopped_early" in arrays else False
        epoch, raw = (int(v) for v in arrays["selected"])
        self.selected_ = {"epoch": epoch, "weights": "raw" if raw else "average"}
        self.train_precision_used_ = str(arrays["train_precision"]) if "train_precision" in arrays else "unknown"
        self.rank_ = self.basis_.shape[1]
        net = _build_net(len(self.z_mean_), self.rank_, self._lags, self.hidden_size, self.num_layers,
                         tuple(self.decoder_sizes), self.dropout, self.recurrent)
        net.load_state_dict(torch.load(directory / "weights.pt", weights_only=True))
        net.eval()
        self.net_ = net


class _Training:
    """One SHRED/SDN training run, resumable epoch by epoch (see :meth:`SHRED.start_training`).

    Holds the network, the optimiser, the weight average, the random streams, the best weights
    so far and the early-stopping count; :meth:`advance` runs epochs, :meth:`finish` puts the
    best weights into the estimator and drops the training tensors."""

    def __init__(self, est: SHRED, train, val, seed: int):
        torch = _torch()
        self.est = est
        if est.threads:
            torch.set_num_threads(int(est.threads))
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        Z, X = np.asarray(train.Z, dtype=np.float64), np.asarray(train.X, dtype=np.float64)
        n, T, C = Z.shape
        est.z_mean_, est.z_std_ = input_scaler(Z)
        svd = fit_basis(X, est.energy)
        est.x_mean_, est.x_std_, est.basis_ = svd.x_mean, svd.x_std, svd.basis
        est.rank_, est.singular_values_ = svd.rank, svd.singular_values

        dev = self.dev = est._device()
        # "auto": bf16 autocast where the device computes it natively (1.5x faster LSTM training
        # on this project's CPUs), float32 elsewhere; inference is always float32
        # on a device without it, an explicit "bf16" was refused by check_params before anything ran
        self.bf16 = (est.train_precision == "bf16") or (est.train_precision == "auto" and _native_bf16(dev))
        est.train_precision_used_ = "bf16" if self.bf16 else "fp32"
        self.net = _build_net(C, est.rank_, est._lags, est.hidden_size, est.num_layers, tuple(est.decoder_sizes),
                              est.dropout, est.recurrent).to(dev)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=est.lr, weight_decay=est.weight_decay)
        self.zt = torch.from_numpy(est._prepare_inputs(Z)).to(dev)
        self.yt = torch.from_numpy(est._targets(X)).to(dev)
        self.has_val = val is not None
        if val is not None:
            self.zv = torch.from_numpy(est._prepare_inputs(val.Z)).to(dev)
            self.yv = torch.from_numpy(est._targets(val.X)).to(dev)
            nv, self.Tv = val.Z.shape[:2]
            val_idx = np.arange(nv * self.Tv)
            if est.val_windows and len(val_idx) > est.val_windows:
                val_idx = np.sort(rng.choice(len(val_idx), est.val_windows, replace=False))
            self.x_val = np.asarray(val.X, dtype=np.float64).reshape(nv * self.Tv, -1)[val_idx]  # physical units
            self.val_idx = torch.from_numpy(val_idx).to(dev)
        self.offsets = torch.arange(est._lags, device=dev)
        self.T = T
        # an exponential moving average of the weights over the optimiser's steps is validated
        # (and usually kept) beside the raw weights: the raw weights' l2rel swings by a third from
        # one epoch to the next at a steadily falling loss, the average's does not (docs/estimators.md)
        swa = torch.optim.swa_utils
        self.ema = (swa.AveragedModel(self.net, multi_avg_fn=swa.get_ema_multi_avg_fn(float(est.ema_decay)))
                    if est.ema_decay else None)
        self.scored = self.ema.module if self.ema is not None else self.net
        self.n_windows = n * T
        self.per_epoch = max(est.batch_size, int(round(est.window_fraction * self.n_windows)))
        self.steps_per_epoch = -(-self.per_epoch // est.batch_size)
        n_steps = int(est.epochs) * self.steps_per_epoch
        self.sched = (torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, T_max=n_steps)
                      if est.lr_schedule == "cosine" else None)
        self.gen = torch.Generator().manual_seed(seed)
        # the raw weights are a candidate until the average has had 5 memory lengths of
        # 1/(1 - decay) steps: after that under 1 % of it is the start of training, and the second
        # validation pass is not worth its time (0.6 s of the 4 s an A1 epoch takes on 2 cores)
        self.raw_until = 5.0 / (1.0 - float(est.ema_decay)) if self.ema is not None else 0.0
        self.best, self.best_loss, self.best_score, self.bad_epochs = None, np.inf, np.inf, 0
        self.history, self.epoch, self.stopped, self.seconds = [], 0, False, 0.0
        self.cpu_s, self.epoch_cpu_s = 0.0, []  # process CPU time of this run's epochs (not of other runs')
        self.rng_state = self._rng_state()

    def _rng_state(self):
        """torch's global random state (dropout draws from it), kept per run: the search trains
        several runs in turn, and each must draw as if it ran alone."""
        torch = _torch()
        return (torch.get_rng_state(), torch.cuda.get_rng_state_all() if self.dev.type == "cuda" else None)

    def _set_rng_state(self, state):
        torch = _torch()
        torch.set_rng_state(state[0])
        if state[1] is not None:
            torch.cuda.set_rng_state_all(state[1])

    def _forward(self, xb, model):  # a network's output in float32, under bf16 autocast when chosen
        torch = _torch()
        with torch.autocast(self.dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            return model(xb).float()

    def _batch(self, zp, y, flat_idx, T_):
        s, t = flat_idx // T_, flat_idx % T_
        windows = zp[s[:, None], t[:, None] + self.offsets]  # (B, L, C): inside one scenario by construction
        return windows, y[s, t]

    def _validate(self, model):  # (coefficient MSE, mean l2rel [%]) of a model on the validation windows
        torch = _torch()
        model.eval()
        with torch.no_grad():
            vl, coeffs = 0.0, []
            for k in range(0, len(self.val_idx), 4096):
                xb, yb = self._batch(self.zv, self.yv, self.val_idx[k:k + 4096], self.Tv)
                out = self._forward(xb, model)
                vl += float(torch.sum(torch.mean((out - yb) ** 2, dim=1)))
                coeffs.append(out.cpu().numpy())
        x_hat = self.est._decode(np.concatenate(coeffs).astype(np.float64))
        return vl / len(self.val_idx), mean_l2rel(self.x_val, x_hat)

    def advance(self, until: int) -> float:
        """Run epochs until ``until`` have run in all or early stopping ends the run; return the
        best validation score so far (inf without validation data)."""
        torch = _torch()
        est, net, ema = self.est, self.net, self.ema
        t0, cpu0 = time.perf_counter(), time.process_time()
        self._set_rng_state(self.rng_state)
        while self.epoch < until and not self.stopped:
            epoch = self.epoch
            self.epoch += 1
            net.train()
            pick = torch.randperm(self.n_windows, generator=self.gen)[:self.per_epoch].to(self.dev)
            total = 0.0
            for k in range(0, self.per_epoch, est.batch_size):
                xb, yb = self._batch(self.zt, self.yt, pick[k:k + est.batch_size], self.T)
                loss = torch.mean((self._forward(xb, net) - yb) ** 2)
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
                if ema is not None:
                    ema.update_parameters(net)
                if self.sched is not None:
                    self.sched.step()
                total += loss.item() * len(xb)
            train_loss = total / self.per_epoch
            if not self.has_val:
                self.history.append((epoch, train_loss, np.nan, np.nan, np.nan, np.nan))
                self.epoch_cpu_s.append(self.cpu_s + time.process_time() - cpu0)
                self.best = copy.deepcopy(self.scored.state_dict())
                est.selected_ = {"epoch": epoch, "weights": "average" if ema is not None else "raw"}
                continue
            # candidates: the averaged weights and, early on, the raw ones too (the average lags
            # behind in a short training: a few hundred steps leave it near the first weights)
            steps = (epoch + 1) * self.steps_per_epoch  # taken so far
            scores = [self._validate(self.scored)] + ([self._validate(net)] if steps <= self.raw_until else [])
            val_loss, val_l2rel = scores[0]
            raw = scores[1] if len(scores) > 1 else (np.nan, np.nan)
            self.history.append((epoch, train_loss, val_loss, val_l2rel, *raw))
            self.epoch_cpu_s.append(self.cpu_s + time.process_time() - cpu0)
            for name, model, (c_loss, c_l2rel) in zip(("average", "raw"), (self.scored, net), scores):
                score = c_l2rel if est.select_on == "l2rel" else c_loss
                if score < self.best_score - 1e-12:  # the weights kept: a copy, not a reference to the live tensors
                    self.best_score = score
                    self.best = {k: v.detach().clone() for k, v in model.state_dict().items()}
                    est.selected_ = {"epoch": epoch, "weights": name if ema is not None else "raw"}
            if val_loss < self.best_loss - 1e-12:  # the loss, smooth where the l2rel is not, says when to stop
                self.best_loss, self.bad_epochs = val_loss, 0
            else:
                self.bad_epochs += 1
                if self.bad_epochs >= est._patience:
                    self.stopped = True
        self.rng_state = self._rng_state()
        self.seconds += time.perf_counter() - t0
        self.cpu_s += time.process_time() - cpu0
        return float(self.best_score)

    def finish(self) -> None:
        est = self.est
        self.scored.load_state_dict(self.best)  # the averaged model's module and the raw net: one architecture
        self.scored.eval()
        est.net_ = self.scored.to("cpu")
        est.history_ = np.array(self.history, dtype=float)
        est.fit_seconds_ = self.seconds
        est.epoch_cpu_s_ = np.array(self.epoch_cpu_s, dtype=float)
        est.stopped_early_ = bool(self.stopped)
        est.__dict__.pop("_training", None)  # the training tensors and optimiser go with it


class SDN(SHRED):
    """Shallow decoder network (Erichson et al.): SHRED's decoder fed only the current PMU frame."""

    name = "sdn"
    recurrent = False


def __getattr__(name):  # lets pickle find the torch module class in a fresh process
    if name == "ShallowRecurrentDecoder":
        return _net_class()
    raise AttributeError(name)
