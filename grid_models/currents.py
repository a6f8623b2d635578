"""Branch currents at PMU buses, from a simulated trajectory's bus voltages.

A PMU at a bus measures, besides the bus voltage, the current phasor of each line or transformer
leaving that bus (a substation PMU's current channels). This module gives the true phasors,
their IEEE C37.118.1 errors and the terminal admittance rows of each topology, for the PMU channel
set ``vtfi`` that offers them to every estimator (docs/protocol.md, "What a PMU reports";
docs/kalman.md, "Observability and failures": why the DAE estimator needs them below 10 PMUs).

The current leaving bus ``b`` into branch k, in the topology of each frame, is the branch's
two-port (pi model, taps and phase shift included; :func:`dsebench.grid_models.network.branch_admittances`)

    I_from = Yff V_from + Yft V_to,     I_to = Ytf V_from + Ytt V_to,

p.u. on the system base. A frame at time t is in the topology of the interval ending at t (the
simulator's convention: the sample at ``t_fault`` is the last pre-fault one). While a line fault
is on, the faulted line is two sections meeting at the fault node n, whose voltage follows from
the node's own balance (no injection there):

    V_n = (y1 V_from + y2 V_to) / (y1 + y2 + y1sh + y2sh + 1/z_f),

with y1 = 1/(a (r + jx)), y1sh = j a b/2 (the section from the from-bus, a the fault location)
and y2, y2sh those of the other section, the line's end shunts staying at its ends, as
:meth:`GridModel._augmented_admittance` builds them. So at every bus the currents of its
branches, its loads' and shunts' currents and its machines' injections balance to rounding
(``tests/test_currents.py``).

The PMU channels of the ``vtfi`` channel set (:data:`dsebench.grid_models.pmu.CHANNEL_SETS`), per
PMU bus and branch terminal in the order of :func:`branches_at`, after every bus's V, theta, f:
``Ire_BB_NAME`` and ``Iim_BB_NAME``, the real and imaginary parts of the phasor (p.u., system
base, in the synchronous frame of the bus angles theta), NAME the branch's name (``16-17``). A
PMU reports phasors in rectangular or polar form (IEEE C37.118.2); the rectangular one is linear
in the bus voltages, has no angle to wrap, and is defined for a line that is open (zero).
Their errors (:func:`measure_terminal_currents`) follow the C37.118.1 TVE model of the voltage
phasor: an isotropic complex error of ``eps max(|I|, I_MIN_PU)`` per component.

``I_BB_NAME`` / ``phi_BB_NAME`` (magnitude and angle, :func:`channel_names`,
:func:`measure_currents`) are the polar form the analysis scripts of ``bench/analysis`` use.
"""

from __future__ import annotations

import math

import numpy as np

from .dynamics import GridModel, Topology
from .errors import DsebenchError
from .network import branch_admittances
from .pmu import C37_EPS, C37_118, CURRENT_KINDS, I_MIN_PU, PMUModel, decimation


def branches_at(model: GridModel, buses) -> list[tuple[int, str, str]]:
    """``(bus, branch name, end)`` of every branch of the case at each of ``buses`` (in that order,
    then the case's branch order), ``end`` "from" or "to": the side of the branch at that bus. A
    branch in service in the case has its current channels whatever the configuration: a PMU is
    wired to the line terminal, and reads no current while the line is open."""
    rows = []
    for b in buses:
        if int(b) not in model.bus_pos:
            raise DsebenchError(f"bus {b} is not a bus of the case")
        for name, br in zip(model.branch_names, model.case.branches):
            if not br.in_service:
                continue
            if br.from_bus == int(b):
                rows.append((int(b), name, "from"))
            elif br.to_bus == int(b):
                rows.append((int(b), name, "to"))
    return rows


def channel_names(rows) -> list[str]:
    """``I_BB_NAME`` then ``phi_BB_NAME`` for each ``(bus, name, end)`` of :func:`branches_at`."""
    return [f"{kind}_{b:02d}_{name}" for b, name, _ in rows for kind in ("I", "phi")]


