"""Where a result came from: commit, dirty flag, package versions, CPU/GPU, threads."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

PACKAGES = ("dsebench", "numpy", "scipy", "pandas", "torch", "filterpy", "tabulate")
ROOT = Path(__file__).resolve().parents[1]


def _git(*args) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.lru_cache(maxsize=1)
def environment() -> dict:
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = version(p)
        except PackageNotFoundError:
            versions[p] = None
    gpu = None
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
        threads = torch.get_num_threads()
    except Exception:  # torch missing or broken: still describe the machine
        threads = None
    commit = _git("rev-parse", "HEAD")
    # dirty = the code or data differs from the commit. Prose does not count (docs/), nor the
    # leaderboards a run writes itself: else the second suite of `run a; run b` is always "dirty"
    dirty = _git("status", "--porcelain", "--", ".", ":(exclude)leaderboards", ":(exclude)docs")
    return {"commit": commit or "unknown", "dirty": bool(dirty) if dirty is not None else None,
            "python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu(),
            "cpu_count": os.cpu_count(), "torch_threads": threads, "gpu": gpu or "none",
            **{f"version_{k}": v for k, v in versions.items()}}


def code_version() -> str:
    """What invalidates cached cells: the package version and the commit."""
    env = environment()
    return f"{env['version_dsebench']}+{env['commit'][:12]}"
