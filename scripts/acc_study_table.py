"""Prints an ACC study's summary table from its committed rows and report: one row per method.

    python scripts/acc_study_table.py docs/results/study_acc_sensitivity
    python scripts/acc_study_table.py docs/results/study_acc_lam0.1sigma/replication_seeds5-9 --rows docs/results/study_acc_lam0.1sigma

Reads the report's ``stats_acc_normalized.csv`` (the normalised score, 0 = random, 1 = oracle:
every method's mean over runs pooled over the 7 test conditions with its 95 % stratified-bootstrap
interval; per condition, the probability that the report's reference is better and the Welch and
permutation verdicts, Holm-adjusted over the report), its ``shaping_scale.csv`` (per-step |lambda g w| / |A|, median over runs)
and the per-run rows of ``eval.csv`` (the collision rate over all conditions, mean over runs;
``--rows`` names the folder that holds them when the report is elsewhere, e.g. a replication
on a subset of seeds, whose runs are those of its ``seeds``).
"""
from __future__ import annotations

import argparse
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from torchrl_srpo.studies.folder import EVAL_FILE, read_eval
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.run import read_csv_rows


def _read(path: Path) -> list[dict]:
    """A report's CSV (``stats_*.csv``, ``shaping_scale.csv``), refused if a row is damaged."""
    _, rows, damaged, _ = read_csv_rows(path)
    if damaged:
        raise ConfigError(f"'{path}' line(s) {damaged} are cut short or damaged")
    return rows


def _interval(row: dict) -> str:
    return f"{float(row['mean']):.3f} [{float(row['mean_low']):.3f}, {float(row['mean_high']):.3f}]"


def main(folder: Path, rows_folder: Path | None = None) -> None:
    stats = _read(folder / "stats_acc_normalized.csv")
    shaping = {row["method"]: float(row["ratio_median"]) for row in _read(folder / "shaping_scale.csv")} \
        if (folder / "shaping_scale.csv").is_file() else {}
    seeds = {row["method"]: row["seeds"] for row in stats}
    wanted = {method: {int(s) for s in listed.split()} for method, listed in seeds.items()}
    collisions = defaultdict(lambda: defaultdict(list))  # method -> seed -> per-condition rates
    for row in read_eval((rows_folder or folder) / EVAL_FILE)[0]:
        if int(row["seed"]) in wanted.get(row["method"], set()) and row.get("collision_rate") not in (None, ""):
            collisions[row["method"]][int(row["seed"])].append(float(row["collision_rate"]))
    reference = next((row["reference"] for row in stats if row.get("reference")), "")
    methods = list(dict.fromkeys(row["method"] for row in stats))
    print(f"Normalised score (0 = random, 1 = oracle), {folder / 'stats_acc_normalized.csv'}; reference {reference}\n")
    print(f"| method | runs | normalised score, all conditions | P({reference} better), mean over conditions "
          "| conditions resolved (Welch and permutation, Holm) | collision rate, all conditions | \\|λ g w\\| / \\|A\\| |")
    print("|---|---|---|---|---|---|---|")
    for method in methods:
        pooled = next(row for row in stats if row["method"] == method and row["cell"] == "all")
        cells = [row for row in stats if row["method"] == method and row["cell"] != "all" and row.get("reference")]
        improvement = f"{statistics.mean(float(r['p_reference_better']) for r in cells):.2f}" if cells else "–"
        resolved = f"{sum(r['verdict'] == 'resolved' for r in cells)} of {len(cells)}" if cells else "–"
        per_run = [statistics.mean(rates) for rates in collisions[method].values()]
        collision = f"{statistics.mean(per_run):.3f}" if per_run else "–"
        scale = f"{shaping[method]:.4f}" if method in shaping else "–"
        print(f"| {method} | {pooled['runs']} | {_interval(pooled)} | {improvement} | {resolved} | {collision} | {scale} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a published study folder (its report's stats CSVs at its top)")
    parser.add_argument("--rows", type=Path, default=None, help="the folder holding eval.csv, if not FOLDER")
    arguments = parser.parse_args()
    try:
        main(arguments.folder, arguments.rows)
    except ConfigError as err:
        sys.exit(f"error: {err}")