def current_channel_names(rows) -> list[str]:
    """``Ire_BB_NAME`` then ``Iim_BB_NAME`` for each ``(bus, name, end)`` of :func:`branches_at`:
    the ``vtfi`` channel set's current channels."""
    return [f"{kind}_{b:02d}_{name}" for b, name, _ in rows for kind in CURRENT_KINDS]


def rows_of_channels(model: GridModel, channels) -> list[tuple[int, str, str]]:
    """The ``(bus, branch, end)`` of each current channel pair among ``channels`` (PMU channel
    names, in order: ``Ire_BB_NAME`` followed by its ``Iim_BB_NAME``); [] when there are none.
    A name that is not a terminal of the case's branches at that bus raises DsebenchError."""
    names = [str(c) for c in channels if str(c).split("_", 1)[0] in CURRENT_KINDS]
    if len(names) % 2:
        raise DsebenchError(f"current channels come in pairs ({', '.join(CURRENT_KINDS)}); got {len(names)}")
    rows = []
    for re_name, im_name in zip(names[0::2], names[1::2]):
        kind, bus, branch = (re_name.split("_", 2) + ["", ""])[:3]
        if kind != CURRENT_KINDS[0] or im_name != f"{CURRENT_KINDS[1]}_{bus}_{branch}":
            raise DsebenchError(f"current channels {re_name!r}, {im_name!r} are not one terminal's "
                                f"{CURRENT_KINDS[0]}_BB_NAME, {CURRENT_KINDS[1]}_BB_NAME pair")
        if not bus.isdigit():
            raise DsebenchError(f"current channel {re_name!r} names no bus (Ire_BB_NAME)")
        match = [r for r in branches_at(model, [int(bus)]) if r[1] == branch]
        if not match:
            raise DsebenchError(f"current channel {re_name!r}: branch {branch!r} does not end at bus {int(bus)}")
        rows.append(match[0])
    return rows


def _topology_at(segments, t: float) -> Topology:
    """The topology of the interval ending at t (at an event time, the one before it)."""
    topo = segments[0][1]
    for start, seg in segments[1:]:
        if t > start + 1e-9:
            topo = seg
    return topo


def _two_port(model: GridModel, name: str):
    """(from position, to position, Yff, Yft, Ytf, Ytt) of branch ``name`` in service."""
    import dataclasses

    k = model.branch_names.index(name)
    br = dataclasses.replace(model.case.branches[k], in_service=True)
    f, t, yff, yft, ytf, ytt = branch_admittances(dataclasses.replace(model.case, branches=[br]))
    return int(f[0]), int(t[0]), yff[0], yft[0], ytf[0], ytt[0]


def pi_currents(model: GridModel, rows, v) -> np.ndarray:
    """(B, c) complex: the two-port current of each ``(bus, branch, end)`` of :func:`branches_at`
    at bus voltage phasors ``v`` (B, n_bus), every branch in service and unfaulted."""
    v = np.asarray(v, dtype=complex)
    cols = []
    for _, name, end in rows:
        f, t, yff, yft, ytf, ytt = _two_port(model, name)
        cols.append(yff * v[:, f] + yft * v[:, t] if end == "from" else ytf * v[:, f] + ytt * v[:, t])
    return np.stack(cols, axis=1) if cols else np.zeros((v.shape[0], 0), complex)


