"""Does the DAE estimator gain from branch-current channels? An experiment, not a board.

The DAE estimator of the realistic suite (``dae``, fitted as the runner fits it: design model, its
R, Q, P0 and balance noise) is run on the first test scenarios of the real grid's world (a grid 5 %
off the design model, only the breaker operations told, C37.118 PMU errors) twice, on the same
scenarios and the same V, theta, f measurements:

- as it is (V, theta, f per PMU);
- given, besides, the magnitude and angle of the current leaving each PMU bus into each of its
  branches (``grid_models/currents.py``: the true phasors on the world's grid, with C37.118
  errors), as PMU rows of its Gauss-Newton update: |I| and angle(I) of I = Yff u_from + Yft u_to,
  the branch's two-port on its bus-voltage states u, with analytic derivatives, noise the C37.118
  sigma at the design model's operating-point current. A line open in the topology it is told of
  reads NaN and is left out as a lost channel is. While a fault it is not told of is on the line,
  that line's terminal currents are not the two-port's; nothing down-weights them (the Huber
  weights are on the balance rows);
- the same with those channels rejected as bad data (``RejectingCurrentDAE``: a current residual
  above 5 sigma after the frame's update leaves that channel out of another solve, for up to
  ``--rounds`` rounds, default 1).

The second form is a subclass in this script (``CurrentDAE``), the polar channels of this
experiment with no weights on them; the harness's channel option (``channels = "vtfi"``, rectangular
channels, Huber-weighted in the DAE estimator) came after it (docs/kalman.md, "Observability and
failures"). With every current NaN it reproduces the first form bit for bit
(checked on the first three scenarios of each run).

    python bench/analysis/dae_currents.py [--layouts A4,A8] [--scenarios 12] [--rounds 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from dsebench.bench import runner
from dsebench.bench.metrics import noise_floor, recovery, summary
from dsebench.bench.suite import load_suite
from dsebench.estimators.dae import DAE
from dsebench.estimators.events import EventInfo
from dsebench.estimators.grid_process import _wrap_deg
from dsebench.grid_models import currents


class CurrentDAE(DAE):
    """The fitted DAE estimator given, after its V, theta, f channels (3k), 2c current channels
    [|I| p.u., angle deg] per branch terminal of ``rows`` (:func:`currents.branches_at`)."""

    @classmethod
    def from_fitted(cls, est: DAE, rows) -> "CurrentDAE":
        new = cls.__new__(cls)
        new.__dict__.update(est.__dict__)
        m = est.filter_model_
        new.m3_ = 3 * len(est.layout_)
        new.rows_ = rows
        ports = [currents._two_port(m, name) for _, name, _ in rows]
        ends = [r[2] for r in rows]
        new.i_pos_ = np.array([(p[0], p[1]) for p in ports])  # (from, to) bus positions
        new.i_coef_ = np.array([(p[2], p[3]) if e == "from" else (p[4], p[5]) for p, e in zip(ports, ends)])
        op = m.operating_point()
        i0 = currents.pi_currents(m, rows, op.v0[None])[0]
        s_mag, s_ang = currents.c37_118_current_sigma(i0)
        r_i = np.empty(2 * len(rows))
        r_i[0::2], r_i[1::2] = s_mag, s_ang
        new.r_ = np.concatenate([est.r_, r_i])
        new.problem_ = dataclasses.replace(est.problem_, channels=est.problem_.channels
                                           + tuple(currents.channel_names(rows)))
        return new

    # the V, theta, f parts see only the first 3k channels
    def _usable_channels(self, z):
        keep_v = super()._usable_channels(z[: self.m3_])
        keep_i = self.m3_ + np.flatnonzero(np.isfinite(z[self.m3_:]))
        return np.concatenate([keep_v, keep_i])

    def _align_angles(self, proc, y, z):
        return (yield from super()._align_angles(proc, y, z[: self.m3_]))

    def _chi2_disturbed(self, st, proc, z, t):
        keep = super()._usable_channels(z[: self.m3_])
        if not keep.size:
            return False
        from dsebench.estimators.kalman_core import cho_nis

        _, _, res, _, _, S = yield from self._linearised_innovation(st, proc, z[: self.m3_], keep, t)
        return self._is_disturbed(st, cho_nis(res[keep], S)[0], keep.size)

    def _start(self, proc, s_pr, z, keep):
        return super()._start(proc, s_pr, z[: self.m3_], keep[keep < self.m3_])

    def _currents(self, v):
        f, t = self.i_pos_[:, 0], self.i_pos_[:, 1]
        return self.i_coef_[:, 0] * v[f] + self.i_coef_[:, 1] * v[t]

    def _pmu_h(self, proc, y, v, seg):
        i = self._currents(v)
        h_i = np.empty(2 * len(i))
        h_i[0::2], h_i[1::2] = np.abs(i), np.angle(i, deg=True)
        return np.concatenate([super()._pmu_h(proc, y, v, seg), h_i])

    def residuals(self, st, proc, s, z, keep, t):
        r, g = super().residuals(st, proc, s, z, keep, t)  # wraps the theta rows (keep % 3 == 1 below 3k)
        mp = keep.size
        kv = keep < self.m3_
        # the base wrapped keep % 3 == 1 everywhere: undo that on the current rows, wrap their angles
        n, nb = proc.n, self.filter_model_.n_bus
        h = self._pmu_h(proc, s[:n], s[n:n + nb] + 1j * s[n + nb:], proc.segment_before(t))[keep]
        r_pmu = z[keep] - h
        r_pmu[kv & ((keep % 3) == 1)] = _wrap_deg(r_pmu[kv & ((keep % 3) == 1)])
        ang = ~kv & (((keep - self.m3_) % 2) == 1)
        r_pmu[ang] = _wrap_deg(r_pmu[ang])
        r[:mp] = r_pmu
        return r, g

    def _pmu_triplets(self, proc, v, keep, seg):
        kv = keep[keep < self.m3_]
        rows, cols, vals = super()._pmu_triplets(proc, v, kv, seg)  # rows numbered 0..len(kv)-1, as keep's head
        n, nb = proc.n, self.filter_model_.n_bus
        i = self._currents(v)
        a2 = np.maximum(np.abs(i) ** 2, 1e-300)
        a = np.sqrt(a2)
        f, t = self.i_pos_[:, 0], self.i_pos_[:, 1]
        extra_r, extra_c, extra_v = [], [], []
        for q in range(len(i)):
            for pos, coef in ((f[q], self.i_coef_[q, 0]), (t[q], self.i_coef_[q, 1])):
                for col, d in ((n + pos, coef), (n + nb + pos, 1j * coef)):  # dI / d Re u, d Im u
                    w = np.conj(i[q]) * d
                    extra_r += [self.m3_ + 2 * q, self.m3_ + 2 * q + 1]
                    extra_c += [col, col]
                    extra_v += [w.real / a[q], np.rad2deg(w.imag / a2[q])]
        extra_r, extra_c, extra_v = np.array(extra_r), np.array(extra_c), np.array(extra_v)
        new = np.full(self.m3_ + 2 * len(i), -1)
        new[keep] = np.arange(keep.size)
        ok = new[extra_r] >= 0
        return (np.concatenate([rows, new[extra_r[ok]]]), np.concatenate([cols, extra_c[ok]]),
                np.concatenate([vals, extra_v[ok]]))


class RejectingCurrentDAE(CurrentDAE):
    """:class:`CurrentDAE` with bad-data rejection on the current rows: after a frame's update, a current
    channel whose residual exceeds ``REJECT`` of its noise sigma is left out and the frame is solved
    again from the same prior (the largest-normalised-residual idea of static state estimation).
    Only a line the model's network does not describe, a fault nobody told of on a line at the PMU
    bus, gives such residuals: the worlds perturb machines and loads, not lines."""

    REJECT = 5.0
    ROUNDS = 1  # --rounds

    def _update(self, st, proc, z, v_prior, t, freeze_machines=False):
        post = super()._update(st, proc, z, v_prior, t, freeze_machines)
        for _ in range(self.ROUNDS):  # a gross error pulls the first solve towards it: reject, solve, look again
            keep = self._usable_channels(z)
            cur = keep[keep >= self.m3_]
            if not cur.size:
                break
            r, _ = self.residuals(st, proc, np.concatenate([post[0], post[2]]), z, keep, t)
            rho = np.abs(r[: keep.size][keep >= self.m3_]) / self.r_[cur]
            if not np.any(rho > self.REJECT):
                break
            z = z.copy()
            z[cur[rho > self.REJECT]] = np.nan
            st["rejected"] = st.get("rejected", 0) + int(np.sum(rho > self.REJECT))
            post = super()._update(st, proc, z, v_prior, t, freeze_machines)
        return post


def score(X, X_hat, variables, kinds, channels, clear_frame, dt):
    s = summary(X, X_hat, variables, kinds, measured=channels)
    rec = recovery(X, X_hat, clear_frame, dt, floor=noise_floor(kinds, "c37.118", 60.0))
    per = np.array([summary(X[i:i + 1], X_hat[i:i + 1], variables, kinds, measured=channels)["l2rel"]
                    for i in range(len(X))])
    return s["l2rel"], s["l2rel_V"], int(rec["lost_track"]), per


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--layouts", default="A4,A8")
    p.add_argument("--scenarios", type=int, default=12)
    p.add_argument("--rounds", type=int, default=1, help="bad-data rejection rounds per frame (default 1)")
    args = p.parse_args(argv)
    RejectingCurrentDAE.ROUNDS = args.rounds
    suite = load_suite("realistic")
    print(f"mismatch 0.05, breakers told, C37.118 PMUs, the first {args.scenarios} test scenarios, {args.rounds} "
          "rejection round(s); mean ℓ2,rel %\n")
    print("| layout | PMUs | current channels | DAE (V, θ, f) | + currents | + currents, rejecting | V class (three) | "
          "lost tracks (three) | better than V, θ, f (two) | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for layout in args.layouts.split(","):
        cell = next(c for c in suite.cells() if c.estimator.name == "dae" and c.layout == layout
                    and c.mismatch == 0.05 and c.events == "breakers" and c.simulator == "dsebench")
        with tempfile.TemporaryDirectory() as tmp:
            st = runner._fitted(cell, suite.dataset, suite.evaluation, Path(tmp), {})
        ds, est, problem, buses = st["ds"], st["est"], st["problem"], st["buses"]
        test_idx = ds.split_index("test")[: args.scenarios]
        X, Z, world, ok = runner.world_test_data(ds, 0.05, 0, test_idx, buses, st["pmu"], f_nominal_hz=60.0)
        pos = {int(s): j for j, s in enumerate(world.index)}
        I, rows = currents.dataset_currents(ds, buses, index=[pos[int(s)] for s in test_idx], world=world)
        Z_i = currents.measure_currents(I, seed=0)
        scen = ds.scenario_list()
        told = [EventInfo.from_scenario(scen[i], "breakers", delay_frames=0, dt=problem.dt) for i in test_idx]
        cest = CurrentDAE.from_fitted(est, rows)
        t0 = time.perf_counter()
        base = est.run_streams(Z, told).X
        k = min(3, len(test_idx))  # the check on a few streams: with no current channel the subclass is the DAE
        same = cest.run_streams(np.concatenate([Z[:k], np.full_like(Z_i[:k], np.nan)], axis=2), told[:k]).X
        assert np.array_equal(base[:k], same, equal_nan=True), "with no current channel the subclass must be the DAE"
        Z_all = np.concatenate([Z, Z_i], axis=2)
        with_i = cest.run_streams(Z_all, told).X
        rejecting = RejectingCurrentDAE.from_fitted(est, rows).run_streams(Z_all, told).X
        secs = time.perf_counter() - t0
        kinds = list(ds.variables["kind"])
        clear = np.array([int(np.floor(scen[i].t_clear / problem.dt + 1e-9)) + 1 for i in test_idx])
        a, b, c = (score(X, x, problem.variables, kinds, problem.channels, clear, problem.dt)
                   for x in (base, with_i, rejecting))
        n = len(test_idx)
        print(f"| {layout} | {len(buses)} | {2 * len(rows)} | {a[0]:.3f} | {b[0]:.3f} | {c[0]:.3f} | "
              f"{a[1]:.3f} / {b[1]:.3f} / {c[1]:.3f} | {a[2]} / {b[2]} / {c[2]} | "
              f"{int(np.sum(b[3] < a[3]))} / {int(np.sum(c[3] < a[3]))} of {n} | {secs:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
