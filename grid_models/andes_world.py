"""The ``andes`` world: a dataset's test scenarios re-simulated by another simulator, ANDES.

Every other world comes from dsebench's own simulator, the one that made the training data and
that the Kalman filters model. Here the same scenarios (configuration, fault, its place and
impedance, clearing, duration) run in ANDES (Cui et al., https://github.com/CURENT/andes) on
the case exactly as :func:`dsebench.grid_models.export.export_psse` writes it, and its trajectories are
mapped onto dsebench's variables.

**ANDES runs in its own process, through its command line, and is never imported here.**
ANDES is GPL-3 and dsebench BSD-3; the two exchange files only (PSS/E RAW + DYR in, ANDES's
JSON case, its ``.lst`` / ``.npz`` output back). It is the optional extra ``dsebench[andes]``;
without it, building this world fails with :class:`AndesMissing`, which says how to install
it. ``DSEBENCH_ANDES`` may name the ``andes`` executable (another virtual environment's).

How a scenario is handed to ANDES (:func:`scenario_case`):

- the configuration's outages: the lines' ``u = 0``;
- a fault at a fraction a along a line: a temporary bus splits the line into sections of a and
  1 - a of its series impedance and charging (the from-end shunt stays with the first section,
  the to-end one with the second), as dsebench's own fault node does while the fault is on.
  Outside the fault three shunt devices (b/2 of the node's charging moved to each end, -b/2 at
  the node) make the two sections exactly the single pi section dsebench uses there; they are
  toggled off at the fault and back on at a clearing that keeps the line; ANDES's ``Fault`` sits on
  it (``rf + j xf`` = the dataset's fault impedance; a bolted fault, below 1e-4 p.u., as 1e-4 p.u.
  of reactance, ANDES's own default, because its Newton iteration fails at 1e-5), on at
  ``t_fault``, off at ``t_clear``;
- clearing by opening the line: two ``Toggle`` events open both sections at ``t_clear`` (the
  fault node is then isolated, and the fault removed with it);
- integration: ANDES's implicit trapezoidal rule at a fixed step equal to the dataset's ``dt``,
  Newton tolerance 1e-8, power flow to 1e-10; its constant-power loads converted to constant
  impedance at t = 0 (ANDES's default ``PQ.pq2z``), which is the design model's load.

How its output is mapped (:func:`map_output`), per variable of :func:`dsebench.grid_models.simulate.variable_table`:

- ``V``, ``theta``: ANDES's bus ``v`` and ``a`` (rad to degrees). Both simulators put 0 at the
  slack bus's power-flow angle in a frame rotating at nominal frequency, so the angles share one
  reference;
- ``f``: the same PMU frequency dsebench computes, the angle through a first-order derivative
  filter of time constant ``pmu_tf``, integrated exactly on ANDES's output (the angle linear
  between its output points);
- ``omega``, ``delta``: the machine's speed and rotor angle (the q axis; the same convention);
- the GENROU fluxes, by exact identities between the two state sets (ANDES's GENROU is PSS/E's
  model, dsebench's the same equations in Sauer & Pai's variables): ``psifd = e1q`` (E'q),
  ``psi1d = e2d``, ``psi1q = e1d`` (E'd), ``psi2q = -e2q`` (ANDES's q-axis damper state is
  dsebench's with the opposite sign: both satisfy T''q0 d/dt = -psi - E'd -/+ (X'q - Xl) Iq).
  A machine model without these states leaves its fluxes unmapped: NaN, listed in the
  manifest's ``unmapped``, and left out of the score (never invented). ANDES converts a GENSAL to
  a GENROU (with X'q = Xq, the same q axis); its fluxes map as a GENROU's, except ``e1d``, which
  has no counterpart: a dsebench GENSAL has no ``psi1q``, and a variable the machine does not have
  in :func:`~dsebench.grid_models.simulate.variable_table` is skipped.

Frames: ANDES steps onto every event time and stores the state there before the event (the left
limit, dsebench's convention for a sample at an event), then steps on from the event; its
output is interpolated linearly onto the frame times within each interval between events.

A scenario ANDES does not finish (a non-zero exit, an early stop, a non-finite value, a
timeout) is a **failed** row: NaN in ``X``, its reason in ``runs.json``, counted in the
manifest's ``n_failed``; the harness scores the scenarios that finished and reports how many
did not.

On disk, ``<dataset>/worlds/<split>-andes/``: ``X.npy`` (n, T, n_vars) float32 in dataset
order of ``index``; ``runs.json`` (per scenario: status, reason, seconds, the end time
reached); ``case/`` (the exported RAW + DYR and ANDES's JSON of it); ``manifest.json``
(written last, with the sha256 of every file, the ANDES version and the world hash). Finished
scenarios are kept in ``chunks/`` until the world is assembled, so an interrupted build resumes.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .case import GridCase
from .dataset import Dataset, case_fingerprint
from .errors import DsebenchError
from .io.loader import load_case
from .simulate import Scenario, variable_table
from .storage import (StoreCorrupt, atomic_write, build_lock, built_manifest, keyed_chunks, progress_bar,
                      read_verified, run_pool, save_npy, sha256_file)
from .worlds import world_provenance

FORMAT = "dsebench-andes-world/1"
#: Bump when the hand-over to ANDES or the mapping of its output changes what a build produces.
ANDES_WORLD_VERSION = "3"  # 2: the faulted line one pi section outside the fault; 3: bolted-fault retry
INSTALL_HINT = ("install the optional extra: pip install 'dsebench[andes]' (ANDES, GPL-3, which dsebench runs as "
                "a separate program and never imports), or set DSEBENCH_ANDES to an andes executable")
#: ANDES's Newton tolerances: tight enough that its pre-fault state equals the power flow to 1e-8 p.u.
TDS_TOL = 1e-8
PFLOW_TOL = 1e-10
#: A bolted fault (|z| below this, p.u.) is handed to ANDES as this reactance, ANDES's own default
#: fault reactance: at the dataset's 1e-5 p.u. ANDES's Newton iteration fails at the fault's onset
#: in most scenarios (resistive or reactive; tried with its Fault.scale, restore and max_iter).
BOLTED_X_PU = 1e-4
#: The reactance of a second try where ANDES does not get through a bolted fault at BOLTED_X_PU:
#: after a fault close to a bus its Newton iteration may not converge at the clearing, or may
#: converge to a collapsed solution (then its stability criterion stops it); at 1e-3 p.u. (1.2 ohm
#: at 345 kV, still a low-impedance fault) it gets through 6 of the 8 such test scenarios of the
#: paper preset.
RETRY_X_PU = 1e-3
#: What runs.json records of each scenario.
RUN_FIELDS = ("status", "reason", "seconds", "t_end", "unmapped", "fault_x_pu")
#: Seconds one scenario may take before it counts as failed.
SCENARIO_TIMEOUT_S = 900
#: The flux states of ANDES's GENROU: dsebench's variable = sign * ANDES's state.
GENROU_FLUXES = {"psifd": ("e1q", 1.0), "psi1d": ("e2d", 1.0), "psi1q": ("e1d", 1.0), "psi2q": ("e2q", -1.0)}


class AndesMissing(DsebenchError):
    """ANDES is not installed (or DSEBENCH_ANDES does not name a working executable)."""


class AndesError(DsebenchError):
    """ANDES failed on a step every scenario needs (converting the case), or its output is not readable."""


class AndesWorldCorrupt(StoreCorrupt):
    """A file of the andes world is missing or does not match the hash in its manifest."""


# ---- the ANDES program ----------------------------------------------------------------------
def andes_executable() -> str:
    """The ``andes`` command to run: ``DSEBENCH_ANDES`` if set, else ``andes`` on the PATH."""
    exe = os.environ.get("DSEBENCH_ANDES") or shutil.which("andes")
    if not exe or not (shutil.which(exe) or Path(exe).is_file()):
        where = f"DSEBENCH_ANDES={os.environ['DSEBENCH_ANDES']!r} is not an executable; " \
            if os.environ.get("DSEBENCH_ANDES") else "no 'andes' command on the PATH; "
        raise AndesMissing(f"the andes world needs ANDES: {where}{INSTALL_HINT}")
    return exe


def _env() -> dict:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[k] = "1"  # one scenario per process and core: no oversubscription
    return env


def _run_andes(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([andes_executable(), "-v", "40", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=_env())


@functools.lru_cache(maxsize=4)
def _version_of(exe: str) -> str:
    return _andes_version_now()


def andes_version() -> str:
    """ANDES's version as its command line prints it (``andes misc --version``; asked once per
    process and executable)."""
    return _version_of(andes_executable())


def _andes_version_now() -> str:
    try:
        out = _run_andes(["misc", "--version"], Path.cwd(), 120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise AndesMissing(f"the andes world needs ANDES, and running it failed ({exc}); {INSTALL_HINT}") from None
    match = re.search(r"^andes\s+(\S+)", out.stdout + out.stderr, re.MULTILINE | re.IGNORECASE)
    if out.returncode != 0 or not match:
        raise AndesMissing(f"'andes misc --version' failed (exit {out.returncode}: "
                           f"{(out.stderr or out.stdout).strip()[-300:]}); {INSTALL_HINT}")
    return match.group(1)


def convert_case(case: GridCase, out_dir) -> dict:
    """Export ``case`` as PSS/E RAW v33 + DYR into ``out_dir`` and have ANDES convert it to its JSON
    case (``case.json`` beside them); return that JSON."""
    from .export import export_psse

    out = Path(out_dir)
    raw, dyr = export_psse(case, out, stem="case")
    res = _run_andes(["run", raw.name, "--addfile", dyr.name, "--convert", "json"], out, 600)
    target = out / "case.json"
    if res.returncode != 0 or not target.exists():
        raise AndesError(f"ANDES could not read dsebench's export of case {case.name!r} ({raw}): exit "
                         f"{res.returncode}: {(res.stderr or res.stdout).strip()[-500:]}")
    return json.loads(target.read_text())


# ---- one scenario as an ANDES case ------------------------------------------------------------
def line_index(case: GridCase, andes_case: dict) -> dict[str, object]:
    """dsebench's branch name -> the idx of ANDES's ``Line`` device for it.

    ANDES reads a RAW file's branches, then its transformers, into ``Line`` in file order; a
    pair of buses with several circuits is matched in order of appearance, and every match is
    checked on its series impedance."""
    from collections import defaultdict

    lines = defaultdict(list)
    for ln in andes_case.get("Line", []):
        lines[(int(ln["bus1"]), int(ln["bus2"]))].append(ln)
    used: dict = defaultdict(int)
    out = {}
    for name, br in zip(case.branch_names(), case.branches):
        key = (br.from_bus, br.to_bus)
        k = used[key]
        used[key] += 1
        cands = lines.get(key, [])
        if k >= len(cands):
            raise AndesError(f"ANDES's case has no line {br.from_bus}-{br.to_bus} (circuit {k + 1}) for branch {name}")
        ln = cands[k]
        if abs(float(ln["r"]) - br.r_pu) > 1e-9 or abs(float(ln["x"]) - br.x_pu) > 1e-9:
            raise AndesError(f"branch {name}: ANDES's line {ln['idx']} has r, x = {ln['r']}, {ln['x']}, "
                             f"dsebench's {br.r_pu}, {br.x_pu}")
        out[name] = ln["idx"]
    return out


def _set_config(andes_case: dict, section: str, key: str, value) -> None:
    for c in andes_case.setdefault("_config", []):
        if c["section"] == section and c["key"] == key:
            c["value"] = value
            return
    andes_case["_config"].append({"section": section, "key": key, "value": value})


def base_mva(andes_case: dict) -> float:
    """The system base of an ANDES JSON case (its System.mva setting)."""
    return next((float(c["value"]) for c in andes_case.get("_config", [])
                 if c["section"] == "System" and c["key"] == "mva"), 100.0)


def scenario_case(base: dict, lines: dict, scenario: Scenario, sim: dict, bolted_x: float | None = None) -> dict:
    """The ANDES JSON case of one scenario: ``base`` (ANDES's conversion of the export) with the
    configuration's outages, the fault node, the fault and its clearing, and the integration settings.
    A bolted fault (below :data:`BOLTED_X_PU`) gets the reactance ``bolted_x`` (default BOLTED_X_PU)."""
    d = copy.deepcopy(base)
    by_idx = {ln["idx"]: ln for ln in d["Line"]}
    for name in scenario.outages:
        by_idx[lines[name]]["u"] = 0.0
    _set_config(d, "TDS", "tf", float(sim["duration"]))
    _set_config(d, "TDS", "tstep", float(sim["dt"]))
    _set_config(d, "TDS", "fixt", 1)
    _set_config(d, "TDS", "tol", TDS_TOL)
    _set_config(d, "TDS", "no_tqdm", 1)
    _set_config(d, "PFlow", "tol", PFLOW_TOL)
    fault = scenario.fault
    if fault is None:
        return d
    z = complex(fault.z_pu)
    if abs(z) < BOLTED_X_PU:
        z = complex(0.0, bolted_x or BOLTED_X_PU)
    if fault.bus is not None:
        fault_bus = fault.bus
    else:
        ln = by_idx[lines[fault.branch]]
        a = float(fault.location)
        fault_bus = max(int(b["idx"]) for b in d["Bus"]) + 1
        from_bus = next(b for b in d["Bus"] if int(b["idx"]) == int(ln["bus1"]))
        node = dict(from_bus, idx=fault_bus, name=f"fault node {fault.branch}", v0=1.0)
        d["Bus"].append(node)
        first, second = dict(ln), dict(ln)
        for sec, frac, suffix in ((first, a, "a"), (second, 1.0 - a, "b")):
            sec["idx"] = f"{ln['idx']}_{suffix}"
            sec["name"] = f"{ln['name']}_{suffix}"
            for k in ("r", "x", "b", "g"):
                sec[k] = float(ln.get(k) or 0.0) * frac
        first["bus2"], first["b2"], first["g2"] = fault_bus, 0.0, 0.0
        second["bus1"], second["b1"], second["g1"] = fault_bus, 0.0, 0.0
        d["Line"] = [x for x in d["Line"] if x["idx"] != ln["idx"]] + [first, second]
        # Outside the fault, dsebench's line is one pi section; two sections meeting at the fault
        # node put half the charging at that node instead of at the ends. Shunts that move it
        # back (b/2 of the node's share to each end, -b/2 at the node) make the two sections the
        # single pi exactly: on before the fault, off while it is on, back on after a clearing
        # that keeps the line (ANDES cannot reconnect an isolated node, so the sections stay).
        half = 0.5 * float(ln.get("b") or 0.0)
        comp = [(int(ln["bus1"]), (1.0 - a) * half), (int(ln["bus2"]), a * half), (fault_bus, -half)]
        vn = {int(b["idx"]): b.get("Vn", 1.0) for b in d["Bus"]}
        shunts = [{"idx": f"pi_{k}", "u": 1, "name": f"single pi {k}", "bus": bus, "Sn": float(base_mva(d)),
                   "Vn": vn[bus], "g": 0.0, "b": b} for k, (bus, b) in enumerate(comp) if half]
        d["Shunt"] = list(d.get("Shunt", [])) + shunts
        toggles = [(s["idx"], "Shunt", float(scenario.t_fault)) for s in shunts]
        if scenario.trip:
            toggles += [(s["idx"], "Line", float(scenario.t_clear)) for s in (first, second)]
        else:
            toggles += [(s["idx"], "Shunt", float(scenario.t_clear)) for s in shunts]
        d["Toggle"] = [{"idx": f"toggle_{k}", "u": 1, "name": f"toggle {dev} at {t:g}", "model": model, "dev": dev,
                        "t": t} for k, (dev, model, t) in enumerate(toggles)]
    d["Fault"] = [{"idx": "fault", "u": 1, "name": "fault", "bus": fault_bus, "tf": float(scenario.t_fault),
                   "tc": float(scenario.t_clear), "rf": z.real, "xf": z.imag}]
    return d


# ---- reading and mapping ANDES's output --------------------------------------------------------
def read_output(lst_path, npz_path) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(t (N,), data (N, n_columns), {column name: column}) of an ANDES time-domain output."""
    names = {}
    for line in Path(lst_path).read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) >= 2 and parts[0].isdigit():
            names[parts[1]] = int(parts[0])
    with np.load(npz_path) as z:
        data = np.asarray(z["data"], dtype=np.float64)
    return data[:, 0], data, names


