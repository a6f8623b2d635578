"""Which pooled scores does one angle a turn off decide?

An angle is defined modulo 360 degrees, and the dataset reports continuous ones. An estimate that
ends a turn off (an unmeasured bus's angle that went round the other way through a fault, a rotor
estimate that slipped a pole) is physically right afterwards but 360 degrees off for the rest of
the record. In the paper's pooled ℓ2,rel (per variable over every sample of every scenario, then
the mean over the 177 variables) one such angle in one scenario can outweigh the rest of a cell's
error. This reads a results folder's per-scenario sums (``OUT/scores/KEY.npz``) and lists, per
cell, the scenarios with an angle (θ or δ) whose RMS error exceeds ``--threshold`` degrees (90 by
default: a quarter turn, beyond any estimate that tracks), with the cell's pooled ℓ2,rel, the same
pool without those scenarios, and the ``linear`` row of the same world and layout over the same two
sets of scenarios, so that a reader sees whether the ranking rests on them.

    python bench/analysis/angle_turns.py DIR [--estimators dae,ekf,ukf] [--markdown FILE]

DIR is a results folder (``dsebench run --out DIR`` or ``dsebench archive unpack``). Nothing is
recomputed: the numbers are the cells' own sums (docs/kalman.md, "Angles a turn off").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
from tabulate import tabulate

from dsebench.bench.metrics import pooled
from dsebench.bench.runner import read_scenario_sums

ANGLE_KINDS = ("theta", "delta")
WORLD = ["mismatch", "events", "simulator", "noise", "noise_model", "dropout", "seed"]


def flagged(sums: dict, threshold_deg: float) -> dict:
    """Scenario id -> the number of its angle variables whose RMS error exceeds the threshold."""
    kinds = np.asarray(sums["kinds"])
    rms = np.sqrt(sums["e2"] / np.maximum(np.asarray(sums["n"], dtype=float)[:, None], 1.0))
    hit = (rms > threshold_deg) & np.isin(kinds, ANGLE_KINDS)[None, :]
    return {int(sums["ids"][i]): int(hit[i].sum()) for i in np.flatnonzero(hit.any(axis=1))}


def pool_without(sums: dict, drop) -> float:
    keep = np.flatnonzero(~np.isin(np.asarray(sums["ids"]), list(drop)))
    return pooled(sums, list(sums["kinds"]), index=keep)["l2rel"]


def cells_table(results_dir: Path) -> pd.DataFrame:
    """Every finished cell of the folder (``OUT/cells/*.json``: all runs' cells, where a run's
    ``results.parquet`` lists only its own), one row each."""
    cells = [json.loads(p.read_text()) for p in sorted((results_dir / "cells").glob("*.json"))]
    df = pd.DataFrame([c for c in cells if not c.get("error")])
    if df.empty:
        raise SystemExit(f"{results_dir}: no finished cells in {results_dir / 'cells'}")
    for k in WORLD:
        if k not in df:
            df[k] = np.nan
    return df


def same_world(df: pd.DataFrame, cell) -> np.ndarray:
    """Which rows of ``df`` (:func:`cells_table`) are of ``cell``'s world and layout."""
    same = np.ones(len(df), bool)
    for k in WORLD + ["layout"]:
        numeric = pd.api.types.is_numeric_dtype(df[k])
        same &= np.isclose(df[k].to_numpy(float), float(cell[k])) if numeric else (df[k] == cell[k]).to_numpy()
    return same


def rows(results_dir: Path, estimators, threshold_deg: float) -> list[list]:
    df = cells_table(results_dir)
    out = []
    for _, cell in df[df["estimator_name"].isin(estimators)].iterrows():
        sums = read_scenario_sums(results_dir, cell["key"])
        if sums is None:
            continue
        hits = flagged(sums, threshold_deg)
        if not hits:
            continue
        lin = df[same_world(df, cell) & (df["estimator_name"] == "linear").to_numpy()]
        lin_sums = read_scenario_sums(results_dir, lin["key"].iloc[0]) if len(lin) else None
        world = f"m={float(cell['mismatch']):g}, {cell['events']}, {cell['simulator']}"
        out.append([cell["estimator"], world, cell["layout"],
                    ", ".join(f"{s} ({n})" for s, n in sorted(hits.items())),
                    pooled(sums, list(sums["kinds"]))["l2rel"], pool_without(sums, hits),
                    np.nan if lin_sums is None else pooled(lin_sums, list(lin_sums["kinds"]))["l2rel"],
                    np.nan if lin_sums is None else pool_without(lin_sums, hits)])
    return sorted(out, key=lambda r: (r[0], r[1], r[2]))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, help="a results folder (dsebench run --out, or archive unpack)")
    ap.add_argument("--estimators", default="dae,ekf,ukf", help="estimator names (default dae,ekf,ukf)")
    ap.add_argument("--threshold", type=float, default=90.0, help="RMS angle error that flags, degrees")
    ap.add_argument("--markdown", type=Path, help="also write the table to this file")
    args = ap.parse_args(argv)
    if not (args.results / "cells").is_dir():
        raise SystemExit(f"{args.results}: no cells/ folder (give a results folder of dsebench run --out, "
                         "or one that dsebench archive unpack wrote)")
    table = rows(args.results, args.estimators.split(","), args.threshold)
    head = ["estimator", "world", "layout", "scenarios (angles flagged)", "pooled ℓ2,rel %",
            "without them", "linear, pooled", "linear, without them"]
    text = (f"Cells of `{args.results}` with an angle over {args.threshold:g}° RMS error in a scenario "
            f"({len(table)} cells):\n\n" + tabulate(table, headers=head, tablefmt="github", floatfmt=".3f"))
    print(text)
    if args.markdown:
        args.markdown.write_text(text + "\n")


if __name__ == "__main__":
    main()
