"""Where a result came from: commit, dirty flag, package versions, CPU/GPU, threads.

``code_version()`` is the package version and a hash of all the source that cells run
(``source_files()``), not the commit: what a result records as the code that made it. A finished
cell is keyed by less, the source it runs (``scoring_files()`` and its estimator's import closure:
:func:`dsebench.bench.runner.cell_code_version`), so that a commit that changes only docs, tests,
suites, leaderboards or another estimator's code keeps it.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from dsebench import numerics

PACKAGES = ("dsebench", "numpy", "scipy", "pandas", "torch", "filterpy", "tabulate")
ROOT = Path(__file__).resolve().parents[1]

# What cells run: the Python source of the three packages, and the case data the grid is built
# from. Not bench/perf/ (benchmarks, which no cell runs), not the modules that only render stored
# results (tables, plots, comparisons: a new table layout must not recompute a sweep), not the
# suites (a cell hashes its own parameters), not docs, tests or leaderboards.
SOURCE_PACKAGES = ("grid_models", "estimators", "bench")
SOURCE_EXCLUDE = ("bench/perf", "bench/leaderboard.py", "bench/plots.py", "bench/report.py", "bench/compare.py",
                  "bench/evidence.py", "bench/stats.py")
CASE_DATA = "grid_models/cases"


# where each of dsebench's subpackages lives in the tree (pyproject.toml's package-dir)
_PACKAGE_DIRS = {"bench": "bench", "estimators": "estimators", "grid_models": "grid_models"}


def _module_file(name: str) -> Path | None:
    """The source file of module ``name`` if it is one of dsebench's in this tree, else None."""
    parts = name.split(".")
    if parts[0] != "dsebench":
        return None
    if len(parts) == 1:
        base = ROOT / "dsebench"
    elif parts[1] in _PACKAGE_DIRS:
        base = ROOT.joinpath(_PACKAGE_DIRS[parts[1]], *parts[2:])
    else:  # a module of the top package itself (dsebench/numerics.py)
        base = ROOT.joinpath("dsebench", *parts[1:])
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _module_name(f: Path) -> str | None:
    """The dsebench module name of source file ``f`` (None outside the packages)."""
    try:
        rel = f.resolve().relative_to(ROOT).with_suffix("").parts
    except ValueError:
        return None
    top = {v: k for k, v in _PACKAGE_DIRS.items()}
    if not rel or (rel[0] not in top and rel[0] != "dsebench"):
        return None
    parts = ["dsebench"] + ([top[rel[0]]] if rel[0] in top else []) + list(rel[1:])
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_closure(files) -> list[Path]:
    """``files`` and every dsebench source file they import, at any depth and from any scope (an
    import inside a function counts), sorted.

    A static reading of the import statements: what a fit can run, so that a saved fit is kept
    across changes to code it never imports (:func:`dsebench.bench.runner.fit_store_key`). A
    module's file is followed into its own imports. The package ``__init__`` files that an import
    runs on the way (``dsebench/__init__.py`` and ``estimators/__init__.py`` for
    ``from .base import x`` in ``estimators/``) are in the list but not followed: what they import
    (the registry, the contract checks) defines names the importing module does not use, and
    following them would tie every fit to every estimator."""
    seen: set[Path] = set()
    shallow: set[Path] = set()
    todo = [Path(f).resolve() for f in files]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        here = _module_name(f)
        package = (here if f.name == "__init__.py" else here.rpartition(".")[0]) if here else ""
        targets = []  # the modules an import statement names (not the packages on the way)
        for node in ast.walk(ast.parse(f.read_bytes(), filename=str(f))):
            if isinstance(node, ast.Import):
                targets += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = package.split(".")[:len(package.split(".")) - node.level + 1] if package else []
                    base = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for a in node.names:  # "from p import m": m is a submodule, or a name p defines
                    targets.append(f"{base}.{a.name}" if _module_file(f"{base}.{a.name}") else base)
        for name in targets:
            parts = name.split(".")
            for i in range(1, len(parts)):  # importing a.b.c runs a/__init__ and a/b/__init__ first
                init = _module_file(".".join(parts[:i]))
                if init is not None:
                    shallow.add(init.resolve())
            target = _module_file(name)
            if target is not None and target.resolve() not in seen:
                todo.append(target.resolve())
    return sorted(seen | shallow)


#: the module whose imports are the code every cell runs whatever its estimator: the suite and its
#: cells, the metrics, the PMU model, the simulator and its worlds, the estimator base class
SCORING_ROOT = "bench/runner.py"
#: not part of it: the registry maps every estimator's name to its class, so it changes with every
#: estimator added; a cell's own estimator is covered by its classes' import closure instead
SCORING_EXCLUDE = ("estimators/registry.py",)


