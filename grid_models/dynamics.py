"""The dynamic model of a case: GENROU, GENSAL and GENCLS machines, their exciters and governors
(IEEET1, IEEEX1, SEXS, EXST1, ESST3A, TGOV1, IEEEG1: each a device of a
:mod:`dsebench.grid_models.controllers` class, run in one loop), constant-impedance (or ZIP) loads
and an algebraic network, as batched numpy functions.

This is the public model interface the simulator and the Kalman filters share.

State vector (one row per scenario or sigma point, shape ``(batch, n_states)``),
in blocks, every angle in radians and everything else in p.u. on the machine base:

=============  =====================================================  ========
block          meaning                                                 per
=============  =====================================================  ========
``delta``      rotor angle, synchronous frame (0 rad = the slack
               bus's power-flow angle)                                 machine
``omega``      rotor speed, p.u. of nominal                            machine
``psifd``      field flux linkage, E'q                                 machine
``psi1d``      d-axis damper flux linkage                              machine
``psi1q``      first q-axis flux, E'd                                  machine
``psi2q``      q-axis damper flux linkage                              machine
``vr``         IEEET1/IEEEX1 regulator output                          exciter
``efd``        IEEET1/IEEEX1 output field voltage                      exciter
``xf``         IEEET1/IEEEX1 rate-feedback state                       exciter
``vm``         IEEET1/IEEEX1 transducer output (only where TR > 0)     exciter
``ll``         IEEEX1 lead-lag state (only where TB > 0)               exciter
``p1``         TGOV1 valve position                                    governor
``x2``         TGOV1 reheater lag state                                governor
``sexs_*``,    SEXS, EXST1, ESST3A and IEEEG1 states: each controller
``st1_*``,     class's blocks, in the order of
``st3_*``,     :data:`~dsebench.grid_models.controllers.CONTROLLERS`
``g1_*``
=============  =====================================================  ========

GENSAL machines have psifd, psi1d and psi2q (= psi''q) but no psi1q; GENCLS machines none of the four.

Machine equations (Sauer & Pai, "Power System Dynamics and Stability", 1998,
sec. 3.6 and 6.x: the sub-transient model with X''q = X''d, which is PSS/E's
GENROU without saturation; stator transients neglected, speed voltages at
nominal speed, R_a = 0)::

    T'd0 dE'q/dt  = Efd - E'q - (Xd - X'd) [Id - g_d2 (psi1d + (X'd - Xl) Id - E'q)]
    T''d0 dpsi1d/dt = -psi1d + E'q - (X'd - Xl) Id
    T'q0 dE'd/dt  = -E'd + (Xq - X'q) [Iq - g_q2 (psi2q + (X'q - Xl) Iq + E'd)]
    T''q0 dpsi2q/dt = -psi2q - E'd - (X'q - Xl) Iq
    ddelta/dt     = omega_b (omega - 1)
    2H domega/dt  = Pm/omega - Te - D (omega - 1),   Te = psi''d Iq - psi''q Id

with g_d1 = (X''d - Xl)/(X'd - Xl), g_d2 = (X'd - X''d)/(X'd - Xl)^2 (and q alike),
psi''d = g_d1 E'q + (1 - g_d1) psi1d, psi''q = -g_q1 E'd + (1 - g_q1) psi2q. The
stator sees the subtransient EMF E'' = (-psi''q) + j psi''d (d + jq) behind jX''d,
rotated to the network frame by exp(j(delta - pi/2)).

Because X''q = X''d, each machine is a constant admittance 1/(jX''d) with a
current injection E''/(jX''d). With constant-impedance loads the network is linear,
so per topology the bus voltages are V = M E'' with M = Z[:, gen] / (jX''d) from the
augmented bus impedance matrix Z (loads, machines and any fault shunt included,
the fault node of a line fault eliminated): an exact Kron reduction, computed once
per topology. ZIP loads add a voltage-dependent current, solved by a few
fixed-point sweeps on the same Z each evaluation.

The exciters' and governors' equations are their classes' (:mod:`dsebench.grid_models.controllers`).

Saturation (PSS/E): GENROU adds Se(|psi''|) psi''d to XadIfd and Se(|psi''|) psi''q (Xq - Xl)/(Xd - Xl)
to E'd's equation; GENSAL adds Se(E'q) E'q to XadIfd; Se(x) = B (x - A)^2 / x from S(1.0), S(1.2).
GENSAL's q axis: T''q0 dpsi''q/dt = -psi''q - (Xq - X''q) Iq. The equations and sources of every model
are in docs/simulator.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import kernel as _kernel
from .case import GridCase
from .controllers import BY_MODEL, CONTROLLERS, quadratic_fit
from .errors import CaseDataError, DsebenchError
from .model_specs import MACHINES, column
from .network import make_ybus
from .powerflow import run_powerflow

GEN_STATES = ("delta", "omega", "psifd", "psi1d", "psi1q", "psi2q")
#: the forms of the model's arithmetic: numba's compiled kernel (:mod:`.kernel`) or whole-array numpy
KERNELS = ("numba", "numpy")


def check_kernel(kernel: str | None) -> str:
    """``kernel``, or where None the environment's ``DSEBENCH_KERNEL`` (default numba), checked."""
    import os

    name = kernel if kernel is not None else os.environ.get("DSEBENCH_KERNEL", "numba")
    if name not in KERNELS:
        where = "kernel" if kernel is not None else "the environment variable DSEBENCH_KERNEL"
        raise DsebenchError(f"{where} = {name!r}: the model's kernel is one of {', '.join(KERNELS)}")
    return name
#: the machine models the simulator integrates (GENROU with its four fluxes, GENSAL with three: no psi1q;
#: GENCLS: delta and omega only)
MACHINE_MODELS = ("GENROU", "GENSAL", "GENCLS")
#: the flux states and the machine models that have each
FLUX_OWNERS = {"psifd": ("GENROU", "GENSAL"), "psi1d": ("GENROU", "GENSAL"), "psi1q": ("GENROU",),
               "psi2q": ("GENROU", "GENSAL")}


# ---- topology -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fault:
    """A three-phase fault: at ``bus``, or at ``location`` (0..1 from the from-bus) along ``branch``.

    ``z_pu`` is the fault impedance (system base); a bolted fault is represented by 1e-5 p.u.
    """

    bus: int | None = None
    branch: str | None = None
    location: float = 0.5
    z_pu: complex = 1e-5

    def __post_init__(self):
        if (self.bus is None) == (self.branch is None):
            raise DsebenchError("a fault is either at a bus or on a line, not both or neither")
        if self.branch is not None and not 0.0 < self.location < 1.0:
            raise DsebenchError(f"fault location {self.location} must lie strictly between 0 and 1")
        if abs(complex(self.z_pu)) <= 0.0:
            raise DsebenchError("fault impedance must be nonzero (use a small value for a bolted fault)")


@dataclass(frozen=True)
class Topology:
    """Which branches are out of service, and which fault (if any) is on."""

    outages: frozenset = frozenset()
    fault: Fault | None = None