def _column(names: dict, var: str, model: str, idx) -> int | None:
    """ANDES names an output column '<var> <Model> <idx>', writing an idx 'Model_k' as 'Model k'."""
    s = str(idx)
    label = f"{var} {s.replace('_', ' ')}" if s.startswith(model + "_") else f"{var} {model} {s}"
    return names.get(label)


def machine_devices(case: GridCase, andes_case: dict) -> dict[str, tuple[str, object]]:
    """dsebench's generator name -> (ANDES machine model, device idx), matched by bus and order on it."""
    from collections import defaultdict

    from .dynamics import GridModel

    by_bus = defaultdict(list)
    for model in ("GENROU", "GENCLS", "GENSAL"):
        for dev in andes_case.get(model, []):
            by_bus[int(dev["bus"])].append((model, dev["idx"]))
    used: dict = defaultdict(int)
    out = {}
    for g in GridModel(case).gens:
        k = used[g.bus]
        used[g.bus] += 1
        if k >= len(by_bus[g.bus]):
            raise AndesError(f"ANDES's case has no machine model for generator {g.name} at bus {g.bus}")
        out[g.name] = by_bus[g.bus][k]
    return out


def _frame_values(t, y, frames, events):
    """y (N, k) at ANDES's times t onto the frame times: linear inside each interval between
    events; a frame at an event takes the value stored there before the event (the left limit)."""
    out = np.empty((len(frames), y.shape[1]))
    edges = [-np.inf, *sorted(set(events)), np.inf]
    tol = 1e-9
    for lo, hi in zip(edges[:-1], edges[1:]):
        rows = (t > lo + tol) & (t <= hi + tol)
        if lo == -np.inf:
            rows = t <= hi + tol
        fr = (frames > lo + tol) & (frames <= hi + tol) if lo > -np.inf else frames <= hi + tol
        if not fr.any():
            continue
        if not rows.any():
            raise AndesError(f"ANDES's output has no point between the events at {lo} and {hi} s")
        ts, ys = t[rows], y[rows]
        for j in range(y.shape[1]):
            out[fr, j] = np.interp(frames[fr], ts, ys[:, j])
    return out