@functools.lru_cache(maxsize=1)
def scoring_files() -> tuple:
    """The files of :data:`SCORING_ROOT`'s import closure (less :data:`SCORING_EXCLUDE`) and the case
    data: what a finished cell depends on besides its estimator's own source
    (:func:`dsebench.bench.runner.cell_code_version`)."""
    skip = {(ROOT / e).resolve() for e in SCORING_EXCLUDE}
    files = [f for f in import_closure([ROOT / SCORING_ROOT]) if f not in skip]
    files += [f.resolve() for f in (ROOT / CASE_DATA).rglob("*") if f.is_file() and "__pycache__" not in f.parts]
    return tuple(sorted(set(files)))


def files_hash(files) -> str:
    """sha256 (hex) over the paths (relative to the tree where inside it) and bytes of ``files``."""
    h = hashlib.sha256()
    for f in sorted(Path(p).resolve() for p in files):
        try:
            name = f.relative_to(ROOT).as_posix().encode("utf-8")
        except ValueError:  # a plugin's own file, outside the tree
            name = f.as_posix().encode("utf-8")
        data = f.read_bytes()
        h.update(len(name).to_bytes(8, "little") + name + len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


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


def _model_kernel() -> str:
    """The form of the grid model's arithmetic a run uses by default (``DSEBENCH_KERNEL``)."""
    from dsebench.grid_models.dynamics import check_kernel
    from dsebench.grid_models.errors import DsebenchError

    try:
        return check_kernel(None)
    except DsebenchError:
        return "invalid"


def _torch_capability() -> str:
    try:
        import torch

        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # torch missing, or older than get_cpu_capability
        return "unknown"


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
    # dirty = what a run computes differs from the commit: the packages (their code, case data and
    # suites; not the benchmarks) or the install. Prose (README, docs/), tests and the leaderboards
    # a run writes itself do not count: else the second suite of `run a; run b` is always "dirty"
    dirty = _git("status", "--porcelain", "--", *SOURCE_PACKAGES, *(f":(exclude){e}" for e in SOURCE_EXCLUDE),
                 "pyproject.toml")
    return {"commit": commit or "unknown", "dirty": bool(dirty) if dirty is not None else None,
            "python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu(),
            "cpu_count": os.cpu_count(), "torch_threads": threads, "gpu": gpu or "none",
            # the grid model's arithmetic (grid_models/kernel.py): its two forms agree to rounding only
            "model_kernel": _model_kernel(),
            # glibc's allocator as the entry point left it (bench/allocator.py): the same numbers either
            # way, but a latency measured with freed memory kept is not one measured without
            "allocator": _allocator(),
            # the float64 code path numpy and OpenBLAS took (dsebench/numerics.py) and the SIMD torch
            # dispatches to: the name in "cpu" does not say whether this EPYC has AVX-512
            **numerics.describe(), "torch_cpu_capability": _torch_capability(),
            **{f"version_{k}": v for k, v in versions.items()}}


def _allocator() -> str:
    from dsebench.bench.allocator import allocator_note

    return allocator_note().removeprefix("allocator: ")


def _excluded(rel: str) -> bool:
    parts = rel.split("/")
    return "__pycache__" in parts or any(p.startswith(".") for p in parts) or any(rel == e or rel.startswith(e + "/") for e in SOURCE_EXCLUDE)


def source_files(root: Path | str | None = None) -> list[str]:
    """The files ``source_hash`` covers, as sorted POSIX paths relative to ``root`` (default: the
    repository the packages live in): every ``*.py`` of grid_models/, estimators/ and bench/
    except bench/perf/, and every file under grid_models/cases/; ``__pycache__`` and hidden
    files (editor droppings) are skipped."""
    root = Path(root) if root is not None else ROOT
    found = set()
    for pkg in SOURCE_PACKAGES:
        for f in (root / pkg).rglob("*.py"):
            found.add(f)
    cases = root / CASE_DATA
    if cases.is_dir():
        found.update(f for f in cases.rglob("*"))
    rels = (f.relative_to(root).as_posix() for f in found if f.is_file())
    return sorted(r for r in rels if not _excluded(r))


def source_hash(root: Path | str | None = None) -> str:
    """sha256 (hex) over the relative path and the bytes of every file of ``source_files(root)``."""
    root = Path(root) if root is not None else ROOT
    h = hashlib.sha256()
    for rel in source_files(root):
        data = (root / rel).read_bytes()
        name = rel.encode("utf-8")
        # length-prefixed, so no two different file sets give the same byte stream
        h.update(len(name).to_bytes(8, "little") + name + len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def package_version() -> str:
    try:
        return version("dsebench")
    except PackageNotFoundError:
        return "unknown"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The package version and a hash of all the source cells run (what a cell records as the code
    that scored it; what keys a cell whose own source cannot be read)."""
    pkg = package_version()
    # a run with the model's numpy form (DSEBENCH_KERNEL=numpy) differs from the compiled kernel's at the
    # rounding level: its cells are not the default run's, so neither reuses the other's
    kernel = _model_kernel()
    return f"{pkg}+src.{source_hash()[:16]}" + ("" if kernel == "numba" else f".{kernel}-model")
