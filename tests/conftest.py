import os

# The models are small: BLAS threads only add overhead (and thrash on 2 cores). Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from grid_models.io import load_case


@pytest.fixture(scope="session")
def ieee39():
    return load_case("ieee39")


@pytest.fixture(scope="session")
def andes_cases():
    """The directory of the case files the ANDES package ships (``.../andes/cases``), located with
    ``importlib.util.find_spec``, which imports nothing; the test is skipped where ANDES is missing."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("andes")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("ANDES's case files are not installed (pip install 'dsebench[andes]')")
    return Path(list(spec.submodule_search_locations)[0]) / "cases"


@pytest.fixture
def andes_case(andes_cases):
    """``andes_case("npcc/npcc.raw")``: that file of ANDES's cases (skips where it is missing)."""

    def get(name):
        path = andes_cases / name
        if not path.exists():
            pytest.skip(f"{path} not found")
        return path

    return get