def _pmu_frequency(t, theta, tf, omega_b, events):
    """f (N, n_bus) p.u. at ANDES's times: 1 + (theta - z)/(omega_b Tf), Tf dz/dt = theta - z with
    theta linear between output points (exact), held at its post-event value across an event."""
    z = np.empty_like(theta)
    z[0] = theta[0]
    ev = np.array(sorted(set(events))) if events else np.array([])
    for i in range(len(t) - 1):
        h = t[i + 1] - t[i]
        if h <= 0:
            z[i + 1] = z[i]
            continue
        a = np.exp(-h / tf)
        crosses = ev.size and np.any((ev >= t[i] - 1e-12) & (ev < t[i + 1] - 1e-12))
        if crosses:  # the angle jumps at the event: its value after it over the short step
            z[i + 1] = theta[i + 1] + (z[i] - theta[i + 1]) * a
        else:
            s = (theta[i + 1] - theta[i]) / h
            z[i + 1] = theta[i + 1] - s * tf + (z[i] - theta[i] + s * tf) * a
    return 1.0 + (theta - z) / (omega_b * tf)


def map_output(case: GridCase, andes_case: dict, t, data, names, scenario: Scenario, sim: dict,
               n_frames: int) -> tuple[np.ndarray, list[str]]:
    """ANDES's output as dsebench's full state: (X (n_frames, n_vars) float32 with NaN where a
    variable does not map, the names of the unmapped variables)."""
    from .dynamics import GridModel

    model = GridModel(case)
    table = variable_table(model)
    index = {r["name"]: j for j, r in enumerate(table)}
    frames = np.arange(n_frames) / float(sim["rate"])
    events = [] if scenario.fault is None else [float(scenario.t_fault), float(scenario.t_clear)]
    buses = [b.number for b in case.buses]
    cols_v = [_column(names, "v", "Bus", n) for n in buses]
    cols_a = [_column(names, "a", "Bus", n) for n in buses]
    missing = [f"bus {n}" for n, cv, ca in zip(buses, cols_v, cols_a) if cv is None or ca is None]
    if missing:
        raise AndesError(f"ANDES's output has no voltage of {', '.join(missing[:5])}")
    theta = data[:, cols_a]
    f = _pmu_frequency(t, theta, float(sim["pmu_tf"]), 2 * np.pi * float(case.frequency_hz), events)
    X = np.full((n_frames, len(table)), np.nan)
    for k, n in enumerate(buses):
        block = np.stack([data[:, cols_v[k]], np.rad2deg(theta[:, k]), f[:, k]], axis=1)
        vals = _frame_values(t, block, frames, events)
        for j, var in enumerate(("V", "theta", "f")):
            X[:, index[f"{var}_{n:02d}"]] = vals[:, j]
    devices = machine_devices(case, andes_case)
    for g in model.gens:
        mdl, idx = devices[g.name]
        wanted = {"omega": ("omega", 1.0), "delta": ("delta", 1.0)}
        if mdl == "GENROU":
            wanted.update(GENROU_FLUXES)
        for var, (state, sign) in wanted.items():
            if f"{var}_{g.name}" not in index:
                # a variable this machine does not have in dsebench (ANDES turns a GENSAL into a GENROU,
                # whose e1d has no counterpart: GENSAL has no psi1q): nothing to map
                continue
            c = _column(names, state, mdl, idx)
            if c is None:
                raise AndesError(f"ANDES's output has no {state} of {mdl} {idx} (generator {g.name})")
            y = data[:, c] * sign
            if var == "delta":
                y = np.rad2deg(y)
            X[:, index[f"{var}_{g.name}"]] = _frame_values(t, y[:, None], frames, events)[:, 0]
    unmapped = [r["name"] for j, r in enumerate(table) if np.isnan(X[:, j]).all()]
    return X.astype(np.float32), unmapped


