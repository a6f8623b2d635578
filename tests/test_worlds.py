"""Mismatch worlds: test trajectories from a grid whose parameters differ from the nominal case."""

import dataclasses
import json
import time

import numpy as np
import pytest

import dsebench.grid_models.worlds as worlds
from dsebench.grid_models.dataset import build_dataset, preset_spec
from dsebench.grid_models.dynamics import Fault, GridModel
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.perturb import (GENROU_FACTORS, IEEET1_FACTORS, TGOV1_FACTORS, apply_factors, grid_model_for,
                                 load_names, load_shares, world_grid)
from dsebench.grid_models.simulate import Scenario, simulate
from dsebench.grid_models.worlds import WorldCorrupt, build_world, load_world

M = 0.05


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return build_dataset(preset_spec("small"), tmp_path_factory.mktemp("ds") / "small", n_jobs=1, progress=False)


@pytest.fixture(scope="module")
def world(small):
    """The m = 0.05 test world, built in two goes: interrupted after two scenarios, then resumed."""
    real = worlds._world_scenario
    calls = []

    def interrupted(*args):
        if len(calls) == 2:
            raise RuntimeError("interrupted")
        calls.append(args[3])
        return real(*args)

    worlds._world_scenario = interrupted
    try:
        with pytest.raises(RuntimeError, match="interrupted"):
            build_world(small, M, seed=0, n_jobs=1)
    finally:
        worlds._world_scenario = real
    resumed = []
    worlds._world_scenario = lambda *a: resumed.append(a[3]) or real(*a)
    try:
        w = build_world(small, M, seed=0, n_jobs=1)
    finally:
        worlds._world_scenario = real
    assert sorted(calls + resumed) == sorted(int(k) for k in small.split_index("test"))  # nothing simulated twice
    assert not (w.path / "chunks").exists()
    return w


# ---- the perturbed grid -------------------------------------------------------------------
def test_zero_mismatch_is_the_nominal_grid(ieee39):
    case, factors = world_grid(ieee39, 0.0, [0, 1, 2])
    assert [r.params for r in case.dynamics] == [r.params for r in ieee39.dynamics]
    assert case.loads == ieee39.loads and case.branches == ieee39.branches
    for name, entry in factors.items():
        for k, v in entry.items():
            assert v == ([1.0, 0.0, 0.0] if k == "zip" else 1.0), (name, k, v)
    assert np.array_equal(load_shares(case, factors), np.tile([1.0, 0.0, 0.0], (len(case.buses), 1)))


def test_factors_laws_and_names(ieee39):
    case, factors = world_grid(ieee39, M, [7, 0x6121D, 3, 0])
    gens = [g.name for g in ieee39.generators]
    assert set(factors) == set(gens) | set(load_names(ieee39)) and "load_16" in factors
    json.dumps(factors)  # JSON-able
    for g in gens:
        assert set(factors[g]) == set(GENROU_FACTORS + IEEET1_FACTORS + TGOV1_FACTORS)
        assert all(1 - M <= v <= 1 + M for v in factors[g].values())
    for name in load_names(ieee39):
        e = factors[name]
        assert 1 - M <= e["P"] <= 1 + M and 1 - M <= e["Q"] <= 1 + M
        z, i, p = e["zip"]
        assert 0 <= i <= M and 0 <= p <= M and abs(z + i + p - 1) < 1e-12
    nom = {(r.model, r.bus): r.params for r in ieee39.dynamics}
    for r in case.dynamics:
        g = next(x.name for x in ieee39.generators if x.bus == r.bus)
        n = nom[(r.model, r.bus)]
        if r.model == "GENROU":
            ratio = [r.params[k] / n[k] for k in ("Xd", "Xq", "Xd_p", "Xq_p", "Xd_pp", "Xl")]
            assert np.allclose(ratio, factors[g]["reactances"], rtol=1e-14, atol=0)
            assert r.params["H"] == n["H"] * factors[g]["H"]
        if r.model == "TGOV1":
            assert r.params["R"] == n["R"] * factors[g]["R"] and r.params["T2"] < r.params["T3"]
    # the same entropy, the same grid; another entropy, another grid
    assert world_grid(ieee39, M, [7, 0x6121D, 3, 0])[1] == factors
    assert world_grid(ieee39, M, [8, 0x6121D, 3, 0])[1] != factors


