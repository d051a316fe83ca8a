"""Compares one method's runs in two study folders: the same method before and after a change of its recipe.

    python scripts/compare_studies.py docs/results/study_mujoco_scaling docs/results/study_mujoco
    python scripts/compare_studies.py BEFORE AFTER method=PPO columns=train_return,sampled_return,return_mean

Reads each folder's ``eval.csv`` and, on every task (``condition``) both hold runs of ``method``
on, compares AFTER's runs with BEFORE's on each of ``columns`` (higher is better): the mean ± std
of each side (run count in brackets), the difference of means with its 95 % bootstrap interval
(runs resampled within each side, 2,000 replications, seed 0), P(AFTER better) with its interval,
and Welch's and the permutation test's p-values, Holm-adjusted over every task and column
printed (one family), with the study reports' verdict (*resolved*: both adjusted p below 0.05).
The two folders' runs are different runs (their own seeds and configs): this is an unpaired
comparison, as the study reports make between methods.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from torchrl_srpo.studies.folder import EVAL_FILE, read_eval
from torchrl_srpo.studies.statistics import adjust_comparisons, compare, permutation_resamples
from torchrl_srpo.training.config import ConfigError, parse_options

DEFAULTS = {"method": "PPO", "columns": "train_return,sampled_return,return_mean", "reps": 2000}


def _scores(folder: Path, method: str, column: str) -> dict[str, list[float]]:
    """Per task, the finite ``column`` values of ``method``'s runs in ``folder``'s ``eval.csv``."""
    path = folder / EVAL_FILE
    if not path.is_file():
        raise ConfigError(f"'{path}' does not exist (a study folder holds its eval.csv at its top)")
    rows = [row for row in read_eval(path)[0] if row["method"] == method]
    if not rows:
        raise ConfigError(f"'{path}' holds no runs of method '{method}'")
    if column not in rows[0]:
        return {}  # a study scored before the column existed: the column is left out, and said so
    out: dict[str, list[float]] = {}
    for row in rows:
        if row[column] not in (None, "") and np.isfinite(float(row[column])):
            out.setdefault(str(row["condition"]), []).append(float(row[column]))
    return out


def _difference_interval(after: np.ndarray, before: np.ndarray, reps: int) -> tuple[float, float]:
    """95 % bootstrap interval of ``mean(after) - mean(before)``, each side resampled on its own."""
    rng = np.random.default_rng(0)
    a = after[rng.integers(0, len(after), (reps, len(after)))].mean(1)
    b = before[rng.integers(0, len(before), (reps, len(before)))].mean(1)
    return tuple(np.quantile(a - b, [0.025, 0.975]).tolist())


def comparison_lines(before: Path, after: Path, method: str = "PPO",
                     columns: tuple[str, ...] = ("train_return", "sampled_return", "return_mean"),
                     reps: int = 2000) -> list[str]:
    """The markdown table of ``method``'s runs in ``after`` against those in ``before`` (see the module)."""
    cells, missing = [], []
    for column in columns:
        a_scores, b_scores = _scores(after, method, column), _scores(before, method, column)
        if not (a_scores and b_scores):
            missing.append(column)
        for task in [t for t in a_scores if t in b_scores]:
            cells.append((task, column, np.asarray(a_scores[task]), np.asarray(b_scores[task])))
    if not cells:
        raise ConfigError(f"'{before}' and '{after}' share no task on which both have '{method}' runs with "
                          f"{', '.join(columns)}")
    permutation_reps = permutation_resamples(len(cells), reps)
    raw = [compare(a[:, None], b[:, None], reps=reps, permutation_reps=permutation_reps)[0] for _, _, a, b in cells]
    judged = adjust_comparisons(raw)
    lines = [f"| task | metric | before: {before.name} | after: {after.name} | difference [95 % CI] | "
             "P(after better) [95 % CI] | Welch p (Holm) | permutation p (Holm) | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def side(values: np.ndarray) -> str:
        spread = f" ± {values.std(ddof=1):.0f}" if len(values) > 1 else ""
        return f"{values.mean():.0f}{spread} ({len(values)})"

    for (task, column, a, b), c in zip(cells, judged):
        low, high = _difference_interval(a, b, reps)
        lines.append(f"| {task} | {column} | {side(b)} | {side(a)} | {c.difference:+.0f} [{low:+.0f}, {high:+.0f}] | "
                     f"{c.improvement.point:.2f} [{c.improvement.low:.2f}, {c.improvement.high:.2f}] | "
                     f"{c.welch_p:.3f} ({c.welch_p_adjusted:.3f}) | {c.permutation_p:.3f} ({c.permutation_p_adjusted:.3f}) "
                     f"| {c.verdict()} |")
    lines.append("")
    lines.append(f"Holm over the {len(cells)} comparisons above; the permutation test draws {permutation_reps:,} "
                 "relabellings where it is not exact."
                 + (f" Not in both folders' rows, so left out: {', '.join(missing)}." if missing else ""))
    return lines


def main(argv: list[str]) -> None:
    words, options = parse_options(argv, DEFAULTS)
    if len(words) != 2:
        raise ConfigError("pass two study folders: BEFORE AFTER (e.g. docs/results/study_mujoco_scaling "
                          "docs/results/study_mujoco)")
    columns = tuple(column for column in str(options["columns"]).split(",") if column)
    print("\n".join(comparison_lines(Path(words[0]), Path(words[1]), str(options["method"]), columns,
                                     int(options["reps"]))))


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except ConfigError as err:
        sys.exit(f"error: {err}")
