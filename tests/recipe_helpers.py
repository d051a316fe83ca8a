"""Helpers of the recipe tests: tiny budgets and reading a run's metrics."""
from __future__ import annotations

import csv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN_FILES = ("config.yaml", "metrics.csv", "checkpoint.pt", "learning_curve.png", "summary.json")

# Overrides shared by every recipe's smoke tests: 4 short ACC envs, a cheap evaluation.
TINY_COMMON = [
    "env.num_envs=4",
    "env.acc.horizon=50",
    "eval.episodes=4",
    "eval.oracle_episodes=2",
    "eval.oracle_iterations=3",
    "run.progress=false",
    "run.checkpoint_interval=1",
]


def read_rows(run_dir: Path) -> list[dict]:
    """The rows of a run directory's ``metrics.csv``."""
    with open(Path(run_dir) / "metrics.csv", newline="") as handle:
        return list(csv.DictReader(handle))