def test_stored_factors_rebuild_the_grid_exactly(ieee39):
    case, factors = world_grid(ieee39, 0.3, [1, 2, 3])
    again = apply_factors(ieee39, json.loads(json.dumps(factors)))
    assert again == case


def test_orderings_kept_and_zero_stays_zero(ieee39):
    g = ieee39.generators[0]
    dyn = [dataclasses.replace(r, params={**r.params, "KE": 0.0}) if r.model == "IEEET1" else r
           for r in ieee39.dynamics]
    nominal = dataclasses.replace(ieee39, dynamics=dyn)
    _, factors = world_grid(nominal, 0.5, [0])
    factors[g.name].update({"T2": 1.9, "T3": 0.2, "Tdo_p": 0.01, "Tdo_pp": 1.9, "KE": 1.4})
    case = apply_factors(nominal, factors)
    gov, mach, exc = (case.dynamic(case.generators[0], k).params for k in ("governor", "machine", "exciter"))
    assert gov["T2"] == pytest.approx(0.999 * gov["T3"]) and gov["T2"] < gov["T3"]
    assert mach["Tdo_pp"] < mach["Tdo_p"]
    assert exc["KE"] == 0.0


@pytest.mark.parametrize("bad", [1.0, -0.1, float("nan"), "x"])
def test_mismatch_out_of_range(ieee39, small, bad):
    with pytest.raises(DsebenchError, match=f"mismatch {bad!r}"):
        world_grid(ieee39, bad, [0])
    with pytest.raises(DsebenchError, match="mismatch"):
        build_world(small, bad)


def test_grid_model_for_refuses_other_factors(ieee39):
    _, factors = world_grid(ieee39, M, [0])
    with pytest.raises(DsebenchError, match="not built from these factors"):
        grid_model_for(ieee39, factors)


# ---- per-bus ZIP loads in GridModel --------------------------------------------------------
def _run(model):
    sc = Scenario(fault=Fault(branch="16-17", location=0.3), t_fault=0.1, t_clear=0.2, trip=True)
    return simulate(model, [sc], duration=0.6).full_state()


def test_load_model_forms(ieee39):
    n = len(ieee39.buses)
    ref = _run(GridModel(ieee39))
    assert np.array_equal(_run(GridModel(ieee39, load_model="impedance")), ref)
    assert np.array_equal(_run(GridModel(ieee39, load_model=np.tile([1.0, 0.0, 0.0], (n, 1)))), ref)
    zip_model = GridModel(ieee39, load_model=(0.4, 0.3, 0.3))
    assert zip_model.zip == (0.4, 0.3, 0.3) and zip_model.zip_bus is None
    per_bus = GridModel(ieee39, load_model=np.tile([0.4, 0.3, 0.3], (n, 1)))
    assert np.array_equal(_run(per_bus), _run(zip_model))
    assert np.array_equal(_run(GridModel(ieee39, load_model=per_bus.zip)), _run(per_bus))  # zip rebuilds it
    with pytest.raises(DsebenchError, match="shape"):
        GridModel(ieee39, load_model=np.ones((3, 3)) / 3)
    bad = np.tile([1.0, 0.0, 0.0], (n, 1))
    bad[5] = (0.5, 0.6, -0.1)
    with pytest.raises(DsebenchError, match="bus 6"):
        GridModel(ieee39, load_model=bad)


# ---- worlds -------------------------------------------------------------------------------
def test_zero_mismatch_world_is_the_dataset(small):
    w = build_world(small, 0.0)
    idx = small.split_index("test")
    assert np.array_equal(w.index, idx)
    assert w.X.dtype == np.float32 and np.array_equal(np.asarray(w.X), np.asarray(small.X[idx]))
    assert w.n_redrawn == 0 and list(w.attempts) == [1] * len(idx)
    assert all(v == ([1.0, 0.0, 0.0] if k == "zip" else 1.0) for f in w.factors for e in f.values()
               for k, v in e.items())
    nominal = w.nominal_case()
    assert [r.params for r in w.grid_case(0).dynamics] == [r.params for r in nominal.dynamics]
    assert w.path == small.path / "worlds" / "test-m0-s0"