# ---- one scenario (runs in a worker thread; ANDES in its own process) ----------------------------
def run_scenario(case: GridCase, base: dict, lines: dict, scenario: Scenario, sim: dict, n_frames: int,
                 work_dir=None, timeout: float = SCENARIO_TIMEOUT_S) -> dict:
    """Simulate one scenario in ANDES: {"status": "ok" or "failed", "X", "unmapped", "reason",
    "seconds", "t_end", "fault_x_pu"}. Never raises for a scenario ANDES cannot finish (that is a
    failed row). A bolted fault that ANDES does not get through at :data:`BOLTED_X_PU` is tried
    once more at :data:`RETRY_X_PU` (``reason`` then keeps why the first try failed)."""
    t0 = time.perf_counter()
    bolted = scenario.fault is not None and abs(complex(scenario.fault.z_pu)) < BOLTED_X_PU
    tries = (BOLTED_X_PU, RETRY_X_PU) if bolted else (None,)
    first = ""
    for x in tries:
        tmp = Path(tempfile.mkdtemp(prefix="andes-", dir=work_dir))
        try:
            res = _run_once(case, base, lines, scenario, sim, n_frames, tmp, timeout, x)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        res["fault_x_pu"] = x
        if res["status"] == "ok" or x == tries[-1]:
            break
        first = f"at a fault reactance of {x:g} p.u.: {res['reason']}"
    if first:
        res["reason"] = (f"retried at {RETRY_X_PU:g} p.u. after failing {first}" if res["status"] == "ok"
                         else f"{res['reason']} (and {first})")
    res["seconds"] = time.perf_counter() - t0
    return res


