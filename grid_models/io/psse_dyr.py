"""Reader and writer of PSS/E dynamic data (DYR) files.

A record is ``IBUS 'MODEL' ID  p1 p2 ... /``; it may span several lines and
ends at the ``/``. The parameters of each supported model, in DYR order, are
declared in :mod:`dsebench.grid_models.model_specs` (machines) and :mod:`dsebench.grid_models.controllers`
(exciters, governors), listed by :mod:`dsebench.grid_models.dyr_models`.
"""

from __future__ import annotations

from pathlib import Path

from ..case import DynamicRecord
from ..dyr_models import MODELS
from ..model_specs import check_params
from ..errors import CaseFormatError
from ._tokens import split_fields, to_float, to_int, unquote


def _records(path: Path):
    """Yield (first line number, text) of each '/'-terminated record; '@' comment lines are skipped."""
    buf: list[str] = []
    start = None
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith(("@", "//", "#")):
            continue
        if start is None:
            start = lineno
        quoted = False
        for k, ch in enumerate(line):
            if ch == "'":
                quoted = not quoted
            elif ch == "/" and not quoted:
                buf.append(line[:k])
                yield start, " ".join(buf)
                buf, start = [], None
                break
        else:
            buf.append(line)
    if buf and " ".join(buf).strip():
        raise CaseFormatError(path, start, "record is not terminated by '/'")


def read_dyr(path) -> list[DynamicRecord]:
    path = Path(path)
    records = []
    for lineno, text in _records(path):
        f = split_fields(text.replace(",", " "))
        if len(f) < 3:
            raise CaseFormatError(path, lineno, "a record needs IBUS 'MODEL' ID and parameters")
        bus = to_int(path, lineno, "dynamic record", "IBUS", f[0])
        model = unquote(f[1]).strip().upper()
        if model not in MODELS:
            raise CaseFormatError(path, lineno, f"unsupported dynamic model '{model}' "
                                  f"(supported: {', '.join(MODELS)})", "MODEL")
        spec = MODELS[model]
        mid = unquote(f[2]).strip() or "1"
        values = f[3:]
        if len(values) != spec.n_fields:
            raise CaseFormatError(path, lineno, f"{model} record for bus {bus} has {len(values)} parameters, "
                                  f"needs {spec.n_fields} ({' '.join(p.name for p in spec.all_params)})")
        params = {}
        for p, v in zip(spec.all_params, values):
            params[p.name] = (to_int if p.check == "int" else to_float)(path, lineno, f"{model} record", p.name, v)
        problem = check_params(spec, params)
        if problem:
            raise CaseFormatError(path, lineno, f"bus {bus}: {problem}")
        records.append(DynamicRecord(model, bus, mid, params, source=f"{path}:{lineno}"))
    return records


def write_dyr(records, path, comments: dict | None = None) -> Path:
    """Write records as DYR; ``comments`` maps (bus, id) to a line written before that generator's records."""
    path = Path(path)
    out = []
    done = set()
    for rec in records:
        key = (rec.bus, rec.id)
        spec = MODELS[rec.model]
        vals = " ".join(
            str(int(rec.params[p.name])) if p.check == "int" else f"{rec.params[p.name]:.6g}" for p in spec.all_params
        )
        line = f"{rec.bus:6d} '{rec.model}' {rec.id:>2s}  {vals} /"
        if comments and key in comments and key not in done:
            line += f" {comments[key]}"  # PSS/E ignores what follows the '/'
            done.add(key)
        out.append(line)
    path.write_text("\n".join(out) + "\n")
    return path
