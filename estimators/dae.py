"""``dae``: a robust iterated Kalman filter on the grid's differential-algebraic model, with every bus
voltage in its state (``docs/kalman.md``, "The DAE estimator").

State of a frame, s = (y, u) with N = n + 2 n_bus entries:

- y (n): every dynamic state of the filter's model and one PMU-lag state per PMU bus, the EKF's
  (:class:`dsebench.estimators.grid_process.GridProcess`), carried from frame to frame with its
  covariance P;
- u (2 n_bus): the bus voltages in rectangular coordinates, [Re V (n_bus), Im V (n_bus)] p.u.,
  started at each frame from the model's network (the algebraic part of the DAE) with a spread
  ``v_prior`` (10 p.u. by default: no information, only a finite covariance) and no correlation
  with y. What sets them is the PMUs and the network's current balance below, weighed like a
  measurement; a tighter prior pulls the voltages to the model's network, which a fault it is not
  told of makes wrong (at one PMU, 0.1 p.u. scored 18.7 % against 7.5 % with 10).

Each frame k:

1. **predict** y as the EKF does (RK4 sub-steps of the model, the network solved inside, through
   the topologies the estimator is told of; F its linearisation): y^-, P^- = F P F' + Q. While an
   injection the model's network does not have is on (``hold_voltages``, the default: the
   previous frame found one), the machines are predicted at the bus voltages last estimated, held
   over the frame, instead of at the network's (``GridProcess.propagate_held``): a fault nobody
   told it of then reaches the machines' prediction through the voltages the PMUs and the balance
   found, as in the DAE itself, and not only their update. Not across a breaker operation told
   inside the frame, which changes the voltages;
2. **update** by Gauss-Newton on the stacked residuals (an iterated EKF, at most ``iterations``
   steps), started from the prior with the measured phasors put in at the PMU buses:

   - the PMU rows: |V_b|, theta_b (deg, the angle nearest the lag state) and
     f_b = 1 + (theta_b - z_b)/(omega_b Tf) of each usable channel, functions of u_b and z_b only,
     noise R (the EKF's rule);
   - the current balance of every bus, g_b = (Y V - I_N(E''(x)) - I_zip(V))_b = 0 (Y from
     :meth:`dsebench.grid_models.dynamics.GridModel.admittance`, rebuilt for each topology told, I_N the
     machines' Norton currents E''/jX''d, I_zip the ZIP loads' currents), two real rows per bus with
     noise sigma_g,b = ``q_g`` times the bus's current scale (the net currents that meet there at
     the operating point: branches, load, machines): model mismatch, not near zero. With
     ``adapt_g`` (the default) each stream scales sigma_g,b^2 by a factor lambda that it estimates
     from its own quiet frames (variance component estimation, :meth:`DAE._adapt_noise`; with
     ``adapt_r``, a factor on R for each kind of PMU channel too), so it is tight where the model
     holds and loose where it does not; ``q_g`` is its starting value, and frames with an injection
     use at least it;
   - **Huber weights** (iteratively reweighted, each step): a bus whose standardised balance residual
     rho_b (by sigma_g,b and the variance its rows get from the prior of the machine states)
     exceeds ``huber_c`` has its rows' variance divided by w_b = huber_c / rho_b. A faulted line the
     estimator is not told of, or a wrong load, then becomes an unknown injection at its buses by
     itself; no rule looks at the truth. A machine bus whose residual the machine's own uncertainty
     explains keeps its weight: it is the machine's state that is off, not the network;

   each step s_{i+1} = s^- + P^- J' S^-1 (r_i + J (s_i - s^-)), J the sparse Jacobian of the rows at
   s_i (``scipy.sparse``), S = J P^- J' + W factored by Cholesky, never inverted; then
   P = P^- - P^- J' S^-1 J P^- at the last step, of which y's block goes on.

Told only the breakers (or nothing), it also runs the EKF's disturbance rules
(:class:`dsebench.estimators.kalman.EKF`) in this form:

- the EKF's chi-square test on the frame's PMU innovations (the voltages from the model's network):
  a disturbed frame's machine states keep their prediction (the EKF's predict-only), while the bus
  voltages and the PMU lags are estimated;
- while a disturbance is on (that test, or a bus weight below ``INJECTION_W``), the prior takes the
  EKF's disturbed process noise (10 Q, each rotor speed at least dt / 2H) and room for the
  subtransient fluxes (``FLUX_STEP``) and the lags (``LAG_STEP``), which the unseen fault moves
  within a frame. The frame where an injection first appears is solved again from that prior;
- when it ends, P grows by P0 (the EKF's re-anchoring).

Told the breakers, a line that opens after a disturbance is read as the end of a fault on that line
(``infer_fault``, the default; :meth:`DAE._reconstruct_fault`): protection opens a line because it
carries a fault. At the frame of the opening it re-estimates the frames since the disturbance was
first flagged as if told of a bolted fault on that line from then to the opening, at 13 places
along it, and goes on from the place whose frames predict the PMUs best. Only the opening's frame
and the later ones change.

A fault cleared with no line opened is told of by nothing. Where a disturbance has lasted
``SEARCH_WAIT`` frames with no breaker operation (``search_lines``; :meth:`DAE._search_fault`), the
frames since are re-estimated under faults tried on every line in service, their places and their
clearing times narrowed in stages (about 130 hypotheses), and the estimator goes on from the one
whose frames predict the PMUs best, where it explains the disturbance (its chi-square at most
``SEARCH_ACCEPT`` = 0.1 of the frames' chi-square with no fault); otherwise the stream goes on as it
was.

Jacobians: the PMU rows and Y are analytic; E'' is linear in the fluxes (their columns are exact
unit differences, all machines at once) and dE''/d delta = j E''; the ZIP currents by forward
differences of each bus's own voltage (two batched calls). ``tests/test_dae.py`` checks J against
central differences of the residual function.

What it is told: the ``EventInfo`` of the cell, the same as every estimator, and the design model
(perturbed further by ``model_error`` as the EKF's). Its observability verdict is the EKF's
(:mod:`dsebench.estimators.observability`), a fact about the layout. Lockstep: ``run_streams``
batches its model calls over the streams as the EKF's (:mod:`dsebench.estimators.lockstep`); its
algebra is per stream.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
import scipy.sparse

from dsebench.grid_models.dynamics import Fault, Topology

from .base import in_range
from .events import EventInfo, as_event_info
from .grid_process import EPS_T, GridProcess, _wrap_deg, _wrap_rad
from .kalman import DIST_FACTOR, NIS_WINDOW, PLAUSIBLE, REANCHOR, _KalmanBase
from .kalman_core import CovarianceError, cho_nis, repair_covariance
from .lockstep import run_frame

#: a bus whose final Huber weight is below this carries an injection the model does not have
INJECTION_W = 0.2
#: the least standard deviation per frame of a flux state while an injection is on (p.u.)
FLUX_STEP = 0.1
#: the same for the PMU lag states (rad): their prediction follows the model's bus angles, which the
#: injection moves by up to tens of degrees; the PMUs' theta and f then set them
LAG_STEP = 0.2
#: the Gauss-Newton iteration stops early once no state moves by more than this (p.u. or rad): 1e-4
#: of the PMUs' accuracy floor (1e-3 p.u., 0.05 deg). A quiet frame converges in 3 steps (the third
#: moves ~1e-9); a fault's reweighting may use all ``iterations``
STEP_TOL = 1e-7
#: the adaptive noise (``adapt_g``): the variance factors (lambda of sigma_g^2, and those of R) stay
#: within these bounds (q_g 0.02 then spans 0.0002 to 0.2 of each bus's current)
ADAPT_BOUNDS = (1e-4, 1e2)
#: their prior: a factor 1 with the weight of this many redundant rows of its group (a quiet frame
#: adds the redundancy numbers of its rows, a few to a few tens), so the first frames do not swing it
ADAPT_PRIOR = 10.0
#: ``infer_fault``: the places along a line that trips where the fault before it is tried (a share of
#: the line from its from-bus; the datasets draw 0.05 to 0.95), and the most frames from the first
#: flagged one to the breaker operation that are re-estimated (0.5 s: longer than any clearing)
FAULT_LOCATIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
FAULT_MAX_FRAMES = 25
#: the impedance of the fault it assumes (p.u.): a bolted fault, the one that trips a line at once
FAULT_Z = 1e-5
#: ``search_lines``: a disturbance that no breaker operation has ended this many frames after its
#: first flagged one (0.3 s, longer than any clearing) is searched for as a fault cleared with no
#: line opened, first on every line at its middle for these clearing times (s), then at
#: ``FAULT_LOCATIONS`` on the ``SEARCH_LINES`` best lines at their best time, then the best place at
#: every time of ``SEARCH_FINE_DURATIONS``, then at +-0.05 of that place. A clearing time says which
#: frames see the fault: n of them for any time in [0.02 n, 0.02 (n + 1)) after the frame t_q, so
#: each time tried is such an interval's middle, 0.02 n + 0.01 (a time on a frame would leave that
#: frame's own sample to the convention of the network's interval that ends there): n = 1, 2, 4
#: and 7 first (a short fault's single frames matter most), then every n from 1 to 10 (0.2 s)
SEARCH_WAIT = 15
SEARCH_DURATIONS = (0.03, 0.05, 0.09, 0.15)
SEARCH_LINES = 3
SEARCH_FINE_DURATIONS = tuple(round(0.02 * n + 0.01, 2) for n in range(1, 11))
#: last, a compass search from the best on its place and clearing time together (a nearer fault
#: cleared sooner looks much like a farther one cleared later): these steps first (share of the
#: line, s), each round trying the four neighbours and halving both steps where none is better, for
#: this many rounds. Which frames see the fault is settled before it, but how long it lasted
#: within the last of them still moves the rotors, and the frames after it show that
SEARCH_STEPS = (0.05, 0.005)
SEARCH_ROUNDS = 6
#: the found fault is kept only where it explains the disturbance: the sum of its frames' chi-square at
#: most this share of the sum with no fault (the same frames re-estimated without one). In an
#: experiment on 8 validation faults at 1 PMU and 5 at 3 PMUs the hypotheses that helped scored
#: 0.0005 to 0.07 of it and those that hurt 0.11 to 0.25
SEARCH_ACCEPT = 0.1
#: the disturbance test's threshold (``dist_factor``'s default): this many times the chi-square point
#: where the EKF's is ``DIST_FACTOR`` (10) times it. At 1 PMU on validation the fault-on frames of
#: three faults far from it scored 38 to 73 against the EKF's 211 and were never flagged, while
#: the frames before a fault scored at most 4 to 10 and those after clearing up to 27 (53 in two
#: of 20); chosen on validation at 1, 3 and 39 PMUs
#: (``bench/perf/results/dae_search_lines_validation.log``)
DIST_TEST_FACTOR = 2.0
#: the EMF states, in the order of the EMF Jacobian's batched rows
EMF_KINDS = ("delta", "psifd", "psi1d", "psi1q", "psi2q")


class _JacobianPattern:
    """The fixed sparsity of J = [J_y, J_u] in one topology and one set of usable channels, built
    once from the triplets' (row, col) and reused by every Gauss-Newton step and frame that has them:
    J_y as a CSR matrix whose ``data`` each step overwrites, and the sparse product J_u J_u' as index
    pairs. At these sizes (a few hundred rows) building, slicing and transposing scipy objects each
    step cost more than the arithmetic.

    ``rows``, ``cols``: the triplets' indices in the order :meth:`DAE._jacobian_triplets` gives them
    (repeats add up); ``shape``: (m, N); ``n``: the number of y columns."""

    def __init__(self, rows, cols, shape, n):
        m, N = shape
        self.m, self.n, self.nu = m, n, N - n
        on_y = cols < n
        self.y_sel, self.u_sel = np.flatnonzero(on_y), np.flatnonzero(~on_y)
        y_lin, self.y_inv = np.unique(rows[on_y] * n + cols[on_y], return_inverse=True)
        y_rows = y_lin // n
        self.Jy = scipy.sparse.csr_matrix((np.zeros(y_lin.size), y_lin % n,
                                           np.searchsorted(y_rows, np.arange(m + 1))), shape=(m, n))
        u_lin, self.u_inv = np.unique(rows[~on_y] * self.nu + (cols[~on_y] - n), return_inverse=True)
        self.u_rows, self.u_cols = u_lin // self.nu, u_lin % self.nu
        self.n_u = u_lin.size
        # (J_u J_u')_ij = sum over columns k of J_u[i, k] J_u[j, k]: every pair of entries in one column
        order = np.argsort(self.u_cols, kind="stable")
        starts = np.searchsorted(self.u_cols[order], np.arange(self.nu + 1))
        a, b = [], []
        for k in range(self.nu):
            e = order[starts[k]:starts[k + 1]]
            a.append(np.repeat(e, e.size))
            b.append(np.tile(e, e.size))
        a, b = np.concatenate(a), np.concatenate(b)
        target, self.pair_inv = np.unique(self.u_rows[a] * m + self.u_rows[b], return_inverse=True)
        self.pair_a, self.pair_b = a, b
        self.pair_i, self.pair_j = target // m, target % m

    def split(self, vals):
        """(J_y with ``vals``'s y entries, J_u's entry values (summed repeats))."""
        self.Jy.data[:] = np.bincount(self.y_inv, weights=vals[self.y_sel], minlength=self.Jy.data.size)
        return self.Jy, np.bincount(self.u_inv, weights=vals[self.u_sel], minlength=self.n_u)

    def add_ju_jut(self, S, u_vals, scale):
        """S += scale J_u J_u' (S dense (m, m), in place)."""
        prod = np.bincount(self.pair_inv, weights=u_vals[self.pair_a] * u_vals[self.pair_b],
                           minlength=self.pair_i.size)
        S[self.pair_i, self.pair_j] += scale * prod  # (each (i, j) once: no repeat is lost)

    def ju_t(self, u_vals, a):
        """J_u' a (nu,)."""
        return np.bincount(self.u_cols, weights=u_vals * a[self.u_rows], minlength=self.nu)


