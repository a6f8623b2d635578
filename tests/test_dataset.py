"""The PMU model and the fault-scenario dataset: content, split, caching, corruption, resumption."""

import json

import numpy as np
import pandas as pd
import pytest

import dsebench.grid_models.dataset as dsmod
from dsebench.grid_models.dataset import DatasetCorrupt, build_dataset, load_dataset, preset_spec
from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.pmu import PMUModel, channel_names, measure


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return build_dataset(preset_spec("small"), tmp_path_factory.mktemp("ds") / "small", n_jobs=1, progress=False)


def test_small_dataset_content(small):
    spec = preset_spec("small")
    n, T, V = small.X.shape
    assert (n, V) == (spec.n_scenarios, 177) and T == int(spec.duration * spec.rate) + 1
    assert small.X.dtype == np.float32 and np.isfinite(small.X).all()
    np.testing.assert_allclose(small.t, np.arange(T) / spec.rate)
    assert list(small.variables.columns) == ["name", "kind", "bus", "generator", "unit"]
    sc = small.scenarios
    for col in ("configuration", "fault_line", "location", "clear_s", "trip", "stable", "seed", "split"):
        assert col in sc.columns
    assert sc["stable"].all()
    assert ((sc["clear_s"] >= 0.02) & (sc["clear_s"] <= 0.2)).all()
    assert sc["configuration"].nunique() <= spec.n_configurations
    assert small.manifest["n_candidates"] >= n
    # every scenario starts in its configuration's steady state: first frames are identical
    k = int(round(spec.t_fault * spec.rate))
    assert np.abs(small.X[:, :k + 1] - small.X[:, :1]).max() < 1e-5
    assert np.abs(small.X[:, k + 1] - small.X[:, k]).max() > 1e-2  # and the fault comes right after


def test_split_by_scenario(small):
    idx = {s: set(small.split_index(s)) for s in ("train", "val", "test")}
    assert not (idx["train"] & idx["val"]) and not (idx["train"] & idx["test"]) and not (idx["val"] & idx["test"])
    assert sum(len(v) for v in idx.values()) == small.X.shape[0]
    assert len(idx["train"]) == 32 and len(idx["val"]) == 4 and len(idx["test"]) == 4


def test_readable_without_dsebench(small):
    X = np.load(small.path / "X.npy")
    sc = pd.read_csv(small.path / "scenarios.csv")
    manifest = json.loads((small.path / "manifest.json").read_text())
    assert list(X.shape) == manifest["shape"]["X"] and len(sc) == X.shape[0]
    assert manifest["units"]["theta"] == "deg" and manifest["generator_version"]


