"""Benchmark: where a SHRED (or SDN) training epoch's time goes, and what larger batches buy.

    python bench/perf/shred_training.py                       # A1 and A8, batch 256, 1024, 4096
    python bench/perf/shred_training.py --only A1 --batch 256,1024 --epochs 3 --threads 1

On the paper dataset's training split, one fit is started as the harness starts it (the same
windows, scalers and network), then ``--epochs`` epochs are run by hand with a timer around each
part of a training step: building the batch of lag windows (a gather), the forward pass, the
backward pass, the optimiser step with the weight average's update, and the epoch's validation
pass(es). It prints the milliseconds per epoch of each part, the epoch's total and its ratio to
batch 256 (the default), with the CPU and the torch thread count. Run it with nothing else on the
machine: a second job on the other core inflates every figure.

The validation loss after the timed epochs is printed too, but a few epochs say nothing about
convergence: the learning curves on the boards do (docs/estimators.md).
"""

from __future__ import annotations

import argparse
import platform
import time



def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def profile(case: str, estimator: str, batch: int, epochs: int, seed: int = 0) -> dict:
    import torch

    from shred import _data  # bench/perf/shred.py: the same data the accuracy benchmark trains on

    from dsebench.estimators.registry import make_estimator

    problem, data, _ = _data(case, seed)
    lr = 1e-3 * (batch / 256) ** 0.5  # the square-root scaling rule for Adam
    est = make_estimator(estimator, batch_size=batch, lr=lr, epochs=epochs, train_precision="fp32")
    est.start_training(problem, data["train"], data["val"], seed=seed)
    tr = est._training
    parts = dict(gather=0.0, forward=0.0, backward=0.0, step=0.0, validate=0.0)
    clock = time.perf_counter
    for _ in range(epochs):
        tr.net.train()
        pick = torch.randperm(tr.n_windows, generator=tr.gen)[:tr.per_epoch]
        for k in range(0, tr.per_epoch, batch):
            t0 = clock()
            xb, yb = tr._batch(tr.zt, tr.yt, pick[k:k + batch], tr.T)
            t1 = clock()
            loss = torch.mean((tr._forward(xb, tr.net) - yb) ** 2)
            t2 = clock()
            tr.opt.zero_grad()
            loss.backward()
            t3 = clock()
            tr.opt.step()
            if tr.ema is not None:
                tr.ema.update_parameters(tr.net)
            t4 = clock()
            parts["gather"] += t1 - t0
            parts["forward"] += t2 - t1
            parts["backward"] += t3 - t2
            parts["step"] += t4 - t3
        t0 = clock()
        val_loss, val_l2rel = tr._validate(tr.scored)
        parts["validate"] += clock() - t0
    per_epoch = {k: 1e3 * v / epochs for k, v in parts.items()}
    return {"case": case, "estimator": estimator, "batch": batch, "lr": lr, "steps_per_epoch": tr.steps_per_epoch,
            **{f"{k}_ms": v for k, v in per_epoch.items()}, "epoch_ms": sum(per_epoch.values()),
            "val_loss": val_loss, "val_l2rel": val_l2rel}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="A1,A8", help="comma-separated layouts")
    ap.add_argument("--estimator", default="shred")
    ap.add_argument("--batch", default="256,1024,4096", help="comma-separated batch sizes")
    ap.add_argument("--epochs", type=int, default=3, help="timed epochs per setting")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the suites' -j 2 gives each worker 1)")
    args = ap.parse_args(argv)
    import torch
    from tabulate import tabulate

    torch.set_num_threads(args.threads)
    rows = []
    for case in args.only.split(","):
        base = None
        for b in (int(v) for v in args.batch.split(",")):
            r = profile(case, args.estimator, b, args.epochs)
            base = base or r["epoch_ms"]
            r["ratio"] = base / r["epoch_ms"]
            rows.append(r)
            print(f"{case} batch {b}: {r['epoch_ms']:.0f} ms/epoch", flush=True)
    cols = ["case", "batch", "steps_per_epoch", "gather_ms", "forward_ms", "backward_ms", "step_ms", "validate_ms",
            "epoch_ms", "ratio"]
    print(f"\n{args.estimator}, {_cpu_name()}, torch {torch.__version__}, {args.threads} thread(s), float32, "
          f"{args.epochs} epochs per row (ms per epoch; ratio: batch {args.batch.split(',')[0]}'s epoch time over "
          "this row's)\n")
    print(tabulate([[r[c] for c in cols] for r in rows], headers=cols, tablefmt="github", floatfmt=".1f"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