def _run_once(case, base, lines, scenario, sim, n_frames, tmp: Path, timeout, bolted_x) -> dict:
    (tmp / "scenario.json").write_text(json.dumps(scenario_case(base, lines, scenario, sim, bolted_x=bolted_x)))
    try:
        res = _run_andes(["run", "scenario.json", "-r", "tds", "--no-pbar"], tmp, timeout)
    except subprocess.TimeoutExpired:
        return _failed(f"ANDES did not finish within {timeout:g} s")
    lst, npz = tmp / "scenario_out.lst", tmp / "scenario_out.npz"
    if res.returncode != 0 or not (lst.exists() and npz.exists()):
        return _failed(f"ANDES exited with {res.returncode}: {(res.stderr or res.stdout).strip()[-300:]}")
    t, data, names = read_output(lst, npz)
    t_end = float(t[-1])
    if t_end < float(sim["duration"]) - 1e-6:
        return _failed(f"ANDES stopped at t = {t_end:.3f} s of {sim['duration']} s ({_last_words(res)})", t_end)
    X, unmapped = map_output(case, base, t, data, names, scenario, sim, n_frames)
    gone = set(unmapped)
    mapped = [j for j, n in enumerate(variable_table_names(case)) if n not in gone]
    if not np.isfinite(X[:, mapped]).all():
        return _failed("ANDES's trajectory is not finite", t_end)
    return {"status": "ok", "X": X, "unmapped": unmapped, "reason": "", "t_end": t_end}


