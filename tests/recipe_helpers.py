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


def untimed(rows: list[dict]) -> list[dict]:
    """``rows`` without their wall-clock column (``update_s``), the one thing two identical runs differ in."""
    return [{key: value for key, value in row.items() if key != "update_s"} for row in rows]


def train_straight_and_split(main, args: list[str], root: Path, frames: int) -> tuple[list[dict], list[dict]]:
    """Trains ``frames`` frames in one go (run ``straight``) and as half, then resumed to all (run ``split``).

    Returns:
        The metrics rows of both runs, without their timings: a resume is exact when they are equal.
    """
    main([*args, f"run.root={root}", "run.name=straight", f"collector.total_frames={frames}"])
    main([*args, f"run.root={root}", "run.name=split", f"collector.total_frames={frames // 2}"])
    main([f"resume={Path(root) / 'split'}", f"collector.total_frames={frames}"])
    return untimed(read_rows(Path(root) / "straight")), untimed(read_rows(Path(root) / "split"))
