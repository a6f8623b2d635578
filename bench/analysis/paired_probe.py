"""New cells against a board's cells of the same worlds, paired by scenario.

A probe runs some cells of a suite at a newer code into a folder of its own (``dsebench run SUITE
--out NEW --only ...``) while the board's cells stay at the code they ran at (``dsebench archive
unpack runs/SUITE --out BOARD``). Both score the same test scenarios of the same worlds (the
dataset, the worlds and the PMU noise draws are keyed by their content, not by the code), so each
new cell can be set beside the board's rows of its world and layout:

    python bench/analysis/paired_probe.py NEW BOARD [--against ekf,ukf,dae,linear] [--markdown FILE]

For each new cell: its pooled ℓ2,rel with the 95 % bootstrap interval over scenarios
(``stats.pooled_interval``), its lost tracks and divergences; for each board row named by
``--against`` (estimator names; ``dae`` is the board's own DAE row, at its older code): that row's
pooled ℓ2,rel, the per-scenario median ratio new/row, wins of n and the Wilcoxon p, Holm-corrected
over every comparison printed (``stats.compare``, ``stats.holm``). Nothing is recomputed: the
numbers are the cells' own per-scenario sums. A probe is not a board: its cells ran at another
code than the board's, and it says so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tabulate import tabulate

from dsebench.bench.metrics import pooled
from dsebench.bench.runner import read_scenario_sums
from dsebench.bench.stats import compare, holm, pooled_interval

from angle_turns import cells_table, same_world


def _per_scenario(sums: dict) -> dict:
    """Scenario id -> its own ℓ2,rel (the pool of that scenario alone: one pool per row of the index)."""
    own = pooled(sums, list(sums["kinds"]), index=np.arange(len(sums["ids"]))[:, None])["l2rel"]
    return {int(s): float(v) for s, v in zip(sums["ids"], own)}


def rows(new_dir: Path, board_dir: Path, against) -> list[list]:
    new, board = cells_table(new_dir), cells_table(board_dir)
    out, ps = [], []
    for _, cell in new.iterrows():
        if cell.get("estimator_name") in ("svd_floor", "sim_gap"):
            continue
        sums = read_scenario_sums(new_dir, cell["key"])
        if sums is None:
            continue
        kinds = list(sums["kinds"])
        mean = pooled(sums, kinds)["l2rel"]
        low, high = pooled_interval(sums, kinds)
        mine = _per_scenario(sums)
        world = f"m={float(cell['mismatch']):g}, {cell['events']}, {cell['simulator']}"
        head = [cell["estimator"], world, cell["layout"], f"{mean:.3f} [{low:.3f}, {high:.3f}]",
                f"{int(cell.get('lost_track', 0) or 0)} / {int(cell.get('diverged', 0) or 0)}"]
        same = same_world(board, cell)
        for name in against:
            hit = board[same & (board["estimator_name"] == name).to_numpy()]
            if not len(hit):
                continue
            other = read_scenario_sums(board_dir, hit["key"].iloc[0])
            theirs = _per_scenario(other)
            ids = sorted(set(mine) & set(theirs))
            c = compare([mine[i] for i in ids], [theirs[i] for i in ids])
            out.append(head + [hit["estimator"].iloc[0], f"{pooled(other, list(other['kinds']))['l2rel']:.3f}",
                               f"{c['ratio']:.3f} [{c['ratio_low']:.3f}, {c['ratio_high']:.3f}]",
                               f"{c['wins']} / {c['n']}", c["p"]])
            ps.append(c["p"])
    for r, p in zip(out, holm(ps)):
        r[-1] = f"{r[-1]:.2g} ({p:.2g})"
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("new", type=Path, help="the probe's results folder (dsebench run --out)")
    ap.add_argument("board", type=Path, help="the board's results folder (dsebench archive unpack)")
    ap.add_argument("--against", default="ekf,ukf,dae,linear", help="the board's estimator names to pair with")
    ap.add_argument("--markdown", type=Path, help="also write the table to this file")
    args = ap.parse_args(argv)
    for d in (args.new, args.board):
        if not (d / "cells").is_dir():
            raise SystemExit(f"{d}: no cells/ folder (give a results folder of dsebench run --out, "
                             "or one that dsebench archive unpack wrote)")
    table = rows(args.new, args.board, args.against.split(","))
    head = ["probe row", "world", "layout", "ℓ2,rel % [95 %]", "lost / diverged", "board row",
            "its ℓ2,rel %", "median ratio [95 %]", "lower in", "Wilcoxon p (Holm)"]
    text = (f"Cells of `{args.new}` against the rows of `{args.board}` in their world and layout, "
            f"paired by scenario:\n\n" + tabulate(table, headers=head, tablefmt="github"))
    print(text)
    if args.markdown:
        args.markdown.write_text(text + "\n")


if __name__ == "__main__":
    main()
