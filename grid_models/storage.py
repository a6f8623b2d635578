"""How dsebench keeps what it computes on disk: the one home of the storage helpers that the
dataset (:mod:`.dataset`), the mismatch worlds (:mod:`.worlds`) and the ANDES world
(:mod:`.andes_world`) share, and that the harness uses for its results.

- atomic writes (a reader never sees half a file: write beside it, then rename) and the
  progress bar that can be switched off;
- manifests and file hashes: a directory whose ``manifest.json``, written last, lists the
  sha256 of every file, read back verified;
- the chunk cache of an interrupted build (finished batches, each with its sha256, under a key
  stamp) and the pool runner that keeps every finished result before it raises;
- the build lock: one process at a time builds a given directory (two runs that need one world
  would otherwise write into one ``chunks/`` folder, and the first to finish removes it under the
  other).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from concurrent.futures import FIRST_COMPLETED, wait
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import DsebenchError


class StoreCorrupt(DsebenchError):
    """A stored directory is incomplete or does not match its manifest (the message names the file)."""


# ---- atomic writes and progress -------------------------------------------------------------
def atomic_write(path, writer) -> None:
    """Call ``writer(tmp_path)`` on a temporary file in the same directory, then rename it to ``path``.

    On any error (or interrupt) the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        writer(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npz(path, **arrays) -> None:
    """np.savez to exactly ``path`` (np.savez appends .npz to a bare name)."""
    import numpy as np

    _to_exact_path(path, np.savez, **arrays)


def save_npy(path, array) -> None:
    """np.save to exactly ``path`` (np.save appends .npy to a bare name, e.g. a temporary one)."""
    import numpy as np

    _to_exact_path(path, np.save, array)


def _to_exact_path(path, save, *args, **kwargs):
    with open(path, "wb") as fh:
        save(fh, *args, **kwargs)


def progress_bar(total: int, enabled: bool = True, **kwargs):
    """tqdm(total=..., **kwargs); when not ``enabled``, tqdm's own disabled bar (update/close do nothing)."""
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, **kwargs)


# ---- file hashes and manifests ----------------------------------------------------------------
def sha256_file(path: Path) -> str:
    """The sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_verified(path, fmt: str, corrupt=None, *, verify: bool = True, kind: str = "dataset"):
    """(manifest, X) of a directory written as datasets and worlds are: ``manifest.json`` (written
    last) with the format ``fmt``, the sha256 of every file and the shape of ``X.npy``; with
    ``verify`` every file's sha256 is checked. ``X`` is memory-mapped. Anything missing or
    different raises ``corrupt`` (default :class:`StoreCorrupt`) naming the file."""
    corrupt = corrupt or StoreCorrupt
    path = Path(path)
    mpath = path / "manifest.json"
    if not mpath.exists():
        raise corrupt(f"{path}: no manifest.json (not a {kind}, or its build did not finish)")
    try:
        manifest = json.loads(mpath.read_text())
    except ValueError as exc:
        raise corrupt(f"{mpath}: not valid JSON ({exc})") from None
    if manifest.get("format") != fmt:
        raise corrupt(f"{mpath}: format {manifest.get('format')!r} is not {fmt}")
    for name, digest in manifest["files"].items():
        f = path / name
        if not f.exists():
            raise corrupt(f"{f}: missing")
        if verify and sha256_file(f) != digest:
            raise corrupt(f"{f}: content does not match its sha256 in the manifest")
    X = np.load(path / "X.npy", mmap_mode="r")
    if list(X.shape) != manifest["shape"]["X"]:
        raise corrupt(f"{path / 'X.npy'}: shape {X.shape} differs from the manifest")
    return manifest, X


def built_manifest(out: Path) -> dict:
    """The manifest of a directory built before ({} if there is none or it is unreadable)."""
    try:
        return json.loads((Path(out) / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}


# ---- the chunk cache and the pool runner --------------------------------------------------------
class Chunks:
    """Finished candidate batches on disk (npz + json with its sha256)."""

    def __init__(self, root: Path):
        self.dir = root / "chunks"
        self.dir.mkdir(parents=True, exist_ok=True)

    def _paths(self, start, stop):
        stem = f"chunk_{start:06d}_{stop:06d}"
        return self.dir / f"{stem}.npz", self.dir / f"{stem}.json"

    def load(self, start, stop):
        npz, meta = self._paths(start, stop)
        if not (npz.exists() and meta.exists()):
            return None
        try:
            info = json.loads(meta.read_text())
            if info["sha256"] != sha256_file(npz):
                return None
            with np.load(npz) as data:
                return data["X"], data["t"], info["rows"]
        except (OSError, ValueError, KeyError):
            return None  # a partial or corrupt chunk is simply rebuilt

    def save(self, start, stop, X, t, rows):
        npz, meta = self._paths(start, stop)
        atomic_write(npz, lambda p: save_npz(p, X=X, t=t))
        atomic_write(meta, lambda p: Path(p).write_text(json.dumps({"sha256": sha256_file(npz), "rows": rows})))


def run_pool(pool, fn, calls, done) -> None:
    """``fn(*args)`` for every ``args`` of ``calls`` on ``pool``, each result handed to ``done`` (which
    keeps it on disk) as it finishes. On a failure the calls not yet started are cancelled and the
    first failure raised, after every call that finished beside it was handed on: a failure must
    not lose a finished result."""
    pending = {pool.submit(fn, *args) for args in calls}
    try:
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            error = None
            for fut in finished:
                if fut.exception() is not None:
                    error = error or fut.exception()
                else:
                    done(fut.result())
            if error is not None:
                raise error
    except BaseException:
        for fut in pending:
            fut.cancel()
        raise


def keyed_chunks(out: Path, key: str) -> Chunks:
    """The finished scenarios of an interrupted build of ``key`` in ``out/chunks`` (those of another
    build, another version or dataset, are discarded)."""
    chunks = Chunks(out)
    stamp = chunks.dir / "KEY"
    if stamp.exists() and stamp.read_text().strip() != key:
        shutil.rmtree(chunks.dir)
        chunks = Chunks(out)
    if not stamp.exists():
        atomic_write(stamp, lambda p: Path(p).write_text(key))
    return chunks


# ---- the build lock ------------------------------------------------------------------------------
@contextmanager
def build_lock(out):
    """Hold the exclusive lock on building the directory ``out`` (a dataset, a world) while the block
    runs; another process that asks for it waits until it is released, then finds the directory
    built and loads it instead of building it again.

    The lock is ``flock`` on a file beside ``out`` (``.NAME.lock`` in its parent, never inside: a
    manifest lists the directory's own files), released by the kernel when the process ends, so a
    killed build leaves no stale lock. Where the platform has no ``flock`` (not POSIX) it locks
    nothing.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock (dsebench's machines are Linux)
        yield
        return
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f".{out.name}.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
