"""A results folder in the compact form a repository keeps (``runs/SUITE/``), and back.

A board that takes tens of CPU hours is run in pieces across sessions, and the machines this
project runs on keep nothing between sessions but the repository. A results folder as the runner
writes it (``dsebench run --out OUT``) is too large to commit: each cell's per-scenario sums
(``OUT/scores/KEY.npz``: the squared errors of every test scenario and variable, float64) are about
300 kB, and its fits megabytes. The packed form keeps what a board is built from:

- ``cells/KEY.json``: the cell's row, byte for byte (its key names the code it ran);
- ``scores/KEY.parquet``: its per-scenario, per-phase table, its scores in float32, zstd-encoded;
- ``sums/KEY.npz``: its per-scenario sums (``e2``, ``x2``, ``dx2``) in float32 (7 significant
  digits, where the boards print 3 or 4), each array stored once by its content in
  ``sums/a-HASH.npz`` (every cell of a world shares the truth's energies ``x2``, and an SVD floor's
  sums are the same at every layout);
- the SVD floor and sim-to-sim gap rows once per sweep point: a run of other code writes them again
  under another key (it names the package's code version), with the same numbers;
- ``curves/FIT.csv``: the learning curves, as they are;
- ``samples/KEY.npz``: one test scenario's trajectories, only for the cells the reconstruction
  figure draws (the headline world at its sparsest layout).

Fits are not kept: a learned estimator's fit point is scored in all its worlds when it ends
(``docs/suites.md``, "Running a long board across sessions"). :func:`unpack` writes a results folder
back (the runner's own file formats, the sums in float64 again) that ``dsebench run --out OUT``
resumes and ``dsebench report OUT`` builds the board from. Both only add: a key already at the
destination is kept, so packing a later piece rewrites nothing an earlier commit holds.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from dsebench.grid_models.errors import DsebenchError
from dsebench.grid_models.storage import _to_exact_path, atomic_write, save_npz

CELLS, SCORES, SUMS, CURVES, SAMPLES = "cells", "scores", "sums", "curves", "samples"


def _cells(folder: Path, what: str) -> list[Path]:
    cells = sorted((folder / CELLS).glob("*.json")) if (folder / CELLS).is_dir() else []
    if not cells:
        raise DsebenchError(f"{folder}: no {CELLS}/*.json: not {what}")
    return cells


def _copy(src: Path, dst: Path) -> bool:
    if dst.exists() or not src.exists():
        return False
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(dst, lambda p: shutil.copyfile(src, p))
    return True


def _sample_keys(rows: pd.DataFrame) -> set[str]:
    """The cells the reconstruction figure draws (the headline world's, at its sparsest layout)."""
    from .plots import reconstruction_cells

    drawn = reconstruction_cells(rows) if {"layout", "status", "key"} <= set(rows.columns) else None
    return set() if drawn is None else set(drawn[0]["key"])


def _reference_point(row: dict):
    """A reference row's sweep point and score: the same floor written again by a run of other code
    (its key names the package's code version) is the same row, and is packed once."""
    from .report import SWEEP_POINT

    return tuple(json.dumps(row.get(k)) for k in SWEEP_POINT), row.get("l2rel")


def _is_reference(row: dict) -> bool:
    from .report import REFERENCE_NAMES

    return row.get("estimator_name") in REFERENCE_NAMES


def _put_array(dest: Path, array, dtype) -> str:
    """Store ``array`` once by its content in ``dest/sums/a-HASH.npz``; its name, to refer to it by.
    A floor's sums are the same at every layout of its world (they depend on the test states only)."""
    a = np.ascontiguousarray(array, dtype=dtype)
    name = f"a-{hashlib.sha256(a.tobytes() + str(a.shape).encode()).hexdigest()[:16]}"
    if not (dest / SUMS / f"{name}.npz").exists():
        atomic_write(dest / SUMS / f"{name}.npz", lambda q: _save_compressed(q, a=a))
    return name


def pack(out_dir, dest) -> dict:
    """Add the cells of the results folder ``out_dir`` that ``dest`` lacks, in the packed form.
    Returns the counts written: ``{"cells": n, "kept": n, "curves": n, "samples": n}``."""
    out, dest = Path(out_dir), Path(dest)
    cells = _cells(out, "a results folder of dsebench run")
    rows = {p.stem: json.loads(p.read_text()) for p in cells}
    packed = [json.loads(p.read_text()) for p in sorted((dest / CELLS).glob("*.json"))] if (dest / CELLS).is_dir() else []
    packed_refs = {_reference_point(r) for r in packed if _is_reference(r)}
    new = []
    for p in cells:
        if (dest / CELLS / p.name).exists():
            continue
        if _is_reference(rows[p.stem]):
            point = _reference_point(rows[p.stem])
            if point in packed_refs:
                continue  # the same floor under another code version's key
            packed_refs.add(point)
        new.append(p)
    samples = _sample_keys(pd.DataFrame(list(rows.values())))
    n_samples = 0
    for p in new:  # scores and sums first, the cell last: a cell in dest always has its scores
        key = p.stem
        table = out / SCORES / f"{key}.parquet"
        if table.exists():
            (dest / SCORES).mkdir(parents=True, exist_ok=True)
            frame = _floats_as(pd.read_parquet(table), np.float64, np.float32)
            atomic_write(dest / SCORES / f"{key}.parquet",
                         lambda q: frame.to_parquet(q, index=False, compression="zstd"))
        sums = out / SCORES / f"{key}.npz"
        if sums.exists():
            (dest / SUMS).mkdir(parents=True, exist_ok=True)
            with np.load(sums, allow_pickle=False) as z:
                s = {k: z[k] for k in z.files}
            refs = {f"{k}_ref": np.array(_put_array(dest, s[k], np.float32)) for k in ("e2", "x2", "dx2")}
            atomic_write(dest / SUMS / f"{key}.npz", lambda q: _save_compressed(
                q, ids=s["ids"], kinds=s["kinds"], n=s["n"], **refs))
        if key in samples:
            src = out / SAMPLES / f"{key}.npz"
            if src.exists():
                (dest / SAMPLES).mkdir(parents=True, exist_ok=True)
                with np.load(src, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
                atomic_write(dest / SAMPLES / f"{key}.npz", lambda q: _save_compressed(q, **arrays))
                n_samples += 1
        _copy(p, dest / CELLS / p.name)
    n_curves = sum(_copy(c, dest / CURVES / c.name) for c in sorted((out / CURVES).glob("*.csv"))) \
        if (out / CURVES).is_dir() else 0
    return {"cells": len(new), "kept": len(cells) - len(new), "curves": n_curves, "samples": n_samples}


def unpack(dest, out_dir) -> dict:
    """Write the packed cells of ``dest`` that the results folder ``out_dir`` lacks, in the runner's
    own formats. Returns ``{"cells": n, "kept": n, "curves": n, "samples": n}``."""
    dest, out = Path(dest), Path(out_dir)
    cells = _cells(dest, "a packed run (dsebench archive pack)")
    new = [p for p in cells if not (out / CELLS / p.name).exists()]
    n_samples = 0
    for p in new:
        key = p.stem
        if (dest / SCORES / f"{key}.parquet").exists():
            (out / SCORES).mkdir(parents=True, exist_ok=True)
            frame = _floats_as(pd.read_parquet(dest / SCORES / f"{key}.parquet"), np.float32, np.float64)
            atomic_write(out / SCORES / f"{key}.parquet", lambda q: frame.to_parquet(q, index=False))
        if (dest / SUMS / f"{key}.npz").exists():
            with np.load(dest / SUMS / f"{key}.npz", allow_pickle=False) as z:
                s = {k: z[k] for k in z.files}
            arrays = {}
            for k in ("e2", "x2", "dx2"):
                ref = dest / SUMS / f"{s[k + '_ref']}.npz"
                if not ref.exists():
                    raise DsebenchError(f"{dest / SUMS / (key + '.npz')}: its sums {k} ({ref.name}) are missing")
                with np.load(ref, allow_pickle=False) as z:
                    arrays[k] = z["a"].astype(np.float64)
            (out / SCORES).mkdir(parents=True, exist_ok=True)
            atomic_write(out / SCORES / f"{key}.npz", lambda q: save_npz(
                q, ids=s["ids"], kinds=s["kinds"], e2=arrays["e2"], x2=arrays["x2"], dx2=arrays["dx2"], n=s["n"]))
        n_samples += _copy(dest / SAMPLES / f"{key}.npz", out / SAMPLES / f"{key}.npz")
        _copy(p, out / CELLS / p.name)
    n_curves = sum(_copy(c, out / CURVES / c.name) for c in sorted((dest / CURVES).glob("*.csv"))) \
        if (dest / CURVES).is_dir() else 0
    return {"cells": len(new), "kept": len(cells) - len(new), "curves": n_curves, "samples": n_samples}


def _save_compressed(path, **arrays) -> None:
    _to_exact_path(path, np.savez_compressed, **arrays)  # as storage.save_npz does for np.savez


def _floats_as(frame: pd.DataFrame, old, new) -> pd.DataFrame:
    cols = [c for c in frame.columns if frame[c].dtype == old]
    return frame.astype({c: new for c in cols})