def variable_table_names(case: GridCase) -> list[str]:
    from .dynamics import GridModel

    return [r["name"] for r in variable_table(GridModel(case))]


def _last_words(res) -> str:
    lines = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip()]
    return lines[-1].strip()[:200] if lines else "no message"


def _failed(reason: str, t_end: float | None = None) -> dict:
    return {"status": "failed", "X": None, "unmapped": [], "reason": reason, "t_end": t_end}


# ---- the world ---------------------------------------------------------------------------------
@dataclass
class AndesWorld:
    """ANDES's trajectories of one split: ``X`` (n, T, n_vars) float32, row i for dataset scenario
    ``index[i]``; ``failed[i]`` True where ANDES did not finish (that row is NaN); ``unmapped``
    the variables that have no ANDES counterpart (NaN in every row)."""

    path: Path
    X: np.ndarray
    index: np.ndarray
    failed: np.ndarray
    runs: list
    unmapped: list
    manifest: dict
    split: str
    mismatch: float = 0.0
    seed: int = 0
    simulator: str = "andes"
    factors: list = field(default_factory=list)

    @property
    def world_hash(self) -> str:
        return self.manifest["world_hash"]

    @property
    def n_failed(self) -> int:
        return int(self.failed.sum())

    @property
    def n_redrawn(self) -> int:
        return 0


