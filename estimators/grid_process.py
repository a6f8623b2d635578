"""The Kalman filters' process model and noise tables, on the grid model's equations.

:class:`GridProcess` is the filter's view of a :class:`dsebench.grid_models.dynamics.GridModel`:
the states plus one PMU-lag state per PMU bus, integrated frame to frame with RK4 sub-steps
through the topologies the filter is told of, with its Jacobians (``docs/kalman.md``). The base
tables of process noise (``Q_BASE``), initial spread (``P0_BASE``) and PMU accuracy floor
(``R_FLOOR``) live beside it. Its own module because both the filters
(:mod:`dsebench.estimators.kalman`) and the observability analysis
(:mod:`dsebench.estimators.observability`) build on it.
"""

from __future__ import annotations

import copy

import numpy as np

from dsebench.grid_models.dynamics import GridModel, Topology, apply_map

from .events import as_event_info

EPS_T = 1e-9
#: process noise per frame, per kind of state (rad or p.u.)
Q_BASE = {"delta": 6e-4, "omega": 6e-5, "psifd": 6e-4, "psi1d": 6e-4, "psi1q": 6e-4, "psi2q": 6e-4,
          "vr": 6e-3, "efd": 6e-4, "xf": 6e-4, "vm": 6e-4, "p1": 6e-4, "x2": 6e-4, "lag": 3e-5,
          # the other exciters' and governors' states, at the level of their IEEET1/TGOV1 counterparts
          # (regulator outputs as vr, field voltages, transducers, lead-lags and feedbacks as efd, valves as p1)
          "ll": 6e-4, "sexs_ll": 6e-4, "sexs_efd": 6e-4, "st1_vm": 6e-4, "st1_ll": 6e-4, "st1_va": 6e-3,
          "st1_xf": 6e-4, "st3_vc": 6e-4, "st3_ll": 6e-4, "st3_vr": 6e-3, "st3_vm": 6e-4,
          "g1_ll": 6e-4, "g1_gv": 6e-4, "g1_x4": 6e-4, "g1_x5": 6e-4, "g1_x6": 6e-4, "g1_x7": 6e-4}
#: initial standard deviation per kind of state
P0_BASE = {"delta": 0.01, "omega": 1e-4, "psifd": 0.01, "psi1d": 0.01, "psi1q": 0.01, "psi2q": 0.01,
           "vr": 0.1, "efd": 0.01, "xf": 0.01, "vm": 0.01, "p1": 0.01, "x2": 0.01, "lag": 0.01,
           # the other exciters' and governors' states, as their IEEET1/TGOV1 counterparts (see Q_BASE)
           "ll": 0.01, "sexs_ll": 0.01, "sexs_efd": 0.01, "st1_vm": 0.01, "st1_ll": 0.01, "st1_va": 0.1,
           "st1_xf": 0.01, "st3_vc": 0.01, "st3_ll": 0.01, "st3_vr": 0.1, "st3_vm": 0.01,
           "g1_ll": 0.01, "g1_gv": 0.01, "g1_x4": 0.01, "g1_x5": 0.01, "g1_x6": 0.01, "g1_x7": 0.01}
#: PMU accuracy floor per channel kind (V p.u., theta deg, f p.u.; a current component p.u., as V)
R_FLOOR = {"V": 1e-3, "theta": 0.05, "f": 1e-4, "Ire": 1e-3, "Iim": 1e-3}

# angles to [-180, 180] degrees / [-pi, pi] rad: a - period * round(a / period), four times faster than
# the modulo form (a + 180) % 360 - 180 on the UKF's (2n + 1, k) arrays, and equal to it but at +-180
def _wrap_deg(a):
    a = np.asarray(a)
    return a - 360.0 * np.round(a / 360.0)


def _wrap_rad(a):
    a = np.asarray(a)
    return a - (2 * np.pi) * np.round(a / (2 * np.pi))


