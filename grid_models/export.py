"""Export a case as a PSS/E v33 RAW + DYR pair, written atomically."""

from __future__ import annotations

from pathlib import Path

from .storage import atomic_write
from .case import GridCase
from .io import write_dyr, write_raw


def export_psse(case: GridCase, out_dir, stem: str | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.raw`` and ``<stem>.dyr`` into ``out_dir`` (created if needed); return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or case.name
    raw, dyr = out / f"{stem}.raw", out / f"{stem}.dyr"
    names = {(g.bus, g.id): f"{g.name} {g.mbase_mva:g} MVA" for g in case.generators}
    atomic_write(raw, lambda p: write_raw(case, p))
    atomic_write(dyr, lambda p: write_dyr(case.dynamics, p, comments=names))
    return raw, dyr