def andes_world_dir(ds: Dataset, split: str = "test") -> Path:
    return Path(ds.path) / "worlds" / f"{split}-andes"


def andes_world_key(ds: Dataset, split: str, version: str) -> str:
    payload = {"format": FORMAT, "version": ANDES_WORLD_VERSION, "dataset": ds.manifest["content_hash"],
               "case": case_fingerprint(ds.manifest["spec"]["case"]), "split": split, "andes": version,
               "tds_tol": TDS_TOL, "pflow_tol": PFLOW_TOL, "bolted_x": BOLTED_X_PU, "retry_x": RETRY_X_PU}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def build_andes_world(ds: Dataset, *, split: str = "test", n_jobs: int | None = None, progress: bool = False,
                      limit: int | None = None) -> AndesWorld:
    """Build (or reuse) the andes world of ``split`` under ``ds.path/worlds``; return it.

    ``limit`` simulates only the first ``limit`` scenarios of the split (a partial world, kept
    apart from the full one, for tests and trials)."""
    version = andes_version()  # fails first, with the install hint, where ANDES is missing
    index = ds.split_index(split)
    if limit is not None:
        index = index[: int(limit)]
        split_name = f"{split}{int(limit)}"
    else:
        split_name = split
    out = andes_world_dir(ds, split_name)
    with build_lock(out):  # one process at a time builds it; another waits, then loads it
        return _build_andes_world(ds, out, andes_world_key(ds, split_name, version), version, split_name, index,
                                  n_jobs, progress)


def _build_andes_world(ds, out, key, version, split_name, index, n_jobs, progress) -> AndesWorld:
    if built_manifest(out).get("key") == key:
        try:
            return load_andes_world(out)
        except AndesWorldCorrupt:
            pass  # rebuild what is broken
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    spec = ds.manifest["spec"]
    case = load_case(spec["case"])
    sim = {k: spec[k] for k in ("duration", "rate", "dt", "pmu_tf")}
    names = variable_table_names(case)
    if names != ds.variable_names:
        raise DsebenchError(f"{ds.path}: the dataset's variables differ from the simulator's for case {spec['case']}")
    case_dir = out / "case"
    if case_dir.exists():
        shutil.rmtree(case_dir)
    base = convert_case(case, case_dir)
    lines = line_index(case, base)
    ids = [int(k) for k in index]
    results = _simulate_all(ds, out, key, case, base, lines, ids, sim, n_jobs, progress)
    T = len(ds.t)
    X = np.stack([results[k]["X"] if results[k]["status"] == "ok" else np.full((T, len(names)), np.nan, np.float32)
                  for k in ids])
    runs = [{"scenario": k, **{f: results[k].get(f) for f in RUN_FIELDS}} for k in ids]
    unmapped = sorted({v for r in runs for v in r["unmapped"]}, key=names.index)
    _write(out, ds, key, version, split_name, ids, X, runs, unmapped, names, sim, case_dir,
           build_s=time.perf_counter() - t_start)
    shutil.rmtree(out / "chunks", ignore_errors=True)
    return load_andes_world(out)