class GridProcess:
    """The filter's process and measurement functions for one scenario (batched over rows of y)."""

    def __init__(self, model: GridModel, layout, dt, substeps, pmu_tf, events=None, currents=()):
        """``events``: the :class:`dsebench.estimators.events.EventInfo` the filter is told (None: no event,
        the intact configuration); the filter models exactly the topologies it lists. ``currents``:
        the ``(bus, branch, end)`` of each current channel pair the PMUs report after their V,
        theta, f (:func:`dsebench.grid_models.currents.rows_of_channels`; none by default)."""
        events = as_event_info(events)
        self.m = model
        self.op = model.operating_point(events.outages if events is not None else ())
        segs = events.segments() if events is not None else [(0.0, Topology())]
        self.seg_t = np.array([t for t, _ in segs])
        self.topologies = [topo for _, topo in segs]
        self.ctx = [model.context([(self.op, topo)]) for _, topo in segs]
        self.cols = np.array([model.bus_pos[int(b)] for b in layout])
        # the rows of the network map at the PMU buses, per topology: V_pmu = E'' @ m_pmu.T
        self.m_pmu = {id(c): c.m_bus[0][self.cols].T.copy() for c in self.ctx}
        # the current channels: I = Yc V_bus in each topology (the configuration's outages included),
        # so I = E'' @ m_cur with m_cur = (Yc m_bus)^T (n_gen, c), as V_pmu = E'' @ m_pmu
        self.currents = list(currents)
        self.m3 = 3 * len(self.cols)  # the V, theta, f channels come first; the currents' 2c follow
        self.n_meas = self.m3 + 2 * len(self.currents)
        self.y_cur, self.m_cur = {}, {}
        if self.currents:
            from dsebench.grid_models.currents import terminal_admittance

            for c, topo in zip(self.ctx, self.topologies):
                yc = terminal_admittance(model, self.currents, topo, self.op.outages)
                self.y_cur[id(c)] = yc
                self.m_cur[id(c)] = (yc @ c.m_bus[0]).T.copy()
        self.nx = model.n_states
        self.n = self.nx + len(self.cols)
        # the states the measurements depend on (through E'' and the lag): H's non-zero columns
        emf_states = np.concatenate([np.arange(self.nx)[model.sl[k]]
                                     for k in ("delta", "psifd", "psi1d", "psi1q", "psi2q")])
        self.h_cols = np.concatenate([np.sort(emf_states), np.arange(self.nx, self.n)])
        self.dt, self.substeps, self.tf = dt, int(substeps), pmu_tf
        self._jacobian_plan()

    def _jacobian_plan(self):
        """Which columns of A = d rhs / dy one perturbed row of the Jacobian's batch carries.

        A local state (the model's ``local_groups``: speeds, exciter and governor states) reaches
        only its own machine's rows, and a lag state only its own rate: one row perturbs a whole
        group, one state per machine, and each column is read off its owner's rows. The EMF states
        reach every machine and get a row each. At npcc's 140 PMUs that is 163 rows instead of 475;
        the entries are the same numbers as one row per column, since no row sees two perturbations."""
        m, nx, n = self.m, self.nx, self.n
        groups = list(m.local_groups()) + ([np.arange(nx, n)] if n > nx else [])
        grouped = np.zeros(n, bool)
        for g in groups:
            grouped[g] = True
        singles = np.flatnonzero(~grouped)
        owner_rows: dict = {}
        for j, o in enumerate(m.state_owners):
            owner_rows.setdefault(o, []).append(j)
        batch = len(singles) + len(groups)
        pattern = np.zeros((batch, n), bool)  # which states each batch row perturbs
        pattern[np.arange(len(singles)), singles] = True
        rows, cols, src = [], [], []  # A[rows, cols] = D[src, rows] / eps[cols] for the grouped columns
        for r, g in enumerate(groups, start=len(singles)):
            pattern[r, g] = True
            for c in g:
                own = [c] if c >= nx else owner_rows[m.state_owners[c]]
                rows += own
                cols += [c] * len(own)
                src += [r] * len(own)
        self._jac = (singles, pattern, np.array(rows, int), np.array(cols, int), np.array(src, int))

    def ctx_after(self, t):
        """Topology of the interval that starts at t (events at t already applied)."""
        return self.ctx[int(np.searchsorted(self.seg_t, t + EPS_T) - 1)]

    def ctx_before(self, t):
        """Topology of the interval that ends at t (left limit: a sample at an event time is pre-event)."""
        return self.ctx[self.segment_before(t)]

    def segment_before(self, t) -> int:
        """Index (into ``topologies`` and ``ctx``) of the interval that ends at t (see :meth:`ctx_before`)."""
        return max(int(np.searchsorted(self.seg_t, t - EPS_T) - 1), 0)

    def y0(self):
        v0 = self.op.v0
        return np.concatenate([self.op.x0, np.angle(v0[self.cols])])

    def _v_pmu(self, x, ctx, emf=None):
        if ctx.z_bus is not None:  # ZIP loads: the full nonlinear network
            return self.m.network(x, ctx)[:, self.cols]
        e = self.m.emf(x, ctx)[0] if emf is None else emf[0]
        m_pmu = self.m_pmu[id(ctx)]
        if m_pmu.ndim == 2:
            return e @ m_pmu
        return apply_map(m_pmu, e)  # a grouped context (:meth:`grouped`): one map per group of rows

    def grouped(self, procs, ctxs, rows: int):
        """(process, context) that evaluate ``rows`` consecutive batch rows per group g in
        ``ctxs[g]``, a context of ``procs[g]`` (processes of one model and layout, as the streams
        of one cell): the batched form of this process's functions, equal to each process's own
        to rounding. :mod:`dsebench.estimators.lockstep` advances streams with it."""
        gctx = self.m.grouped_context(ctxs, rows)
        batch = copy.copy(self)
        # the model's (G, rows, cols) form of the maps: each process keeps its own transposed, (n_gen, k)
        batch.m_pmu = {id(gctx): np.stack([p.m_pmu[id(c)] for p, c in zip(procs, ctxs)]).transpose(0, 2, 1)}
        if self.currents:
            batch.m_cur = {id(gctx): np.stack([p.m_cur[id(c)] for p, c in zip(procs, ctxs)]).transpose(0, 2, 1)}
            batch.y_cur = {id(gctx): np.stack([p.y_cur[id(c)] for p, c in zip(procs, ctxs)])}
        return batch, gctx

    def rhs(self, y, ctx, v_bus=None):
        """dy/dt (B, n) of states y (B, n): the model's, and the PMU lags'. ``v_bus``: bus voltages
        (n_bus,) complex held in place of the network's solution (:meth:`propagate_held`)."""
        x, z = y[:, : self.nx], y[:, self.nx:]
        out = np.empty_like(y)
        vt = None if v_bus is None else v_bus[self.m.gen_bus]
        _, (_, emf) = self.m.derivative(x, ctx, return_aux=True, out=out[:, : self.nx], v_terminal=vt)
        v = self._v_pmu(x, ctx, emf) if v_bus is None else np.broadcast_to(v_bus[self.cols], (len(y), len(self.cols)))
        # the lag: Tf dz/dt = theta - z, with theta the bus angle nearest z
        out[:, self.nx:] = self.m.lag_rate(v, z, self.tf)
        return out

    def _rk4(self, y, ctx, h, v_bus=None):
        c = self.m.clamp
        k1 = self.rhs(y, ctx, v_bus)
        k2 = self.rhs(c(y + 0.5 * h * k1), ctx, v_bus)
        k3 = self.rhs(c(y + 0.5 * h * k2), ctx, v_bus)
        k4 = self.rhs(c(y + h * k3), ctx, v_bus)
        return c(y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))

    def _substeps(self, t0, t1):
        """(ctx, h) of each RK4 sub-step from t0 to t1; sub-steps end exactly at events in [t0, t1)."""
        h_nom = (t1 - t0) / self.substeps
        t, out = t0, []
        while t < t1 - EPS_T:
            nxt = self.seg_t[self.seg_t > t + EPS_T]
            stop = min(t1, nxt[0]) if nxt.size else t1
            n_sub = max(1, int(np.ceil((stop - t) / h_nom - 1e-9)))
            ctx = self.ctx_after(t)
            out += [(ctx, (stop - t) / n_sub)] * n_sub
            t = stop
        return out

    def propagate(self, y, t0, t1):
        """Advance states y (B, n) from t0 to t1, splitting the sub-steps at events in [t0, t1)."""
        y = np.array(y, dtype=float)
        for ctx, h in self._substeps(t0, t1):
            y = self._rk4(y, ctx, h)
        return y

    def propagate_linearized(self, y, t0, t1):
        """(y(t1), F): the propagated state and the product of the sub-steps' RK4 linearisations
        Phi(A_i h_i); A_i is taken where a sub-step starts when an event splits the frame, else
        once at the frame's start."""
        y = np.array(y, dtype=float)
        subs, one_jacobian = self.frame_plan(t0, t1)
        if one_jacobian:
            # no event inside the frame: one Jacobian, at the frame's start, for its equal sub-steps
            # (F = Phi(A h)^k; the sub-steps' own Jacobians differ by O(h), and cost 1 ms each at n = 149)
            ctx, h = subs[0]
            F = np.linalg.matrix_power(self._phi(self.jacobian_rhs(y, ctx), h), len(subs))
            for ctx, h in subs:
                y = self._rk4(y[None], ctx, h)[0]
            return y, F
        F = np.eye(len(y))
        for ctx, h in subs:
            F = self._phi(self.jacobian_rhs(y, ctx), h) @ F
            y = self._rk4(y[None], ctx, h)[0]
        return y, F

    def propagate_held(self, y, t0, t1, v_bus):
        """(y(t1), F) as :meth:`propagate_linearized`, with the bus voltages held at ``v_bus`` (n_bus,)
        complex p.u. over the frame instead of solved from the network: the machines see the
        voltages a DAE estimator has found, a fault the network does not have included, and F is
        the linearisation at those voltages (each machine then reaches only its own states). One
        Jacobian per sub-step."""
        y = np.array(y, dtype=float)
        v_bus = np.asarray(v_bus, dtype=complex)
        F = np.eye(len(y))
        for ctx, h in self._substeps(t0, t1):
            pert, eps = self.jacobian_rows(y)
            F = self._phi(self.jacobian_from(y, self.rhs(pert, ctx, v_bus), eps, ctx, v_bus), h) @ F
            y = self._rk4(y[None], ctx, h, v_bus)[0]
        return y, F

    @staticmethod
    def _phi(A, h):
        """The RK4 stability polynomial I + Ah + (Ah)^2/2 + (Ah)^3/6 + (Ah)^4/24, in two products:
        I + Ah + (Ah)^2 (I/2 + Ah/6 + (Ah)^2/24)."""
        Ah = A * h
        A2 = Ah @ Ah
        inner = A2 / 24.0 + Ah / 6.0
        inner[np.diag_indices_from(inner)] += 0.5
        out = A2 @ inner + Ah
        out[np.diag_indices_from(out)] += 1.0
        return out

    def measure(self, y, t):
        """PMU channels (B, 3k + 2c): V p.u., theta deg, f p.u. at the PMU buses, then the real and
        imaginary parts of each current channel's phasor (p.u.), state y at time t."""
        return self.measure_in(y, self.ctx_before(t))

    def measure_in(self, y, ctx):
        """:meth:`measure` in the topology ``ctx``."""
        x, z = y[:, : self.nx], y[:, self.nx:]
        emf = self.m.emf(x, ctx) if self.currents else None
        v = self._v_pmu(x, ctx, emf)
        theta = z + _wrap_rad(np.angle(v) - z)  # the angle nearest the lag state z
        out = np.empty((y.shape[0], self.n_meas))
        m3 = self.m3
        out[:, 0:m3:3] = np.abs(v)
        out[:, 1:m3:3] = np.rad2deg(theta)
        out[:, 2:m3:3] = 1.0 + (theta - z) / (self.m.omega_b * self.tf)
        if self.currents:
            i = self._i_terminal(x, ctx, emf)
            out[:, m3::2], out[:, m3 + 1::2] = i.real, i.imag
        return out

    def _i_terminal(self, x, ctx, emf):
        """The current channels' phasors (B, c) complex p.u. at states x in the topology ``ctx``."""
        if ctx.z_bus is not None:  # ZIP loads: the full nonlinear network, then the terminals' rows
            yc = self.y_cur[id(ctx)]
            v = self.m.network(x, ctx, emf=emf)
            return v @ yc.T if yc.ndim == 2 else apply_map(yc, v)  # (grouped: (G, c, n_bus))
        m_cur = self.m_cur[id(ctx)]
        return emf[0] @ m_cur if m_cur.ndim == 2 else apply_map(m_cur, emf[0])

    def jacobian_rhs(self, y, ctx, eps=None):
        """A = d rhs / dy (n, n) by forward differences, one batched call: a row per EMF state, a
        row per group of local states (see :meth:`_jacobian_plan`), and the unperturbed state.

        (Forward, not central: half the model calls, and a truncation error ~eps |f''| that is
        1e-6 of the slopes, far below what the filter's Q allows for; tests compare both.)"""
        pert, eps = self.jacobian_rows(y, eps)
        return self.jacobian_from(y, self.rhs(pert, ctx), eps, ctx)

    def jacobian_rows(self, y, eps=None):
        """(the states (rows, n) whose rhs :meth:`jacobian_rhs` differences, the steps eps (n,))."""
        eps = 1e-6 * (1.0 + np.abs(y)) if eps is None else eps
        return np.concatenate([y + self._jac[1] * eps, y[None]]), eps

    def jacobian_from(self, y, f, eps, ctx, v_bus=None):
        """A from the rhs ``f`` of :meth:`jacobian_rows`'s states (and, at a limit, more calls in ``ctx``,
        with the bus voltages ``v_bus`` held where ``f`` held them)."""
        n = len(y)
        singles, pattern, rows, cols, src = self._jac
        f0 = f[-1]
        D = self._wrap_lag_rates(f[:-1] - f0)
        A = np.zeros((n, n))
        A[:, singles] = (D[: len(singles)] / eps[singles, None]).T
        A[rows, cols] = D[src, rows] / eps[cols]
        held_rows = []
        for idx, lo, hi in self.m.limited_states():  # every model's non-windup states
            near_lo, near_hi = y[idx] <= lo + eps[idx], y[idx] >= hi - eps[idx]
            # a non-windup state at (or within eps of) a limit with its derivative pointing out is held
            # there: its row is 0, not the jump of the gate across the limit divided by eps
            held = (near_lo & (f0[idx] <= 0.0)) | (near_hi & (f0[idx] >= 0.0))
            # one that is leaving the limit is differenced into the interior (backwards at an upper
            # limit): a step across the limit switches the gate and gives a slope of d / eps
            inward = near_hi & ~held
            for j in idx[inward]:
                yj = y.copy()
                yj[j] -= eps[j]
                A[:, j] = self._wrap_lag_rates(f0 - self.rhs(yj[None], ctx, v_bus)[0]) / eps[j]
            held_rows.append(idx[held])
        for rows in held_rows:  # after every inward column, so that no column refills a held row
            A[rows, :] = 0.0
        return A

    def _wrap_lag_rates(self, d):
        """Differences of rhs values (..., n), in place: the lag entries are (theta - z)/Tf with
        theta - z wrapped to +-pi, so they are differenced as angles (a perturbation across the
        wrap, where a faulted bus's angle is arbitrary, would give 2 pi / eps)."""
        d[..., self.nx:] = _wrap_rad(d[..., self.nx:] * self.tf) / self.tf
        return d

    def network(self, x, t):
        """Bus voltage phasors (B, n_bus) of states x (B, nx) at time t (the interval ending at t)."""
        return self.m.network(x, self.ctx_before(t))

    def frame_plan(self, t0, t1):
        """(ctx, h) of each sub-step from t0 to t1 and whether one Jacobian serves them all (no event
        inside the frame, equal sub-steps): the plan :meth:`propagate_linearized` follows."""
        subs = self._substeps(t0, t1)
        return subs, len({id(c) for c, _ in subs}) == 1 and np.ptp([h for _, h in subs]) < EPS_T

    def transition(self, y, t0, t1):
        """F, the linearisation of the RK4 sub-steps from t0 to t1 along the trajectory from y."""
        return self.propagate_linearized(y, t0, t1)[1]

    def jacobian_measure(self, y, t):
        """H = d measure / dy (3k + 2c, n) by forward differences in the states the PMUs see: the
        subtransient EMF's (delta and the four fluxes) and the PMU lag states; the other columns
        (speeds, exciters, governors) are exactly zero, since V and theta depend on the EMFs only."""
        pert, eps = self.measure_jacobian_rows(y)
        return self.measure_jacobian_from(y, self.measure(pert, t), eps)

    def measure_jacobian_rows(self, y):
        """(the states (rows, n) whose measurements :meth:`jacobian_measure` differences, the steps)."""
        cols = self.h_cols
        eps = 1e-6 * (1.0 + np.abs(y[cols]))
        pert = np.repeat(y[None], len(cols) + 1, axis=0)
        pert[np.arange(len(cols)), cols] += eps
        return pert, eps

    def measure_jacobian_from(self, y, h, eps):
        """H from the measurements ``h`` of :meth:`measure_jacobian_rows`'s states."""
        cols = self.h_cols
        d = h[:-1] - h[-1]
        m3 = self.m3  # (the current channels that follow are no angles)
        d[:, 1:m3:3] = _wrap_deg(d[:, 1:m3:3])
        k = self.m.omega_b * self.tf  # f - 1 = (theta - z)/(omega_b Tf), also an angle in disguise
        d[:, 2:m3:3] = _wrap_rad(d[:, 2:m3:3] * k) / k
        H = np.zeros((h.shape[1], len(y)))
        H[:, cols] = (d / eps[:, None]).T
        return H

    def kinds(self):
        return [self.m.state_kinds[i] for i in range(self.nx)] + ["lag"] * len(self.cols)
