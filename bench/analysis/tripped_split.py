"""Two runs of one estimator, scenario by scenario, split by how each test fault was cleared.

    python bench/analysis/tripped_split.py NEW OLD [--estimator DAE] [--markdown FILE]

NEW and OLD are results folders (``dsebench run --out``, or ``dsebench archive unpack``) holding
cells of the same estimator label in the same worlds. For each (world, layout) they share, the
test scenarios are split into those whose fault was cleared by opening its line (the breaker
operation a ``breakers`` world tells) and those cleared without (nothing told), as the paper
dataset's scenario table says (the dataset of the realistic and paper suites). Per group: how
many scenarios NEW scores lower or higher than OLD by more than 0.1 % (a change below it is
rounding between codes), the median ratio NEW/OLD, the lost tracks of each, and per phase the
mean per-scenario ℓ2,rel of each. It was written for the DAE estimator's fault reconstruction
(``infer_fault``), which acts only on the first group: the second must not move.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from tabulate import tabulate

from dsebench.bench import runner
from dsebench.bench.metrics import LOST_RATIO

from angle_turns import cells_table, same_world

PHASES = ("fault_on", "first_second", "settled")


def scores(folder: Path, key: str) -> pd.DataFrame:
    """A cell's per-scenario table (``OUT/scores/KEY.parquet``), indexed by (scenario, phase)."""
    return pd.read_parquet(folder / runner.SCORES / f"{key}.parquet").set_index(["scenario", "phase"])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("new", type=Path)
    ap.add_argument("old", type=Path)
    ap.add_argument("--estimator", default="DAE", help="the cells' estimator label (default DAE)")
    ap.add_argument("--markdown", type=Path, help="also write the table to this file")
    args = ap.parse_args(argv)
    new, old = cells_table(args.new), cells_table(args.old)
    new, old = new[new["estimator"] == args.estimator], old[old["estimator"] == args.estimator]
    pairs = []
    for _, cell in new.sort_values("layout").iterrows():
        hit = old[same_world(old, cell)]
        if len(hit):
            pairs.append((cell, scores(args.new, cell["key"]), scores(args.old, hit["key"].iloc[0])))
    if not pairs:
        raise SystemExit(f"no {args.estimator} cell of one world and layout in both {args.new} and {args.old}")
    scenarios = runner.dataset_for({"preset": "paper"}).scenario_list()
    rows = []
    for cell, new_t, old_t in pairs:
        a, b = old_t.xs("all", level="phase"), new_t.xs("all", level="phase")
        b = b.loc[a.index]
        tripped = np.array([bool(scenarios[int(i)].trip) for i in a.index])
        ratio = (b["l2rel"] / a["l2rel"]).to_numpy()
        for name, sel in (("line opened", tripped), ("no line opened", ~tripped)):
            row = {"world": f"{cell['simulator']}, m={float(cell['mismatch']):g}, {cell['events']}",
                   "layout": cell["layout"], "faults": name,
                   "n": int(sel.sum()), "lower": int((ratio[sel] < 0.999).sum()),
                   "higher": int((ratio[sel] > 1.001).sum()),
                   "median ratio": round(float(np.median(ratio[sel])), 3) if sel.any() else float("nan"),
                   "lost old → new": f"{int((a['ratio'].to_numpy()[sel] >= LOST_RATIO).sum())} → "
                                     f"{int((b['ratio'].to_numpy()[sel] >= LOST_RATIO).sum())}"}
            ids = a.index[sel]
            for phase in PHASES:
                po, pn = old_t.xs(phase, level="phase"), new_t.xs(phase, level="phase")
                row[phase] = (f"{po.loc[po.index.intersection(ids), 'l2rel'].mean():.3f} → "
                              f"{pn.loc[pn.index.intersection(ids), 'l2rel'].mean():.3f}")
            rows.append(row)
    text = (f"`{args.new}` against `{args.old}`, the {args.estimator} cells of each world and layout in both, per "
            "test scenario (lower / higher: by more than 0.1 %; phases: mean per-scenario ℓ2,rel %, old → new):\n\n"
            + tabulate(pd.DataFrame(rows), headers="keys", tablefmt="github", showindex=False) + "\n")
    print(text)
    if args.markdown:
        args.markdown.write_text(text)


if __name__ == "__main__":
    main()
