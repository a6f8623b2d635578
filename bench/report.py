"""Leaderboard and plots from a results directory (used by ``run`` and ``report``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dsebench.grid_models.storage import atomic_write
from dsebench.grid_models.errors import DsebenchError

from . import plots
from .compare import read_results
from .evidence import gather
from .leaderboard import normalise, render, render_detail
from .runner import FLOOR_NAME, SIM_GAP_NAME, read_curves

#: where boards go by default: leaderboards/ of the working folder, as results/ is (from the
#: project root, its committed boards; elsewhere, a user's own folder, never the installed package)
LEADERBOARDS = Path("leaderboards")


RUN_COMMAND = "run_command.txt"  # beside the results: the command that produced them

#: options of ``dsebench run`` / ``report`` that name this machine's folders or how it printed, not
#: what was computed: a board's Reproduce line leaves them out (with their values)
_LOCAL_OPTIONS = {"--out": True, "--leaderboards": True, "--scheduler": True, "--resume": False, "--json": False}


def _drop_options(words: list[str], options: dict[str, bool]) -> list[str]:
    """``words`` without the options named in ``options`` (True: the option takes a value, given
    as the next word or after ``=``)."""
    kept, skip = [], False
    for w in words:
        if skip:
            skip = False
            continue
        name = w.split("=", 1)[0]
        if name in options:
            skip = options[name] and "=" not in w
            continue
        kept.append(w)
    return kept


def portable_command(command: str) -> str:
    """``command`` as a reader reruns it elsewhere: without the folders it wrote to (``--out``,
    ``--leaderboards``), a Dask scheduler's address, ``--resume`` or ``--json``, which change
    where results go and how progress prints, never the numbers. An absolute results folder given to
    ``dsebench report`` becomes ``RESULTS``. Suite, ``-j``, ``--only`` and ``--executor`` stay."""
    import shlex

    try:
        words = shlex.split(command)
    except ValueError:  # an unbalanced quote: keep it as it was recorded
        return command
    kept = _drop_options(words, _LOCAL_OPTIONS)
    if kept[:2] == ["dsebench", "report"]:
        kept = [("RESULTS" if Path(w).is_absolute() else w) if not w.startswith("-") else w for w in kept]
    return " ".join(shlex.quote(w) for w in kept)


def whole_suite_command(command: str) -> str:
    """The recorded ``dsebench run`` ``command`` without ``--only`` or ``--plan``: what reproduces a
    board collected from the cells of several runs (``dsebench report --collect``), where the
    recorded command is only the last piece's."""
    import shlex

    try:
        words = shlex.split(command)
    except ValueError:
        return command
    return " ".join(shlex.quote(w) for w in _drop_options(words, {"--only": True, "--plan": False}))


def write_report(results_dir, suite_name: str, command: str, out_dir=None) -> Path:
    """Leaderboard and plots of the results in ``results_dir``. ``command`` is the command line
    that called this: a ``dsebench run`` is recorded beside the results, so that a leaderboard
    rebuilt later by ``dsebench report`` still names the run that reproduces its numbers."""
    results_dir = Path(results_dir)
    df = _in_suite_order(_one_reference_per_point(read_results(results_dir)), suite_name)
    cells = df[df["estimator_name"] != "svd_floor"] if "estimator_name" in df.columns else df
    if not (cells["status"] == "ok").any():  # nothing to rank: say why instead of an empty board
        errors = df.loc[df["status"] == "error", "error"]
        why = f"; first error: {errors.iloc[0]}" if len(errors) else ""
        raise DsebenchError(f"{results_dir}: none of the {len(cells)} cells succeeded, so no leaderboard was "
                            f"written (the cells' results are kept there){why}")
    record = results_dir / RUN_COMMAND
    rebuilt_by = None
    if command.startswith("dsebench run "):
        atomic_write(record, lambda p: Path(p).write_text(command + "\n"))
    else:
        command, rebuilt_by = (record.read_text().strip() if record.exists() else f"dsebench run {suite_name}",
                               command)
    out = Path(out_dir) if out_dir else LEADERBOARDS
    out.mkdir(parents=True, exist_ok=True)
    evidence = gather(df, results_dir)  # intervals and paired tests (None for results without per-scenario scores)
    if evidence is not None:
        df = df.copy()
        ci = df["key"].map(lambda k: evidence.interval(k) if isinstance(k, str) else None)
        df["l2rel_low"] = [c[0] if c else np.nan for c in ci]
        df["l2rel_high"] = [c[1] if c else np.nan for c in ci]
    scores_path = results_dir / "scores.parquet"
    scores = pd.read_parquet(scores_path) if scores_path.exists() else None
    curves = read_curves(results_dir, df)
    made = []
    variables = _variable_names(df)
    for name, fn in (("error-vs-pmus", lambda p: plots.error_vs_pmus(df, p)),
                     ("distribution", lambda p: plots.distribution(df, scores, p)),
                     ("heatmap", lambda p: plots.heatmap(df, p)),
                     ("reconstruction", lambda p: plots.reconstruction(df, results_dir, variables, p)),
                     ("learning-curves", lambda p: plots.learning_curves(curves, p))):
        path = out / f"{suite_name}-{name}.png"
        if fn(path) is not None:
            made.append(path.name)
    md, detail = out / f"{suite_name}.md", out / f"{suite_name}-detail.md"
    if rebuilt_by and "--collect" in rebuilt_by.split():  # cells of several runs: the whole suite reproduces them
        command = whole_suite_command(command)
    command, rebuilt_by = portable_command(command), rebuilt_by and portable_command(rebuilt_by)
    text = render(df, suite_name, command, made, rebuilt_by=rebuilt_by, evidence=evidence, detail=detail.name,
                  missing=missing_cells(df, suite_name))
    atomic_write(detail, lambda p: Path(p).write_text(render_detail(df, suite_name, command, made, rebuilt_by,
                                                                    board=md.name)))
    atomic_write(md, lambda p: Path(p).write_text(text))
    return md