@dataclass
class NetworkSolution:
    """Per-topology linear map from machine EMFs to bus voltages.

    ``m_bus`` (n_bus, n_gen): V_bus = m_bus @ E''_net; ``m_gen`` (n_gen, n_gen): the rows at the
    machine terminals; ``z_load`` (n_bus, n_bus): bus impedance matrix used for ZIP load currents.
    """

    topology: Topology
    m_bus: np.ndarray
    m_gen: np.ndarray
    z_bus: np.ndarray


# ---- operating point ------------------------------------------------------------------------
@dataclass
class OperatingPoint:
    """The pre-event steady state of one network configuration (outage set).

    ``x0`` (n_states,) is the equilibrium; ``vref`` (n_exc,), ``p0`` (n_gov,) the controller
    references, ``efd0``/``pm0`` (n_gen,) field voltage and mechanical power held by machines
    without an exciter/governor; ``y_load`` (n_bus,) the constant-impedance load admittances
    (system base) derived from the power-flow voltages; ``s_zip`` the ZIP parts.
    """

    outages: frozenset
    v0: np.ndarray
    x0: np.ndarray
    vref: np.ndarray
    p0: np.ndarray
    efd0: np.ndarray
    pm0: np.ndarray
    y_load: np.ndarray
    load_i: np.ndarray = field(default=None)  # constant-current part, p.u. at |V0| (complex, conj form)
    load_p: np.ndarray = field(default=None)  # constant-power part, p.u.
    v0_abs: np.ndarray = field(default=None)
    e_cls: np.ndarray = field(default=None)  # (n_cls,) |E'| of the classical (GENCLS) machines


@dataclass
class Context:
    """What a batch evaluation needs beside the state: stacked network maps and references.

    Arrays have a leading axis of length 1 (broadcast over the batch) or batch. The network maps
    may also have G groups (:meth:`GridModel.grouped_context`): a batch of B = G P rows in which
    each run of P consecutive rows shares one network, as P sigma points of one of G filters do.
    """

    m_gen: np.ndarray  # (B|1, n_gen, n_gen)
    m_bus: np.ndarray  # (B|1, n_bus, n_gen)
    z_bus: np.ndarray  # (B|1, n_bus, n_bus) only used with ZIP loads
    vref: np.ndarray  # (B|1, n_exc)
    p0: np.ndarray  # (B|1, n_gov)
    efd0: np.ndarray  # (B|1, n_gen)
    pm0: np.ndarray  # (B|1, n_gen)
    load_i: np.ndarray  # (B|1, n_bus)
    load_p: np.ndarray  # (B|1, n_bus)
    v0_abs: np.ndarray  # (B|1, n_bus)
    e_cls: np.ndarray = None  # (B|1, n_cls) |E'| of the classical machines


