"""Streams advanced in lockstep: the filters of many scenarios one frame at a time, their model
evaluations batched into one call per kind.

A model-based filter writes one frame of its step as a generator, its *frame*: it yields each model
evaluation it needs as a request ``(process, name, *args)``, ``name`` one of :data:`SERVED`
(functions of :class:`dsebench.estimators.grid_process.GridProcess`), receives the answer, and
returns the step's result. Two drivers run frames:

- :func:`run_frame` answers one frame's requests one by one with the frame's own process: the
  streaming ``step``;
- :func:`run_frames` advances the frames of many streams together. Each round it takes every
  waiting stream's request and serves all requests of one name in batched model calls
  (:class:`ProcessBatch`), each group of rows in its own stream's topology; streams that ask
  for different things (one is disturbed and skips its update, one has an event inside the
  frame) are served apart in the same round.

Both evaluate the same functions on the same states; only the products are batched, so the
estimates agree to rounding (``tests/test_lockstep.py``). An exception raised by a model call
reaches the one frame that asked, as in the streaming step.
"""

from __future__ import annotations

import numpy as np

#: the process functions a frame may request
SERVED = ("propagate", "propagate_linearized", "propagate_held", "measure", "jacobian_measure", "network")
#: the most batch rows of one model call: the gain is in gathering the streams' one-row calls (the
#: EKF's mean, the outputs); calls of many rows already cost the same per row, and beyond a few
#: hundred rows their temporaries fall out of cache (the UKF at 2048 rows was slower than alone)
MAX_ROWS = 640


def run_frame(frame):
    """Run one frame, answering each request with its own process; returns the frame's result."""
    answer, error = None, None
    while True:
        try:
            request = frame.send(answer) if error is None else frame.throw(error)
        except StopIteration as stop:
            return stop.value
        proc, name, *args = request
        try:
            answer, error = getattr(proc, name)(*args), None
        except Exception as exc:  # noqa: BLE001 -- handed to the frame, which raises or handles it
            answer, error = None, exc


def run_frames(frames, batch: ProcessBatch | None = None) -> list:
    """Run the frames of several streams together (one frame each); returns their results in order."""
    batch = ProcessBatch() if batch is None else batch
    results = [None] * len(frames)
    waiting = {}

    def advance(i, answer=None, error=None):
        try:
            waiting[i] = frames[i].send(answer) if error is None else frames[i].throw(error)
        except StopIteration as stop:
            results[i] = stop.value

    for i in range(len(frames)):
        advance(i)
    while waiting:
        requests, by_name = dict(waiting), {}
        waiting.clear()
        for i, req in requests.items():
            by_name.setdefault(req[1], []).append(i)
        for name, ids in by_name.items():
            for i, (answer, error) in zip(ids, batch.serve(name, [requests[i] for i in ids])):
                advance(i, answer, error)
    return results


def _one(request):
    proc, name, *args = request
    try:
        return getattr(proc, name)(*args), None
    except Exception as exc:  # noqa: BLE001 -- handed to the frame that asked
        return None, exc