def test_world_differs_from_nominal(small, world):
    idx = small.split_index("test")
    nominal = np.asarray(small.X[idx])
    assert world.X.shape == nominal.shape and world.X.dtype == np.float32 and np.isfinite(world.X).all()
    assert np.array_equal(world.index, idx) and world.mismatch == M and world.split == "test"
    assert world.path == small.path / "worlds" / "test-m0.05-s0"
    k = int(round(small.manifest["spec"]["t_fault"] * small.rate))
    # before the fault each world row rests in its own steady state, which is not the nominal one
    assert np.abs(world.X[:, :k + 1] - world.X[:, :1]).max() < 1e-5
    assert np.abs(world.X[:, 0] - nominal[:, 0]).max() > 1e-3
    assert np.abs(world.X - nominal).max(axis=(1, 2)).min() > 1e-3
    assert world.n_redrawn == int(np.sum(world.attempts - 1)) == world.manifest["n_redrawn"]


def test_world_reloads_and_reproduces(small, world, monkeypatch):
    monkeypatch.setattr(worlds, "_world_scenario", lambda *a: pytest.fail("re-simulated"))
    again = build_world(small, M, seed=0)
    assert again.world_hash == world.world_hash
    loaded = load_world(world.path)
    assert loaded.factors == world.factors and np.array_equal(loaded.X, world.X)
    for f in loaded.factors:
        for name, e in f.items():
            for key, v in e.items():
                if key == "zip":
                    assert 0 <= v[1] <= M and 0 <= v[2] <= M
                else:
                    assert 1 - M <= v <= 1 + M, (name, key, v)
    # the stored factors rebuild the grid; re-simulating one scenario on it gives its row exactly
    assert np.array_equal(loaded.resimulate(1, small), np.asarray(world.X[1]))
    case = loaded.grid_case(1)
    assert case.name.startswith("ieee39~") and case.loads != loaded.nominal_case().loads


def test_world_hash_and_corruption(small, world):
    w0 = build_world(small, 0.0)
    assert w0.world_hash != world.world_hash
    assert json.loads((world.path / "grid_params.json").read_text())["scenarios"][0]["scenario"] == world.index[0]
    corrupt = world.path.parent / "corrupt"
    import shutil

    shutil.copytree(world.path, corrupt)
    x = np.load(corrupt / "X.npy")
    x[0, 0, 0] += 1
    np.save(corrupt / "X.npy", x)
    with pytest.raises(WorldCorrupt, match="sha256"):
        load_world(corrupt)


def test_other_seed_other_world_in_parallel(small, world):
    w1 = build_world(small, M, seed=1, n_jobs=2)
    assert w1.world_hash != world.world_hash and w1.factors != world.factors
    assert not np.array_equal(w1.X, world.X)
    # built in worker processes, reproduced here bit for bit
    assert np.array_equal(w1.resimulate(0, small), np.asarray(w1.X[0]))


def _build_in_child(ds, mismatch, out_q):
    try:
        w = build_world(ds, mismatch, seed=0, n_jobs=1)
        out_q.put(("ok", w.world_hash))
    except BaseException as exc:  # the race's symptom was a FileNotFoundError in the second build
        out_q.put(("error", f"{type(exc).__name__}: {exc}"))


def test_two_runs_that_need_one_world_build_it_once(small, tmp_path, monkeypatch):
    """Two processes that need one world at once (two `dsebench run --only` pieces): the second
    waits for the first's build and loads it. Without the build lock both simulated every scenario
    into one chunks/ folder, and the first to finish removed it under the other."""
    import multiprocessing as mp
    import os

    log = tmp_path / "simulated.txt"
    real = worlds._world_scenario

    def slow_and_logged(*args):
        with open(log, "a") as fh:  # one short append per call: atomic between processes
            fh.write(f"{os.getpid()} {args[3]}\n")
        time.sleep(0.5)  # long enough for the other process to reach the build meanwhile
        return real(*args)

    monkeypatch.setattr(worlds, "_world_scenario", slow_and_logged)
    ctx = mp.get_context("fork")  # the children inherit the patched function
    q = ctx.Queue()
    procs = [ctx.Process(target=_build_in_child, args=(small, 0.02, q)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [q.get(timeout=300) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert [r[0] for r in results] == ["ok", "ok"], results
    assert results[0][1] == results[1][1]  # one world, loaded by both
    calls = log.read_text().split()
    sids = [int(s) for s in calls[1::2]]
    assert sorted(sids) == sorted(int(k) for k in small.split_index("test"))  # each scenario simulated once
    assert len(set(calls[0::2])) == 1  # all by one process