def _simulate_all(ds, out, key, case, base, lines, ids, sim, n_jobs, progress):
    chunks = keyed_chunks(out, key)  # (another ANDES, version or dataset: a fresh start)
    scenarios = ds.scenario_list()
    T = len(ds.t)
    results: dict = {}
    todo = []
    for k in ids:
        cached = chunks.load(k, k + 1)
        if cached is not None:
            row = cached[2][0]
            results[k] = {**row, "X": cached[0][0] if row["status"] == "ok" else None, "seconds": None}
        else:
            todo.append(k)
    bar = progress_bar(len(ids), progress, unit="scenario", desc="world andes", leave=False)
    bar.update(len(ids) - len(todo))
    work = out / "work"
    work.mkdir(exist_ok=True)

    def one(k):
        return k, run_scenario(case, base, lines, scenarios[k], sim, T, work_dir=work)

    def done(k, res):
        X = res["X"] if res["status"] == "ok" else np.full((T, len(ds.variable_names)), np.nan, np.float32)
        meta = {f: res.get(f) for f in RUN_FIELDS}
        chunks.save(k, k + 1, X[None], ds.t, [meta])
        results[k] = res
        bar.update(1)

    n_jobs = n_jobs or min(os.cpu_count() or 1, 8)
    try:
        with ThreadPoolExecutor(max_workers=max(1, min(n_jobs, len(todo) or 1))) as pool:
            run_pool(pool, one, [(k,) for k in todo], lambda res: done(*res))
    finally:
        bar.close()
        shutil.rmtree(work, ignore_errors=True)
    return results


def _write(out, ds, key, version, split, ids, X, runs, unmapped, names, sim, case_dir, *, build_s):
    X = np.ascontiguousarray(X, dtype=np.float32)
    files = {}
    for name, writer in (("X.npy", lambda p: save_npy(p, X)),
                         ("runs.json", lambda p: Path(p).write_text(json.dumps(runs, indent=1)))):
        atomic_write(out / name, writer)
        files[name] = sha256_file(out / name)
    for f in sorted(case_dir.iterdir()):
        files[f"case/{f.name}"] = sha256_file(f)
    world_hash = hashlib.sha256((key + "".join(files[k] for k in sorted(files))).encode()).hexdigest()
    secs = [r["seconds"] for r in runs if r["seconds"] is not None]
    failed = [r for r in runs if r["status"] != "ok"]
    manifest = {
        "format": FORMAT,
        "world_version": ANDES_WORLD_VERSION,
        "key": key,
        "world_hash": world_hash,
        "simulator": "andes",
        "andes_version": version,
        "split": split,
        **world_provenance(ds, X, names, sim),
        "andes_settings": {"method": "trapezoid, fixed step", "tstep": sim["dt"], "tds_tol": TDS_TOL,
                           "pflow_tol": PFLOW_TOL, "bolted_fault_x_pu": BOLTED_X_PU,
                           "retry_fault_x_pu": RETRY_X_PU, "loads": "PQ converted to constant impedance (pq2z)"},
        "unmapped": unmapped,
        "n_scenarios": len(ids),
        "n_failed": len(failed),
        "failed": [{"scenario": r["scenario"], "reason": r["reason"]} for r in failed],
        "retried": [{"scenario": r["scenario"], "fault_x_pu": r["fault_x_pu"], "reason": r["reason"]} for r in runs
                    if r["status"] == "ok" and r.get("fault_x_pu") == RETRY_X_PU],
        "files": files,
        "build_seconds": round(build_s, 2),
        "seconds_per_scenario_median": round(float(np.median(secs)), 3) if secs else None,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write(out / "manifest.json", lambda p: Path(p).write_text(json.dumps(manifest, indent=2)))


def load_andes_world(path, verify: bool = True) -> AndesWorld:
    """Load an andes world directory; with ``verify`` every file's sha256 is checked against the manifest."""
    path = Path(path)
    manifest, X = read_verified(path, FORMAT, AndesWorldCorrupt, verify=verify, kind="andes world")
    runs = json.loads((path / "runs.json").read_text())
    return AndesWorld(path=path, X=X, index=np.array([r["scenario"] for r in runs], dtype=int),
                      failed=np.array([r["status"] != "ok" for r in runs], dtype=bool), runs=runs,
                      unmapped=list(manifest.get("unmapped", [])), manifest=manifest, split=manifest["split"])
