"""Batched time-domain (RMS) simulation of many scenarios at once.

Integrator: classical explicit Runge-Kutta 4 at a fixed step ``dt`` (default 5 ms), every
scenario advanced together as one array. The step is independent of the output rate (it
must divide the frame period). Events never fall inside a step: a scenario whose event lies
inside a step takes a partial step to the event, switches topology and finishes the step,
and the RK4 restarts at the event. The step is justified by the convergence test in
``tests/test_simulate.py`` and ``bench/perf/simulate.py``, which compares with a 10x smaller step.

Outputs are sampled at the frame rate. At an event time the sample is the left limit: the
sample at ``t_fault`` is the last pre-fault one.

Bus frequency, as a PMU (and PowerFactory's phase-angle-derivative measurement) derives
it: the derivative of the bus voltage angle through a first-order filter of time constant
``pmu_tf`` (default 0.05 s), f = 1 + s/(1 + s Tf) theta / omega_b. It is realised with one
lag state z per bus, Tf dz/dt = theta - z, so that f = 1 + (theta - z)/(omega_b Tf); an
angle jump at an event moves f at once, as it moves a real PMU's estimate.

Angles: the synchronous frame rotating at nominal frequency, 0 at the slack bus's
power-flow angle (what a PMU measures, up to a constant). Bus angles are continuous in
time (unwrapped against their lag z), so they never wrap at +-180 degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .dynamics import Fault, GridModel, OperatingPoint, Topology
from .errors import DsebenchError

EPS_T = 1e-9


@dataclass(frozen=True)
class Scenario:
    """One simulation: a network configuration, an optional fault and how it is cleared.

    ``outages``: branches out of service for the whole run (the configuration);
    ``fault`` on at ``t_fault`` s, cleared at ``t_clear`` s by removing it, or, with
    ``trip``, by opening the faulted line.
    """

    outages: tuple = ()
    fault: Fault | None = None
    t_fault: float = 1.0
    t_clear: float | None = None
    trip: bool = False

    def segments(self) -> list[tuple[float, Topology]]:
        """(start time, topology) of each constant-topology interval."""
        segs = [(0.0, Topology())]
        if self.fault is None:
            return segs
        if self.t_clear is None or not self.t_clear > self.t_fault:
            raise DsebenchError(f"clearing time {self.t_clear} must come after the fault at {self.t_fault} s")
        if self.t_fault < 0:
            raise DsebenchError("the fault time must be >= 0")
        if self.trip and self.fault.branch is None:
            raise DsebenchError("clearing by tripping needs a line fault (a faulted line to open)")
        segs.append((self.t_fault, Topology(fault=self.fault)))
        post = frozenset({self.fault.branch}) if self.trip else frozenset()
        segs.append((self.t_clear, Topology(outages=post)))
        return segs


@dataclass
class SimulationResult:
    """Sampled trajectories of a batch of scenarios.

    ``t`` (T,) s; ``v`` (B, T, n_bus) p.u.; ``theta_deg`` (B, T, n_bus); ``f`` (B, T, n_bus) p.u.;
    ``states`` (B, T, n_states) in the model's units (angles rad); ``stable`` (B,) bool,
    ``t_unstable`` (B,) s or NaN (first sample with a rotor-angle spread beyond 180 degrees
    from the centre of inertia); ``finite`` (B,) bool.
    """

    model: GridModel
    scenarios: list
    t: np.ndarray
    v: np.ndarray
    theta_deg: np.ndarray
    f: np.ndarray
    states: np.ndarray
    stable: np.ndarray
    t_unstable: np.ndarray
    finite: np.ndarray
    dt: float = 0.0

    def full_state(self) -> np.ndarray:
        """(B, T, n_vars) in the variable order of :func:`variable_table`."""
        m = self.model
        cols = []
        for k in range(m.n_bus):
            cols += [self.v[:, :, k], self.theta_deg[:, :, k], self.f[:, :, k]]
        for g in range(m.n_gen):
            for name, _, _ in GEN_VARS:  # a classical machine has no fluxes: no columns for them
                j = m.state_index(name, g)
                if j is not None:
                    cols.append(np.rad2deg(self.states[:, :, j]) if name == "delta" else self.states[:, :, j])
        return np.stack(cols, axis=-1)


GEN_VARS = (("omega", "omega", "p.u."), ("delta", "delta", "deg"), ("psi1d", "psi1d", "p.u."),
            ("psi1q", "psi1q", "p.u."), ("psi2q", "psi2q", "p.u."), ("psifd", "psifd", "p.u."))
BUS_VARS = (("V", "V", "p.u."), ("theta", "theta", "deg"), ("f", "f", "p.u."))


def variable_table(model: GridModel) -> list[dict]:
    """Name, kind, bus or generator, unit of every full-state variable (177 for ieee39)."""
    rows = []
    for b in model.case.buses:
        for name, kind, unit in BUS_VARS:
            rows.append({"name": f"{name}_{b.number:02d}", "kind": kind, "bus": b.number, "generator": "",
                         "unit": unit})
    for k, g in enumerate(model.gens):
        for name, kind, unit in GEN_VARS:
            if model.state_index(name, k) is None:  # a classical machine's fluxes
                continue
            rows.append({"name": f"{name}_{g.name}", "kind": kind, "bus": g.bus, "generator": g.name,
                         "unit": unit})
    return rows


@dataclass
class _Batch:
    """Mutable per-scenario integration state."""

    model: GridModel
    ops: list
    segs: list
    seg: np.ndarray
    ctx: object = field(default=None)

    def next_time(self) -> np.ndarray:
        return np.array([s[k + 1][0] if k + 1 < len(s) else np.inf for s, k in zip(self.segs, self.seg)])

    def set_context(self, rows=None):
        m = self.model
        pairs = [(self.ops[b], self.segs[b][self.seg[b]][1]) for b in range(len(self.ops))]
        if rows is None:
            self.ctx = m.context(pairs)
            return
        sub = m.context([pairs[b] for b in rows])
        for name in ("m_gen", "m_bus", "z_bus"):
            arr = getattr(self.ctx, name)
            if arr is not None:
                arr[rows] = getattr(sub, name)


def _sub_context(ctx, rows):
    import dataclasses

    return dataclasses.replace(ctx, **{k: (None if getattr(ctx, k) is None else getattr(ctx, k)[rows])
                                       for k in ("m_gen", "m_bus", "z_bus", "vref", "p0", "efd0", "pm0", "load_i",
                                                 "load_p", "v0_abs", "e_cls")})


def _bus_angles(model: GridModel, x, z, ctx, emf=None):
    """Bus voltages (B, n_bus) and their angles made continuous against the lag z (rad): the angle
    nearest z. ``emf``: the model's EMFs of x where the caller has them."""
    v = model.network(x, ctx, emf=emf)
    if model.kernel == "numba":  # wrap(angle(V) - z) compiled: one atan2 per bus, no complex exponential
        return v, z + model.lag_rate(v, z, 1.0)
    return v, z + np.angle(v * np.exp(-1j * z))


