"""EKF and UKF dynamic state estimation of the whole system, on filterpy.

Filter state (n = n_states + k): every dynamic state of the grid model (delta, omega,
psifd, psi1d, psi1q, psi2q of each machine; VR, Efd, the rate-feedback state of each
exciter; the valve and reheater states of each governor) plus the PMU filter's lag state
of each of the k PMU buses, so that the measured frequency is modelled exactly as the PMU
forms it (f = 1 + (theta - z)/(omega_b Tf), Tf dz/dt = theta - z).

Process model: the grid model's own equations (:class:`dsebench.grid_models.dynamics.GridModel`,
the filter's copy of it: the design model the harness gives, or that model perturbed further
with ``model_error``), integrated from frame to frame with ``substeps`` RK4 steps; the network
is solved inside (Kron-reduced per topology). The filter models exactly the topologies the
:class:`dsebench.estimators.events.EventInfo` given to ``init_state`` lists: at the ``oracle`` level the
fault-on network and the clearing, at ``breakers`` the line opened at its reported time, at
``none`` the pre-fault network throughout (the configuration is known at every level).
Measurement model: V [p.u.], theta [deg] and f [p.u.] of the PMU buses; angle residuals are
wrapped to +-180 degrees.

Documented rules, never tuned per scenario:

- **R** = diag((alpha * s_ref)^2 + s_floor^2 + s_pmu^2) per channel: alpha the PMU noise level,
  s_ref the channel's typical standard deviation over a fault trajectory (from the training
  measurements when given, else from three fault simulations of the filter's own model),
  s_floor the accuracy of a good PMU in a transient (0.1 % in V, 0.05 deg, 1e-4 p.u. = 6 mHz
  in f, within IEEE C37.118.1's limits), which also covers the filter's own discretisation,
  and s_pmu the sigma of the PMUs' named error model where the problem has one (``c37.118``:
  the datasheet of a compliant PMU, which an operator knows).
- **Q** = diag(q^2) per frame with q a base level per kind of state (``Q_BASE``) times
  ``q_scale`` times (1 + 20 * model_error): more model error, more process noise.
- **P0** = diag(p^2) with p per kind (``P0_BASE``) times (1 + 20 * model_error).
- **x0**: the equilibrium of the filter's own model for the configuration (its power flow),
  with its angles aligned to the first PMU frame (the mean angle offset at the PMU buses),
  then corrected by the update with that frame. The true state is never used.

EKF: the transition Jacobian is F = Phi(A h)^substeps with A = d(rhs)/dy at the frame's start
(forward differences, one batched call of n + 1 states) and Phi the RK4 stability polynomial;
a frame split by an event takes the product of Phi(A_i h_i) over its sub-steps, each A_i where
its sub-step starts, in the topology of that sub-step. The measurement Jacobian H by forward
differences in the states the PMUs see. ``tests/test_kalman.py`` checks A and H against central
differences and F against finite differences of the nonlinear propagation.

UKF: filterpy's UnscentedKalmanFilter with Van der Merwe sigma points, all 2n + 1 of them
propagated and measured as one batched call (:class:`dsebench.estimators.kalman_core.BatchUKF`), and
a guarded square root.

Disturbance rules, when the filter is not told the fault (events ``breakers`` or ``none``;
``disturbance_handling``, default on). They look at the innovations only, never at the truth:

- **detect**: a frame whose normalised innovation squared over its m usable channels exceeds
  DIST_FACTOR (10) times the (1 - DIST_P) = 99.99 % point of chi2(m) is disturbed (a fault on:
  the PMUs see a network the model does not have). At most DIST_MAX_FRAMES (15, 0.3 s, longer
  than any fault of the dataset) in a row count as disturbed; a longer one is a lasting model
  error, left to the divergence watch.
- **skip and inflate**: a disturbed frame is predict only, its process noise DIST_Q (10) times Q,
  and each rotor speed's at least dt / (2H), the most one frame of a fault can change it (all
  of the machine's rated power lost; H from the filter's own model).
- **re-anchor**: when the disturbance ends, and at each breaker operation the filter is told
  of, P grows by P0 (REANCHOR = 1 initial standard deviation), and the next RECOVER_FRAMES (10)
  updates weight each channel by Huber's rule (HUBER_C = 1.345 standardised innovations; R_ii
  divided by the weight) in place of the EKF's gate, which would drop every channel of a state
  that is far off.
- disturbed frames stay out of the divergence watch's innovation window.

Streams: ``step`` advances one stream; ``run_streams`` (and ``estimate_many``) advance every stream of
a cell together, one frame at a time, each frame's model evaluations batched over the streams
(:mod:`dsebench.estimators.lockstep`): the same estimates to rounding, fewer and larger model calls.

Failures: a filter whose state or covariance becomes non-finite or physically implausible
(a speed 20 % off nominal, a flux beyond 5 p.u.), whose covariance cannot be repaired, or
whose normalised innovation squared, averaged over 25 frames, stays above 100 times the
99.9 % point of its chi-square band, is stopped and recorded as diverged with the
time; its later estimates are NaN; it never raises. The layout's linearised observability
(rank, condition number, verdict) is a fact about the layout, reported once by
``layout_diagnostics``, not as a failure of each scenario.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.stats import chi2

from dsebench.grid_models.currents import rows_of_channels

from .base import GRID_MODEL, Estimator, StreamEstimates, check_rules, in_range
from .events import as_event_info
from .grid_process import EPS_T, P0_BASE, Q_BASE, R_FLOOR, GridProcess, _wrap_deg
from .kalman_core import (BatchUKF, CovarianceError, cho_nis, ekf_predict, ekf_update, make_ekf, make_points,
                          nis, repair_covariance)
from .lockstep import ProcessBatch, run_frame, run_frames
from .observability import analyse, describe, misspecified_model

#: a state outside these bounds is a diverged filter, whatever its covariance says
PLAUSIBLE = {"omega": 0.2, "flux": 5.0}
#: EKF innovation gate, in standard deviations of the predicted channel
GATE = 6.0
#: below this PMU voltage (p.u.) the angle and frequency channels are not used
V_MIN_ANGLE = 0.1
NIS_WINDOW = 25
NIS_FACTOR = 100.0
#: disturbance rules (events not told; see the module docstring): the chi-square test's false-alarm
#: probability per frame and its factor (the filter's NIS is not calibrated to 1 under model error
#: and noise of unknown spread; a fault's innovations are 10^2 to 10^4 times the noise), the process-noise
#: inflation of a disturbed frame (in standard deviations of Q), the longest disturbance (frames),
#: the re-anchoring (in initial standard deviations), and the frames after it that take Huber-weighted
#: updates (constant HUBER_C) in place of the gate
DIST_P = 1e-4
DIST_FACTOR = 10.0
DIST_Q = 10.0
DIST_MAX_FRAMES = 15
REANCHOR = 1.0
RECOVER_FRAMES = 10
HUBER_C = 1.345


@functools.lru_cache(maxsize=4096)
def _chi2_point(q: float, dof: int) -> float:
    """chi2.ppf(q, dof), kept: scipy's ppf costs 0.2 ms a call, and the filters ask it every frame
    for one of a few channel counts."""
    return float(chi2.ppf(q, dof))


TWO_PI = 2.0 * np.pi


def _turns_off_anchor(anchor, theta, delta):
    """Whole turns (integers, as floats) that put each reported angle back on its branch.

    An angle is defined modulo one turn; the dataset reports continuous ones (the simulator keeps
    each bus angle nearest its lag state, and integrates the rotor angles). An estimate that swings
    wrongly through a fault can end a turn off: an unmeasured bus's angle, followed frame by frame,
    went round the other way, or an estimated rotor slipped a pole. Physically nothing is wrong
    afterwards, but the reported angle is 360 degrees off for the rest of the record, and in the
    pooled metric one such angle in one scenario outweighs the rest of a cell's error
    (docs/kalman.md, "Angles a turn off"). The branch is set against the system's rotation since
    the first frame: the median over machines of delta - delta_0, robust to a minority that
    slipped. ``anchor``: (theta_0, delta_0) of the first frame (rad); ``theta`` (n_bus,), ``delta``
    (n_gen,) now (rad). Returns (turns_bus, turns_gen): for each angle the k that puts
    angle + 2 pi k within half a turn of its anchor plus the rotation; all 0 in a trajectory whose
    angles stay within half a turn of the system's, as every stable one does."""
    theta0, delta0 = anchor
    rotation = float(np.median(delta - delta0))
    return np.round((theta0 + rotation - theta) / TWO_PI), np.round((delta0 + rotation - delta) / TWO_PI)