def terminal_admittance(model: GridModel, rows, topology: Topology = Topology(),
                        configuration=frozenset()) -> np.ndarray:
    """(c, n_bus) complex: the current leaving each ``(bus, branch, end)`` of :func:`branches_at` is
    ``Yc @ v`` at bus voltage phasors ``v`` (n_bus,), in ``topology``, ``configuration`` (branches
    out of service before any event) besides its outages. A branch out is a zero row; a line with
    the topology's fault on it is its two sections meeting at the fault node, that node's voltage
    eliminated (the module's docstring), so its rows stay linear in the bus voltages."""
    out = np.zeros((len(rows), model.n_bus), complex)
    fault = topology.fault
    for j, (_, name, end) in enumerate(rows):
        if name in topology.outages or name in configuration:
            continue
        if fault is not None and fault.branch == name:
            br = model._branch_by_name[name]
            f, t = model.bus_pos[br.from_bus], model.bus_pos[br.to_bus]
            a = fault.location
            y1, y2 = 1.0 / (complex(br.r_pu, br.x_pu) * a), 1.0 / (complex(br.r_pu, br.x_pu) * (1.0 - a))
            y1sh, y2sh = 0.5j * br.b_pu * a, 0.5j * br.b_pu * (1.0 - a)
            d = y1 + y2 + y1sh + y2sh + 1.0 / complex(fault.z_pu)  # V_n = (y1 V_f + y2 V_t) / d
            if end == "from":
                out[j, f] += y1 + y1sh + complex(br.shunt_from_pu) - y1 * y1 / d
                out[j, t] += -y1 * y2 / d
            else:
                out[j, t] += y2 + y2sh + complex(br.shunt_to_pu) - y2 * y2 / d
                out[j, f] += -y1 * y2 / d
            continue
        f, t, yff, yft, ytf, ytt = _two_port(model, name)
        out[j, f] += yff if end == "from" else ytf
        out[j, t] += yft if end == "from" else ytt
    return out


def branch_currents(model: GridModel, scenario, times, v, buses) -> tuple[np.ndarray, list]:
    """The current phasors (T, c) complex leaving each PMU bus into each of its branches, and the
    rows ``(bus, branch, end)`` of :func:`branches_at` they follow.

    ``scenario``: a :class:`dsebench.grid_models.simulate.Scenario` (its configuration, fault and
    clearing); ``times`` (T,) s; ``v`` (T, n_bus) the bus voltage phasors (V e^{j theta}, buses in
    ``model.case.buses`` order) of the grid the scenario ran on, which ``model`` must be. A branch
    out of service in a frame (in the scenario's configuration, or opened at clearing) carries zero
    current there."""
    times = np.asarray(times, dtype=float)
    v = np.asarray(v, dtype=complex)
    if v.ndim != 2 or v.shape != (len(times), model.n_bus):
        raise DsebenchError(f"bus voltages of shape {v.shape} do not match {len(times)} frames x {model.n_bus} buses")
    rows = branches_at(model, buses)
    configuration = model.check_outages(scenario.outages)
    segs = scenario.segments()
    topo = [_topology_at(segs, t) for t in times]
    out = np.zeros((len(times), len(rows)), complex)
    for tp in {id(tp): tp for tp in topo}.values():  # each topology's frames at once
        frames = np.array([x is tp for x in topo])
        out[frames] = v[frames] @ terminal_admittance(model, rows, tp, configuration).T
    return out, rows


def trajectory_currents(model: GridModel, scenario, times, X, variable_names, buses) -> tuple[np.ndarray, list]:
    """:func:`branch_currents` from a full-state trajectory ``X`` (T, n_vars), whose ``V_BB`` (p.u.)
    and ``theta_BB`` (degrees) columns give every bus's voltage phasor (a dataset row or a world's)."""
    pos = {n: i for i, n in enumerate(variable_names)}
    try:
        cv = [pos[f"V_{b.number:02d}"] for b in model.case.buses]
        ct = [pos[f"theta_{b.number:02d}"] for b in model.case.buses]
    except KeyError as exc:
        raise DsebenchError(f"the trajectory has no variable {exc.args[0]}: it is not of this case's buses") from None
    X = np.asarray(X, dtype=np.float64)
    return branch_currents(model, scenario, times, X[:, cv] * np.exp(1j * np.deg2rad(X[:, ct])), buses)