class ProcessBatch:
    """The batched form of :data:`SERVED` over the processes of one cell's streams (one model, one
    layout). Groups of requests with the same shape and sub-steps share one model call of at most
    :data:`MAX_ROWS` rows, each stream's rows in its own topology (``GridProcess.grouped``); the
    grouped contexts are kept for the next frames, since a stream's topologies do not change."""

    def __init__(self, max_rows: int = MAX_ROWS):
        self.max_rows = int(max_rows)
        self._grouped = {}

    def serve(self, name, requests) -> list:
        """(answer, exception) for each request ``(proc, name, *args)`` of one name."""
        if name not in SERVED:
            raise ValueError(f"no batched process function {name!r} (one of {', '.join(SERVED)})")
        if len(requests) == 1 or not requests[0][0].m._linear_loads:
            # one stream, or ZIP loads (their fixed-point network solve stops on the whole batch's
            # convergence, which would change each stream's numbers): each alone
            return [_one(r) for r in requests]
        out = [None] * len(requests)
        groups = {}
        for j, req in enumerate(requests):
            groups.setdefault(self._key(name, req), []).append(j)
        for key, ids in groups.items():
            if key is None:  # served alone (an event inside an EKF frame)
                for j in ids:
                    out[j] = _one(requests[j])
                continue
            per_call = max(1, self.max_rows // key[0])
            for start in range(0, len(ids), per_call):
                part = ids[start:start + per_call]
                try:
                    answers = getattr(self, "_" + name)([requests[j] for j in part])
                    results = [(a, None) for a in answers]
                except Exception:  # noqa: BLE001 -- find which stream's call fails, and hand it only that
                    results = [_one(requests[j]) for j in part]
                for j, r in zip(part, results):
                    out[j] = r
        return out

    # ---- grouping ----------------------------------------------------------------------------
    @staticmethod
    def _key(name, req):
        """Requests with one key are served by one call: (rows per stream, the sub-steps' lengths, ...)."""
        proc, _, y, *times = req
        rows = 1 if y.ndim == 1 else y.shape[0]
        if name == "propagate":
            return rows, tuple(h for _, h in proc._substeps(*times))
        if name == "propagate_linearized":
            subs, one_jacobian = proc.frame_plan(*times)
            return (proc._jac[1].shape[0] + 1, tuple(h for _, h in subs)) if one_jacobian else None
        if name == "jacobian_measure":
            return len(proc.h_cols) + 1, times[0]
        if name == "propagate_held":  # each stream's own voltages: served alone (a disturbed frame, rare)
            return None
        return rows, times[0]

    def _group(self, procs, ctxs, rows):
        """The grouped (process, context) of ``rows`` rows per stream in the contexts ``ctxs``."""
        key = (tuple(id(c) for c in ctxs), rows)
        if key not in self._grouped:
            # the contexts are the streams' own, alive while their processes are: ids stay unique
            self._grouped[key] = (procs[0].grouped(procs, ctxs, rows), ctxs)
        return self._grouped[key][0]

    @staticmethod
    def _split(a, rows):
        return [a[i * rows:(i + 1) * rows] for i in range(len(a) // rows)]

    # ---- the batched functions (requests of one key) ----------------------------------------------
    def _measure(self, reqs):
        procs = [r[0] for r in reqs]
        ys, t = [r[2] for r in reqs], reqs[0][3]
        vp, ctx = self._group(procs, [p.ctx_before(t) for p in procs], len(ys[0]))
        return self._split(vp.measure_in(np.concatenate(ys), ctx), len(ys[0]))

    def _network(self, reqs):
        procs = [r[0] for r in reqs]
        xs, t = [r[2] for r in reqs], reqs[0][3]
        vp, ctx = self._group(procs, [p.ctx_before(t) for p in procs], len(xs[0]))
        return self._split(vp.m.network(np.concatenate(xs), ctx), len(xs[0]))

    def _rk4_all(self, procs, y, subs_each, rows):
        """Every stream's RK4 sub-steps (the same lengths), rows (S rows, n) together."""
        for j, (_, h) in enumerate(subs_each[0]):
            vp, ctx = self._group(procs, [subs[j][0] for subs in subs_each], rows)
            y = vp._rk4(y, ctx, h)
        return y

    def _propagate(self, reqs):
        procs = [r[0] for r in reqs]
        ys, (t0, t1) = [np.asarray(r[2], dtype=float) for r in reqs], reqs[0][3:5]
        subs_each = [p._substeps(t0, t1) for p in procs]
        return self._split(self._rk4_all(procs, np.concatenate(ys), subs_each, len(ys[0])), len(ys[0]))

    def _propagate_linearized(self, reqs):
        """GridProcess.propagate_linearized of frames without an event: the Jacobians' rows of every
        stream in one call, each A assembled and its Phi formed per stream, the means together."""
        procs = [r[0] for r in reqs]
        ys, (t0, t1) = [np.asarray(r[2], dtype=float) for r in reqs], reqs[0][3:5]
        plans = [p.frame_plan(t0, t1)[0] for p in procs]
        rows = [p.jacobian_rows(y) for p, y in zip(procs, ys)]
        vp, ctx = self._group(procs, [subs[0][0] for subs in plans], len(rows[0][0]))
        f = self._split(vp.rhs(np.concatenate([r for r, _ in rows]), ctx), len(rows[0][0]))
        F = [np.linalg.matrix_power(p._phi(p.jacobian_from(y, fi, eps, subs[0][0]), subs[0][1]), len(subs))
             for p, y, fi, (_, eps), subs in zip(procs, ys, f, rows, plans)]
        y1 = self._rk4_all(procs, np.stack(ys), plans, 1)
        return list(zip(y1, F))

    def _jacobian_measure(self, reqs):
        procs = [r[0] for r in reqs]
        ys, t = [r[2] for r in reqs], reqs[0][3]
        rows = [p.measure_jacobian_rows(y) for p, y in zip(procs, ys)]
        vp, ctx = self._group(procs, [p.ctx_before(t) for p in procs], len(rows[0][0]))
        h = self._split(vp.measure_in(np.concatenate([r for r, _ in rows]), ctx), len(rows[0][0]))
        return [p.measure_jacobian_from(y, hi, eps) for p, y, hi, (_, eps) in zip(procs, ys, h, rows)]