class GridModel:
    """Batched dynamic model of a case.

    Parameters
    ----------
    case : GridCase
        Every in-service generator needs a machine record (GENROU, GENSAL or GENCLS); an exciter
        (IEEET1, IEEEX1, SEXS, EXST1, ESST3A) and a governor (TGOV1, IEEEG1) are optional (without them field
        voltage / mechanical power stay constant). Any other model is refused, naming its DYR line.
    load_model : ``"impedance"``, a (z, i, p) tuple of fractions summing to 1 (ZIP), or an
        (n_bus, 3) array of such fractions, one row per bus in the order of ``case.buses``
        Loads are constant impedance unless a ZIP split is given; the constant-power part
        turns into constant impedance below ``zip_vmin`` p.u. (as ANDES and PSS/E do). A per-bus
        split (the mismatch worlds of :mod:`dsebench.grid_models.worlds`) applies row b to the loads of
        bus b; rows of buses without load are ignored. ``zip`` is then a tuple of per-bus tuples
        (so ``GridModel(case, load_model=model.zip)`` rebuilds it) and ``zip_bus`` the array.

    The machines are the model's own; every exciter and governor is a device of one of the
    :data:`~dsebench.grid_models.controllers.CONTROLLERS` classes (``controllers``), which the model
    runs in one loop, in their order, with no model special-cased here.
    """

    def __init__(self, case: GridCase, load_model="impedance", zip_vmin: float = 0.7, kernel: str | None = None):
        self.case = case
        self.kernel = check_kernel(kernel)
        self.base_mva = case.base_mva
        self.omega_b = 2 * np.pi * case.frequency_hz
        self.bus_pos = case.bus_index()
        self.n_bus = len(case.buses)
        self._loads(load_model, zip_vmin)
        self.gens = [g for g in case.generators if g.in_service]
        self.n_gen = len(self.gens)
        self.gen_names = [g.name for g in self.gens]
        self.gen_bus = np.array([self.bus_pos[g.bus] for g in self.gens], dtype=int)
        self.branch_names = case.branch_names()
        self._branch_by_name = dict(zip(self.branch_names, case.branches))
        self._machines([self._machine_record(g) for g in self.gens])
        self._devices()
        self._layout()
        self._net_cache: dict = {}
        self._op_cache: dict = {}

    def _loads(self, load_model, zip_vmin):
        """The load model: ``zip`` (and ``zip_bus`` for a per-bus split), checked."""
        self.zip_bus = None  # (n_bus, 3) with a per-bus split, else None
        if isinstance(load_model, str) and load_model == "impedance":
            self.zip = (1.0, 0.0, 0.0)
        elif np.ndim(load_model) == 2:
            shares = np.array(load_model, dtype=float)
            if shares.shape != (self.n_bus, 3):
                raise DsebenchError(f"a per-bus ZIP split must have shape ({self.n_bus}, 3) (one row per bus), "
                                    f"got {shares.shape}")
            bad = np.flatnonzero(~np.isfinite(shares).all(axis=1) | (shares.min(axis=1) < 0)
                                 | (np.abs(shares.sum(axis=1) - 1.0) > 1e-9))
            if bad.size:
                b = self.case.buses[int(bad[0])].number
                raise DsebenchError(f"ZIP load fractions {tuple(shares[bad[0]])} of bus {b} must be >= 0 "
                                    "and sum to 1")
            self.zip_bus = shares
            self.zip = tuple(tuple(float(v) for v in row) for row in shares)
        else:
            z, i, p = (float(v) for v in load_model)
            if min(z, i, p) < 0 or abs(z + i + p - 1.0) > 1e-9:
                raise DsebenchError(f"ZIP load fractions {load_model} must be >= 0 and sum to 1")
            self.zip = (z, i, p)
        # constant impedance everywhere: the network is linear, no ZIP sweeps
        self._linear_loads = (self.zip == (1.0, 0.0, 0.0) if self.zip_bus is None
                              else bool(np.all(self.zip_bus == (1.0, 0.0, 0.0))))
        self.zip_vmin = zip_vmin

    def _machine_record(self, g):
        rec = self.case.dynamic(g, "machine")
        if rec is None or rec.model not in MACHINE_MODELS:
            raise CaseDataError(f"generator {g.name} at bus {g.bus} has no machine record ({', '.join(MACHINE_MODELS)}): "
                                "the simulator needs one for every in-service generator")
        if rec.model == "GENCLS" and not g.zsource_x_pu > 0:
            raise CaseDataError(f"{rec.source}: GENCLS of {g.name} needs the generator's source reactance "
                                f"ZX > 0 in the network file (its X'd), got {g.zsource_x_pu}")
        return rec

    def _machines(self, recs):
        """The machines' parameters and the sub-transient model's constants. Machines with a field
        winding (GENROU, GENSAL) carry the flux states; GENCLS (classical) machines only delta and
        omega. The parameters below the swing's (H, D) are over the field machines."""
        models = self.machine_models = [r.model for r in recs]
        self.mbase_ratio = np.array([g.mbase_mva / self.case.base_mva for g in self.gens])  # S_mach / S_base
        self.rou = np.array([k for k, m in enumerate(models) if m == "GENROU"], dtype=int)
        self.sal = np.array([k for k, m in enumerate(models) if m == "GENSAL"], dtype=int)
        self.cls = np.array([k for k, m in enumerate(models) if m == "GENCLS"], dtype=int)
        self.fld = np.array([k for k, m in enumerate(models) if m != "GENCLS"], dtype=int)
        self._fld_all = len(self.fld) == self.n_gen
        self._f = slice(None) if self._fld_all else self.fld  # a view, not a copy, when no machine is classical
        is_sal = np.array([models[k] == "GENSAL" for k in self.fld], dtype=bool)
        self._fs = np.flatnonzero(is_sal)  # GENSAL positions among the field machines
        self._fr = np.flatnonzero(~is_sal)  # GENROU positions: the owners of psi1q
        self.H, self.D = column(recs, "H", MACHINES), column(recs, "D", MACHINES)
        fr = [recs[k] for k in self.fld]
        self.Xd, self.Xq, self.Xdp, self.Xl = (column(fr, k, MACHINES) for k in ("Xd", "Xq", "Xd_p", "Xl"))
        # GENSAL has no transient q winding: X'q = Xq and T'q0 unused (1.0), so that E'd = 0 stays 0
        self.Xqp = np.array([r.params.get("Xq_p", r.params["Xq"]) for r in fr], dtype=float)
        self.Td0p, self.Td0pp, self.Tq0pp = (column(fr, k, MACHINES) for k in ("Tdo_p", "Tdo_pp", "Tqo_pp"))
        self.Tq0p = column(fr, "Tqo_p", MACHINES, default=1.0)
        # the reactance behind which each machine's EMF sits: X''d (GENROU, GENSAL), X'd = ZSORCE's X (GENCLS)
        self.Xpp = np.array([r.params["Xd_pp"] if m != "GENCLS" else self.gens[k].zsource_x_pu
                             for k, (r, m) in enumerate(zip(recs, models))], dtype=float)
        xpp_r = self.Xpp[self._f]
        self.gd1 = (xpp_r - self.Xl) / (self.Xdp - self.Xl)
        self.gq1 = (xpp_r - self.Xl) / (self.Xqp - self.Xl)
        self.gd2 = (self.Xdp - xpp_r) / (self.Xdp - self.Xl) ** 2
        self.gq2 = (self.Xqp - xpp_r) / (self.Xqp - self.Xl) ** 2
        # GENSAL's psi''q is its one q-axis state (psi2q): gamma_q1 = 0, and its damper sees Xq - X''q
        self.gq1[self._fs] = 0.0
        self.gq2[self._fs] = 0.0
        self.xq2 = self.Xqp - self.Xl  # what a q-damper's flux loses to Iq: X'q - Xl (GENROU)
        self.xq2[self._fs] = (self.Xq - xpp_r)[self._fs]  # Xq - X''q (GENSAL)
        self._machine_saturation(recs)
        # unsaturated round-rotor machines only: dE'q/dt in the form (Efd - E'q - ...) the simulator has
        # always evaluated it in, which keeps the ieee39 trajectories bit for bit (_field_derivative)
        self._eqp_first = not self._fs.size and not self._msat.size
        self.xpp_sys = self.Xpp / self.mbase_ratio  # X''d on the system base
        self._inv_jxpp = 1.0 / (1j * self.Xpp)
        self._fld_pos = np.full(self.n_gen, -1)
        self._fld_pos[self.fld] = np.arange(len(self.fld))  # a generator's position among the field machines

    def _devices(self):
        """Every exciter and governor as a device of its controller class, refusing what is not simulated."""
        found: dict = {cls: [] for cls in CONTROLLERS}
        for k, g in enumerate(self.gens):
            for group in ("exciter", "governor"):
                d = self.case.dynamic(g, group)
                if d is None:
                    continue
                if group == "exciter" and self.machine_models[k] == "GENCLS":
                    raise CaseDataError(f"{d.source}: {d.model} of {g.name}: a classical machine (GENCLS) has no "
                                        "field winding to excite")
                cls = BY_MODEL.get(d.model)
                if cls is None or cls.group != group:
                    raise CaseDataError(f"{d.source}: {group} {d.model} of {g.name} is read from the DYR but not "
                                        "simulated yet")
                found[cls].append((k, d))
            pss = self.case.dynamic(g, "pss")
            if pss is not None:  # refuse rather than silently simulate without it
                raise CaseDataError(f"{pss.source}: {pss.model} (power system stabiliser) of {g.name} is read "
                                    "from the DYR but not simulated yet; remove the record to simulate without it")
        self.controllers = [cls([k for k, _ in devs], [d for _, d in devs], [self.gen_names[k] for k, _ in devs])
                            for cls, devs in found.items() if devs]
        self.exciters = [c for c in self.controllers if c.group == "exciter"]
        self.governors = [c for c in self.controllers if c.group == "governor"]
        n_ref = {"exciter": 0, "governor": 0}  # each device's references: its slice of vref or p0
        for c in self.controllers:
            c.ref = slice(n_ref[c.group], n_ref[c.group] + c.n)
            n_ref[c.group] += c.n
            c.all_machines = bool(np.array_equal(c.owners, np.arange(self.n_gen)))
        self.n_exc, self.n_gov = n_ref["exciter"], n_ref["governor"]

    def controller(self, model: str):
        """The controller whose devices are of DYR ``model`` (IEEET1 also holds the IEEEX1 devices)."""
        for c in self.controllers:
            if model in c.models():
                return c
        raise DsebenchError(f"case {self.case.name!r} has no {model} device")

    def _layout(self):
        """The state vector: the machines' blocks, then each controller's, as contiguous named blocks."""
        names, units, kinds, owners = [], [], [], []
        self.idx: dict[str, np.ndarray] = {}
        pos = 0

        def block(name, owners_, unit):
            nonlocal pos
            n = len(owners_)
            self.idx[name] = np.arange(pos, pos + n)
            pos += n
            for o in owners_:
                names.append(f"{name}_{o}")
                units.append(unit)
                kinds.append(name)
                owners.append(o)

        for s in GEN_STATES:
            owners_ = (self.gen_names if s in ("delta", "omega") else
                       [n for n, mdl in zip(self.gen_names, self.machine_models) if mdl in FLUX_OWNERS[s]])
            block(s, owners_, "rad" if s == "delta" else "p.u.")
        for c in self.controllers:
            for name, have in c.blocks():
                block(name, [c.names[j] for j in have], "p.u.")
        self.n_states = pos
        # the blocks are contiguous: slices give views instead of fancy-index copies (the hot path)
        self.sl = {k: slice(int(v[0]), int(v[-1]) + 1) if len(v) else slice(0, 0) for k, v in self.idx.items()}
        for c in self.controllers:
            c.sl = self.sl
        self.state_names, self.state_units, self.state_kinds, self.state_owners = names, units, kinds, owners
        self._state_of = {(k, o): j for j, (k, o) in enumerate(zip(kinds, owners))}
        # the non-windup limited blocks (name, lo, hi), in the controllers' order: see limited_states
        self._limited = [(name, np.asarray(lo, float), np.asarray(hi, float)) for c in self.controllers
                         for name, lo, hi in c.limited() if len(self.idx[name])]

    # ---- network ---------------------------------------------------------------------------
    def check_outages(self, outages) -> frozenset:
        out = frozenset(outages)
        for name in out:
            if name not in self._branch_by_name:
                raise DsebenchError(f"unknown branch {name!r} (branches are named like "
                                    f"{self.branch_names[0]!r}; see 'dsebench grid info')")
        return out

    def _branch_case(self, outages: frozenset) -> GridCase:
        import dataclasses

        brs = [dataclasses.replace(b, in_service=b.in_service and n not in outages)
               for n, b in zip(self.branch_names, self.case.branches)]
        return dataclasses.replace(self.case, branches=brs)

    def network_solution(self, op: OperatingPoint, topology: Topology) -> NetworkSolution:
        """The linear map bus voltages = M E'' for one topology (cached)."""
        key = (op.outages, topology)
        if key in self._net_cache:
            return self._net_cache[key]
        y = self._augmented_admittance(op, topology)
        n = self.n_bus
        z = np.linalg.inv(y)[:n, :n] if y.shape[0] == n else _kron_last(y)
        m_bus = z[:, self.gen_bus] / (1j * self.xpp_sys)[None, :]
        sol = NetworkSolution(topology, m_bus, m_bus[self.gen_bus], z)
        self._net_cache[key] = sol
        return sol

    def admittance(self, op: OperatingPoint, topology: Topology):
        """The bus admittance matrix (n_bus, n_bus) of the current balance the EMFs drive, sparse
        (``scipy.sparse`` CSR, complex p.u. on the system base): the branches in service, the
        constant-impedance loads, each machine's 1/jX''d at its bus and the fault's admittance (a
        line fault's own node eliminated). ``Y V = I_N(E'')`` plus the ZIP loads' currents
        (:meth:`norton_current`, :meth:`load_current`) is the network equation whose solution
        :meth:`network` gives; an estimator that keeps the bus voltages as states weighs it."""
        import scipy.sparse

        key = ("Y", op.outages, topology)
        if key not in self._net_cache:
            y = self._augmented_admittance(op, topology)
            if y.shape[0] > self.n_bus:  # Kron-eliminate the fault node (no injection there)
                n = self.n_bus
                y = y[:n, :n] - np.outer(y[:n, n], y[n, :n]) / y[n, n]
            y = scipy.sparse.csr_matrix(y)
            y.eliminate_zeros()
            self._net_cache[key] = y
        return self._net_cache[key]

    def norton_current(self, e):
        """The machines' Norton currents E''/jX''d (B, n_bus) complex, summed at their buses, from
        subtransient EMFs ``e`` (B, n_gen) in the network frame (:meth:`emf`)."""
        out = np.zeros((e.shape[0], self.n_bus), complex)
        np.add.at(out, (slice(None), self.gen_bus), e / (1j * self.xpp_sys))
        return out

    def load_current(self, v, ctx: Context):
        """The ZIP loads' extra current injections (B, n_bus) at bus voltages ``v`` (B, n_bus); zero
        for constant-impedance loads (they are in :meth:`admittance`)."""
        if self._linear_loads:
            return np.zeros_like(v)
        return self._zip_current(v, ctx)

    def _augmented_admittance(self, op: OperatingPoint, topology: Topology):
        """Dense Y of the buses with loads and machine admittances, and the fault: (n_bus, n_bus), or
        (n_bus + 1) square with a line fault's node last."""
        outages = self.check_outages(topology.outages) | op.outages
        fault = topology.fault
        if fault is not None and fault.branch is not None:
            if fault.branch not in self._branch_by_name:
                raise DsebenchError(f"unknown faulted branch {fault.branch!r}")
            if fault.branch in outages:
                raise DsebenchError(f"faulted branch {fault.branch} is out of service")
            if self._branch_by_name[fault.branch].transformer:
                raise DsebenchError(f"branch {fault.branch} is a transformer: line faults are on lines only")
            outages = outages | {fault.branch}
        y = make_ybus(self._branch_case(outages)).toarray()
        n = self.n_bus
        y[np.diag_indices(n)] += op.y_load
        np.add.at(y, (self.gen_bus, self.gen_bus), 1.0 / (1j * self.xpp_sys))
        if fault is not None:
            if fault.bus is not None:
                if fault.bus not in self.bus_pos:
                    raise DsebenchError(f"fault bus {fault.bus} is not a bus of the case")
                k = self.bus_pos[fault.bus]
                y[k, k] += 1.0 / complex(fault.z_pu)
            else:  # split the line at the fault point into two sections meeting at node n
                br = self._branch_by_name[fault.branch]
                a = fault.location
                big = np.zeros((n + 1, n + 1), complex)
                big[:n, :n] = y
                f, t = self.bus_pos[br.from_bus], self.bus_pos[br.to_bus]
                for (i, j, frac) in ((f, n, a), (n, t, 1.0 - a)):
                    ys = 1.0 / (complex(br.r_pu, br.x_pu) * frac)
                    ysh = 0.5j * br.b_pu * frac
                    big[i, i] += ys + ysh
                    big[j, j] += ys + ysh
                    big[i, j] -= ys
                    big[j, i] -= ys
                big[f, f] += complex(br.shunt_from_pu)  # line shunts stay at the line's ends
                big[t, t] += complex(br.shunt_to_pu)
                big[n, n] += 1.0 / complex(fault.z_pu)
                y = big
        return y

    # ---- initialisation --------------------------------------------------------------------
    def operating_point(self, outages=()) -> OperatingPoint:
        """Power flow of the configuration and the equilibrium state of every model."""
        outages = self.check_outages(outages)
        if outages in self._op_cache:
            return self._op_cache[outages]
        pf = run_powerflow(self._branch_case(outages))
        v0 = pf.v
        base = self.base_mva
        pos = self.bus_pos
        s_load = np.zeros(self.n_bus, complex)
        for ld in self.case.loads:
            if ld.in_service:
                s_load[pos[ld.bus]] += complex(ld.p_mw, ld.q_mvar) / base
        vabs = np.abs(v0)
        zf, if_, pf_ = self.zip if self.zip_bus is None else self.zip_bus.T
        y_load = zf * np.conj(s_load) / vabs**2
        load_i = if_ * s_load  # constant-current part: S = load_i * |V|/|V0|
        load_p = pf_ * s_load

        gen_index = {g.name: i for i, g in enumerate(self.case.generators)}
        pg = np.array([pf.p_gen_mw[gen_index[n]] for n in self.gen_names]) / base
        qg = np.array([pf.q_gen_mvar[gen_index[n]] for n in self.gen_names]) / base
        vt = v0[self.gen_bus]
        i_sys = np.conj((pg + 1j * qg) / vt)
        i_m = i_sys / self.mbase_ratio  # machine base
        # the rotor's q axis: along E_Q = V + jXq I (GENROU, GENSAL); a classical machine's angle is its
        # E' = V + jX'd I
        x_axis = self.Xpp.copy()
        x_axis[self._f] = self.Xq
        if self._msat.size:  # a saturated GENROU's q axis: along V + jXq,sat I (see _saturated_xq)
            x_axis[self.fld[self._msat]] = self._saturated_xq(np.abs(vt + 1j * self.Xpp * i_m)[self.fld])[self._msat]
        e_q = vt + 1j * x_axis * i_m
        delta = np.angle(e_q)
        rot = np.exp(1j * (delta - np.pi / 2))
        idq, vdq = i_m * np.conj(rot), vt * np.conj(rot)
        id_, iq = idq.real, idq.imag
        vd, vq = vdq.real, vdq.imag
        psi_dpp = vq + self.Xpp * id_
        psi_qpp = self.Xpp * iq - vd
        r = self._f
        eqp = psi_dpp[r] + (self.Xdp - self.Xpp[r]) * id_[r]
        edp = (self.Xq - self.Xqp) * iq[r]
        sat_d = sat_q = 0.0
        if self._msat.size:  # the saturation terms at rest: E'd and Efd carry them (XadIfd = Efd)
            sat_d, sat_q = self._saturation(psi_dpp[r], psi_qpp[r], eqp)
            edp = edp + sat_q
        psikd = eqp - (self.Xdp - self.Xl) * id_[r]
        psikq = -edp - self.xq2 * iq[r]
        efd = np.zeros(self.n_gen)  # a classical machine has no field: 0
        efd[r] = eqp + (self.Xd - self.Xdp) * id_[r] + sat_d
        te = psi_dpp * iq - psi_qpp * id_
        e_cls = psi_dpp[self.cls]  # |E'| of each classical machine: on its q axis, held constant
        x0 = np.zeros(self.n_states)
        for name, val in zip(GEN_STATES, (delta, np.ones(self.n_gen), eqp, psikd, edp[self._fr], psikq)):
            x0[self.idx[name]] = val

        vrefs, p0s = [], []
        for c in self.controllers:  # each device's equilibrium and reference; at rest XadIfd = Efd
            o = c.owners
            if c.group == "exciter":
                ph = {"vt_c": vt[o], "it_c": i_m[o]} if c.needs_phasors else {}
                vrefs.append(c.init(x0, self.idx, efd[o], np.abs(vt[o]), efd[o], **ph))
            else:
                p0s.append(c.init(x0, self.idx, te[o]))
        vref, p0 = (v[0] if len(v) == 1 else np.concatenate(v) if v else np.zeros(0) for v in (vrefs, p0s))
        op = OperatingPoint(outages, v0, x0, vref, p0, efd, te, y_load, load_i, load_p, vabs, e_cls)
        self._op_cache[outages] = op
        return op

    def _machine_saturation(self, recs):
        """A, B of each field machine's quadratic saturation Se(x) = B (x - A)^2 / x from S(1.0), S(1.2).

        The input x is |psi''| (GENROU) or E'q (GENSAL), as in PSS/E; S1 = S12 = 0: none."""
        n = len(self.fld)
        self.msat_a, self.msat_b = np.zeros(n), np.zeros(n)
        for j, k in enumerate(self.fld):
            rec = recs[k]
            s1, s12 = rec.params["S1"], rec.params["S12"]
            if s1 == 0.0 and s12 == 0.0:
                continue
            if not 1.2 * s12 > s1:  # else no quadratic through both points rises from A < 1
                raise CaseDataError(f"{rec.source}: {rec.model} saturation of {self.gen_names[k]} needs "
                                    f"1.2 S(1.2) > S(1.0), got S(1.0) = {s1}, S(1.2) = {s12}")
            self.msat_a[j], self.msat_b[j] = quadratic_fit(1.0, s1, 1.2, s12)
        self._msat = np.flatnonzero(self.msat_b > 0)  # positions among the field machines
        is_sal = np.zeros(n, dtype=bool)
        is_sal[self._fs] = True
        self._sat_on_eqp = is_sal
        # PSS/E scales GENROU's q-axis saturation by (Xq - Xl)/(Xd - Xl); GENSAL's q axis does not saturate
        self.sat_kq = np.where(is_sal, 0.0, (self.Xq - self.Xl) / (self.Xd - self.Xl))

    def _saturation(self, psi_d, psi_q, eqp):
        """The saturation terms (over the field machines) added to XadIfd (d axis) and to E'd's equation:
        GENROU Se(|psi''|) psi''d and Se(|psi''|) psi''q (Xq - Xl)/(Xd - Xl); GENSAL Se(E'q) E'q and 0."""
        x = np.where(self._sat_on_eqp, eqp, np.sqrt(psi_d**2 + psi_q**2))
        se = self.msat_b * np.maximum(x - self.msat_a, 0.0) ** 2 / np.maximum(x, 1e-6)
        return se * np.where(self._sat_on_eqp, eqp, psi_d), se * self.sat_kq * psi_q

    def _saturated_xq(self, psi_abs):
        """q-axis reactance of each field machine at rest with saturation: X''q + (Xq - X''q)/(1 + Se kq).

        At rest E''d (1 + Se kq) = (Xq - X''q) Iq, i.e. Vd = Xq,sat Iq: the rotor's q axis lies along
        V + jXq,sat I. |psi''| = |V + jX''I| does not depend on the rotor angle, so Se is known at once
        and the equilibrium needs no iteration."""
        xpp = self.Xpp[self._f]
        se = self.msat_b * np.maximum(psi_abs - self.msat_a, 0.0) ** 2 / np.maximum(psi_abs, 1e-6)
        return xpp + (self.Xq - xpp) / (1.0 + se * self.sat_kq)

    # ---- batched evaluation ----------------------------------------------------------------
    def context(self, pairs) -> Context:
        """Stack (operating point, topology) pairs into a Context for a batch (one pair broadcasts)."""
        nets = [self.network_solution(op, topo) for op, topo in pairs]
        ops = [op for op, _ in pairs]
        return Context(
            m_gen=np.stack([n.m_gen for n in nets]),
            m_bus=np.stack([n.m_bus for n in nets]),
            z_bus=np.stack([n.z_bus for n in nets]) if not self._linear_loads else None,
            vref=np.stack([o.vref for o in ops]),
            p0=np.stack([o.p0 for o in ops]),
            efd0=np.stack([o.efd0 for o in ops]),
            pm0=np.stack([o.pm0 for o in ops]),
            load_i=np.stack([o.load_i for o in ops]),
            load_p=np.stack([o.load_p for o in ops]),
            v0_abs=np.stack([o.v0_abs for o in ops]),
            e_cls=np.stack([o.e_cls for o in ops]),
        )

    @staticmethod
    def grouped_context(ctxs, rows: int) -> Context:
        """One Context for G = len(ctxs) groups of ``rows`` consecutive batch rows, group g in
        ``ctxs[g]`` (each a Context of one pair, leading axis 1): its network maps are stacked
        (G, ...), its references repeated to one row per batch row (G rows, ...). Evaluations on it
        equal those on each group's own Context to rounding (the same products, batched)."""
        def stack(name, repeat):
            arrs = [getattr(c, name) for c in ctxs]
            if arrs[0] is None:
                return None
            out = np.concatenate(arrs)
            return np.repeat(out, rows, axis=0) if repeat and rows > 1 else out
        maps = {k: stack(k, False) for k in ("m_gen", "m_bus", "z_bus")}
        refs = {k: stack(k, True) for k in ("vref", "p0", "efd0", "pm0", "load_i", "load_p", "v0_abs", "e_cls")}
        return Context(**maps, **refs)

    def emf(self, x, ctx: Context | None = None):
        """Subtransient EMFs: (E''_net (B, n_gen) complex, network frame; psi''d, psi''q; rotation).

        A classical machine's EMF is its constant |E'| on the q axis (``ctx.e_cls``; ``ctx`` is
        needed only when the case has GENCLS machines)."""
        if self.kernel == "numba":
            t = self._kernel_tables()
            e_cls = ctx.e_cls if ctx is not None else t["no_cls"]
            if not self._fld_all and ctx is None:
                raise DsebenchError("the EMF of a classical machine (GENCLS) needs the operating context")
            return _kernel.compiled().emf(np.ascontiguousarray(x), t["i_delta"], self.fld, t["i_psifd"], t["i_psi1d"],
                                          t["i_psi1q"], t["i_psi2q"], self.gd1, self.gq1, self.cls,
                                          np.ascontiguousarray(e_cls))
        i = self.sl
        delta = x[:, i["delta"]]
        psi_dpp = self.gd1 * x[:, i["psifd"]] + (1 - self.gd1) * x[:, i["psi1d"]]
        psi_qpp = -self.gq1 * self._edp(x) + (1 - self.gq1) * x[:, i["psi2q"]]
        if not self._fld_all:
            if ctx is None:
                raise DsebenchError("the EMF of a classical machine (GENCLS) needs the operating context")
            full_d, full_q = np.empty((x.shape[0], self.n_gen)), np.zeros((x.shape[0], self.n_gen))
            full_d[:, self.fld], full_q[:, self.fld] = psi_dpp, psi_qpp
            full_d[:, self.cls] = ctx.e_cls
            psi_dpp, psi_qpp = full_d, full_q
        rot = np.exp(1j * (delta - np.pi / 2))
        return (-psi_qpp + 1j * psi_dpp) * rot, psi_dpp, psi_qpp, rot

    def _edp(self, x):
        """E'd = -psi1q over the field machines (B, n_fld): the psi1q block itself (a view) without GENSAL,
        else 0 at the GENSAL machines, which have no transient q winding."""
        ed = x[:, self.sl["psi1q"]]
        if not self._fs.size:
            return ed
        full = np.zeros((x.shape[0], len(self.fld)))
        full[:, self._fr] = ed
        return full

    def _zip_current(self, v, ctx):
        """Extra bus current injections (B, n_bus) of the constant-current and constant-power load parts."""
        r = np.abs(v) / ctx.v0_abs
        vmin = self.zip_vmin
        # constant current: S = S_I r; constant power: S = S_P; below r = vmin both continue as
        # impedances (S ~ r^2), continuous at the threshold, so a fault cannot make them diverge
        low = r < vmin
        s_i = ctx.load_i * np.where(low, r**2 / vmin, r)
        s_p = ctx.load_p * np.where(low, (r / vmin) ** 2, 1.0)
        vs = np.where(np.abs(v) > 1e-9, v, 1e-9)
        return -np.conj((s_i + s_p) / vs)

    def network(self, x, ctx: Context, buses: bool = True, emf=None):
        """Bus voltage phasors (B, n_bus) complex p.u. (or the machine terminals only, (B, n_gen)).
        ``emf``: :meth:`emf`'s result for these states where the caller has it (from ``derivative``)."""
        e = self.emf(x, ctx)[0] if emf is None else emf[0]
        if ctx.z_bus is not None:
            v = self._zip_solve(e, ctx)
            return v if buses else v[:, self.gen_bus]
        return apply_map(ctx.m_bus if buses else ctx.m_gen, e)

    def _zip_solve(self, e, ctx, tol: float = 1e-11, max_sweeps: int = 60):
        """Bus voltages with ZIP loads: V = M E'' + Z I_zip(V), fixed-point sweeps to ``tol`` p.u."""
        v_lin = v = apply_map(ctx.m_bus, e)
        for _ in range(max_sweeps):
            v_new = v_lin + apply_map(ctx.z_bus, self._zip_current(v, ctx))
            done = np.max(np.abs(v_new - v)) < tol
            v = v_new
            if done:
                break
        return v

    def derivative(self, x, ctx: Context, return_aux: bool = False, out=None, v_terminal=None):
        """State derivative dx/dt (B, n_states) at states x (B, n_states); time in seconds.

        With ``return_aux`` also returns (V_terminal (B, n_gen) complex, (E''_net, psi''d, psi''q, rot))
        for callers that need the algebraic solution consistent with this evaluation. ``out``: a
        (B, n_states) array (or view) to write dx/dt into, as the Kalman filters' augmented state does.
        ``v_terminal``: the machines' terminal voltages (B, n_gen) or (n_gen,) complex p.u. to use
        instead of the network's solution (a DAE estimator's voltages, which may carry a fault the
        network does not have); the network is then not solved.
        """
        i = self.sl
        compiled = self.kernel == "numba"
        if compiled:  # the kernel's functions take C-ordered arrays: one compiled form each (see kernel.py)
            x = np.ascontiguousarray(x)
        emf = self.emf(x, ctx)
        e, psi_dpp, psi_qpp, rot = emf
        if v_terminal is not None:
            vt = np.ascontiguousarray(np.broadcast_to(np.asarray(v_terminal, dtype=complex), e.shape))
        elif ctx.z_bus is None:
            vt = apply_map(ctx.m_gen, e)
        else:
            vt = self._zip_solve(e, ctx)[:, self.gen_bus]
        if compiled:
            i_m, id_, iq, te, vabs = _kernel.compiled().currents(e, vt, rot, self._inv_jxpp, psi_dpp, psi_qpp)
        else:
            i_m = (e - vt) * self._inv_jxpp  # machine base: (E'' - V) / jX''d with X'' on the machine base
            idq = i_m * np.conj(rot)
            id_, iq = idq.real, idq.imag
            te = psi_dpp * iq - psi_qpp * id_
            vabs = np.abs(vt)

        omega = x[:, i["omega"]]
        dx = np.empty_like(x) if out is None or (compiled and not out.flags.c_contiguous) else out
        r = self._f  # the field machines' currents and field voltages (all of them: a view)
        fc = self._kernel_field_current(x, id_[:, r], psi_dpp[:, r], psi_qpp[:, r]) if compiled else None
        efd = self._exciter_outputs(x, dx, ctx, vt, vabs, i_m, id_, psi_dpp, psi_qpp, None if fc is None else fc[0])
        pm = self._governor_outputs(x, dx, ctx, omega)
        if compiled:
            self._kernel_field_derivative(x, dx, id_[:, r], iq[:, r], efd[..., r], fc)
        else:
            self._field_derivative(x, dx, id_[:, r], iq[:, r], efd[..., r], psi_dpp[:, r], psi_qpp[:, r])
        dx[:, i["delta"]] = self.omega_b * (omega - 1.0)
        dx[:, i["omega"]] = (pm / omega - te - self.D * (omega - 1.0)) / (2.0 * self.H)
        if out is not None and dx is not out:  # the kernel wrote a C-ordered copy of a view
            out[...] = dx
            dx = out
        if return_aux:
            return dx, (vt, emf)
        return dx

    def field_current(self, x, id_f, psi_d, psi_q):
        """XadIfd (B, n_fld), the field current in the d axis's reactance base, and the q-axis saturation
        term: what the field voltage must supply at rest (T'd0 dE'q/dt = Efd - XadIfd)."""
        i = self.sl
        eqp, psikd = x[:, i["psifd"]], x[:, i["psi1d"]]
        xad = eqp + (self.Xd - self.Xdp) * (id_f - self.gd2 * (psikd + (self.Xdp - self.Xl) * id_f - eqp))
        if not self._msat.size:
            return xad, 0.0
        sat_d, sat_q = self._saturation(psi_d, psi_q, eqp)
        return xad + sat_d, sat_q

    def _exciter_outputs(self, x, dx, ctx, vt, vabs, i_m, id_, psi_dpp, psi_qpp, xad=None):
        """Efd (B|1, n_gen) of every machine: its exciter's output, each exciter's derivative written into
        ``dx``; ``ctx.efd0`` where a machine has none. ``xad``: XadIfd of the field machines where the
        caller has it (the compiled kernel), else computed here when an exciter needs it."""
        if not self.exciters:
            return ctx.efd0
        efd = None
        compiled = self.kernel == "numba"
        for c in self.exciters:
            if c.needs_ifd and xad is None:
                f = self._f
                xad, _ = self.field_current(x, id_[:, f], psi_dpp[:, f], psi_qpp[:, f])
            ph = {"vt_c": vt[:, c.owners], "it_c": i_m[:, c.owners]} if c.needs_phasors else {}
            xad_c = xad[:, self._fld_pos[c.owners]] if c.needs_ifd else None
            if compiled:  # the kernel reads each device's |Vt| from the machines' through its owners
                out = c.compiled(x, dx, ctx.vref[..., c.ref], vabs, xad_c, **ph)
            else:
                out = c.derivative(x, dx, ctx.vref[..., c.ref], vabs if c.all_machines else vabs[:, c.owners],
                                   xad_c, **ph)
            efd = _scatter(efd, out, c, ctx.efd0, x.shape[0])
        return efd

    def _governor_outputs(self, x, dx, ctx, omega):
        """Pm (B|1, n_gen) of every machine: its governor's output, each governor's derivative written
        into ``dx``; ``ctx.pm0`` where a machine has none."""
        pm = None
        for c in self.governors:
            if self.kernel == "numba":  # the kernel reads each device's speed from the state
                out = c.compiled(x, dx, ctx.p0[..., c.ref], self.idx["omega"])
            else:
                out = c.derivative(x, dx, ctx.p0[..., c.ref], (omega if c.all_machines else omega[:, c.owners]) - 1.0)
            pm = _scatter(pm, out, c, ctx.pm0, x.shape[0])
        return ctx.pm0 if pm is None else pm

    # ---- the compiled kernel's tables and calls (grid_models/kernel.py) ---------------------------
    def _kernel_tables(self) -> dict:
        """The state indices and constants the compiled kernel reads, built on first use."""
        t = getattr(self, "_ktables", None)
        if t is None:
            i_psi1q = np.full(len(self.fld), -1, dtype=np.int64)
            i_psi1q[self._fr] = self.idx["psi1q"]
            t = {"i_delta": self.idx["delta"], "i_psifd": self.idx["psifd"], "i_psi1d": self.idx["psi1d"],
                 "i_psi2q": self.idx["psi2q"], "i_psi1q": i_psi1q, "no_cls": np.zeros((1, 0)),
                 "no_xad": np.zeros((1, 1)), "has_sat": bool(self._msat.size),
                 "on_eqp": np.asarray(self._sat_on_eqp, dtype=bool)}
            self._ktables = t
        return t

    def _kernel_field_current(self, x, id_f, psi_d, psi_q):
        """(XadIfd, the q-axis saturation term) over the field machines, where an exciter or the field
        equations need them, else None (the ieee39 form of dE'q/dt forms its own)."""
        if self._eqp_first and not any(c.needs_ifd for c in self.exciters):
            return None
        t = self._kernel_tables()
        return _kernel.compiled().field_current(
            x, t["i_psifd"], t["i_psi1d"], np.ascontiguousarray(id_f), np.ascontiguousarray(psi_d),
            np.ascontiguousarray(psi_q), self.Xd, self.Xdp, self.Xl, self.gd2, t["has_sat"], t["on_eqp"],
            self.msat_a, self.msat_b, self.sat_kq)

    def _kernel_field_derivative(self, x, dx, id_f, iq_f, efd_f, fc):
        """The flux derivatives into dx; ``fc``: :meth:`_kernel_field_current`'s (XadIfd, saturation) or None."""
        t = self._kernel_tables()
        xad_f, sat_q = fc if fc is not None else (t["no_xad"], t["no_xad"])
        _kernel.compiled().field_derivative(
            x, dx, t["i_psifd"], t["i_psi1d"], t["i_psi1q"], t["i_psi2q"], np.ascontiguousarray(id_f),
            np.ascontiguousarray(iq_f), np.ascontiguousarray(efd_f), xad_f, sat_q, self._eqp_first, self.Xd,
            self.Xdp, self.Xl, self.Xq, self.Xqp, self.gd2, self.gq2, self.xq2, self.Td0p, self.Td0pp, self.Tq0p,
            self.Tq0pp)

    def _field_derivative(self, x, dx, id_f, iq_f, efd_f, psi_d, psi_q):
        """The flux derivatives of the field machines (GENROU with or without saturation, GENSAL with
        its one q damper psi''q, PSS/E's saturation terms), in place into dx."""
        i = self.sl
        eqp, psikd, psikq = x[:, i["psifd"]], x[:, i["psi1d"]], x[:, i["psi2q"]]
        if self._eqp_first:  # T'd0 dE'q/dt = Efd - E'q - (Xd - X'd)(...): XadIfd's terms in this order, bit for bit
            dx[:, i["psifd"]] = (efd_f - eqp - (self.Xd - self.Xdp) * (
                id_f - self.gd2 * (psikd + (self.Xdp - self.Xl) * id_f - eqp))) / self.Td0p
            sat_q = None
        else:
            xad, sat_q = self.field_current(x, id_f, psi_d, psi_q)
            dx[:, i["psifd"]] = (efd_f - xad) / self.Td0p
        dx[:, i["psi1d"]] = (-psikd + eqp - (self.Xdp - self.Xl) * id_f) / self.Td0pp
        ed = self._edp(x)
        if self._fr.size:
            d_ed = -ed + (self.Xq - self.Xqp) * (iq_f - self.gq2 * (psikq + (self.Xqp - self.Xl) * iq_f + ed))
            if sat_q is not None:
                d_ed = d_ed + sat_q
            dx[:, i["psi1q"]] = (d_ed / self.Tq0p)[:, self._fr]
        # GENROU: T''q0 dpsi2q/dt = -psi2q - E'd - (X'q - Xl) Iq; GENSAL: -psi''q - (Xq - X''q) Iq (E'd = 0)
        dx[:, i["psi2q"]] = (-psikq - ed - self.xq2 * iq_f) / self.Tq0pp

    def state_index(self, kind: str, gen: int) -> int | None:
        """The state index of ``kind`` (a GEN_STATES block) of generator position ``gen``, or None
        where that machine has no such state (a classical machine's fluxes)."""
        return self._state_of.get((kind, self.gen_names[gen]))

    def local_groups(self) -> list[np.ndarray]:
        """State indices that a finite-difference Jacobian may perturb together, one array per group.

        Every state kind but the EMF's (delta and the four fluxes, which reach every machine through
        the network) is *local*: it enters the derivatives of its own machine's states only (the speed
        its angle and its governor; a controller's states its other states and its machine's field or
        torque). A group is one local kind, one state per machine, so the columns of a group touch
        disjoint rows: ``state_owners`` names whose rows they are."""
        emf = {"delta", "psifd", "psi1d", "psi1q", "psi2q"}
        return [np.asarray(v) for k, v in self.idx.items() if k not in emf and len(v)]

    def limited_states(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every non-windup limited state block of every model, as (state indices, lower limits, upper
        limits), one entry per non-empty block: IEEET1/IEEEX1's ``vr``, TGOV1's ``p1``, then the
        controllers' (SEXS ``sexs_efd``, ESST3A ``st3_vr`` and ``st3_vm``, IEEEG1 ``g1_gv``; EXST1 limits
        its output, not a state). A state at a limit with its derivative pointing out is held there."""
        return [(self.idx[name], lo, hi) for name, lo, hi in self._limited]

    def clamp(self, x):
        """Hold the non-windup limited states inside their limits (in place); returns x."""
        for name, lo, hi in self._limited:
            v = x[:, self.sl[name]]  # the blocks are contiguous: a view
            np.clip(v, lo, hi, out=v)
        return x

    def bus_angle_rate(self, x, dx, ctx: Context, emf=None):
        """d(theta)/dt (B, n_bus) in rad/s of every bus voltage, from the state and its derivative.

        V = M E'' within a topology, so dV/dt = M dE''/dt with
        dE''/dt = rot (dE''d + j dE''q) + j (ddelta/dt) E''; dtheta/dt = Im(dV/dt / V).
        (Constant-impedance loads; with ZIP loads the linear part is used.)
        """
        i = self.idx
        e, _, _, rot = self.emf(x, ctx) if emf is None else emf
        d_psi_dpp = self.gd1 * dx[:, i["psifd"]] + (1 - self.gd1) * dx[:, i["psi1d"]]
        d_psi_qpp = -self.gq1 * self._edp(dx) + (1 - self.gq1) * dx[:, i["psi2q"]]
        if not self._fld_all:  # a classical machine's |E'| does not change
            full_d, full_q = np.zeros((x.shape[0], self.n_gen)), np.zeros((x.shape[0], self.n_gen))
            full_d[:, self.fld], full_q[:, self.fld] = d_psi_dpp, d_psi_qpp
            d_psi_dpp, d_psi_qpp = full_d, full_q
        de = rot * (-d_psi_qpp + 1j * d_psi_dpp) + 1j * dx[:, i["delta"]] * e
        if ctx.m_bus.shape[0] == 1 or ctx.m_bus.shape[0] != x.shape[0]:  # one map, or one per group of rows
            v, dv = apply_map(ctx.m_bus, e), apply_map(ctx.m_bus, de)
        else:  # one batched product for both
            both = np.matmul(ctx.m_bus, np.stack([e, de], axis=-1))
            v, dv = both[..., 0], both[..., 1]
        vs = np.where(np.abs(v) > 1e-12, v, 1e-12)
        return (dv / vs).imag

    def pmu(self, x, ctx: Context, buses, dx=None):
        """PMU quantities at ``buses`` from the states: (B, 3k) as [V p.u., theta deg, f p.u.] per bus.

        f here is the instantaneous 1 + (dtheta/dt)/omega_b (the simulator additionally passes it
        through the PMU filter); ``dx`` may be given to avoid recomputing the derivative.
        theta is the principal angle in (-180, 180] degrees of the synchronous frame.
        """
        cols = np.array([self.bus_pos[int(b)] for b in buses])
        v = self.network(x, ctx)[:, cols]
        if dx is None:
            dx = self.derivative(x, ctx)
        f = 1.0 + self.bus_angle_rate(x, dx, ctx)[:, cols] / self.omega_b
        out = np.empty((x.shape[0], 3 * len(cols)))
        out[:, 0::3] = np.abs(v)
        out[:, 1::3] = np.angle(v, deg=True)
        out[:, 2::3] = f
        return out

    def lag_rate(self, v, z, tf: float):
        """dz/dt (B, k) of first-order lags z (rad) that follow the angles of the phasors v (B, k), time
        constant tf (s): (theta - z)/tf with theta - z the angle difference wrapped to +-pi, the angle
        nearest z (a PMU's frequency filter, as the Kalman filters model it)."""
        if self.kernel == "numba":
            return _kernel.compiled().lag_rate(np.ascontiguousarray(v), np.ascontiguousarray(z), float(tf))
        a = np.angle(v) - z
        return (a - (2 * np.pi) * np.round(a / (2 * np.pi))) / tf

    def coi_angle(self, x):
        """Centre-of-inertia rotor angle (B,), rad, weighted by H * S_mach."""
        w = self.H * self.mbase_ratio
        return x[:, self.idx["delta"]] @ w / w.sum()

    def coi_speed(self, x):
        w = self.H * self.mbase_ratio
        return x[:, self.idx["omega"]] @ w / w.sum()


def _scatter(acc, out, c, held, batch):
    """The machines' outputs so far (None: none yet) with controller ``c``'s ``out`` (B, c.n) in its
    machines' columns; ``held`` (B|1, n_gen) where no controller has written. A controller of every
    machine gives its output as it is (then it is the only one of its group)."""
    if c.all_machines:
        return out
    if acc is None:
        acc = np.broadcast_to(held, (batch, held.shape[-1])).copy()
    acc[:, c.owners] = out
    return acc


def apply_map(m, e):
    """Batched complex matrix-vector product: m (B|1, r, c) times e (B, c) -> (B, r); or m (G, r, c)
    with B = G P, each run of P consecutive rows of e taking its group's matrix."""
    if m.shape[0] == 1:
        return e @ m[0].T
    if m.shape[0] == e.shape[0]:
        return np.matmul(m, e[..., None])[..., 0]
    g = m.shape[0]
    if e.shape[0] % g:
        raise ValueError(f"a batch of {e.shape[0]} rows cannot be split into {g} groups")
    return np.matmul(e.reshape(g, e.shape[0] // g, -1), m.transpose(0, 2, 1)).reshape(e.shape[0], -1)


def _kron_last(y):
    """Eliminate the last node of y (no injection there) and invert: Z of the first n nodes."""
    n = y.shape[0] - 1
    yr = y[:n, :n] - np.outer(y[:n, n], y[n, :n]) / y[n, n]
    return np.linalg.inv(yr)
