"""Compare two results tables and gate on regressions: ``dsebench compare OLD NEW --fail-on "l2rel:+5%"``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
from tabulate import tabulate

from dsebench.grid_models.errors import DsebenchError

IDENTITY = ["estimator", "layout", "noise", "noise_model", "dropout", "simulator", "mismatch", "events", "seed"]
RULE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*:\s*\+\s*([0-9.]+)\s*(%?)\s*$")


def read_results(path) -> pd.DataFrame:
    p = Path(path)
    if p.is_dir():
        for name in ("results.parquet", "results.csv"):
            if (p / name).exists():
                p = p / name
                break
        else:
            raise DsebenchError(f"{path}: no results.parquet or results.csv in this directory")
    if not p.exists():
        raise DsebenchError(f"{path}: no such results file")
    if p.suffix == ".parquet":
        return pd.read_parquet(p)
    if p.suffix == ".csv":
        return pd.read_csv(p, keep_default_na=False, na_values=[""])
    raise DsebenchError(f"{path}: not a results table (.parquet or .csv)")


def parse_rules(text: str | None) -> list[tuple[str, float, bool]]:
    """"l2rel:+5%,latency_p50_ms:+1" -> [(metric, threshold, relative)]."""
    if not text:
        return []
    rules = []
    for part in text.split(","):
        m = RULE.match(part)
        if not m:
            raise DsebenchError(f"--fail-on {part!r}: write METRIC:+X% (relative) or METRIC:+X (absolute)")
        rules.append((m.group(1), float(m.group(2)), m.group(3) == "%"))
    return rules


def relative_change(a: float, b: float) -> float:
    """(b - a) / |a| in percent; from a = 0: 0 if b is 0 too, else +-inf with the sign of b."""
    if a:
        return (b - a) / abs(a) * 100
    return 0.0 if b == a else float(np.copysign(np.inf, b - a))


def _point(idx) -> str:
    """A cell's sweep point in words: the noise, and the other axes where they are not the default."""
    _, _, noise, noise_model, dropout, simulator, mismatch, events, seed = idx
    parts = [noise_model] if noise_model else []
    parts += [f"α={noise:g}"] if noise or not noise_model else []
    parts += [f"dropout {dropout:g}"] if dropout else []
    parts += [f"simulator {simulator}"] if simulator != "dsebench" else []
    parts += [f"mismatch {mismatch:g}"] if mismatch else []
    parts += [f"events {events}"] if events != "oracle" else []
    return ", ".join(parts + [f"seed {seed}"])


def compare(old: pd.DataFrame, new: pd.DataFrame, rules) -> tuple[str, list[str]]:
    """A markdown table of the changes and the list of violated rules (empty: no regression)."""
    metrics = [r[0] for r in rules] or ["l2rel"]
    for m in metrics:
        for name, df in (("OLD", old), ("NEW", new)):
            if m not in df.columns:
                raise DsebenchError(f"metric {m!r} is not a column of the {name} results")
    from .leaderboard import normalise

    old, new = normalise(old), normalise(new)
    o = old[old["status"] == "ok"].set_index(IDENTITY)
    n = new[new["status"] == "ok"].set_index(IDENTITY)
    common = o.index.intersection(n.index)
    rows, violations = [], []
    for idx in common:
        row = [idx[0], idx[1], _point(idx)]
        for m in metrics:
            a, b = float(o.loc[idx, m]), float(n.loc[idx, m])
            row += [f"{a:.4g}", f"{b:.4g}", f"{relative_change(a, b):+.1f} %"]
        rows.append(row)
    for metric, thr, relative in rules:
        for idx in common:
            a, b = float(o.loc[idx, metric]), float(n.loc[idx, metric])
            change = relative_change(a, b) if relative else b - a
            if change > thr:
                violations.append(f"{metric} of {idx[0]} on {idx[1]} ({_point(idx)}) rose by "
                                  f"{change:.2f}{' %' if relative else ''} ({a:.4g} -> {b:.4g}), above +{thr:g}"
                                  f"{' %' if relative else ''}")
    missing = o.index.difference(n.index)
    for idx in missing:
        violations.append(f"cell {idx[0]} on {idx[1]} ({_point(idx)}) is missing or failed in NEW")
    headers = ["estimator", "layout", "point"] + [h for m in metrics for h in (f"{m} old", f"{m} new", "change")]
    return tabulate(rows, headers=headers, tablefmt="github"), violations if rules else []
