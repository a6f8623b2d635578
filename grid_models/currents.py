"""Branch currents at PMU buses, from a simulated trajectory's bus voltages.

A PMU at a bus measures, besides the bus voltage, the current phasor of each line or transformer
leaving that bus (a substation PMU's current channels). This module gives the true phasors and
their IEEE C37.118.1 errors; the PMU channel option that feeds them to the estimators is not
built yet (docs/kalman.md, "Observability and failures": why the DAE estimator needs them below
10 PMUs).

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

Channels, per PMU bus and branch, in the order of :func:`branches_at`: ``I_BB_NAME``, the
magnitude (p.u., system base), and ``phi_BB_NAME``, the angle (degrees, the frame of the bus
angles theta), NAME the branch's name (``16-17``).
"""

from __future__ import annotations

import math

import numpy as np

from .dynamics import GridModel, Topology
from .errors import DsebenchError
from .network import branch_admittances
from .pmu import C37_EPS

#: a current channel meets the 1 % TVE bound from 10 % of its rating up (IEEE C37.118.1): below
#: this magnitude (p.u., system base) its error is that of a current of this magnitude
I_MIN_PU = 0.1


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


def _faulted_line_currents(model: GridModel, fault, v):
    """(I leaving the from-bus, I leaving the to-bus) (T,) of a line with a fault on it."""
    br = model._branch_by_name[fault.branch]
    f, t = model.bus_pos[br.from_bus], model.bus_pos[br.to_bus]
    a = fault.location
    y1, y2 = 1.0 / (complex(br.r_pu, br.x_pu) * a), 1.0 / (complex(br.r_pu, br.x_pu) * (1.0 - a))
    y1sh, y2sh = 0.5j * br.b_pu * a, 0.5j * br.b_pu * (1.0 - a)
    vf, vt = v[:, f], v[:, t]
    vn = (y1 * vf + y2 * vt) / (y1 + y2 + y1sh + y2sh + 1.0 / complex(fault.z_pu))
    i_from = (y1 + y1sh) * vf - y1 * vn + complex(br.shunt_from_pu) * vf
    i_to = (y2 + y2sh) * vt - y2 * vn + complex(br.shunt_to_pu) * vt
    return i_from, i_to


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
    out = pi_currents(model, rows, v)
    for tp in {id(tp): tp for tp in topo}.values():  # each topology's frames at once
        frames = np.array([x is tp for x in topo])
        for j, (_, name, end) in enumerate(rows):
            if name in tp.outages or name in configuration:
                out[frames, j] = 0.0
            elif tp.fault is not None and tp.fault.branch == name:
                i_from, i_to = _faulted_line_currents(model, tp.fault, v[frames])
                out[frames, j] = i_from if end == "from" else i_to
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


def dataset_currents(ds, buses, index=None, world=None) -> tuple[np.ndarray, list]:
    """The current phasors (n, T, c) of dataset scenarios, with the rows of :func:`branches_at`.

    Without ``world``: the rows ``index`` (default all) of ``ds`` (a :class:`~dsebench.grid_models.dataset.Dataset`),
    on the design model. With ``world`` (a :class:`~dsebench.grid_models.worlds.World` of ``ds``):
    its rows, each on its own true grid, for the dataset scenarios ``world.index`` (``index``, if
    given, selects among those rows)."""
    from .io import load_case

    scenarios = ds.scenario_list()
    if world is None:
        model = GridModel(load_case(ds.manifest["spec"]["case"]))
        rows_idx = np.arange(len(scenarios)) if index is None else np.asarray(index)
        items = [(model, int(r), ds.X[int(r)]) for r in rows_idx]
    else:
        picks = np.arange(len(world.index)) if index is None else np.asarray(index)
        items = [(world.grid_model(int(i)), int(world.index[int(i)]), world.X[int(i)]) for i in picks]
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