def terminal_currents_of(model: GridModel, scenarios, times, X, variable_names, rows) -> np.ndarray:
    """(n, T, 2c): the ``vtfi`` current channels' true values, ``[Ire, Iim]`` per terminal of
    ``rows`` (:func:`branches_at`'s), of the trajectories ``X`` (n, T, n_vars) of ``scenarios`` on
    ``model`` (:func:`trajectory_currents`)."""
    buses = list(dict.fromkeys(b for b, _, _ in rows))
    out = []
    for scenario, x in zip(scenarios, np.asarray(X)):
        i, got = trajectory_currents(model, scenario, times, x, variable_names, buses)
        i = i[:, [got.index(r) for r in rows]]
        z = np.empty((i.shape[0], 2 * i.shape[1]))
        z[:, 0::2], z[:, 1::2] = i.real, i.imag
        out.append(z)
    return np.stack(out) if out else np.zeros((0, len(times), 2 * len(rows)))


def dataset_currents(ds, buses, index=None, world=None) -> tuple[np.ndarray, list]:
    """The current phasors (n, T, c) of dataset scenarios, with the rows of :func:`branches_at`.

    Without ``world``: the rows ``index`` (default all) of ``ds`` (a :class:`~dsebench.grid_models.dataset.Dataset`),
    on the design model. With ``world`` (a :class:`~dsebench.grid_models.worlds.World` of ``ds``):
    its rows, each on its own true grid, for the dataset scenarios ``world.index`` (``index``, if
    given, selects among those rows); a world of the design case itself (the ANDES world, which has
    no grids of its own) on the design model."""
    from .io import load_case

    scenarios = ds.scenario_list()
    design = GridModel(load_case(ds.manifest["spec"]["case"]))
    if world is None:
        rows_idx = np.arange(len(scenarios)) if index is None else np.asarray(index)
        items = [(design, int(r), ds.X[int(r)]) for r in rows_idx]
    else:
        picks = np.arange(len(world.index)) if index is None else np.asarray(index)
        grid = getattr(world, "grid_model", None)
        items = [(grid(int(i)) if grid is not None else design, int(world.index[int(i)]), world.X[int(i)])
                 for i in picks]
    out, rows = [], branches_at(items[0][0], buses) if items else []
    for model, sid, X in items:
        out.append(trajectory_currents(model, scenarios[sid], ds.t, X, ds.variable_names, buses)[0])
    return (np.stack(out) if out else np.zeros((0, len(ds.t), len(rows)), complex)), rows


def c37_118_current_sigma(i, i_min: float = I_MIN_PU) -> tuple[np.ndarray, np.ndarray]:
    """(sigma of the magnitude, p.u.; sigma of the angle, degrees) of current phasors ``i`` under
    the C37.118.1 error model of :mod:`dsebench.grid_models.pmu` (1 % TVE at 3 sigma:
    eps = 0.01 / (3 sqrt 2) per component), a current below ``i_min`` measured as well as one of
    ``i_min``: eps max(|i|, i_min) and eps max(1, i_min / |i|) rad."""
    if not i_min > 0:
        raise DsebenchError(f"the smallest rated current i_min = {i_min} p.u. must be > 0")
    mag = np.abs(np.asarray(i))
    floor = np.maximum(mag, i_min)
    with np.errstate(divide="ignore"):
        ang = np.where(mag > 0, C37_EPS * floor / np.where(mag > 0, mag, 1.0), math.pi)
    return C37_EPS * floor, np.rad2deg(np.minimum(ang, math.pi))


def measure_currents(i, *, seed: int = 0, i_min: float = I_MIN_PU) -> np.ndarray:
    """Current channels (T, 2c), ``[|I|, angle deg]`` per branch, with C37.118.1 errors drawn from
    their own stream (``np.random.default_rng([seed, 0xC37, 0x1])``: the voltage channels' errors
    are unchanged by adding currents). An open branch's channels are NaN (nothing to measure)."""
    i = np.asarray(i, dtype=complex)
    s_mag, s_ang = c37_118_current_sigma(i, i_min)
    rng = np.random.default_rng([seed, 0xC37, 0x1])
    mag = np.abs(i) + rng.standard_normal(i.shape) * s_mag
    ang = np.angle(i, deg=True) + rng.standard_normal(i.shape) * s_ang
    open_ = i == 0
    mag[open_], ang[open_] = np.nan, np.nan
    out = np.empty(i.shape[:-1] + (2 * i.shape[-1],))
    out[..., 0::2], out[..., 1::2] = mag, ang
    return out


