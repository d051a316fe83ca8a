"""Prints the MuJoCo benchmark table of docs/benchmarks.md from a study's rows: CleanRL's published PPO beside ours.

    python scripts/mujoco_benchmark_table.py studies/mujoco
    python scripts/mujoco_benchmark_table.py docs/results/study_mujoco

Reads the study folder's ``eval.csv`` (``recipes/study.py mujoco`` writes it): per task, CleanRL's
published ``ppo_continuous_action.py`` return at 1M steps (MuJoCo v4, the mean episodic training
return at the end of training, mean ± std over its seeds; constants in
``torchrl_srpo/studies/report.py``, ``CLEANRL_PPO_MUJOCO``), and for each of our methods its
end-of-training return (``train_return``: the training episodes of each run's last iterations,
CleanRL's metric) and its evaluation return (``return_mean``: the deterministic policy on fresh
evaluation episodes), mean ± std over runs with their count. The same table heads the study's
``report/report.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchrl_srpo.studies.folder import EVAL_FILE, read_eval
from torchrl_srpo.studies.report import cleanrl_benchmark_lines
from torchrl_srpo.training.config import ConfigError


def main(folder: Path) -> None:
    rows = read_eval(folder / EVAL_FILE)[0]
    if not any(row["env"] == "gym" for row in rows):
        raise ConfigError(f"'{folder / EVAL_FILE}' holds no gymnasium runs")
    print("\n".join(cleanrl_benchmark_lines(rows)))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a study folder (its eval.csv at its top)")
    arguments = parser.parse_args()
    try:
        main(arguments.folder)
    except ConfigError as err:
        sys.exit(f"error: {err}")
