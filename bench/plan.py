"""What a suite's run in a results folder has done, what is left and what the rest will cost
(``dsebench run SUITE --out DIR --plan``). Nothing is run: a board that takes tens of CPU hours is
run in pieces across sessions (``--only``, ``--resume`` into one ``--out``), and this says where
it stands.

A cell is done when ``OUT/cells/KEY.json`` exists for the key the run would give it now (the same
key ``run_suite`` computes: its content and the code it runs, ``runner.cell_code_version``).
Unit costs are read off the done cells, one core each (a ``-j 2`` run halves the wall time):

- scoring: the median ``estimate_s`` of the estimator's done cells at that layout, else at any
  layout;
- fitting: the median ``fit_s`` of the estimator's done fit points (one per layout, noise,
  dropout and seed; every world of a fit point shares its fit). A fit point counts as fitted when
  one of its cells is done; its saved fit in ``OUT/fits`` is what the run reuses.

An estimator with no done cell has no unit cost ("?"), nor has the simulation of a world's test
scenarios that no done cell needed yet (a few minutes a world: ``docs/protocol.md``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from dsebench import numerics
from dsebench.grid_models.errors import DsebenchError

from . import runner
from .suite import Suite


def world_label(cell) -> str:
    """The world a cell is scored in, as ``--only`` names it: ``m0.05 breakers``, ``andes oracle``."""
    if cell.simulator != "dsebench":
        return f"{cell.simulator} {cell.events}"
    return f"m{cell.mismatch:g} {cell.events}"


def plan(suite: Suite, out_dir, only: str | None = None) -> pd.DataFrame:
    """One row per cell of the suite (or of the ``only`` selection): its estimator, layout, seed,
    world, fit point, whether it is done, and its CPU seconds (spent if done, else estimated, NaN
    where no done cell gives a unit cost; ``fit_s_left`` is charged to one cell per unfitted fit
    point)."""
    from dsebench.grid_models.io import load_case

    cells = runner.select(suite.cells(), only)
    ds = runner.dataset_for(suite.dataset)
    case = load_case(ds.manifest["spec"]["case"])
    h = ds.manifest["content_hash"]
    cells_dir = Path(out_dir) / "cells"
    rows = []
    for c in cells:
        key = c.key(h, runner.cell_code_version(c, case), suite.evaluation)
        path = cells_dir / f"{key}.json"
        done = json.loads(path.read_text()) if path.exists() else None
        rows.append({"estimator": c.estimator.label, "layout": c.layout, "seed": c.seed, "world": world_label(c),
                     "fit_point": c.fit_key(h, ""), "key": key, "done": done is not None,
                     "status": done.get("status") if done else None,
                     "estimate_s": _num(done, "estimate_s"), "fit_s": _num(done, "fit_s")})
    df = pd.DataFrame(rows)
    df.attrs["dataset_hash"] = h
    df.attrs["other_datasets"] = other_datasets(cells_dir, h)
    # a fit point's fit is spent once, whichever of its worlds' cells are done
    first = df["done"] & ~df[df["done"]].duplicated(["estimator", "fit_point"]).reindex(df.index, fill_value=True)
    df["fit_s_spent"] = np.where(first, df["fit_s"].fillna(0.0), 0.0)
    return _estimate(df)


def other_datasets(cells_dir, dataset_hash: str) -> list[dict]:
    """The cells in ``cells_dir`` computed on another dataset than ``dataset_hash``, per dataset:
    its hash, how many cells, the CPUs and float64 code paths (``env_numerics``) they ran on. A run
    here reuses none of them: most often the dataset was built on another machine kind, whose numpy
    or OpenBLAS took other code paths (``dsebench/numerics.py``)."""
    groups: dict[str, dict] = {}
    for f in sorted(Path(cells_dir).glob("*.json")) if Path(cells_dir).is_dir() else []:
        try:
            row = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        other = row.get("dataset_hash")
        if not other or other == dataset_hash:
            continue
        g = groups.setdefault(other, {"dataset_hash": other, "cells": 0, "cpus": set(), "numerics": set()})
        g["cells"] += 1
        g["cpus"].add(str(row.get("env_cpu", "?")))
        g["numerics"].add(str(row.get("env_numerics", "not recorded")))
    return [{**g, "cpus": sorted(g["cpus"]), "numerics": sorted(g["numerics"])} for g in groups.values()]


def _num(row, name) -> float:
    v = row.get(name) if row else None
    return float(v) if isinstance(v, (int, float)) and np.isfinite(v) else np.nan


def _estimate(df: pd.DataFrame) -> pd.DataFrame:
    done = df[df["done"]]
    by_layout = done.groupby(["estimator", "layout"])["estimate_s"].median()
    by_est = done.groupby("estimator")["estimate_s"].median()
    fits = done.groupby(["estimator", "fit_point"])["fit_s"].first()  # one fit per fit point
    fit_cost = fits.groupby(level=0).median()
    fitted = set(fits.index)
    score_left, fit_left, charged = [], [], set()
    for r in df.itertuples():
        if r.done:
            score_left.append(0.0)
            fit_left.append(0.0)
            continue
        score_left.append(by_layout.get((r.estimator, r.layout), by_est.get(r.estimator, np.nan)))
        point = (r.estimator, r.fit_point)
        if point in fitted or point in charged:
            fit_left.append(0.0)
        else:
            charged.add(point)
            fit_left.append(fit_cost.get(r.estimator, np.nan))
    return df.assign(estimate_s_left=score_left, fit_s_left=fit_left)


def summary(df: pd.DataFrame, by: str = "estimator") -> pd.DataFrame:
    """Per estimator (or per ``by="world"``): cells done of all, fit points fitted of all, CPU hours
    spent and left (NaN where a cell left has no unit cost)."""
    out = []
    for name, part in df.groupby(by, sort=False):
        fitted = part[part["done"]].drop_duplicates(["estimator", "fit_point"])
        spent = part["fit_s_spent"].sum() + part["estimate_s"].fillna(0).sum()
        unknown = part.loc[~part["done"], ["estimate_s_left", "fit_s_left"]].isna().any(axis=None)
        left = np.nansum(part[["estimate_s_left", "fit_s_left"]].to_numpy()) / 3600
        row = {by: name, "cells done": f"{int(part['done'].sum())} / {len(part)}"}
        if by == "estimator":
            row["fits done"] = f"{len(fitted)} / {part['fit_point'].nunique()}"
        out.append({**row, "CPU h spent": spent / 3600, "CPU h left": np.nan if unknown else left})
    return pd.DataFrame(out)


def render(df: pd.DataFrame, suite_name: str, out_dir) -> str:
    """The summary as a table, with the totals and the wall time at ``-j 2``."""
    from tabulate import tabulate

    s = summary(df)
    left = s["CPU h left"]
    known = left.dropna().sum()
    # tabulate's missingval stands for None only: a NaN (no unit cost) is made None to print as "?"
    table = lambda t: tabulate(t.astype(object).where(t.notna(), None), headers="keys",  # noqa: E731
                               tablefmt="github", showindex=False, floatfmt=".2f", missingval="?")
    lines = [f"{suite_name} in {out_dir}: {int(df['done'].sum())} of {len(df)} cells done",
             table(s), "By world (each fit counted once: in the first of its worlds, in the suite's order, that is "
             "done, else in the first that is left):",
             table(summary(df, by="world")),
             f"CPU hours left: {known:.1f}" + (" (plus the estimators marked ?, which have no done cell to "
                                               "time)" if left.isna().any() else "")
             + f"; about {known / 2:.1f} h on 2 cores with -j 2. Unit costs are the done cells' medians "
               "(`dsebench.bench.plan`); the simulation of worlds not yet built is not counted."]
    for g in df.attrs.get("other_datasets", []):
        lines.append(f"Not reused: {g['cells']} cell{'s' if g['cells'] != 1 else ''} in {out_dir} were computed on another dataset (content hash "
                     f"{g['dataset_hash'][:12]}…, on {', '.join(g['cpus'])}; numerics {', '.join(g['numerics'])}) "
                     f"than this machine builds ({df.attrs['dataset_hash'][:12]}…; numerics {numerics.label()}). "
                     "Continue them on a machine that builds their dataset (docs/suites.md, \"The same bytes on "
                     "every machine kind\").")
    return "\n\n".join(lines)


def check_out_dir(out_dir) -> None:
    if not Path(out_dir).is_dir():
        raise DsebenchError(f"--plan: results folder {out_dir} does not exist (nothing has run there yet; "
                            "give the --out of the run)")