def _rhs(model: GridModel, y, ctx, tf: float):
    ns = model.n_states
    x, z = y[:, :ns], y[:, ns:]
    dx, (_, emf) = model.derivative(x, ctx, return_aux=True)
    _, theta = _bus_angles(model, x, z, ctx, emf)
    return np.concatenate([dx, (theta - z) / tf], axis=1)


def _rk4(model, y, ctx, h, tf):
    """One RK4 step of length h (B, 1) for every row of y."""
    c = model.clamp
    k1 = _rhs(model, y, ctx, tf)
    k2 = _rhs(model, c(y + 0.5 * h * k1), ctx, tf)
    k3 = _rhs(model, c(y + 0.5 * h * k2), ctx, tf)
    k4 = _rhs(model, c(y + h * k3), ctx, tf)
    y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    model.clamp(y)
    return y


def simulate(
    model: GridModel,
    scenarios,
    *,
    duration: float = 10.0,
    rate: float = 50.0,
    dt: float = 0.005,
    pmu_tf: float = 0.05,
    progress=None,
) -> SimulationResult:
    """Simulate ``scenarios`` (a list of :class:`Scenario`) together; sample at ``rate`` frames/s.

    ``progress``, if given, is called with the number of steps done after each frame.
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise DsebenchError("no scenarios to simulate")
    frame = 1.0 / rate
    steps_per_frame = int(round(frame / dt))
    if steps_per_frame < 1 or abs(steps_per_frame * dt - frame) > 1e-9 * frame:
        raise DsebenchError(f"the step dt = {dt} s must divide the frame period 1/rate = {frame} s")
    n_frames = int(round(duration * rate))
    if abs(n_frames * frame - duration) > 1e-9:
        raise DsebenchError(f"duration {duration} s is not a whole number of frames at {rate} frames/s")
    n_steps = n_frames * steps_per_frame
    B = len(scenarios)
    m = model
    ops: list[OperatingPoint] = [m.operating_point(s.outages) for s in scenarios]
    segs = [s.segments() for s in scenarios]
    for s in segs:
        for t, topo in s:
            if t > duration + EPS_T:
                raise DsebenchError(f"event at {t} s lies after the end of the simulation ({duration} s)")
    batch = _Batch(m, ops, segs, np.zeros(B, dtype=int))
    batch.set_context()
    ns, nb = m.n_states, m.n_bus
    y = np.concatenate([np.stack([op.x0 for op in ops]), np.stack([np.angle(op.v0) for op in ops])], axis=1)

    T = n_frames + 1
    out_v = np.empty((B, T, nb))
    out_th = np.empty((B, T, nb))
    out_f = np.empty((B, T, nb))
    out_x = np.empty((B, T, ns))
    stable = np.ones(B, bool)
    t_unstable = np.full(B, np.nan)
    finite = np.ones(B, bool)
    nan_from = np.full(B, T)

    def record(j, t):
        x, z = y[:, :ns], y[:, ns:]
        v, th = _bus_angles(m, x, z, batch.ctx)
        out_v[:, j] = np.abs(v)
        out_th[:, j] = np.rad2deg(th)
        out_f[:, j] = 1.0 + (th - z) / (m.omega_b * pmu_tf)
        out_x[:, j] = x
        spread = np.max(np.abs(x[:, m.idx["delta"]] - m.coi_angle(x)[:, None]), axis=1)
        lost = stable & (spread > np.pi)
        t_unstable[lost] = t
        stable[lost] = False

    def apply_events(rows):
        """Switch the given scenarios to their next segment at the current time."""
        if rows.size:
            batch.seg[rows] += 1
            batch.set_context(rows)

    t_now = np.zeros(B)
    for k in range(n_steps):
        t0 = k * dt
        if k % steps_per_frame == 0:
            record(k // steps_per_frame, t0)
            if progress is not None:
                progress(k)
        t1 = (k + 1) * dt
        t_now[:] = t0
        while True:
            te = batch.next_time()
            # events at the end of the step wait for the next one, after that instant is sampled
            at = np.flatnonzero((np.abs(te - t_now) < EPS_T) & (t_now < t1 - EPS_T))
            apply_events(at)
            if at.size:
                continue  # several events at the same instant
            target = np.where(te < t1 - EPS_T, te, t1)
            h = target - t_now
            rows = np.flatnonzero(h > EPS_T)
            if rows.size == 0:
                break
            if rows.size == B:
                y = _rk4(m, y, batch.ctx, h[:, None], pmu_tf)
            else:
                y[rows] = _rk4(m, y[rows], _sub_context(batch.ctx, rows), h[rows, None], pmu_tf)
            t_now[rows] = target[rows]
        bad = ~np.isfinite(y).all(axis=1)
        if bad.any():  # numerical blow-up (only after loss of synchronism): freeze as NaN
            finite[bad] = False
            stable[bad] = False
            t_unstable[bad & np.isnan(t_unstable)] = t1
            y[bad] = 0.0
            y[bad, m.idx["omega"]] = 1.0
            nan_from[bad] = np.minimum(nan_from[bad], -(-(k + 1) // steps_per_frame))
    record(n_frames, n_steps * dt)
    for b in np.flatnonzero(nan_from < T):  # samples after a blow-up are invalid
        for arr in (out_v, out_th, out_f, out_x):
            arr[b, nan_from[b]:] = np.nan
    return SimulationResult(m, scenarios, np.arange(T) * frame, out_v, out_th, out_f, out_x, stable, t_unstable,
                            finite, dt)

