"""Write files so that a reader never sees half of one: write beside it, then rename."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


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
