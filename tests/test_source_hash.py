"""Cells are keyed by a hash of the source they run, not by the commit."""

import shutil
from pathlib import Path

import pytest

from dsebench.bench import environment as env

REPO = Path(env.__file__).resolve().parents[1]


@pytest.fixture()
def tree(tmp_path):
    root = tmp_path / "repo"
    ignore = shutil.ignore_patterns("__pycache__")
    for d in ("grid_models", "estimators", "bench", "docs", "tests"):
        shutil.copytree(REPO / d, root / d, ignore=ignore)
    return root


def edit(path: Path, extra: str = "\n# edited\n"):
    path.write_bytes(path.read_bytes() + extra.encode())


def test_what_is_hashed(tree):
    files = env.source_files(tree)
    assert files == sorted(files) and files == env.source_files(REPO)
    assert "estimators/base.py" in files and "grid_models/pmu.py" in files and "bench/runner.py" in files
    assert "grid_models/cases/ieee39/ieee39.raw" in files and "grid_models/cases/ieee39/ieee39.dyr" in files
    assert not any(f.startswith(("bench/perf/", "docs/", "tests/", "bench/suites/")) for f in files)
    assert not any("__pycache__" in f for f in files)
    assert env.source_hash(tree) == env.source_hash(REPO)  # independent of where the tree lies


def test_code_version_uses_source_hash():
    v = env.code_version()
    pkg, src = v.split("+")
    assert src == "src." + env.source_hash()[:16] and pkg
    assert env.code_version() is v  # cached


def test_docs_tests_perf_suites_and_pycache_keep_the_hash(tree):
    before = env.source_hash(tree)
    edit(tree / "docs" / "suites.md")
    edit(tree / "tests" / "test_bench.py")
    edit(next((tree / "bench" / "perf").glob("*.py")))
    for renderer in ("leaderboard.py", "plots.py", "report.py", "compare.py"):  # they only render stored cells
        edit(tree / "bench" / renderer)
    (tree / "bench" / "perf" / "new_benchmark.py").write_text("print('fast')\n")
    edit(next((tree / "bench" / "suites").glob("*.toml")), "\n# a comment\n")
    (tree / "estimators" / "__pycache__").mkdir(exist_ok=True)
    (tree / "estimators" / "__pycache__" / "base.cpython-311.pyc").write_bytes(b"\0junk")
    (tree / "leaderboards").mkdir()
    (tree / "leaderboards" / "smoke.md").write_text("| a |\n")
    assert env.source_hash(tree) == before


@pytest.mark.parametrize("target", ["estimators/base.py", "grid_models/cases/ieee39/ieee39.dyr",
                                    "grid_models/cases/ieee39/ieee39.raw", "bench/runner.py"])
def test_code_and_case_data_change_the_hash(tree, target):
    before = env.source_hash(tree)
    edit(tree / target)
    assert env.source_hash(tree) != before


def test_new_renamed_and_removed_source_change_the_hash(tree):
    before = env.source_hash(tree)
    (tree / "estimators" / "extra.py").write_text("X = 1\n")
    added = env.source_hash(tree)
    assert added != before
    (tree / "estimators" / "extra.py").rename(tree / "estimators" / "extra2.py")
    assert env.source_hash(tree) not in (before, added)  # the path counts, not only the bytes
    (tree / "estimators" / "extra2.py").unlink()
    assert env.source_hash(tree) == before


def test_a_fit_hashes_the_code_it_imports_and_no_other():
    from dsebench.estimators import kalman, shred, testing

    def closure(module):
        return {p.relative_to(REPO).as_posix() for p in env.import_closure([module.__file__])}

    learned, filters = closure(shred), closure(kalman)
    assert {"estimators/shred.py", "estimators/lagwindow.py", "estimators/base.py",
            "estimators/__init__.py", "dsebench/__init__.py"} <= learned
    assert "estimators/kalman.py" not in learned and not any(p.startswith("bench/") for p in learned)
    assert {"estimators/kalman.py", "estimators/kalman_core.py"} <= filters and "estimators/shred.py" not in filters
    assert "grid_models/simulate.py" in closure(testing)  # imported inside a function: it counts
    # the package __init__ an import runs is hashed, but what it imports (every estimator, through
    # the registry) is not followed
    assert "estimators/__init__.py" in learned and "estimators/registry.py" not in learned
    a = env.files_hash(env.import_closure([shred.__file__]))
    assert a == env.files_hash(sorted(env.import_closure([shred.__file__]), reverse=True))
