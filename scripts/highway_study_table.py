"""Prints a highway study's tables from its committed rows: the judgement and the training curve.

    python scripts/highway_study_table.py docs/results/study_highway_recipe
    python scripts/highway_study_table.py docs/results/study_highway --scores

Reads the folder's ``eval.csv`` (each run's judgement: return, crash rate, episode length, Table I
metrics and, with ``--scores``, the normalised score against the planner; in a study judged on the
batched env, its rows, the tables' judge, not highway-env's subset beside them) and
each run's ``metrics.csv`` (its training curve on the batched env), and prints two markdown
tables, one row per method: the judgement (mean over seeds, and the seeds' range),
and the training return at 50k, 100k and 150k frames and at the end (mean over seeds of the
nearest logged iteration).
"""
from __future__ import annotations

import statistics
import sys
from collections import defaultdict
from pathlib import Path

from torchrl_srpo.studies.folder import EVAL_FILE, read_eval, read_run_metrics, run_folder
from torchrl_srpo.studies.judges import table_judge, table_rows
from torchrl_srpo.training.config import ConfigError

JUDGED = (  # (eval.csv column, condition, header, digits)
    ("crash_rate", "nominal", "crash, nominal", 2),
    ("crash_rate", "adversarial", "crash, adversarial", 2),
    ("episode_length_mean", "nominal", "length, nominal", 1),
    ("return_mean", "nominal", "return, nominal", 1),
    ("return_mean", "adversarial", "return, adversarial", 1),
    ("velocity_violation_mean", "adversarial", "velocity violation, adv.", 2),
)
SCORED = (  # --scores: the evaluation ran the planner (planner_episodes > 0)
    ("normalized", "nominal", "score vs planner, nominal", 3),
    ("normalized", "adversarial", "score vs planner, adv.", 3),
)
CURVE_FRAMES = (50_000, 100_000, 150_000)


def _cell(values: list[float], digits: int) -> str:
    if not values:
        return "–"
    mean = statistics.mean(values)
    return f"{mean:.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}]" if len(values) > 1 else f"{mean:.{digits}f}"


def main(folder: Path, scores: bool = False) -> None:
    all_rows = read_eval(folder / EVAL_FILE)[0]
    rows, judge = table_rows(all_rows), table_judge(all_rows)
    methods = list(dict.fromkeys(row["method"] for row in rows))
    if scores and not any(row.get("normalized") not in (None, "") for row in rows):
        sys.exit(f"error: --scores: {folder / 'eval.csv'} has no 'normalized' column (evaluated with planner_episodes=0)")
    columns = JUDGED + (SCORED if scores else ())
    judged = defaultdict(list)
    curves = defaultdict(lambda: defaultdict(list))
    seeds = defaultdict(set)
    for row in rows:
        seeds[row["method"]].add(row["seed"])
        for column, condition, _, _ in columns:
            if row["condition"] == condition and row.get(column) not in (None, "", "nan"):
                judged[row["method"], column, condition].append(float(row[column]))
    for row in rows:
        if row["condition"] != "nominal":
            continue
        log = [(int(r["frames"]), float(r["episode_return"])) for r in read_run_metrics(run_folder(folder, row["run"]))]
        for frames in CURVE_FRAMES:
            if log[-1][0] >= frames:
                curves[row["method"]][frames].append(min(log, key=lambda point: abs(point[0] - frames))[1])
        curves[row["method"]]["end"].append(statistics.mean(value for _, value in log[-5:]))
    judged_on = "the batched env" if judge == "batched" else "highway-env"
    print(f"Judged on {judged_on} ({folder / 'eval.csv'}); mean over seeds [min, max]\n")
    print("| method | seeds | " + " | ".join(header for _, _, header, _ in columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    for method in methods:
        cells = [_cell(judged[method, column, condition], digits) for column, condition, _, digits in columns]
        print(f"| {method} | {len(seeds[method])} | " + " | ".join(cells) + " |")
    print("\nTraining return on the batched env (nominal; mean over seeds [min, max]; the end: the last 5 iterations)\n")
    print("| method | " + " | ".join(f"{f // 1000}k" for f in CURVE_FRAMES) + " | end |")
    print("|---|" + "---|" * (len(CURVE_FRAMES) + 1))
    for method in methods:
        print(f"| {method} | " + " | ".join(_cell(curves[method][k], 1) for k in (*CURVE_FRAMES, "end")) + " |")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--scores"]
    if len(args) != 1 or args[0] in ("-h", "--help"):
        print(__doc__)
        sys.exit(0 if len(args) == 1 else 2)
    try:
        main(Path(args[0]), scores="--scores" in sys.argv[1:])
    except ConfigError as err:
        sys.exit(f"error: {err}")
