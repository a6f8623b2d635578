"""One float64 code path on every AVX2 CPU (dsebench/numerics.py): what the pin sets, when it stands
aside, what a process reports, and that the dataset cache keys it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dsebench import numerics

HAS_AVX2 = {"avx2", "fma"} <= numerics._cpu_flags()
HAS_AVX512 = "avx512f" in numerics._cpu_flags()
PIN_VARS = ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE", "DSEBENCH_NUMERICS")


def _python(code: str, **env) -> str:
    """Run ``code`` in a fresh interpreter with the pin's variables unset except ``env``."""
    base = {k: v for k, v in os.environ.items() if k not in PIN_VARS}
    out = subprocess.run([sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


REPORT = "import dsebench, json; from dsebench import numerics; print(json.dumps(numerics.describe()))"


@pytest.mark.skipif(not HAS_AVX2, reason="the pin applies only on a CPU with AVX2 and FMA")
def test_import_pins_numpy_and_openblas_to_their_avx2_path():
    d = json.loads(_python(REPORT))
    assert "OPENBLAS_CORETYPE=Haswell" in d["numerics_pinned"]
    assert "NPY_DISABLE_CPU_FEATURES=" in d["numerics_pinned"]
    # what numpy really runs: its AVX2 targets (X86_V3 in numpy >= 2.4), never an AVX-512 one
    assert d["numerics"].endswith("openblas Haswell")
    assert "X86_V4" not in d["numerics"] and "AVX512" not in d["numerics"]


def test_the_pin_stands_aside_for_the_user_and_for_native():
    mine = json.loads(_python(REPORT, OPENBLAS_CORETYPE="Sandybridge"))
    assert "OPENBLAS_CORETYPE" not in mine["numerics_pinned"]
    assert mine["numerics"].endswith("openblas Sandybridge")
    native = json.loads(_python(REPORT, DSEBENCH_NUMERICS="native"))
    assert native["numerics_pinned"] == "nothing" and native["numerics_mode"] == "native"
    late = json.loads(_python("import numpy, dsebench, json; from dsebench import numerics; "
                              "print(json.dumps(numerics.describe()))"))
    assert late["numerics_pinned"] == "nothing"  # numpy was loaded first: too late to pin


def test_another_code_path_is_another_dataset_cache_key():
    """A process on numpy's SSE4 loops (X86_V2) computes other last bits, so it must not share a
    cached dataset with the default path: the label, and with it the spec key, differ."""
    code = ("import dsebench; from dsebench.grid_models.dataset import preset_spec, spec_key; "
            "from dsebench import numerics; print(numerics.label(), '|', spec_key(preset_spec('small')))")
    here = _python(code)
    reduced = _python(code, NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR")
    if here.split("|")[0] == reduced.split("|")[0]:
        pytest.skip("numpy has no dispatch target above its baseline on this CPU")
    assert "X86_V2" in reduced or "SSE" in reduced
    assert here.split("|")[1] != reduced.split("|")[1]


@pytest.mark.skipif(not HAS_AVX2 or HAS_AVX512, reason="on AVX-512 the native path differs by design")
def test_on_an_avx2_cpu_the_pin_changes_no_byte(tmp_path):
    """Where the CPU's own path is already the AVX2 one, the pinned build is the native build."""
    hashes = {}
    for mode in ("portable", "native"):
        out = tmp_path / mode
        code = ("import dsebench; from dsebench.grid_models.dataset import preset_spec, build_dataset; "
                f"build_dataset(preset_spec('small', n_scenarios=4), {str(out)!r}, n_jobs=1, progress=False); print('ok')")
        _python(code, DSEBENCH_NUMERICS=mode, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        manifest = json.loads((out / "manifest.json").read_text())
        hashes[mode] = manifest["content_hash"]
        assert manifest["numerics_mode"] == mode
    assert hashes["portable"] == hashes["native"]


def test_an_unknown_numerics_mode_is_refused_by_the_cli():
    out = subprocess.run([sys.executable, "-m", "dsebench.bench.cli", "list", "suites"],
                         env={**os.environ, "DSEBENCH_NUMERICS": "fast"}, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "DSEBENCH_NUMERICS" in out.stderr and "'fast'" in out.stderr and "Traceback" not in out.stderr


def test_every_cell_says_what_code_path_it_ran():
    from dsebench.bench.environment import environment

    env = environment()
    assert env["numerics"].startswith("numpy ") and "openblas" in env["numerics"]
    assert env["numerics_mode"] in numerics.MODES
    assert env["torch_cpu_capability"]
    assert Path(numerics.__file__).name == "numerics.py"


def test_a_board_names_the_code_paths_its_cells_ran():
    """One phrase where every cell ran the same path; per estimator where pieces of a board ran on
    two machine kinds; "not recorded" for cells older than the record."""
    import pandas as pd

    from dsebench.bench.leaderboard import machine_phrase

    same = pd.DataFrame({"estimator": ["EKF", "SHRED"], "estimator_name": ["ekf", "shred"],
                         "env_numerics": ["numpy X86_V3, openblas Haswell"] * 2,
                         "env_torch_cpu_capability": ["AVX2"] * 2})
    assert machine_phrase(same) == "numpy X86_V3, openblas Haswell; torch AVX2"
    mixed = same.assign(env_torch_cpu_capability=["AVX2", "AVX512"])
    assert machine_phrase(mixed) == ("numpy X86_V3, openblas Haswell; torch AVX2: EKF | "
                                     "numpy X86_V3, openblas Haswell; torch AVX512: SHRED")
    old = same.drop(columns=["env_numerics", "env_torch_cpu_capability"])
    assert machine_phrase(old) == "not recorded; torch not recorded"
