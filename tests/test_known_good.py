"""Known-good trajectories: the simulator against the numbers it gave when tests/data/known_good.npz was
written (``python tests/data/make_known_good.py``), on ieee39, ieee39 with IEEEX1 lead-lags, the case
with every other model, and npcc. A refactoring of the model must reproduce them; only an intended
change of the numbers rewrites the file.

Held to 1e-10 of each quantity's scale rather than bit for bit: numpy's vectorised exp, sin and cos
differ in the last bit between CPU kinds (AVX-512 or not), and the file must hold on any x86-64 CPU.
A refactoring is checked bit for bit on one machine, old code against new (say so in its commit)."""

from pathlib import Path

import importlib.util

import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "known_good.npz"
_spec = importlib.util.spec_from_file_location("make_known_good", DATA.with_name("make_known_good.py"))
known = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(known)


@pytest.fixture(scope="module")
def stored():
    with np.load(DATA) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", ["ieee39", "ieee39_ieeex1", "every_model", "npcc"])
def test_the_simulator_reproduces_its_known_good_trajectories(name, stored, request):
    if name == "npcc":
        request.getfixturevalue("andes_case")("npcc/npcc.raw")  # skips where npcc's files are not installed
    case, line = known.cases()[name]
    now = known.trajectory(case, line)
    for k, value in now.items():
        ref = stored[f"{name}.{k}"]
        scale = np.abs(ref).max(axis=0) + 1e-3
        assert value.shape == ref.shape, (name, k)
        np.testing.assert_allclose(value / scale, ref / scale, rtol=0, atol=1e-10, err_msg=f"{name}.{k}")
