"""The allocator tuning of the entry points (bench/allocator.py) keeps freed memory in the
process and changes no number: the filters' estimates are bit for bit those of glibc's defaults."""

import subprocess
import sys

import pytest

from dsebench.bench import allocator

_RUN = """
import hashlib, sys
sys.path.insert(0, {perf!r})
import numpy as np
from dsebench.bench.allocator import tune_allocator
if sys.argv[1] == "tuned":
    assert tune_allocator()
import kalman as K
from dsebench.estimators.kalman import EKF, UKF
problem, Z, events = K._streams("ieee39", "A5", 3, 40, "numba")
for cls in (EKF, UKF):
    X = cls().fit(problem).run_streams(Z, events).X
    print(cls.__name__, hashlib.sha256(np.ascontiguousarray(X).tobytes()).hexdigest())
"""


@pytest.mark.skipif(allocator.mallopt() is None, reason="glibc's mallopt only")
def test_the_tuned_allocator_gives_the_same_estimates_bit_for_bit(tmp_path):
    from pathlib import Path

    perf = str(Path(__file__).resolve().parents[1] / "bench" / "perf")
    script = tmp_path / "run.py"
    script.write_text(_RUN.format(perf=perf))
    out = {how: subprocess.run([sys.executable, str(script), how], capture_output=True, text=True, timeout=300)
           for how in ("default", "tuned")}
    for how, res in out.items():
        assert res.returncode == 0, (how, res.stderr[-2000:])
    lines = {how: [ln for ln in res.stdout.splitlines() if ln.startswith(("EKF", "UKF"))] for how, res in out.items()}
    assert len(lines["tuned"]) == 2 and lines["tuned"] == lines["default"]


def test_tune_allocator_is_idempotent_and_says_what_it_did(monkeypatch):
    monkeypatch.setattr(allocator, "_state", {})
    assert allocator.allocator_note() == "allocator: glibc defaults"
    first = allocator.tune_allocator()
    assert allocator.tune_allocator() is first
    assert ("freed memory kept" in allocator.allocator_note()) is first


def test_results_and_boards_name_the_allocator(monkeypatch):
    """A cell's environment says how the allocator was left, and a board's footer repeats it: a
    latency measured with freed memory kept is not comparable with one measured without."""
    import pandas as pd

    from dsebench.bench import environment
    from dsebench.bench.leaderboard import _footer

    monkeypatch.setattr(allocator, "_state", {"done": True, "mmap_threshold": 32 * 1024**2,
                                              "trim_threshold": 1024**3})
    environment.environment.cache_clear()
    try:
        env = environment.environment()
    finally:
        environment.environment.cache_clear()  # the next caller sees this process's own allocator
    assert env["allocator"] == "glibc, freed memory kept (mmap threshold 32 MiB, trim threshold 1 GiB)"
    footer = "\n".join(_footer(pd.DataFrame({f"env_{k}": [v] for k, v in env.items()}), "dsebench run smoke", None))
    assert "allocator glibc, freed memory kept (mmap threshold 32 MiB" in footer
    old = "\n".join(_footer(pd.DataFrame({"env_commit": ["abc"]}), "dsebench run smoke", None))
    assert "allocator" not in old  # cells from before the field: nothing claimed