def measure_terminal_currents(i, pmu: PMUModel = PMUModel(), *, seed: int = 0, dataset_rate: float = 50.0,
                              lost=None, i_min: float = I_MIN_PU) -> tuple[np.ndarray, np.ndarray]:
    """The ``vtfi`` current channels (n, T', 2c), ``[Ire, Iim]`` per terminal, of true phasors ``i``
    (n, T, c) complex, and their noise standard deviation (n, 2c), as
    :func:`dsebench.grid_models.pmu.measure` draws the voltage channels':

    - alpha: ``N(0, (alpha std(s))^2)``, std over the signal's own scenario;
    - ``"c37.118"``: an isotropic complex error of ``eps max(|I|, i_min)`` per component, each
      frame (1 % TVE at 3 sigma; a current below ``i_min`` is measured as well as one of ``i_min``),
      its sigma column the mean over the scenario's frames;
    - ``lost`` (n, T', 2c) bool: the channels lost, NaN (:func:`lost_terminals`: a PMU's lost
      frame takes its terminals' channels with it).

    Each error source draws from its own stream (``[seed, 0xC37, 0x2]``, ``[seed, 0xA1, 0x2]``), so
    adding currents leaves the voltage channels' measurements unchanged."""
    i = np.asarray(i, dtype=complex)
    if i.ndim != 3:
        raise DsebenchError(f"current phasors must be (scenarios, frames, terminals), not shape {i.shape}")
    if not i_min > 0:
        raise DsebenchError(f"the smallest rated current i_min = {i_min} p.u. must be > 0")
    step = decimation(dataset_rate, pmu.rate)
    i = i[:, ::step]
    z = np.empty(i.shape[:2] + (2 * i.shape[2],))
    z[..., 0::2], z[..., 1::2] = i.real, i.imag
    with np.errstate(invalid="ignore"):
        sigma_alpha = pmu.alpha * np.nanstd(z, axis=1) if pmu.alpha else np.zeros((z.shape[0], z.shape[2]))
    sigma = sigma_alpha
    if pmu.error_model == C37_118:
        per = np.repeat(C37_EPS * np.maximum(np.abs(i), i_min), 2, axis=2)
        noise_c37 = np.random.default_rng([seed, 0xC37, 0x2]).standard_normal(z.shape) * per
        with np.errstate(invalid="ignore"):
            sigma = np.sqrt(sigma_alpha**2 + np.nanmean(per, axis=1) ** 2)
        z = z + noise_c37
    if pmu.alpha:
        z = z + np.random.default_rng([seed, 0xA1, 0x2]).standard_normal(z.shape) * sigma_alpha[:, None, :]
    if lost is not None:
        lost = np.asarray(lost, dtype=bool)
        if lost.shape != z.shape:
            raise DsebenchError(f"lost channels of shape {lost.shape} do not match the currents' {z.shape}")
        z[lost] = np.nan
    return z, sigma


def lost_terminals(z_voltage, layout, rows) -> np.ndarray:
    """(n, T', 2c) bool: the current channels of every frame in which the PMU of their bus lost its
    voltage channels (``z_voltage`` (n, T', 3k), NaN where lost; ``layout`` its k buses in order)."""
    z_voltage = np.asarray(z_voltage)
    pos = {int(b): j for j, b in enumerate(layout)}
    lost_v = np.isnan(z_voltage[..., 0::3])  # V, the first of each PMU's three channels
    which = np.repeat([pos[int(b)] for b, _, _ in rows], 2).astype(int)
    return lost_v[..., which]