class _KalmanBase(Estimator):
    """Common parts of the EKF and the UKF (hyperparameters: see the subclasses)."""

    needs = frozenset({GRID_MODEL})  # training data, when given, only set the typical signal spread in R

    def __init__(self, model_error=0.0, model_seed=0, substeps=2, q_scale=1.0, pmu_tf=0.05,
                 disturbance_handling=True, current_error=0.02):
        self.model_error = model_error
        self.model_seed = model_seed
        self.substeps = substeps
        self.q_scale = q_scale
        self.pmu_tf = pmu_tf
        self.disturbance_handling = disturbance_handling
        self.current_error = current_error

    def _rules(self):
        return self._model_rules() + [
            ("disturbance_handling", isinstance(self.disturbance_handling, (bool, np.bool_)), "true or false"),
        ]

    def _model_rules(self):
        """The rules of the hyperparameters of the filter's model and noise, which every subclass has."""
        return [
            ("model_error", in_range(self.model_error, 0, 1, high_open=True), "a number in [0, 1)"),
            ("model_seed", in_range(self.model_seed, 0, integer=True), "an integer >= 0"),
            ("substeps", in_range(self.substeps, 1, integer=True), "an integer >= 1"),
            ("q_scale", in_range(self.q_scale, 0, low_open=True), "a number > 0"),
            ("pmu_tf", in_range(self.pmu_tf, 0, low_open=True), "a time constant > 0 [s]"),
            ("current_error", in_range(self.current_error, 0), "a number >= 0 (a fraction of the terminal current)"),
        ]

    def check_params(self):
        check_rules(self, self._rules())

    # ---- fitting: the filter's own model, R, Q, P0, observability -------------------------------------
    def _fit(self, problem, train, val, seed):
        true_model = problem.grid
        self.filter_model_ = (misspecified_model(true_model, self.model_error, self.model_seed)
                              if self.model_error else true_model)
        m = self.filter_model_
        layout = tuple(int(b) for b in problem.layout)
        self.layout_ = layout
        self.dt_ = float(problem.dt)
        inflate = 1.0 + 20.0 * float(self.model_error)
        self.currents_ = rows_of_channels(m, problem.channels)
        proc = GridProcess(m, layout, self.dt_, self.substeps, self.pmu_tf, currents=self.currents_)
        kinds = proc.kinds()
        self.q_ = np.array([Q_BASE[k] for k in kinds]) * self.q_scale * inflate
        self.p0_ = np.array([P0_BASE[k] for k in kinds]) * inflate
        s_ref = self._signal_spread(problem, train, proc)
        floor = np.array([R_FLOOR[c.split("_")[0]] for c in problem.channels])
        self.r_ = np.sqrt((problem.noise_alpha * s_ref) ** 2 + floor**2 + self._error_model_sigma(problem, proc) ** 2
                          + self._current_model_sigma(problem, proc) ** 2)
        self.observability_ = analyse(m, layout, dt=self.dt_, substeps=self.substeps, pmu_tf=self.pmu_tf,
                                      r_std=self.r_, currents=self.currents_)
        self._outputs_map(problem)

    def _current_model_sigma(self, problem, proc):
        """The current channels' error from the filter's own branch model (0 on the other channels):
        ``current_error`` times each terminal's current at the design operating point (at least
        I_MIN_PU). A two-port off by a fraction misstates its current by as much, where the PMU's
        own error is 0.24 %; without this term the currents of a grid 5 % off its model read as
        20-sigma innovations every frame, and the divergence watch stops the filter."""
        from dsebench.grid_models.pmu import I_MIN_PU

        out = float(self.current_error) * np.maximum(self._operating_currents(problem, proc), I_MIN_PU)
        out[:proc.m3] = 0.0
        return out

    @staticmethod
    def _operating_currents(problem, proc):
        """|I| of each current channel's terminal at the design operating point, per channel (both
        components of a terminal read its magnitude; 0 on the V, theta, f channels)."""
        i = np.zeros(problem.n_channels)
        if proc.currents:
            i[proc.m3::2] = i[proc.m3 + 1::2] = np.abs(proc.y_cur[id(proc.ctx[0])] @ proc.op.v0)
        return i

    @staticmethod
    def _error_model_sigma(problem, proc):
        """The per-channel error of the PMUs' named error model (a compliant PMU's datasheet), else 0;
        a current channel's at the design operating point's current of its terminal."""
        if not problem.noise_model:
            return np.zeros(problem.n_channels)
        from dsebench.grid_models.pmu import c37_118_sigma

        return c37_118_sigma(problem.channels, f_nominal_hz=problem.grid.case.frequency_hz,
                             i=_KalmanBase._operating_currents(problem, proc))

    def _signal_spread(self, problem, train, proc):
        """Typical std of each channel over a fault trajectory (train data, else own-model faults)."""
        if train is not None:
            Z = np.asarray(train.Z, dtype=float)
            spread = np.nanmean(np.nanstd(Z, axis=1), axis=0)
            return spread / np.sqrt(1.0 + problem.noise_alpha**2)
        from dsebench.grid_models.dynamics import Fault
        from dsebench.grid_models.pmu import measure
        from dsebench.grid_models.simulate import Scenario, simulate, variable_table

        scen = [Scenario(fault=Fault(branch=b, location=0.5), t_fault=0.5, t_clear=0.6)
                for b in ("16-17", "4-5", "26-27") if b in self.filter_model_.branch_names]
        scen = scen or [Scenario()]
        res = simulate(self.filter_model_, scen, duration=3.0)
        names = [v["name"] for v in variable_table(self.filter_model_)]
        X = res.full_state()
        Z, _ = measure(X, names, self.layout_)
        if proc.currents:  # the currents' spread over the same faults, on the filter's own model
            from dsebench.grid_models.currents import terminal_currents_of

            Z = np.concatenate([Z, terminal_currents_of(self.filter_model_, scen, res.t, X, names, proc.currents)],
                               axis=2)
        return np.nanmean(np.nanstd(Z, axis=1), axis=0)

    def _outputs_map(self, problem):
        """Where each output variable comes from: ('bus', kind, position) or ('gen', kind, index)."""
        m = self.filter_model_
        src = []
        for name in problem.variables:
            kind, _, owner = name.partition("_")
            if kind in ("V", "theta", "f"):
                src.append(("bus", kind, m.bus_pos[int(owner)]))
            else:
                src.append(("gen", kind, m.gen_names.index(owner)))
        self.out_src_ = src
        # one gather from [|V| (nb), theta deg (nb), f (nb), x (n_states), delta deg (ng)] per step
        nb, nx = m.n_bus, m.n_states
        base = {"V": 0, "theta": nb, "f": 2 * nb}
        take = []
        for where, kind, pos in src:
            if where == "bus":
                take.append(base[kind] + pos)
            elif kind == "delta":
                take.append(3 * nb + nx + pos)
            else:
                take.append(3 * nb + int(m.state_index(kind, pos)))
        self.out_take_ = np.array(take, dtype=int)

    def skip_reason(self, problem):
        if problem.grid is None:
            return f"{self.name} needs the grid model"
        return None

    def layout_diagnostics(self):
        """The layout's linearised observability (rank, state size, condition number, verdict)."""
        o = self.observability_
        return {"obs_rank": int(o["rank"]), "obs_n": int(o["n"]), "obs_cond": float(o["condition_number"]),
                "obs_verdict": o["verdict"], "obs_unobservable": int(o["n_unobservable"]),
                "obs_unobservable_outputs": int(o["n_unobservable_outputs"]),
                "obs_detail": describe(o)}

    # ---- streaming --------------------------------------------------------------------------------
    def init_state(self, events=None):
        events = as_event_info(events)
        proc = GridProcess(self.filter_model_, self.layout_, self.dt_, self.substeps, self.pmu_tf, events,
                           currents=self.currents_)
        # the disturbance rules run when the filter is not told the fault (events breakers or none)
        handling = bool(self.disturbance_handling) and not (events is not None and events.knows_fault)
        return {"proc": proc, "k": 0, "t": 0.0, "y": proc.y0(), "P": np.diag(self.p0_**2), "nis": [],
                "failure": None, "theta_out": None, "zf": None, "filter": self._new_filter(proc),
                "handling": handling, "disturbed": 0, "n_disturbed": 0, "n_reanchored": 0, "recovering": 0}

    def run_streams(self, Z, events=None):
        """Every stream of the batch advanced together, one frame at a time: each frame's model
        evaluations (propagation, Jacobians, measurements) batched over the streams
        (:func:`dsebench.estimators.lockstep.run_frames`). The estimates and failures equal those of
        the ``step`` loop of each stream to rounding."""
        states = [self.init_state(e) for e in events]
        out = np.empty((Z.shape[0], Z.shape[1], len(self.out_src_)))
        batch = ProcessBatch()
        for t in range(Z.shape[1]):
            frames = [self._frame(st, Z[i, t]) for i, st in enumerate(states)]
            for i, (st, x) in enumerate(run_frames(frames, batch)):
                states[i], out[i, t] = st, x
        return StreamEstimates(out, [list(self.stream_failures(st)) for st in states])

    def estimate_many(self, Z, events=None):
        """The estimates of :meth:`run_streams` (the streams in lockstep)."""
        return self.run_streams(Z, events).X

    def stream_failures(self, state):
        """The stream's divergence, if it diverged: its state carries it from that frame on."""
        return [state["failure"]] if state["failure"] is not None else []

    def step(self, state, z_t):
        return run_frame(self._frame(state, z_t))

    def _frame(self, state, z_t):
        """One frame of :meth:`step` as a generator that yields its model evaluations as requests
        (:mod:`dsebench.estimators.lockstep`): served one by one by ``step``, batched over the
        streams of a cell by :meth:`run_streams`."""
        st = dict(state)
        proc = st["proc"]
        z = np.asarray(z_t, dtype=float)
        if st["failure"] is not None:
            st["k"] += 1
            return st, np.full(len(self.out_src_), np.nan)
        t = st["k"] * self.dt_
        try:
            if st["k"] == 0:
                st["y"] = yield from self._align_angles(proc, st["y"], z)
            else:
                st["y"], st["P"] = yield from self._predict(st, proc, t - self.dt_, t)
                if st["handling"] and np.any((proc.seg_t > t - self.dt_ + EPS_T) & (proc.seg_t <= t + EPS_T)):
                    self._reanchor(st)  # a breaker operation in this frame: the topology just changed
            keep = self._usable_channels(z)
            if keep.size:
                st["y"], st["P"], value, disturbed = yield from self._update(st, proc, z, keep, t)
                self._track_disturbance(st, disturbed)
                if not disturbed:  # the divergence watch judges the frames the model should explain
                    st["nis"] = (st["nis"] + [value])[-NIS_WINDOW:]  # per channel
            st["P"] = repair_covariance(st["P"])
            why = self._diverged(st)
        except (CovarianceError, np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            why = f"{type(exc).__name__}: {exc}"
        if why:
            st["failure"] = {"kind": "diverged", "t": t, "reason": why}
            st["k"] += 1
            return st, np.full(len(self.out_src_), np.nan)
        out = yield from self._outputs(st, proc, t)
        st["k"] += 1
        return st, out

    # ---- the disturbance rules (events not told): detect, inflate, robustify, re-anchor ---------------
    def _linearised_innovation(self, st, proc, z, keep, t):
        """The EKF's innovation terms at the prior y, P of the stream: (H, h(y) of every channel, the
        residual z - h (angles wrapped), P H' and H P H' over the channels ``keep``, S = H P H' + R).

        H is zero outside the columns h_cols (the EMF states and the lags): the products run over
        those only (on npcc 296 of 474 columns at 140 PMUs), the same numbers as the full products."""
        y, P = st["y"], st["P"]
        H_all = yield (proc, "jacobian_measure", y, t)
        h_all = (yield (proc, "measure", y[None], t))[0]
        res = z - h_all
        res[1:proc.m3:3] = _wrap_deg(res[1:proc.m3:3])
        hc = proc.h_cols
        Hc = H_all[np.ix_(keep, hc)]
        PHT = P[:, hc] @ Hc.T
        HPH = Hc @ PHT[hc]
        return H_all, h_all, res, PHT, HPH, HPH + np.diag(self.r_[keep] ** 2)

    def _is_disturbed(self, st, d2, m):
        """The chi-square test of one frame's innovations: d2 = nu' S^-1 nu over its m channels above
        DIST_FACTOR times the (1 - DIST_P) point of chi2(m). Only while handling, and for at most
        DIST_MAX_FRAMES frames in a row: longer than any fault stays on, a disturbance is a lasting
        model error, which the divergence watch must judge instead."""
        return (st["handling"] and st["k"] > 0 and st["disturbed"] < DIST_MAX_FRAMES
                and d2 > DIST_FACTOR * _chi2_point(1.0 - DIST_P, m))

    def _track_disturbance(self, st, disturbed):
        if disturbed:
            st["disturbed"] += 1
            st["n_disturbed"] += 1
        elif st["disturbed"]:  # the disturbance is over (the fault cleared): re-anchor on the measurements
            self._reanchor(st)
            st["disturbed"] = 0
        elif st["recovering"]:
            st["recovering"] -= 1

    def _reanchor(self, st):
        """Widen the covariance by the initial uncertainty, so that the next updates pull the state
        onto what the PMUs see after a fault the model did not know of; those updates are
        Huber-weighted (a state far off would have every channel gated out)."""
        st["P"] = st["P"] + np.diag((REANCHOR * self.p0_) ** 2)
        st["n_reanchored"] += 1
        st["recovering"] = RECOVER_FRAMES

    def _q_disturbance(self):
        """The process noise of a disturbed frame: DIST_Q times Q's, and for each rotor speed at least
        the most a fault can change it in one frame, dt / (2H) (all of a machine's rated electrical
        power lost, from the filter's own model: a rule of the model, not of the truth)."""
        q = DIST_Q * self.q_
        sl = self.filter_model_.sl["omega"]
        q[sl] = np.maximum(q[sl], self.dt_ / (2.0 * self.filter_model_.H))
        return np.diag(q**2)

    @staticmethod
    def _test_nis(st, nu, rows, S, d2, m3):
        """(d2, m) of the disturbance test and the divergence watch of one frame: the normalised
        innovation squared over its m channels. ``nu`` and ``S`` are the innovation and its
        covariance over the usable channels ``rows``, ``d2`` the NIS over all of them, returned as
        it is (m = all of them) unless the frame has current channels (``channels = "vtfi"``, rows
        from ``m3`` on) and the filter is disturbed or recovering: then over the V, theta, f
        channels alone, where it has any.

        Why: a current's sensitivity to the angle across a short line is 1/x (40 p.u. per radian on
        9-39). After a fault's predict-only frames the state is some degrees off, and over all
        channels the NIS stayed above the threshold long after the fault cleared: the filter stayed
        "disturbed" frame after frame, predicting only, until it slipped poles (the EKF with
        currents diverged in 8 to 13 of 68 test scenarios, `leaderboards/currents.md` before this
        rule). The currents still detect a fault's onset (with one PMU they see a remote fault that
        its voltage hardly does); the end of a disturbance, and the recovery, are judged on the V,
        theta, f channels, as they are without currents, and the currents wait until the recovery is
        over (:meth:`_recovery_channels`)."""
        vtf = rows < m3
        if not (st["disturbed"] or st["recovering"]) or vtf.all() or not vtf.any():
            return d2, rows.size
        return nis(nu[vtf], S[np.ix_(vtf, vtf)]), int(vtf.sum())

    @staticmethod
    def _recovery_channels(keep, m3):
        """Which of the channels ``keep`` to use in an update after a disturbance (the frame that
        ends it and the recovery frames): the V, theta, f channels, not the current channels (rows
        from ``m3`` on), which rejoin once the recovery is over. After the predict-only frames the
        covariance is wide, so even a current within a few standard deviations of its prediction
        was outside its linearisation: on validation (the 5 % world, A5) the UKF given the currents
        within 6 sigma in these frames fell off track again at the next frame, and slipped poles."""
        return keep < m3

    @staticmethod
    def _huber_r2(r2, nu, s_diag):
        """Huber's weights on the standardised innovations, as inflated variances: a channel more than
        HUBER_C standard deviations off is weighted by HUBER_C / |r| (R_ii / w_i), the rest fully."""
        r = np.abs(nu) / np.sqrt(s_diag)
        w = np.minimum(1.0, HUBER_C / np.maximum(r, 1e-300))
        return r2 / w

    def _usable_channels(self, z):
        """Finite channels, without the angle and frequency of a PMU whose voltage is below 0.1 p.u.:
        near a bolted fault the phase angle is undefined (PMUs flag such data as invalid). A current
        channel stays usable: its phasor is defined at any voltage."""
        ok = np.isfinite(z)
        m3 = 3 * len(self.layout_)
        dead = np.flatnonzero(ok[0:m3:3] & (np.nan_to_num(z[0:m3:3], nan=1.0) < V_MIN_ANGLE))
        ok[3 * dead + 1] = False
        ok[3 * dead + 2] = False
        return np.flatnonzero(ok)

    def _align_angles(self, proc, y, z):
        """Shift all angles by the mean offset between the first frame and the model's steady state."""
        theta = z[1:proc.m3:3]
        ok = np.isfinite(theta)
        if not ok.any():
            return y
        model_theta = (yield (proc, "measure", y[None], 0.0))[0, 1:proc.m3:3]
        shift = np.deg2rad(np.mean(_wrap_deg(theta[ok] - model_theta[ok])))
        y = y.copy()
        y[proc.m.idx["delta"]] += shift
        y[proc.nx:] += shift
        return y

    def _diverged(self, st):
        if not (np.isfinite(st["y"]).all() and np.isfinite(st["P"]).all()):
            return "non-finite state or covariance"
        y, sl = st["y"], self.filter_model_.sl
        omega = y[sl["omega"]]
        if np.any(np.abs(omega - 1.0) > PLAUSIBLE["omega"]):
            return f"implausible rotor speed {omega[np.argmax(np.abs(omega - 1))]:.4g} p.u."
        flux = np.concatenate([y[sl[k]] for k in ("psifd", "psi1d", "psi1q", "psi2q")])
        if np.any(np.abs(flux) > PLAUSIBLE["flux"]):
            return f"implausible flux {flux[np.argmax(np.abs(flux))]:.4g} p.u."
        if len(st["nis"]) == NIS_WINDOW:
            # each entry is NIS / m (per channel); a consistent filter averages 1. The bound is the
            # 99.9 % point of chi2(3 W)/(3 W), the widest band of any layout (one PMU, 3 channels)
            bound = _chi2_point(0.999, 3 * NIS_WINDOW) / (3 * NIS_WINDOW)
            avg = float(np.mean(st["nis"]))
            if avg > NIS_FACTOR * bound:
                return f"normalised innovation {avg:.3g} per channel over {NIS_WINDOW} frames (bound {bound:.3g})"
        return None

    def _outputs(self, st, proc, t):
        """The full 177-variable estimate from the filter state (angles continuous, f as PMUs form it)."""
        v = (yield (proc, "network", st["y"][None, : proc.nx], t))[0]
        return self._outputs_at(st, proc, v)

    def _outputs_at(self, st, proc, v):
        """:meth:`_outputs` with the bus voltages ``v`` (n_bus,) complex given (an estimator whose
        state holds them)."""
        m = self.filter_model_
        y = st["y"]
        x = y[: proc.nx]
        ang = np.angle(v)
        prev = st["theta_out"]
        theta = ang if prev is None else prev + np.angle(np.exp(1j * (ang - prev)))
        theta[proc.cols] = (y[proc.nx:] + np.angle(v[proc.cols] * np.exp(-1j * y[proc.nx:])))
        delta = x[m.sl["delta"]]
        if prev is None:
            st["angle_anchor"] = (theta.copy(), delta.copy())
        turns_bus, turns_gen = _turns_off_anchor(st["angle_anchor"], theta, delta)
        turns_bus[proc.cols] = 0.0  # a PMU bus's angle is its lag state's branch, as the simulator's
        if turns_bus.any():  # an unmeasured bus's angle went round the other way: put it back
            theta = theta + TWO_PI * turns_bus
            if st["zf"] is not None:  # and its output lag with it, or f would read the turn
                st["zf"] = st["zf"] + TWO_PI * turns_bus
        if turns_gen.any():  # an estimated pole slip: report the rotor angle on the system's branch
            x = x.copy()
            x[m.sl["delta"]] += TWO_PI * turns_gen
        st["theta_out"] = theta
        # frequency: at PMU buses from the filter's own lag states; elsewhere an output lag of the
        # estimated angle with the same time constant (exact exponential discretisation)
        zf = theta.copy() if st["zf"] is None else st["zf"] + (1 - np.exp(-self.dt_ / self.pmu_tf)) * (theta - st["zf"])
        zf[proc.cols] = y[proc.nx:]
        st["zf"] = zf
        f = 1.0 + (theta - zf) / (m.omega_b * self.pmu_tf)
        return np.concatenate([np.abs(v), np.rad2deg(theta), f, x, np.rad2deg(x[m.sl["delta"]])])[self.out_take_]

    # ---- persistence: everything is rebuilt from the hyperparameters and the problem ---------------
    def _fitted_arrays(self):
        return {"q": self.q_, "p0": self.p0_, "r": self.r_}

    def _restore(self, arrays, directory):
        problem = self.problem_
        if problem.grid is None:
            from dsebench.grid_models.errors import DsebenchError

            raise DsebenchError(f"loading a {self.name} needs the grid model (load(path, grid=GridModel(case)))")
        self.filter_model_ = (misspecified_model(problem.grid, self.model_error, self.model_seed)
                              if self.model_error else problem.grid)
        self.layout_ = tuple(int(b) for b in problem.layout)
        self.dt_ = float(problem.dt)
        self.q_, self.p0_, self.r_ = arrays["q"], arrays["p0"], arrays["r"]
        self.currents_ = rows_of_channels(self.filter_model_, problem.channels)
        self.observability_ = analyse(self.filter_model_, self.layout_, dt=self.dt_, substeps=self.substeps,
                                      pmu_tf=self.pmu_tf, r_std=self.r_, currents=self.currents_)
        self._outputs_map(problem)


class EKF(_KalmanBase):
    """Extended Kalman filter (filterpy's ExtendedKalmanFilter) on the whole system.

    Hyperparameters: ``model_error`` (fraction by which inertias, reactances and loads of the
    filter's model are perturbed further, seeded by ``model_seed``; 0 = the design model as
    given), ``substeps`` (RK4 steps per frame), ``q_scale``, ``pmu_tf`` (the PMU frequency
    filter, s), ``disturbance_handling`` (the rules above for a fault the filter is not told of),
    ``current_error`` (the current channels' model error in R, a fraction of each terminal's
    operating-point current; only with ``channels = "vtfi"``).
    """

    name = "ekf"

    def _new_filter(self, proc):
        kf = make_ekf(proc.n, proc.n_meas)
        return kf

    def _predict(self, st, proc, t0, t1):
        y, P = st["y"], st["P"]
        y1, F = yield (proc, "propagate_linearized", y, t0, t1)
        kf = st["filter"]
        kf.x, kf.P = y.copy(), P.copy()
        ekf_predict(kf, y1, F, np.diag(self.q_**2))
        return kf.x.copy(), kf.P.copy()

    def _update(self, st, proc, z, keep, t):
        kf = st["filter"]
        y, P = st["y"], st["P"]
        H_all, h_all, res, PHT, HPH, S_all = yield from self._linearised_innovation(st, proc, z, keep, t)
        r2 = self.r_**2
        # over every usable channel, gated or not: divergence watch; its factor serves the gain below
        consistency, S_cho = cho_nis(res[keep], S_all)
        d2, m = self._test_nis(st, res[keep], keep, S_all, consistency, proc.m3)
        disturbed = self._is_disturbed(st, d2, m)
        consistency = d2 / m  # what the divergence watch judges: per channel
        r2k = r2[keep]
        if disturbed:
            # a disturbance the model does not know of (a fault on): these measurements come from a
            # network the model does not have; predict only, with more process noise
            return y, P + self._q_disturbance(), consistency, True
        if st["recovering"]:
            # just re-anchored: Huber-weighted channels in place of the gate, which would drop them all
            # (the current channels wait: _recovery_channels)
            r2k = self._huber_r2(r2k, res[keep], np.diag(S_all))
            inside = self._recovery_channels(keep, proc.m3)
        else:
            # innovation gate: a channel more than GATE standard deviations off its prediction is an
            # outlier for a linearised filter (it would pull the state far outside the linear range)
            inside = res[keep] ** 2 <= GATE**2 * np.diag(S_all)
            if st["disturbed"]:  # the frame that ends a disturbance: the current channels wait too
                inside &= self._recovery_channels(keep, proc.m3)
        if st["recovering"] or not inside.all():  # another R or fewer channels: another S
            S_all, S_cho = HPH[np.ix_(inside, inside)] + np.diag(r2k[inside]), None
        keep, r2k = keep[inside], r2k[inside]
        if keep.size == 0:
            return y, P, consistency, disturbed
        H, hx = H_all[keep], h_all[keep]
        kf.x, kf.P = y.copy(), P.copy()
        theta_rows = ((keep % 3) == 1) & (keep < proc.m3)

        def residual(a, b):
            r = np.asarray(a) - np.asarray(b)
            r[theta_rows] = _wrap_deg(r[theta_rows])
            return r

        ekf_update(kf, z[keep], H, hx, np.diag(r2k), residual=residual, PHT=PHT[:, inside], S=S_all, S_cho=S_cho)
        return kf.x.copy(), kf.P.copy(), consistency, disturbed


class UKF(_KalmanBase):
    """Unscented Kalman filter (filterpy's UnscentedKalmanFilter, Van der Merwe sigma points).

    Hyperparameters as :class:`EKF` (but one RK4 sub-step per frame by default), plus the
    sigma-point spread ``alpha``, ``beta``, ``kappa``.
    """

    name = "ukf"

    def __init__(self, model_error=0.0, model_seed=0, substeps=1, q_scale=1.0, pmu_tf=0.05,
                 disturbance_handling=True, current_error=0.02, alpha=1e-3, beta=2.0, kappa=0.0):
        # one RK4 step per 20 ms frame is stable for this model (|h lambda| <= 1.7) and, propagating
        # 2n + 1 sigma points, halves the UKF's cost at no loss of accuracy (bench/perf/kalman.py);
        # the EKF keeps two: its linearisation diverged on a one-step process in tests
        super().__init__(model_error, model_seed, substeps, q_scale, pmu_tf, disturbance_handling, current_error)
        self.alpha = alpha
        self.beta = beta
        self.kappa = kappa

    def _rules(self):
        return super()._rules() + [
            ("alpha", in_range(self.alpha, 0, 1, low_open=True), "a number in (0, 1]"),
            ("beta", in_range(self.beta, 0), "a number >= 0"),
            ("kappa", in_range(self.kappa), "a number"),
        ]

    def _new_filter(self, proc):
        m = proc.n_meas
        mask = {"theta": (np.arange(m) % 3 == 1) & (np.arange(m) < proc.m3)}  # the angles (set per update)

        def residual(a, b):
            r = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
            r[..., mask["theta"]] = _wrap_deg(r[..., mask["theta"]])
            return r

        kf = BatchUKF(proc.n, m, self.dt_, fx_batch=None, hx_batch=None,
                      points=make_points(proc.n, self.alpha, self.beta, self.kappa), residual_z_batch=residual)
        kf.theta_mask = mask
        return kf

    def _predict(self, st, proc, t0, t1):
        kf = st["filter"]
        kf.x, kf.P = st["y"].copy(), st["P"].copy()
        kf.Q = np.diag(self.q_**2)
        kf.predict_from((yield (proc, "propagate", kf.prior_sigmas(), t0, t1)))
        return kf.x.copy(), kf.P.copy()

    def _update(self, st, proc, z, keep, t):
        kf = st["filter"]
        kf.x, kf.P = st["y"].copy(), st["P"].copy()
        if st["k"] == 0:  # no predict yet: sigma points around the prior
            kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
        kf.theta_mask["theta"] = ((keep % 3) == 1) & (keep < proc.m3)
        r2 = self.r_**2
        sig_h = yield (proc, "measure", kf.sigmas_f, t)  # measured once: the update below reuses them
        measure = lambda s: sig_h  # noqa: E731  (the update measures these same sigma points)
        if st["handling"] and st["k"] > 0:
            nu, S = self._innovation(kf, sig_h[:, keep], z, keep, r2, proc.m3)
            d2, m = self._test_nis(st, nu, keep, S, nis(nu, S), proc.m3)
            if self._is_disturbed(st, d2, m):  # a fault the model does not know of: predict only
                return kf.x.copy(), kf.P + self._q_disturbance(), d2 / m, True
            if st["recovering"]:  # just re-anchored: Huber-weighted channels
                r2 = r2.copy()
                r2[keep] = self._huber_r2(r2[keep], nu, np.diag(S))
            if (st["recovering"] or st["disturbed"]) and keep[-1] >= proc.m3:  # the currents wait
                keep = keep[self._recovery_channels(keep, proc.m3)]
                kf.theta_mask["theta"] = ((keep % 3) == 1) & (keep < proc.m3)
        kf.update_subset(z, np.diag(r2), keep, measure)
        return kf.x.copy(), kf.P.copy(), nis(kf.y, kf.S) / keep.size, False

    @staticmethod
    def _innovation(kf, sig_h, z, keep, r2, m3):
        """The innovation nu and its covariance S of the channels ``keep`` (their measured sigma
        points ``sig_h``), before the update; the first ``m3`` channels are V, theta, f triples."""
        zp, S = kf._ut(sig_h, kf.Wm, kf.Wc, np.diag(r2[keep]))
        nu = np.asarray(z[keep], dtype=float) - zp
        theta = ((keep % 3) == 1) & (keep < m3)
        nu[theta] = _wrap_deg(nu[theta])
        return nu, S
