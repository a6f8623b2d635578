"""Find and load a case: a built-in name, a directory, or a network file (+ DYR).

A built-in case is a directory of ``grid_models/cases``. Most hold their files; one whose data
may not be shipped (``npcc``: GPL-3 files) holds an ``external.json`` saying where to read them:
a directory named by an environment variable, else an installed package's data directory.
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

from ..case import GridCase
from ..errors import DsebenchError
from .matpower import read_matpower
from .psse_dyr import read_dyr
from .psse_raw import read_raw

CASES_DIR = Path(__file__).resolve().parent.parent / "cases"
BUILTIN_CASES = tuple(sorted(p.name for p in CASES_DIR.iterdir() if p.is_dir() and not p.name.startswith("_")))


def builtin_case_dir(name: str) -> Path:
    return CASES_DIR / name


def external_case_files(name: str) -> tuple[Path, Path]:
    """(network file, dyr file) of a built-in case that is not shipped (``external.json``), found in
    ``$<env>`` when set, else in ``<package>/<package_dir>`` of the installed package (located with
    ``importlib.util.find_spec``, which imports nothing)."""
    meta = json.loads((builtin_case_dir(name) / "external.json").read_text())
    files = [meta["network"], meta["dyr"]]
    env = os.environ.get(meta["env"])
    if env:
        d, where = Path(env), f"${meta['env']} = {env}"
    else:
        try:
            spec = importlib.util.find_spec(meta["package"])
        except (ImportError, ValueError):
            spec = None
        if spec is None or not spec.submodule_search_locations:
            raise DsebenchError(f"case {name!r} is not shipped with dsebench ({meta['why']}) Install the package "
                                f"that has its files ({meta['install']}) or set {meta['env']} to a directory "
                                f"holding {' and '.join(files)}")
        d = Path(list(spec.submodule_search_locations)[0]) / meta["package_dir"]
        where = f"the installed {meta['package']} package"
    missing = [f for f in files if not (d / f).is_file()]
    if missing:
        raise DsebenchError(f"case {name!r}: {', '.join(missing)} not found in {d} ({where})")
    return d / meta["network"], d / meta["dyr"]


def _network_reader(path: Path):
    suffix = path.suffix.lower()
    if suffix == ".raw":
        return read_raw
    if suffix == ".m":
        return read_matpower
    raise DsebenchError(f"{path}: unknown network format '{suffix}' (use a PSS/E .raw or a MATPOWER .m file)")


def resolve_case(spec: str | Path, dyr: str | Path | None = None) -> tuple[Path, Path | None]:
    """Return (network file, dyr file or None) for a case name, a directory or a file."""
    spec_s = str(spec)
    path = builtin_case_dir(spec_s) if spec_s in BUILTIN_CASES else Path(spec_s)
    if not path.exists():
        raise DsebenchError(f"case {spec_s!r} not found: not a built-in case ({', '.join(BUILTIN_CASES)}) "
                            "nor an existing file or directory")
    if spec_s in BUILTIN_CASES and (path / "external.json").exists():  # a built-in case not shipped
        net, found_dyr = external_case_files(spec_s)
    elif path.is_dir():
        nets = sorted(p for p in path.iterdir() if p.suffix.lower() in (".raw", ".m"))
        if len(nets) != 1:
            raise DsebenchError(f"{path}: a case directory needs exactly one network file (.raw or .m), "
                                f"found {len(nets)}")
        net = nets[0]
        dyrs = sorted(path.glob("*.dyr"))
        if len(dyrs) > 1:
            raise DsebenchError(f"{path}: more than one .dyr file; pass the network file and --dyr")
        found_dyr = dyrs[0] if dyrs else None
    else:
        net = path
        beside = path.with_suffix(".dyr")
        found_dyr = beside if beside.exists() else None
    if dyr is not None:
        found_dyr = Path(dyr)
        if not found_dyr.exists():
            raise DsebenchError(f"dynamic data file {dyr} not found")
    return net, found_dyr


def load_case(spec: str | Path = "ieee39", dyr: str | Path | None = None, *, dynamics: bool = True) -> GridCase:
    """Load and validate a case.

    ``spec`` is a built-in case name (``ieee39``), a directory holding one
    network file (PSS/E RAW revision 29 to 35 or MATPOWER ``.m``) and optionally one ``.dyr``,
    or a network file (a ``.dyr`` of the same stem beside it is picked up). ``dynamics=False``
    reads the network alone (what a power flow needs), ignoring any DYR file.
    """
    net, dyr_path = resolve_case(spec, dyr)
    case = _network_reader(net)(net)
    if dyr_path is not None and dynamics:
        case.dynamics = read_dyr(dyr_path)
        case.source_files = case.source_files + (str(dyr_path),)
    if str(spec) in BUILTIN_CASES:
        case.name = str(spec)
    return case.validate()
