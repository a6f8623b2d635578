"""A deliberately wrong copy of a case: what a model-based estimator really has.

``misspecified_case(case, error, seed)`` multiplies, independently per machine and per load, the
inertia H, all reactances of a GENROU machine (Xd, Xq, X'd, X'q, X''d, Xl by one common factor, so
their ordering stays valid) and the load P and Q by 1 + u with u uniform in [-error, +error],
seeded. The network and the power-flow set points of the generators are unchanged (they come
from the operator's own data); where the perturbed loads push a machine's power-flow output
(the slack's) beyond its governor's valve limit, that limit is widened to 1.05 times the
output, so that the wrong model still has a valid steady state.

``world_grid(case, mismatch, entropy)`` makes the *true* grid of a mismatch world
(:mod:`dsebench.grid_models.worlds`): the grid a test trajectory comes from, which differs from the
nominal case that every estimator is given. Each factor is 1 + u, u ~ U[-m, m], drawn from
``np.random.default_rng(np.random.SeedSequence(entropy))``, in this order, generator by generator
(``case.generators``), then load by load (``case.loads``):

- GENROU: H, D, one common factor ``reactances`` for Xd, Xq, X'd, X'q, X''d, Xl (their ordering
  stays valid), and one factor each for T'd0, T''d0, T'q0, T''q0 (where T'' would reach T' it is
  clipped to 0.999 T', so that T'' < T' still holds);
- GENCLS: H, D;
- IEEET1 and IEEEX1: KA, TA, KE, TE (KE may be zero or negative in data: it is multiplied anyway,
  so a zero stays zero and a negative KE stays negative);
- TGOV1: R, T1, T2, T3 (where the nominal has T2 < T3 and the drawn T2 would reach T3, T2 is
  clipped to 0.999 T3);
- each load: P and Q, and its composition: the nominal loads are constant impedance, so the
  composition is drawn additively, I-share = m u1, P-share = m u2 with u1, u2 ~ U[0, 1] (scaled
  down to sum to 1 where they exceed it), Z-share = the rest.

Not perturbed (their records pass through unchanged): GENSAL, SEXS, EXST1, ESST3A and IEEEG1, and the
saturation data of every machine; ``misspecified_case`` perturbs GENROU and GENCLS machines only.

Every factor lies in [1 - m, 1 + m] with m < 1, so every positive parameter stays positive.
The returned ``factors`` dict (JSON-able) names every drawn value, ``{"G01": {"H": ..,
"reactances": .., "Tdo_p": .., "KA": .., "R": .., ...}, "load_16": {"P": .., "Q": .., "zip":
[z, i, p]}, ...}``; :func:`apply_factors` rebuilds the perturbed case from the nominal one and
those factors exactly (``world_grid`` uses it), and :func:`grid_model_for` builds its
``GridModel`` with the per-bus ZIP split. m = 0 gives factors of exactly 1.0, shares (1, 0, 0)
and the nominal parameters.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np

from .case import GridCase
from .errors import DsebenchError

REACTANCES = ("Xd", "Xq", "Xd_p", "Xq_p", "Xd_pp", "Xl")


def misspecified_case(case: GridCase, error: float, seed: int = 0) -> GridCase:
    if not 0.0 <= error < 1.0:
        raise DsebenchError(f"model error {error} must be a fraction in [0, 1)")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9E27]))
    dyn = []
    for rec in case.dynamics:
        p = dict(rec.params)
        if rec.model == "GENROU":
            p["H"] *= 1 + rng.uniform(-error, error)
            k = 1 + rng.uniform(-error, error)
            for name in REACTANCES:
                p[name] *= k
        elif rec.model == "GENCLS":  # its reactance is the network file's ZX, which the operator has
            p["H"] *= 1 + rng.uniform(-error, error)
        dyn.append(dataclasses.replace(rec, params=p))
    loads = [dataclasses.replace(ld, p_mw=ld.p_mw * (1 + rng.uniform(-error, error)),
                                 q_mvar=ld.q_mvar * (1 + rng.uniform(-error, error))) for ld in case.loads]
    out = dataclasses.replace(case, dynamics=dyn, loads=loads, name=f"{case.name}~{error:g}@{seed}")
    return _widen_valve_limits(out)


def _widen_valve_limits(case: GridCase) -> GridCase:
    from .powerflow import run_powerflow

    pf = run_powerflow(case)
    p_gen = {(g.bus, g.id): p / g.mbase_mva for g, p in zip(case.generators, pf.p_gen_mw)}
    dyn = []
    for rec in case.dynamics:
        if rec.model == "TGOV1" and (rec.bus, rec.id) in p_gen:
            need = 1.05 * p_gen[(rec.bus, rec.id)]
            if need > rec.params["VMAX"]:
                rec = dataclasses.replace(rec, params={**rec.params, "VMAX": need})
        dyn.append(rec)
    return dataclasses.replace(case, dynamics=dyn)


# ---- mismatch worlds: the true grid differs from the nominal case ---------------------------
GENROU_FACTORS = ("H", "D", "reactances", "Tdo_p", "Tdo_pp", "Tqo_p", "Tqo_pp")
GENCLS_FACTORS = ("H", "D")
IEEET1_FACTORS = ("KA", "TA", "KE", "TE")
TGOV1_FACTORS = ("R", "T1", "T2", "T3")
LOAD_FACTORS = ("P", "Q")
#: where a drawn lower time constant would reach the upper one it is set to this fraction of it
ORDER_CLIP = 0.999
_GROUP_FACTORS = (("machine", "GENROU", GENROU_FACTORS), ("machine", "GENCLS", GENCLS_FACTORS),
                  ("exciter", "IEEET1", IEEET1_FACTORS), ("exciter", "IEEEX1", IEEET1_FACTORS),
                  ("governor", "TGOV1", TGOV1_FACTORS))
#: the factors of each model a world perturbs (a model not named here is left as the case has it)
MODEL_FACTORS = {model: names for _, model, names in _GROUP_FACTORS}


def check_mismatch(mismatch) -> float:
    """The mismatch level as a float in [0, 1); anything else raises :class:`DsebenchError` naming it."""
    try:
        m = float(mismatch)
    except (TypeError, ValueError):
        raise DsebenchError(f"mismatch {mismatch!r} must be a fraction in [0, 1)") from None
    if not 0.0 <= m < 1.0:
        raise DsebenchError(f"mismatch {mismatch!r} must be a fraction in [0, 1)")
    return m


def load_names(case: GridCase) -> list[str]:
    """``load_16`` for the load of bus 16; ``load_16_<id>`` where a bus carries several loads."""
    count: dict[int, int] = {}
    for ld in case.loads:
        count[ld.bus] = count.get(ld.bus, 0) + 1
    return [f"load_{ld.bus:02d}" if count[ld.bus] == 1 else f"load_{ld.bus:02d}_{ld.id.strip()}"
            for ld in case.loads]


def draw_factors(case: GridCase, mismatch: float, entropy) -> dict:
    """The factors and load shares of one perturbed grid (see the module docstring for the laws)."""
    m = check_mismatch(mismatch)
    rng = np.random.default_rng(np.random.SeedSequence(entropy))

    def factor():
        return 1.0 if m == 0.0 else float(1.0 + rng.uniform(-m, m))

    out: dict = {}
    for g in case.generators:
        entry = {}
        for group, model, names in _GROUP_FACTORS:
            rec = case.dynamic(g, group)
            if rec is not None and rec.model == model:
                for name in names:
                    entry[name] = factor()
        if entry:
            out[g.name] = entry
    for name, _ in zip(load_names(case), case.loads):
        pq = {k: factor() for k in LOAD_FACTORS}
        if m == 0.0:
            shares = [1.0, 0.0, 0.0]
        else:
            i_share, p_share = m * float(rng.uniform(0.0, 1.0)), m * float(rng.uniform(0.0, 1.0))
            if i_share + p_share > 1.0:
                total = i_share + p_share
                i_share, p_share = i_share / total, p_share / total
            shares = [max(0.0, 1.0 - i_share - p_share), i_share, p_share]
        out[name] = {**pq, "zip": shares}
    return out


def world_grid(case: GridCase, mismatch: float, seed_seq_entropy) -> tuple[GridCase, dict]:
    """The true grid of a mismatch world: (perturbed case, factors). See the module docstring.

    ``seed_seq_entropy`` is the entropy of the ``np.random.SeedSequence`` (an int or a list of
    ints); the same entropy always gives the same grid.
    """
    factors = draw_factors(case, mismatch, seed_seq_entropy)
    return apply_factors(case, factors), factors


def factors_digest(factors: dict) -> str:
    """sha256 of the factors' canonical JSON (names the perturbed case)."""
    return hashlib.sha256(json.dumps(factors, sort_keys=True).encode()).hexdigest()