def test_cache_reuse_and_determinism(small, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(dsmod, "_simulate_chunk", lambda *a: calls.append(a) or pytest.fail("re-simulated"))
    again = build_dataset(preset_spec("small"), small.path, n_jobs=1, progress=False)
    assert again.manifest["content_hash"] == small.manifest["content_hash"] and not calls


def test_same_seed_same_numbers_other_seed_differs(small, tmp_path):
    other = build_dataset(preset_spec("small"), tmp_path / "copy", n_jobs=2, progress=False)
    assert other.manifest["content_hash"] == small.manifest["content_hash"]
    np.testing.assert_array_equal(np.asarray(other.X), np.asarray(small.X))
    spec = preset_spec("small", seed=1, n_scenarios=6)
    diff = build_dataset(spec, tmp_path / "seed1", n_jobs=1, progress=False)
    assert not np.array_equal(np.asarray(diff.X[:3]), np.asarray(small.X[:3]))


def test_corruption_detected_and_rebuilt(small, tmp_path):
    import shutil

    d = tmp_path / "bad"
    shutil.copytree(small.path, d)
    with open(d / "X.npy", "r+b") as fh:
        fh.seek(-8, 2)
        fh.write(b"\x00garbage")
    with pytest.raises(DatasetCorrupt, match="X.npy: content does not match"):
        load_dataset(d)
    rebuilt = build_dataset(preset_spec("small"), d, n_jobs=1, progress=False)
    assert rebuilt.manifest["content_hash"] == small.manifest["content_hash"]
    (d / "scenarios.csv").unlink()
    with pytest.raises(DatasetCorrupt, match="missing"):
        load_dataset(d)


def test_interrupted_build_loses_nothing(tmp_path, monkeypatch):
    spec = preset_spec("small", n_scenarios=12)
    real = dsmod._simulate_chunk
    seen = []

    def flaky(spec_, configs, start, stop):
        seen.append(start)
        if len(seen) == 2:
            raise KeyboardInterrupt
        return real(spec_, configs, start, stop)

    monkeypatch.setattr(dsmod, "_simulate_chunk", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(spec, tmp_path / "d", n_jobs=1, chunk_size=8, progress=False)
    assert not (tmp_path / "d" / "manifest.json").exists()
    assert len(list((tmp_path / "d" / "chunks").glob("*.npz"))) == 1
    seen.clear()
    monkeypatch.setattr(dsmod, "_simulate_chunk", lambda *a: seen.append(a[2]) or real(*a))
    ds = build_dataset(spec, tmp_path / "d", n_jobs=1, chunk_size=8, progress=False)
    assert 0 not in seen  # the finished chunk was reused
    ref = build_dataset(spec, tmp_path / "ref", n_jobs=1, chunk_size=8, progress=False)
    assert ds.manifest["content_hash"] == ref.manifest["content_hash"]
    assert not (tmp_path / "d" / "chunks").exists()


def test_other_arguments_in_same_directory_refused(small):
    with pytest.raises(DsebenchError, match="other arguments"):
        build_dataset(preset_spec("small", seed=5), small.path, n_jobs=1, progress=False)


def test_pmu_measurements(small):
    buses = [16, 39]
    z, sigma = small.measurements(buses)
    assert z.shape == (40, small.X.shape[1], 6) and np.all(sigma == 0)
    names = small.variable_names
    np.testing.assert_array_equal(z[:, :, 0], small.X[:, :, names.index("V_16")])
    np.testing.assert_array_equal(z[:, :, 4], small.X[:, :, names.index("theta_39")])
    assert channel_names(buses) == ["V_16", "theta_16", "f_16", "V_39", "theta_39", "f_39"]

    noisy, sigma = small.measurements(buses, PMUModel(alpha=0.15), seed=3)
    clean = z
    resid = noisy - clean
    expected = 0.15 * clean.std(axis=1)
    np.testing.assert_allclose(sigma, expected, rtol=1e-5)
    ratio = resid.std(axis=1) / np.where(expected > 0, expected, 1)
    assert abs(np.median(ratio) - 1.0) < 0.1
    again, _ = small.measurements(buses, PMUModel(alpha=0.15), seed=3)
    np.testing.assert_array_equal(noisy, again)
    other, _ = small.measurements(buses, PMUModel(alpha=0.15), seed=4)
    assert not np.array_equal(noisy, other)

    drop, _ = small.measurements(buses, PMUModel(dropout=0.2), seed=0)
    lost = np.isnan(drop)
    assert 0.15 < lost.mean() < 0.25
    per_pmu = lost.reshape(*lost.shape[:2], 2, 3)
    assert np.all(per_pmu.all(axis=3) == per_pmu.any(axis=3))  # a dropout loses the whole frame

    slow, _ = small.measurements(buses, PMUModel(rate=25.0))
    np.testing.assert_array_equal(slow, z[:, ::2])
    with pytest.raises(DsebenchError, match="must divide"):
        small.measurements(buses, PMUModel(rate=30.0))
    with pytest.raises(DsebenchError, match="bus 40 is not in the dataset"):
        measure(small.X[:1], names, [40])