REFERENCE_NAMES = (FLOOR_NAME, SIM_GAP_NAME)  # rows that are references, not estimators
#: what names a cell of a suite in its results (``Cell.identity``, less what every cell of a suite shares)
CELL_IDENTITY = ["estimator", "layout", "noise", "noise_model", "dropout", "simulator", "mismatch", "events", "seed"]
#: what makes two rows one: a reference row written again under another key is the same row
SWEEP_POINT = [*CELL_IDENTITY, "dataset_hash"]


def _one_reference_per_point(df: pd.DataFrame) -> pd.DataFrame:
    """One SVD floor and sim-to-sim gap row per sweep point. They depend only on the world's test
    states and the training split, but their keys name the whole package's code version, so a
    results folder that pieces run with other code added to (``docs/suites.md``, "Running a long
    board across sessions") holds one per version. Rows that agree are one; rows that disagree are
    kept, and the board refuses them as cells of different runs (``bench/evidence.py``)."""
    if "estimator_name" not in df.columns or "l2rel" not in df.columns:
        return df
    ref = df["estimator_name"].isin(REFERENCE_NAMES)
    cols = [c for c in SWEEP_POINT if c in df.columns]
    if not ref.any():
        return df
    part = df[ref]
    spread = part.groupby(cols, dropna=False)["l2rel"].transform(lambda v: float(np.ptp(v.to_numpy(float))))
    agree = np.isclose(spread, 0.0, rtol=0, atol=1e-12)
    dup = part.duplicated(cols, keep="first") & agree
    return df.drop(index=part.index[dup]).reset_index(drop=True)


def _identity(values) -> tuple:
    return tuple(round(float(v), 9) if isinstance(v, (float, np.floating)) else v for v in values)


def missing_cells(df: pd.DataFrame, suite_name: str) -> pd.DataFrame | None:
    """The shipped suite's cells that ``df`` does not hold (a board of a run not yet finished, e.g.
    one run in pieces across sessions): one row per cell with ``CELL_IDENTITY`` and ``world`` (as
    ``--only`` and ``--plan`` name it), empty when every cell is there; None for a suite that is
    not shipped (a user's file: its cells are not known here). Compared by what the cells are, not
    by their keys, so a board rebuilt where the dataset is not cached still says it."""
    from .plan import world_label
    from .suite import load_suite, shipped_suites

    if suite_name not in shipped_suites() or not set(CELL_IDENTITY) <= set(df.columns):
        return None
    try:
        cells = load_suite(suite_name).cells()
    except DsebenchError:
        return None
    df = normalise(df)
    have = {_identity(r) for r in df[CELL_IDENTITY].itertuples(index=False)}
    rows = []
    for c in cells:
        ident = c.identity()
        if _identity(ident[k] for k in CELL_IDENTITY) not in have:
            rows.append({**{k: ident[k] for k in CELL_IDENTITY}, "world": world_label(c)})
    return pd.DataFrame(rows, columns=[*CELL_IDENTITY, "world"]).assign(n_cells=len(cells))


def _in_suite_order(df: pd.DataFrame, suite_name: str) -> pd.DataFrame:
    """Rows in the order the suite lists its estimators (a board rebuilt from the cells of several
    runs would otherwise list them in the order their files sort); floors and unknown labels last."""
    from .suite import load_suite, shipped_suites

    if suite_name not in shipped_suites():
        return df
    try:
        labels = [e.label for e in load_suite(suite_name).estimators]
    except DsebenchError:
        return df
    rank = df["estimator"].map({lab: i for i, lab in enumerate(labels)}).fillna(len(labels))
    return df.assign(_rank=rank).sort_values("_rank", kind="stable").drop(columns="_rank").reset_index(drop=True)


def _variable_names(df: pd.DataFrame):
    from dsebench.grid_models.dynamics import GridModel
    from dsebench.grid_models.io import load_case
    from dsebench.grid_models.simulate import variable_table

    return [v["name"] for v in variable_table(GridModel(load_case("ieee39")))]