def _below(lower: float, upper: float, nominal_ordered: bool) -> float:
    return ORDER_CLIP * upper if nominal_ordered and lower >= upper else lower


def apply_factors(case: GridCase, factors: dict) -> GridCase:
    """The perturbed case: the nominal ``case`` with ``factors`` (as :func:`world_grid` returns) applied.

    Deterministic: the same nominal case and factors give the same case, parameter for parameter
    (the TGOV1 valve limits are then widened where the perturbed loads need it).
    """
    known = {g.name for g in case.generators} | set(load_names(case))
    unknown = sorted(set(factors) - known)
    if unknown:
        raise DsebenchError(f"factors name {', '.join(unknown)}, which case {case.name!r} does not have")
    owner = {(g.bus, g.id): g.name for g in case.generators}
    dyn = []
    for rec in case.dynamics:
        names = MODEL_FACTORS.get(rec.model)
        entry = factors.get(owner.get((rec.bus, rec.id)), {})
        if names is None or not entry:
            dyn.append(rec)
            continue
        missing = [n for n in names if n not in entry]
        if missing:
            raise DsebenchError(f"factors of {owner[(rec.bus, rec.id)]} lack {', '.join(missing)} ({rec.model})")
        nom = rec.params
        p = dict(nom)
        if rec.model == "GENROU":
            p["H"] = nom["H"] * entry["H"]
            p["D"] = nom["D"] * entry["D"]
            for name in REACTANCES:
                p[name] = nom[name] * entry["reactances"]
            for name in ("Tdo_p", "Tdo_pp", "Tqo_p", "Tqo_pp"):
                p[name] = nom[name] * entry[name]
            p["Tdo_pp"] = _below(p["Tdo_pp"], p["Tdo_p"], nom["Tdo_pp"] < nom["Tdo_p"])
            p["Tqo_pp"] = _below(p["Tqo_pp"], p["Tqo_p"], nom["Tqo_pp"] < nom["Tqo_p"])
        elif rec.model in ("GENCLS", "IEEET1", "IEEEX1"):
            for name in names:
                p[name] = nom[name] * entry[name]
        else:  # TGOV1
            for name in TGOV1_FACTORS:
                p[name] = nom[name] * entry[name]
            p["T2"] = _below(p["T2"], p["T3"], nom["T2"] < nom["T3"])
        dyn.append(dataclasses.replace(rec, params=p))
    loads = []
    for name, ld in zip(load_names(case), case.loads):
        entry = factors.get(name)
        if entry is None:
            raise DsebenchError(f"factors lack {name}")
        loads.append(dataclasses.replace(ld, p_mw=ld.p_mw * entry["P"], q_mvar=ld.q_mvar * entry["Q"]))
    out = dataclasses.replace(case, dynamics=dyn, loads=loads, name=f"{case.name}~{factors_digest(factors)[:12]}")
    return _widen_valve_limits(out)