class DAE(_KalmanBase):
    """Robust iterated EKF on the DAE model, the bus voltages as states (see the module docstring).

    Hyperparameters: those of :class:`dsebench.estimators.kalman.EKF` but ``disturbance_handling``
    (``model_error``, ``model_seed``, ``substeps``, ``q_scale``, ``pmu_tf``, ``current_error``), plus ``q_g`` (the
    current balance's noise, a fraction of each bus's current scale), ``huber_c`` (the robust
    constant, in standard deviations), ``iterations`` (Gauss-Newton steps per frame),
    ``v_prior`` (the spread of the bus voltages' prediction, p.u.), ``hold_voltages`` (predict the
    machines at the voltages last estimated while an injection is on; False: at the network's),
    ``adapt_g`` (estimate the balance noise's scale from the stream itself, :meth:`_adapt_noise`;
    ``q_g`` is then its starting value), ``adapt_r`` (estimate R's scale per channel kind the same
    way), ``g_memory`` (those estimates' memory, frames) and ``infer_fault`` (when a line is opened
    after a disturbance it was not told of, re-estimate the frames since the disturbance began with
    a fault on that line, placed where it best predicts the PMUs: :meth:`_reconstruct_fault`),
    ``search_lines`` (where no line opens, search every line for a fault cleared with no line
    opened: :meth:`_search_fault`) and ``dist_factor`` (the disturbance test's threshold, times
    the chi-square point: :meth:`_is_disturbed`).
    """

    name = "dae"

    def __init__(self, model_error=0.0, model_seed=0, substeps=2, q_scale=1.0, pmu_tf=0.05, q_g=0.02,
                 huber_c=1.345, iterations=4, v_prior=10.0, hold_voltages=True, current_error=0.02,
                 adapt_g=True, adapt_r=False, g_memory=250, infer_fault=True, search_lines=True,
                 dist_factor=DIST_TEST_FACTOR):
        # no disturbance_handling switch: the DAE form of the EKF's disturbance rules is part of this
        # estimator and runs whenever the fault is not told
        self.model_error = model_error
        self.model_seed = model_seed
        self.substeps = substeps
        self.q_scale = q_scale
        self.pmu_tf = pmu_tf
        self.q_g = q_g
        self.huber_c = huber_c
        self.iterations = iterations
        self.v_prior = v_prior
        self.hold_voltages = hold_voltages
        self.current_error = current_error
        self.adapt_g = adapt_g
        self.adapt_r = adapt_r
        self.g_memory = g_memory
        self.infer_fault = infer_fault
        self.search_lines = search_lines
        self.dist_factor = dist_factor

    def _rules(self):
        return self._model_rules() + [
            ("q_g", in_range(self.q_g, 0, low_open=True), "a number > 0 (the balance noise, a fraction of the bus current)"),
            ("huber_c", in_range(self.huber_c, 0, low_open=True), "a number > 0 (standard deviations)"),
            ("iterations", in_range(self.iterations, 1, integer=True), "an integer >= 1"),
            ("v_prior", in_range(self.v_prior, 0, low_open=True), "a number > 0 [p.u.]"),
            ("hold_voltages", isinstance(self.hold_voltages, (bool, np.bool_)), "True or False"),
            ("adapt_g", isinstance(self.adapt_g, (bool, np.bool_)), "True or False"),
            ("adapt_r", isinstance(self.adapt_r, (bool, np.bool_)), "True or False"),
            ("g_memory", in_range(self.g_memory, 1), "a number >= 1 [frames]"),
            ("infer_fault", isinstance(self.infer_fault, (bool, np.bool_)), "True or False"),
            ("search_lines", isinstance(self.search_lines, (bool, np.bool_)), "True or False"),
            ("dist_factor", in_range(self.dist_factor, 0, low_open=True),
             "a number > 0 (times the chi-square point of the disturbance test)"),
        ]

    # ---- fitting: the EKF's R, Q, P0 and observability, and the balance noise ----------------------
    def _fit(self, problem, train, val, seed):
        super()._fit(problem, train, val, seed)
        self._balance_scale()
        self._emf_layout()

    def _restore(self, arrays, directory):
        super()._restore(arrays, directory)
        self._balance_scale()
        self._emf_layout()

    def _balance_scale(self):
        """sigma_g (n_bus,): q_g times each bus's current scale at the intact operating point of the
        filter's model: the sum of the magnitudes of the net currents that meet there (each branch's,
        the load's, each machine's), plus a floor of 0.1 p.u. Model errors (a line's reactance, a
        load) misstate these currents by a fraction, not the balance's gross terms (Y_bb V_b is
        hundreds of p.u. on a short line)."""
        m = self.filter_model_
        op = m.operating_point()
        v0 = op.v0
        Y = m.admittance(op, Topology()).tocoo()
        off = Y.row != Y.col
        branch = np.zeros(m.n_bus)
        np.add.at(branch, Y.row[off], np.abs(Y.data[off] * (v0[Y.col[off]] - v0[Y.row[off]])))
        y_mach = np.zeros(m.n_bus, complex)
        np.add.at(y_mach, m.gen_bus, 1.0 / (1j * m.xpp_sys))
        # the diagonal's rest: the line charging and shunts (Y_bb + sum of the off-diagonals), the load
        shunt = np.asarray(Y.tocsr().sum(axis=1)).ravel() - op.y_load - y_mach
        ctx = m.context([(op, Topology())])
        i_mach = np.zeros(m.n_bus)
        e0 = m.emf(op.x0[None], ctx)[0][0]
        np.add.at(i_mach, m.gen_bus, np.abs((e0 - v0[m.gen_bus]) / (1j * m.xpp_sys)))
        scale = branch + np.abs(shunt * v0) + np.abs(op.y_load * v0) + i_mach + 0.1
        self.sigma_g_ = float(self.q_g) * scale

    def _emf_layout(self):
        """``emf_states_``: (kind, state indices, their machines) of each kind of EMF state the model
        has (GENSAL has no psi1q, GENCLS no flux): the EMF Jacobian's batched rows."""
        m = self.filter_model_
        emf = [np.asarray(m.idx[k], int) for k in EMF_KINDS]
        gen = {name: g for g, name in enumerate(m.gen_names)}
        self.emf_states_ = [(k, j, np.array([gen[m.state_owners[i]] for i in j], int))
                            for k, j in zip(EMF_KINDS, emf) if j.size]

    def fit_info(self):
        return {"q_g": float(self.q_g), "huber_c": float(self.huber_c), "iterations": int(self.iterations),
                "v_prior": float(self.v_prior), "hold_voltages": bool(self.hold_voltages),
                "adapt_g": bool(self.adapt_g), "adapt_r": bool(self.adapt_r),
                "g_memory": float(self.g_memory), "infer_fault": bool(self.infer_fault),
                "search_lines": bool(self.search_lines), "dist_factor": float(self.dist_factor)}

    # ---- streaming --------------------------------------------------------------------------------
    def init_state(self, events=None):
        events = as_event_info(events)
        proc = GridProcess(self.filter_model_, self.layout_, self.dt_, self.substeps, self.pmu_tf, events,
                           currents=self.currents_)
        m = self.filter_model_
        nb = m.n_bus
        ys = [m.admittance(proc.op, topo) for topo in proc.topologies]
        # the balance's Jacobian in u = [Re V, Im V]: [[G, -B], [B, G]] per topology
        yri = [scipy.sparse.bmat([[Y.real, -Y.imag], [Y.imag, Y.real]], format="coo") for Y in ys]
        return {"proc": proc, "k": 0, "t": 0.0, "y": proc.y0(), "P": np.diag(self.p0_**2), "nis": [],
                "failure": None, "theta_out": None, "zf": None, "Y": ys, "Yri": yri,
                "w": np.ones(nb), "injection": False, "n_injection": 0, "iterations_used": 0,
                "u": None, "disturbed": 0, "patterns": {},
                # the balance noise's variance factor lambda (sigma_g^2 lambda) and R's per channel kind
                # (V, theta, f, current rows), and their estimate's running sums (adapt_g): weighted
                # squared residuals and redundancy, per group (those four, then the balance rows)
                "g_factor": 1.0, "r_factor": np.ones(4), "g_stats": None, "g_hold": False,
                "g_sums": (np.full(5, ADAPT_PRIOR), np.full(5, ADAPT_PRIOR)),
                # the EKF's disturbance test runs when the fault is not told (events breakers or none)
                "handling": not (events is not None and events.knows_fault),
                # infer_fault: what it is told, a pending disturbance (the state before its first frame and
                # the frames since: _remember), and the PMU innovations' chi-square of a candidate's frames
                "events": events, "pending": None, "fit": None}

    def _frame(self, state, z_t):
        """One frame: a re-estimation of the frames since a disturbance began where this frame
        holds the opening of a line after it (:meth:`_reconstruct_fault`) or where no line has
        opened ``SEARCH_WAIT`` frames after it (:meth:`_search_fault`), else :meth:`_frame_alone`;
        then the reconstruction's memory."""
        if state["handling"] and state["failure"] is None:
            found = self._reconstruct_fault(state, z_t) if self.infer_fault else None
            if found is None and self.search_lines:
                found = self._search_fault(state, z_t)
            if found is not None:
                return found
        remember = (self.infer_fault or self.search_lines) and state["handling"]
        before = self._snapshot(state) if remember and state["pending"] is None else None
        st, out = yield from self._frame_alone(state, z_t)
        if remember:
            self._remember(before, st, z_t)
        return st, out

    def _frame_alone(self, state, z_t):
        st = dict(state)
        if st["failure"] is not None:
            st["k"] += 1
            return st, np.full(len(self.out_src_), np.nan)
        proc = st["proc"]
        z = np.asarray(z_t, dtype=float)
        t = st["k"] * self.dt_
        try:
            if st["k"] == 0:
                st["y"] = yield from self._align_angles(proc, st["y"], z)
            else:
                t0 = t - self.dt_
                if self.hold_voltages and st["injection"] and st["u"] is not None and proc.frame_plan(t0, t)[1]:
                    # an injection the model's network does not have (a fault not told): the machines are
                    # predicted at the voltages last estimated, not at the network's, until it is gone; not
                    # across a breaker operation told inside the frame, which changes them
                    nb = self.filter_model_.n_bus
                    y1, F = yield (proc, "propagate_held", st["y"], t0, t, st["u"][:nb] + 1j * st["u"][nb:])
                else:
                    y1, F = yield (proc, "propagate_linearized", st["y"], t0, t)
                FPF = F @ st["P"] @ F.T
                st["y"], st["P"] = y1, FPF + (self._q_disturbance() if st["injection"] else np.diag(self.q_**2))
            v = (yield (proc, "network", st["y"][None, : proc.nx], t))[0]
            if st["fit"] is not None:  # a fault hypothesis is being scored (_reconstruct_fault)
                st["fit"] = st["fit"] + self._innovation_chi2(proc, st["y"], v, z, t)
            disturbed = False
            if st["handling"] and st["k"] > 0:  # the test's own rules decide; this only skips its model calls
                disturbed = yield from self._chi2_disturbed(st, proc, z, t)
            if disturbed and not st["injection"]:  # this frame's prior takes the disturbed process noise
                st["P"] = FPF + self._q_disturbance()
            st["g_hold"] = disturbed  # a disturbed frame's balance rows: at least the prior's noise
            post = self._update(st, proc, z, v, t, freeze_machines=disturbed)
            if st["k"] > 0 and post[-1] and not (st["injection"] or disturbed):
                # an injection the prediction did not have (a fault just on): this frame's prior takes
                # the disturbed process noise too, and the update is done again from it
                st["P"] = FPF + self._q_disturbance()
                st["g_hold"] = True  # and the balance rows at least the prior's noise (_factor_in_use)
                post = self._update(st, proc, z, v, t)
            was = st["injection"]
            st["y"], st["P"], u, value, rows, injection = post
            st["injection"] = injection or disturbed
            st["disturbed"] = st["disturbed"] + 1 if st["injection"] else 0
            if was and not st["injection"] and st["handling"]:
                # the disturbance is over (the fault cleared): re-anchor, as the EKF does
                st["P"] = st["P"] + np.diag((REANCHOR * self.p0_) ** 2)
            st["n_injection"] += int(st["injection"])
            st["g_hold"] = False
            if ((self.adapt_g or self.adapt_r) and st["k"] > 0 and not (st["injection"] or was or disturbed)
                    and st["fit"] is None):  # a fault hypothesis's frames say nothing of the model's mismatch
                self._adapt_noise(st)
            st["u"] = u
            if not st["injection"] and rows:  # the divergence watch judges the frames the model explains
                st["nis"] = (st["nis"] + [value / rows])[-NIS_WINDOW:]
            st["P"] = repair_covariance(st["P"])
            why = self._diverged(st)
        except (CovarianceError, np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            why = f"{type(exc).__name__}: {exc}"
        if why:
            st["failure"] = {"kind": "diverged", "t": t, "reason": why}
            st["k"] += 1
            return st, np.full(len(self.out_src_), np.nan)
        nb = self.filter_model_.n_bus
        out = self._outputs_at(st, proc, st["u"][:nb] + 1j * st["u"][nb:])
        st["k"] += 1
        return st, out

    # ---- a fault nobody told of, reconstructed when its line opens ------------------------------------
    def _remember(self, before, st, z):
        """After a frame: the first frame with an injection or a disturbance starts a *pending*
        disturbance, kept with the state before it (``before``, a copy without these keys) and this
        frame's z; the frames after it join it whether flagged or not (at one PMU a fault's frames
        are not all flagged), until ``FAULT_MAX_FRAMES`` have passed or a breaker operation ends it."""
        if st["failure"] is not None:
            st["pending"] = None
        elif st["pending"] is not None:
            start, frames = st["pending"]
            st["pending"] = (start, frames + [np.asarray(z, dtype=float).copy()])
            if len(frames) + 1 > FAULT_MAX_FRAMES:
                st["pending"] = None
        elif st["injection"]:
            st["pending"] = (before, [np.asarray(z, dtype=float).copy()])

    @staticmethod
    def _snapshot(st):
        """The state as it is, without the pending disturbance: a shallow copy, since a frame puts new
        arrays in its state and never writes into the old ones (a reconstruction starts from it)."""
        return {k: v for k, v in st.items() if k != "pending"}

    def _reconstruct_fault(self, state, z_t):
        """Where this frame holds a breaker operation it is told of (a line opened at t_op) and a
        disturbance is pending (:meth:`_remember`), its first frame the one after t_q: protection
        opens a line because it carries a fault. So it re-estimates the frames after t_q as if told
        of a bolted fault (``FAULT_Z``) on that line from t_q to t_op, at each place of
        ``FAULT_LOCATIONS`` and then nearer the best (:meth:`_fault_places`: 13 places in all), and
        goes on from the place whose frames predict the PMUs best: the least sum of the innovations'
        chi-square at the network's voltages, under the designer's R (the prediction-error form of
        the likelihood, its log-determinant left out). Returns (state, output) of this frame, or None
        where there is nothing to reconstruct. The frames before this one keep the estimates they
        streamed; only this frame's and the later ones change. The inception t_q is the frame
        before the first flagged one: exact where a fault starts on a frame, up to one frame early
        otherwise."""
        events, pending = state["events"], state["pending"]
        t = state["k"] * self.dt_
        ops = [op for op in (events.breakers if events is not None else ())
               if t - self.dt_ + EPS_T < op.t <= t + EPS_T]
        if pending is None or not ops or state["k"] == 0:
            return None
        op = ops[0]
        start, frames = pending
        t_q = (start["k"] - 1) * self.dt_
        frames = list(frames) + [np.asarray(z_t, dtype=float)]
        best = None
        tried = {}
        for loc in self._fault_places(tried):
            fit, st, out = self._replay(start, frames, events, (
                (0.0, Topology()),
                (t_q, Topology(fault=Fault(branch=op.line, location=loc, z_pu=FAULT_Z))),
                (op.t, Topology(outages=frozenset({op.line}))), *self._told_after(events, op.t)))
            tried[loc] = fit
            if np.isfinite(fit) and (best is None or fit < best[0]):
                best = (fit, st, out, loc)
        if best is None:
            return None
        _, st, out, loc = best
        return self._go_on(st, events, (op.line, loc, t_q, op.t)), out

    def _candidate_lines(self, events):
        """The lines a fault cleared with no line opened is searched on: every line of the design
        model in service and not out in the configuration it is told of, transformers left out."""
        m = self.filter_model_
        out = set(events.outages)
        return [name for name, b in zip(m.branch_names, m.case.branches)
                if b.in_service and not b.transformer and name not in out]

    @staticmethod
    def _told_after(events, t):
        """The topologies it is told of that begin after t (later breaker operations): a
        hypothesis's network goes on to them as the stream's would."""
        return [(t0, topo) for t0, topo in events.segments() if t0 > t + EPS_T]

    def _replay(self, start, frames, events, segments):
        """The frames z of a pending disturbance re-estimated from the state ``start`` as if told of
        the topologies ``segments``: (the PMU innovations' chi-square summed over them, inf where the
        hypothesis diverged; the state after the last; its output)."""
        st = self.init_state(dataclasses.replace(events, _segments=tuple(segments)))
        st.update({k: v for k, v in start.items() if k not in ("proc", "Y", "Yri", "patterns", "handling",
                                                               "events")})
        st["fit"], st["handling"] = 0.0, False
        out = None
        for z in frames:
            # served here, by the hypothesis's own process, not yielded: in lockstep the batch
            # serves each kind of call at the time its first request gives, and these frames
            # are the past ones, not the frame the streams beside it are at
            st, out = run_frame(self._frame_alone(st, z))
        ok = st["failure"] is None and np.isfinite(st["fit"])
        return (st["fit"] if ok else np.inf), st, out

    @staticmethod
    def _go_on(st, events, found):
        """The chosen hypothesis's state, to go on from: its network (its later topologies are what
        it was told), the disturbance rules back on for what may come, and no second reconstruction
        of this disturbance."""
        st.update({"fit": None, "handling": True, "events": events, "pending": None, "fault_found": found})
        return st

    def _search_fault(self, state, z_t):
        """Where a disturbance is pending (:meth:`_remember`) and has lasted ``SEARCH_WAIT`` frames
        with no breaker operation in them or in the ``FAULT_MAX_FRAMES`` before, a fault cleared
        with no line opened: the frames since t_q (the frame before its first flagged one) are
        re-estimated as if told of a bolted fault on a line from t_q to a clearing time, the line,
        the place and the time searched in stages (:meth:`_search_stages`, see
        ``SEARCH_WAIT``): every line in service that is not a transformer, at its middle; the best
        lines along them; the best place's clearing time; its neighbours. It goes on from the
        hypothesis with the least sum of the innovations' chi-square (designer's R), where that sum
        is at most ``SEARCH_ACCEPT`` of the sum that the frames re-estimated with no fault give; else
        returns None, and the stream goes on as it was. Returns (state, output) of this frame, or
        None."""
        pending = state["pending"]
        if pending is None or state["k"] == 0 or len(pending[1]) != SEARCH_WAIT:
            return None
        events = state["events"] if state["events"] is not None else EventInfo("none")
        start, frames = pending
        t_q = (start["k"] - 1) * self.dt_
        t = state["k"] * self.dt_
        if any(t_q - FAULT_MAX_FRAMES * self.dt_ - EPS_T < op.t <= t + EPS_T for op in events.breakers):
            # a line opened since, or shortly before (its own transient): the fault is the tripped
            # one's (infer_fault), not one cleared with no line opened
            return None
        frames = list(frames) + [np.asarray(z_t, dtype=float)]
        fits, best = self._search_stages(start, frames, events, t_q, self._told_after(events, t))
        if best is None:
            return None
        fit, st, out, (line, loc, dur) = best
        if fit > SEARCH_ACCEPT * self._replay(start, frames, events,
                                              ((0.0, Topology()), *self._told_after(events, t)))[0]:
            return None  # it does not explain the disturbance: no fault on a line is found
        return self._go_on(st, state["events"], (line, loc, t_q, t_q + dur)), out

    def _search_stages(self, start, frames, events, t_q, later):
        """The search of :meth:`_search_fault` over the frames z ``frames`` from the state ``start``:
        bolted faults from t_q, cleared with no line opened, then the topologies ``later``. Returns
        ({(line, place, clearing time): chi-square sum, inf where it diverged}, the best as (fit,
        state, output, key) or None); the first dict's first keys are the first stage's, in the
        order of :meth:`_candidate_lines`."""
        fits, best = {}, [None]

        def score(line, loc, dur):
            key = (line, round(loc, 6), round(dur, 6))
            if key not in fits:
                fit, st, out = self._replay(start, frames, events, (
                    (0.0, Topology()),
                    (t_q, Topology(fault=Fault(branch=line, location=key[1], z_pu=FAULT_Z))),
                    (t_q + key[2], Topology()), *later))
                fits[key] = fit
                if np.isfinite(fit) and (best[0] is None or fit < best[0][0]):
                    best[0] = (fit, st, out, key)
            return fits[key]

        for line in self._candidate_lines(events):
            for dur in SEARCH_DURATIONS:
                score(line, 0.5, dur)
        by_line = {}
        for (line, _, dur), fit in fits.items():
            by_line[line] = min(by_line.get(line, (np.inf, dur)), (fit, dur))
        for line in sorted(by_line, key=lambda ln: by_line[ln][0])[:SEARCH_LINES]:
            for loc in FAULT_LOCATIONS:
                score(line, loc, by_line[line][1])
        if best[0] is None:
            return fits, None
        line, loc, _ = best[0][3]
        for dur in SEARCH_FINE_DURATIONS:
            score(line, loc, dur)
        step_loc, step_t = SEARCH_STEPS
        for _ in range(SEARCH_ROUNDS):  # a compass search on (place, clearing time) from the best
            line, loc, dur = best[0][3]
            for near_loc, near_t in ((loc - step_loc, dur), (loc + step_loc, dur), (loc, dur - step_t),
                                     (loc, dur + step_t)):
                if 0.0 < near_loc < 1.0 and near_t > 0.0:
                    score(line, near_loc, near_t)
            if best[0][3] == (line, loc, dur):  # no neighbour better: nearer ones
                step_loc, step_t = step_loc / 2, step_t / 2
        return fits, best[0]

    @staticmethod
    def _fault_places(tried):
        """The places tried along the line, a generator over ``tried`` ({place: fit}, filled by the
        caller): ``FAULT_LOCATIONS``, then the best one's neighbours at half and a quarter of their
        spacing (0.05, 0.025), each once."""
        yield from FAULT_LOCATIONS
        step = FAULT_LOCATIONS[1] - FAULT_LOCATIONS[0]
        for _ in range(2):
            step /= 2
            best = min(tried, key=tried.get)
            for loc in (round(best - step, 6), round(best + step, 6)):
                if 0.0 < loc < 1.0 and loc not in tried:
                    yield loc

    def _innovation_chi2(self, proc, y, v, z, t):
        """The PMU rows' chi-square at the prior y and the network's voltages v from it (z - h by
        the designer's R, angles wrapped): how well the hypothesis predicts this frame."""
        keep = self._usable_channels(z)
        if not keep.size:
            return 0.0
        r = self._pmu_residual(proc, y, v, z, keep, t)
        return float(np.sum(r**2 / self.r_[keep] ** 2))

    def _pmu_residual(self, proc, y, v, z, keep, t):
        """z - h over the channels ``keep``, angles wrapped (deg): at the lag states of y and the bus
        voltages v (n_bus,) complex."""
        r = z[keep] - self._pmu_h(proc, y, v, proc.segment_before(t))[keep]
        theta = ((keep % 3) == 1) & (keep < proc.m3)
        r[theta] = _wrap_deg(r[theta])
        return r

    # ---- the residuals and their Jacobian -------------------------------------------------------------
    def residuals(self, st, proc, s, z, keep, t):
        """(r, the balance residual g (n_bus,) complex): r = [z - h(s) over the channels ``keep``
        (angles wrapped, deg), -g as 2 n_bus real rows], at the stacked state s (N,)."""
        m = self.filter_model_
        n, nb = proc.n, m.n_bus
        y, v = s[:n], s[n:n + nb] + 1j * s[n + nb:]
        r_pmu = self._pmu_residual(proc, y, v, z, keep, t)
        g = self._balance(st, proc, y, v, t)
        return np.concatenate([r_pmu, -g.real, -g.imag]), g

    def _pmu_h(self, proc, y, v, seg):
        """PMU channels (3k + 2c,) from the bus voltages v (n_bus,) and the lag states: V, theta deg,
        f, then each current channel's Re and Im, I = Yc V in the topology ``seg``: linear in u."""
        zl = y[proc.nx:]
        vp = v[proc.cols]
        theta = zl + _wrap_rad(np.angle(vp) - zl)
        out = np.empty(proc.n_meas)
        m3 = proc.m3
        out[0:m3:3] = np.abs(vp)
        out[1:m3:3] = np.rad2deg(theta)
        out[2:m3:3] = 1.0 + (theta - zl) / (self.filter_model_.omega_b * self.pmu_tf)
        if proc.currents:
            i = proc.y_cur[id(proc.ctx[seg])] @ v
            out[m3::2], out[m3 + 1::2] = i.real, i.imag
        return out

    def _balance(self, st, proc, y, v, t):
        """g = Y V - I_N(E''(x)) - I_zip(V) (n_bus,) complex in the topology of the interval ending at t."""
        m = self.filter_model_
        seg = proc.segment_before(t)
        ctx = proc.ctx[seg]
        e = m.emf(y[None, : proc.nx], ctx)[0]
        return st["Y"][seg] @ v - m.norton_current(e)[0] - m.load_current(v[None], ctx)[0]

    def jacobian(self, st, proc, s, keep, t):
        """J = -d r / d s (the rows' derivative, m x N), sparse CSR, assembled from triplets in one
        call: the PMU rows and Y analytic, the EMF columns exact (linear in the fluxes; j E'' in
        delta), the ZIP loads by forward differences."""
        rows, cols, vals, shape = self._jacobian_triplets(st, proc, s, keep, t)
        return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=shape)

    def _jacobian_triplets(self, st, proc, s, keep, t):
        """(rows, cols, vals, shape) of :meth:`jacobian`'s entries (a (row, col) may repeat: the
        entries add up)."""
        m = self.filter_model_
        n, nb = proc.n, m.n_bus
        y, v = s[:n], s[n:n + nb] + 1j * s[n + nb:]
        seg = proc.segment_before(t)
        ctx = proc.ctx[seg]
        parts = [self._pmu_triplets(proc, v, keep, seg)]
        yr = st["Yri"][seg]  # COO of [[G, -B], [B, G]]: the balance rows' u columns
        parts.append((yr.row, yr.col + n, yr.data))
        parts.append(self._emf_triplets(proc, y, ctx))
        if not m._linear_loads:
            parts.append(self._zip_triplets(v, ctx, n))
        mp = keep.size
        rows = np.concatenate([parts[0][0]] + [p[0] + mp for p in parts[1:]])
        cols = np.concatenate([p[1] for p in parts])
        vals = np.concatenate([p[2] for p in parts])
        return rows, cols, vals, (mp + 2 * nb, n + 2 * nb)

    def _pmu_triplets(self, proc, v, keep, seg):
        """The PMU rows' derivatives: V, theta (deg) and f of PMU j in its bus's Re V, Im V, and f in
        its lag state; a current channel's Re I, Im I in the Re V, Im V of its branch's buses (the
        constant entries of Yc in the topology ``seg``); only the channels ``keep``, renumbered in
        their order."""
        m = self.filter_model_
        n, nb = proc.n, m.n_bus
        k = len(proc.cols)
        vp = v[proc.cols]
        a2 = np.maximum(np.abs(vp) ** 2, 1e-12)
        a = np.sqrt(a2)
        d_th = (-vp.imag / a2, vp.real / a2)  # d theta / d (Re V, Im V), rad
        kf = m.omega_b * self.pmu_tf
        j = np.arange(k)
        rows, cols, vals = [], [], []
        for c, (dr, di) in enumerate(((vp.real / a, vp.imag / a), (np.rad2deg(d_th[0]), np.rad2deg(d_th[1])),
                                     (d_th[0] / kf, d_th[1] / kf))):
            rows += [3 * j + c, 3 * j + c]
            cols += [n + proc.cols, n + nb + proc.cols]
            vals += [dr, di]
        rows.append(3 * j + 2)
        cols.append(proc.nx + j)
        vals.append(np.full(k, -1.0 / kf))
        if proc.currents:  # Re I = G u_re - B u_im, Im I = B u_re + G u_im with Yc = G + jB
            term, bus = np.nonzero(proc.y_cur[id(proc.ctx[seg])])
            yc = proc.y_cur[id(proc.ctx[seg])][term, bus]
            r_re, r_im = proc.m3 + 2 * term, proc.m3 + 2 * term + 1
            rows += [r_re, r_re, r_im, r_im]
            cols += [n + bus, n + nb + bus, n + bus, n + nb + bus]
            vals += [yc.real, -yc.imag, yc.imag, yc.real]
        rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        new = np.full(proc.n_meas, -1)
        new[keep] = np.arange(keep.size)
        ok = new[rows] >= 0
        return new[rows[ok]], cols[ok], vals[ok]

    def _emf_triplets(self, proc, y, ctx):
        """-d[Re; Im] I_N / dx: E''_g depends on machine g's own states only, so one batched EMF
        call perturbs each kind of EMF state on every machine at once."""
        m = self.filter_model_
        nb = m.n_bus
        x = y[: proc.nx]
        pert = np.repeat(x[None], len(self.emf_states_) + 1, axis=0)
        for r, (kind, j, _) in enumerate(self.emf_states_):
            if kind != "delta":
                pert[r, j] += 1.0  # E'' is linear in the fluxes: a unit step gives the slope exactly
        e = m.emf(pert, ctx)[0]
        e0 = e[-1]
        rows, cols, vals = [], [], []
        for r, (kind, j, g) in enumerate(self.emf_states_):
            de = 1j * e0[g] if kind == "delta" else e[r, g] - e0[g]
            c = -de / (1j * m.xpp_sys[g])  # d(-I_N)/dx at the machine's bus
            b = m.gen_bus[g]
            rows += [b, nb + b]
            cols += [j, j]
            vals += [c.real, c.imag]
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)

    def _zip_triplets(self, v, ctx, n):
        """-d[Re; Im] I_zip / du: each bus's load current depends on its own voltage only; forward
        differences in Re V and Im V, every bus at once."""
        m = self.filter_model_
        nb = m.n_bus
        eps = 1e-7 * (1.0 + np.abs(v))
        i = m.load_current(np.stack([v + eps, v + 1j * eps, v]), ctx)
        d_re, d_im = (i[0] - i[2]) / eps, (i[1] - i[2]) / eps
        b = np.arange(nb)
        rows = np.concatenate([b, nb + b, b, nb + b])
        cols = np.concatenate([n + b, n + b, n + nb + b, n + nb + b])
        vals = -np.concatenate([d_re.real, d_re.imag, d_im.real, d_im.imag])
        return rows, cols, vals

    # ---- the update -------------------------------------------------------------------------------
    def _update(self, st, proc, z, v_prior, t, freeze_machines=False):
        """The iterated, reweighted update of one frame (see the module docstring); returns
        (y, P, u, the PMU rows' weighted squared residual, its row count, whether a bus carries an
        injection the model does not have). ``freeze_machines``: the model's states keep their
        prediction (their prior spread is left out of the solve and kept); the bus voltages and the
        PMU lags are estimated."""
        n, nx = proc.n, proc.nx
        keep = self._usable_channels(z)
        s_pr = np.concatenate([st["y"], v_prior.real, v_prior.imag])
        P_prior = st["P"]
        P = P_prior
        if freeze_machines:
            P = P_prior.copy()
            P[:nx, :] = 0.0
            P[:, :nx] = 0.0
        # the PMU rows' noise: R times the stream's factor of each channel kind (V, theta, f, current)
        group = np.where(keep < proc.m3, keep % 3, 3)
        r2_kind = self.r_[keep] ** 2 * st["r_factor"][group]
        r2 = r2_kind
        sg2 = self.sigma_g_**2 * self._factor_in_use(st)
        s = self._start(proc, s_pr, z, keep)
        mp = keep.size
        # the current channels' rows among the kept ones, and their terminal (Huber-weighted pairs)
        cur = np.flatnonzero(keep >= proc.m3)
        term = (keep[cur] - proc.m3) // 2
        for it in range(int(self.iterations)):
            r, g = self.residuals(st, proc, s, z, keep, t)
            if cur.size:  # a terminal whose current the model's branch does not explain (a fault on it)
                r2 = r2_kind.copy()
                r2[cur] /= self._current_weights(r[cur], r2[cur], term)[term]
            rows, cols, vals, shape = self._jacobian_triplets(st, proc, s, keep, t)
            pattern = self._pattern(st, proc, t, keep, rows, cols, shape)
            Jy, u_vals = pattern.split(vals)
            JPy = Jy @ P  # (m, n) dense: sparse rows times the dense prior
            S = np.asarray(Jy @ JPy.T)
            # the balance rows' variance from the machine states' prior (the diagonal of J_y P J_y'): a
            # bus whose residual the machines' uncertainty explains is not an unknown injection
            var_x = np.diag(S)[mp:].copy()
            w = self._weights(g, var_x, sg2)
            pattern.add_ju_jut(S, u_vals, self.v_prior**2)
            S[np.diag_indices_from(S)] += np.concatenate([r2, sg2 / w, sg2 / w])
            L = scipy.linalg.cholesky(S, lower=True, check_finite=False)
            d = s - s_pr
            nu = r + np.bincount(rows, weights=vals * d[cols], minlength=shape[0])  # r + J (s - s_pr)
            a = scipy.linalg.cho_solve((L, True), nu, check_finite=False)
            step = np.concatenate([JPy.T @ a, self.v_prior**2 * pattern.ju_t(u_vals, a)])
            s_new = s_pr + step
            moved = float(np.max(np.abs(s_new - s)))
            s = s_new
            if moved < STEP_TOL:
                break
        st["iterations_used"] = it + 1
        if self.adapt_g or self.adapt_r:
            st["g_stats"] = self._group_redundancy(L, a, np.concatenate([r2, sg2 / w, sg2 / w]),
                                                   np.concatenate([group, np.full(2 * w.size, 4)]),
                                                   np.concatenate([np.ones(mp, bool), w >= 1.0, w >= 1.0]),
                                                   first=0 if self.adapt_r else mp)
        r, g = self.residuals(st, proc, s, z, keep, t)
        w = self._weights(g, var_x, sg2)
        st["w"] = w
        # the covariance at the last linearisation: P - (J_y P)' S^-1 (J_y P) for y's block
        W = scipy.linalg.solve_triangular(L, JPy, lower=True, check_finite=False)
        P_post = P - W.T @ W
        # the divergence watch's statistic on the designer's R (the adapted factors would explain away
        # the misfit it watches for)
        value = float(np.sum(r[:mp] ** 2 * st["r_factor"][group] / r2)) if mp else 0.0
        if freeze_machines:  # no cross-covariance was used, none is created: the x block is the prior's
            P_post[:nx, :nx] = P_prior[:nx, :nx]
        return s[:n], 0.5 * (P_post + P_post.T), s[n:], value, mp, bool(np.min(w) < INJECTION_W)

    def _current_weights(self, r, r2, term):
        """Huber's weights per current terminal on its rows' residuals r (standardised by their noise
        r2): rho = sqrt of the mean of r^2 / r2 over the terminal's kept rows. A line with a fault
        nobody told of carries a current its two-port does not give; this weight makes its channels
        an outlier, as the balance weights make its buses an unknown injection. Indexed by terminal."""
        n_t = int(term.max()) + 1
        rho = np.sqrt(np.bincount(term, weights=r**2 / r2, minlength=n_t)
                      / np.maximum(np.bincount(term, minlength=n_t), 1))
        return np.minimum(1.0, self.huber_c / np.maximum(rho, 1e-300))

    def _pattern(self, st, proc, t, keep, rows, cols, shape):
        """J's sparsity in this frame's topology and channels (:class:`_JacobianPattern`), built on
        first use and kept in the stream's state."""
        key = (proc.segment_before(t), keep.tobytes())
        cache = st.setdefault("patterns", {})
        if key not in cache:
            cache[key] = _JacobianPattern(rows, cols, shape, proc.n)
        return cache[key]

    def _start(self, proc, s_pr, z, keep):
        """The Gauss-Newton's first point: the prior with the measured phasors put in at the PMU buses
        whose V and theta are usable. The balance residuals there then show at once a fault the
        prediction does not have, so the first weights already see it (from the prior alone, where
        the network is the model's, every weight is 1 and the first step spreads the fault's
        current over the machines)."""
        s = s_pr.copy()
        nb = self.filter_model_.n_bus
        have = np.zeros(proc.n_meas, bool)
        have[keep] = True
        m3 = proc.m3
        ok = have[0:m3:3] & have[1:m3:3]
        b = proc.cols[ok]
        v = z[0:m3:3][ok] * np.exp(1j * np.deg2rad(z[1:m3:3][ok]))
        s[proc.n + b], s[proc.n + nb + b] = v.real, v.imag
        return s

    def _chi2_disturbed(self, st, proc, z, t):
        """The EKF's disturbance test (:meth:`_is_disturbed`) on this frame's PMU innovations, with the
        bus voltages as the model's network gives them from the prior y (the EKF's h, H and S). The
        balance weights see an injection only where PMUs look at it; this test sees that the PMUs'
        network is not the model's from any PMU (a remote fault at one PMU)."""
        keep = self._usable_channels(z)
        if not keep.size:
            return False
        _, _, res, _, _, S = yield from self._linearised_innovation(st, proc, z, keep, t)
        return self._is_disturbed(st, cho_nis(res[keep], S)[0], keep.size)

    def _is_disturbed(self, st, d2, m):
        """The EKF's test (:meth:`EKF._is_disturbed`) with this estimator's own threshold,
        ``dist_factor`` times the chi-square point where the EKF's is ``DIST_FACTOR`` times it: d2 is
        scaled instead, so that the EKF's rules (handling, the longest run of flagged frames) stay one."""
        return super()._is_disturbed(st, d2 * (DIST_FACTOR / self.dist_factor), m)

    def _q_disturbance(self):
        """The EKF's disturbed process noise (:meth:`EKF._q_disturbance`), and for every flux state at
        least FLUX_STEP per frame: a fault the prediction does not have moves the subtransient
        fluxes within a frame (T''d0 ~ 30 ms), and without room there the update would explain the
        changed E'' by turning the rotor angle instead."""
        Q = super()._q_disturbance()
        m = self.filter_model_
        d = np.diag(Q).copy()
        for k in ("psi1d", "psi2q"):  # the subtransient windings; the transient ones (T'd0, T'q0 ~ 1 s) move slowly
            d[m.sl[k]] = np.maximum(d[m.sl[k]], FLUX_STEP**2)
        d[m.n_states:] = np.maximum(d[m.n_states:], LAG_STEP**2)
        return np.diag(d)

    def _weights(self, g, var_x, sg2):
        """Huber's weights per bus on the balance residual g (n_bus,) complex, standardised by the
        balance noise ``sg2`` (n_bus,: sigma_g,b^2, times the stream's factor) and the variance
        ``var_x`` (2 n_bus,) that the machine states' prior gives each row: rho_b = sqrt of the mean
        of g_r^2 / (sigma_g,b^2 + var_r) over the bus's two rows."""
        nb = g.size
        rho = np.sqrt(0.5 * (g.real**2 / (sg2 + var_x[:nb]) + g.imag**2 / (sg2 + var_x[nb:])))
        return np.minimum(1.0, self.huber_c / np.maximum(rho, 1e-300))

    @staticmethod
    def _group_redundancy(L, a, W, group, use, first=0):
        """(sum of e_i^2 / W_i, sum of redundancy numbers) per group of rows (5,: the PMU rows' V,
        theta, f and current rows, the balance rows), over the rows ``use``, from the last
        Gauss-Newton step's factor L of S = J P^- J' + W, a = S^-1 nu and W (m,) that step's noise
        variances.

        The linearised posterior residual of row i is e_i = W_i a_i, and its redundancy number (the
        share of its noise left in the residual, 1 - (J P^+ J')_ii / W_i) is r_i = W_i (S^-1)_ii, as
        J P^+ J' = A - A S^-1 A = W - W S^-1 W with A = S - W. If W is right, E[e_i^2 / W_i] = r_i:
        Foerstner's variance component estimation (Helmert's, one step a frame). The groups are
        estimated together because they compete for one residual: a balance noise estimated alone
        grew where the PMUs' R was too small for their noise (the paper's alpha noise, drawn per
        scenario, against an R from the training data). ``use``: False for a down-weighted bus's
        rows (an injection says nothing about the noise of the others). ``first``: only rows from
        this one on are counted (the balance rows, ``mp``, when R's factors are not estimated): the
        diagonal of S^-1 there needs only L's trailing block, as column j of L^-1 is zero above row j."""
        m = L.shape[0]
        inv = scipy.linalg.solve_triangular(L[first:, first:], np.eye(m - first), lower=True, check_finite=False)
        s_inv = np.einsum("ij,ij->j", inv, inv)  # the diagonal of S^-1 = L^-T L^-1, rows first..m
        sel = use[first:]
        num = np.bincount(group[first:][sel], weights=(W * a**2)[first:][sel], minlength=5)
        den = np.bincount(group[first:][sel], weights=(W[first:] * s_inv)[sel], minlength=5)
        return num, den

    @staticmethod
    def _factor_in_use(st):
        """The balance noise's factor of this update: the stream's lambda, but at least 1 (the prior's
        ``q_g``) while an injection is on (the frame before found one, or this frame's first solve
        did): lambda is the model's mismatch in quiet frames, and a network that carries an unknown
        injection is not quiet. Measured on the check data with the balance factor alone (a fault on
        16-17 told only by its breaker, 39 PMUs): with lambda there too, the fault-on frames scored
        2.78 % against 2.47 %."""
        lam = st["g_factor"]
        return max(lam, 1.0) if (st["injection"] or st.get("g_hold")) else lam

    def _adapt_noise(self, st):
        """Update the stream's balance-noise factor lambda, and the PMU channels' R factors, from a
        quiet frame's statistics (:meth:`_group_redundancy`): per group, exponentially weighted sums
        of the weighted squared residuals and of the redundancy over the last ``g_memory`` frames,
        started at a factor 1 with the weight of ``ADAPT_PRIOR`` rows; the factor is their ratio
        (each frame's squared residuals in the units of the factor it used), within
        ``ADAPT_BOUNDS``. Only frames with no injection and no disturbance, this one or the one
        before, count: a fault the model does not have is not its mismatch. What it estimates is the
        noise the model's balance shows on this grid, measured by the PMUs alone, so the same
        estimator is tight where the model is exact and loose where it is off, with no look at any
        world's truth."""
        if st["g_stats"] is None:
            return
        num, den = st["g_stats"]
        beta = 1.0 - 1.0 / float(self.g_memory)
        lam = np.append(st["r_factor"], self._factor_in_use(st))
        # the sums in units of the factors' noise: num / den estimates lambda_true / lambda_in_use
        s_num, s_den = st["g_sums"]
        s_num, s_den = beta * s_num + num * lam, beta * s_den + den
        st["g_sums"] = (s_num, s_den)
        new = np.clip(s_num / s_den, *ADAPT_BOUNDS)
        if self.adapt_g:
            st["g_factor"] = float(new[4])
        if self.adapt_r:
            st["r_factor"] = new[:4]

    def _diverged(self, st):
        why = super()._diverged(st)
        if why is None and st["u"] is not None and not np.isfinite(st["u"]).all():
            return "non-finite bus voltages"
        if why is None and st["u"] is not None:
            nb = self.filter_model_.n_bus
            vabs = np.hypot(st["u"][:nb], st["u"][nb:])
            if np.any(vabs > PLAUSIBLE["flux"]):
                return f"implausible bus voltage {vabs.max():.4g} p.u."
        return why