def load_shares(case: GridCase, factors: dict) -> np.ndarray:
    """(n_bus, 3) ZIP fractions per bus (rows in ``case.buses`` order) from the factors' load shares.

    A bus without load gets (1, 0, 0). Where a bus carries several in-service loads, its row is
    their mean weighted by |S| (exact when they share one composition, or for one load per bus, as
    in ieee39).
    """
    pos = case.bus_index()
    acc = np.zeros((len(case.buses), 3))
    weight = np.zeros(len(case.buses))
    for name, ld in zip(load_names(case), case.loads):
        if not ld.in_service:
            continue
        w = abs(complex(ld.p_mw, ld.q_mvar)) or 1.0
        acc[pos[ld.bus]] += w * np.asarray(factors[name]["zip"], dtype=float)
        weight[pos[ld.bus]] += w
    out = np.tile([1.0, 0.0, 0.0], (len(case.buses), 1))
    has = weight > 0
    out[has] = acc[has] / weight[has, None]
    return out


def grid_model_for(case: GridCase, factors: dict, **kwargs):
    """The ``GridModel`` of a perturbed grid: ``case`` is :func:`apply_factors`'s (or :func:`world_grid`'s)
    output for these ``factors``, which give the per-bus ZIP split. Other arguments go to ``GridModel``.
    """
    from .dynamics import GridModel

    if not case.name.endswith("~" + factors_digest(factors)[:12]):
        raise DsebenchError(f"case {case.name!r} was not built from these factors: pass "
                            "apply_factors(nominal_case, factors) (or world_grid's case)")
    return GridModel(case, load_model=load_shares(case, factors), **kwargs)
