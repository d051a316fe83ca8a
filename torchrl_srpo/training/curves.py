"""A run's learning curve from evaluation: the deterministic policy scored every few frames on fixed scenarios.

The training rows of ``metrics.csv`` are returns of the *stochastic* policy on the batches it
collected, which differ from batch to batch. The evaluation curve (``eval_curve.csv``) instead
scores the deterministic policy, every ``eval.curve_interval`` frames and once before training,
on one fixed draw of scenarios per test condition (``eval.curve_conditions``, ``eval.curve_episodes``
each, seed :data:`CURVE_SEED`): the same draw for every run of a task, so curves of different
methods and seeds are compared on the same episodes. The batched simulators make it cheap (ACC:
about half a second per condition for 64 episodes on one core; highway: the step-exact batched
simulator, not highway-env; a gymnasium task: ``eval.curve_episodes`` seeded episodes of it, the
deterministic episode return).
"""
from __future__ import annotations

import csv
import io
from typing import Any, Callable

from torch import nn

from torchrl_srpo.training.config import HIGHWAY_CURVE_CONDITIONS, to_dataclass
from torchrl_srpo.training.run import RunFiles

__all__ = ["CURVE_COLUMNS", "CURVE_FILE", "CURVE_SEED", "LearningCurve", "make_curve_scorer"]

CURVE_FILE = RunFiles.EVAL_CURVE

CURVE_SEED = 20_000
"""Seed of the curve's scenarios: apart from training (``seed + i``), probes and the final evaluation."""

CURVE_COLUMNS = ("iteration", "frames", "condition", "episodes", "eval_seed", "return_mean", "return_std",
                 "collision_rate")
"""The columns of ``eval_curve.csv``: one row per evaluation and condition."""

def make_curve_scorer(cfg: Any) -> Callable[[nn.Module], dict[str, dict[str, float]]]:
    """``actor -> {condition: {"return_mean", "return_std", "collision_rate"}}`` on the curve's scenarios.

    The scenarios (and, on ACC, their random-policy baseline) are drawn once, here.
    """
    names = list(cfg.eval.curve_conditions)
    episodes = int(cfg.eval.curve_episodes)
    if cfg.env.name == "acc":
        from torchrl_srpo.eval.acc import ACC_CONDITIONS, ACCTestSuite

        suite = ACCTestSuite(to_dataclass(cfg.env.acc), {name: ACC_CONDITIONS.get(name, {}) for name in names},
                             episodes=episodes, seed=CURVE_SEED, oracle_episodes=0, device=cfg.device)

        def score_acc(actor: nn.Module) -> dict[str, dict[str, float]]:
            return {name: {key: row[key] for key in ("return_mean", "return_std", "collision_rate")}
                    for name, row in suite.score(actor).items()}

        return score_acc
    if cfg.env.name == "gym":
        from torchrl_srpo.eval.gym import evaluate_gym

        gym_cfg = to_dataclass(cfg.env.gym)

        def score_gym(actor: nn.Module) -> dict[str, dict[str, float]]:
            metrics = evaluate_gym(actor, gym_cfg, episodes=episodes, seed=CURVE_SEED, device=cfg.device)
            # a gymnasium task has no collisions: the column stays, empty
            return {"nominal": {"return_mean": metrics["return_mean"], "return_std": metrics["return_std"],
                                "collision_rate": float("nan")}}

        return score_gym
    from torchrl_srpo.eval.highway import evaluate_highway  # imports highway-env (pygame): lazily

    highway_cfg = to_dataclass(cfg.env.highway)

    def score_highway(actor: nn.Module) -> dict[str, dict[str, float]]:
        rows = {}
        for name in names:
            metrics = evaluate_highway(actor, highway_cfg, episodes=episodes, adversarial=HIGHWAY_CURVE_CONDITIONS[name],
                                       seed=CURVE_SEED, backend="batched")
            rows[name] = {"return_mean": metrics["return_mean"], "return_std": metrics["return_std"],
                          "collision_rate": metrics["crash_rate"]}
        return rows

    return score_highway


class LearningCurve:
    """The rows of a run's ``eval_curve.csv``, evaluated when due and kept with the run's state.

    Args:
        cfg: the run's config (``eval.curve_interval``: frames between evaluations, 0 = no curve;
            ``eval.curve_conditions``; ``eval.curve_episodes``).
        rows: the rows of a resumed run (from its checkpoint), else none.

    Examples:
        >>> from torchrl_srpo.training.config import PPOTrainConfig, load_config
        >>> cfg = load_config(PPOTrainConfig, overrides=["eval.curve_interval=1000"])
        >>> LearningCurve(cfg).due(frames=0)  # the untrained policy first
        True
        >>> curve = LearningCurve(cfg, rows=[{"frames": 0}])  # evaluated at 0 frames
        >>> curve.due(frames=999), curve.due(frames=1000), curve.due(frames=2400)
        (False, True, True)
    """

    def __init__(self, cfg: Any, rows: list[dict] | None = None) -> None:
        self.cfg = cfg
        self.interval = int(cfg.eval.curve_interval)
        self.rows: list[dict] = list(rows or [])
        self._scorer: Callable | None = None

    @property
    def enabled(self) -> bool:
        return self.interval > 0

    @property
    def last_frames(self) -> int | None:
        return int(self.rows[-1]["frames"]) if self.rows else None

    def due(self, frames: int) -> bool:
        """Whether the policy after ``frames`` frames is evaluated: before training, then each time the
        frame count passes a multiple of the interval."""
        if not self.enabled:
            return False
        last = self.last_frames
        if last is None:
            return True
        return frames // self.interval > last // self.interval

    def record(self, actor: nn.Module, iteration: int, frames: int) -> list[dict]:
        """Scores ``actor`` on the curve's scenarios and appends its rows; returns them."""
        if self._scorer is None:
            self._scorer = make_curve_scorer(self.cfg)
        was_training = actor.training
        actor.eval()
        try:
            scores = self._scorer(actor)
        finally:
            actor.train(was_training)
        new = [{"iteration": int(iteration), "frames": int(frames), "condition": name,
                "episodes": int(self.cfg.eval.curve_episodes), "eval_seed": CURVE_SEED, **values}
               for name, values in scores.items()]
        self.rows.extend(new)
        return new

    def text(self) -> str:
        """The rows as CSV text (``eval_curve.csv``)."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=CURVE_COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.rows)
        return buffer.getvalue()

    @staticmethod
    def parse(text: str) -> list[dict]:
        """Rows of ``eval_curve.csv`` text, typed."""
        rows = []
        for row in csv.DictReader(io.StringIO(text)):
            typed = {key: (row[key] if key == "condition" else float(row[key])) for key in CURVE_COLUMNS}
            for key in ("iteration", "frames", "episodes", "eval_seed"):
                typed[key] = int(typed[key])
            rows.append(typed)
        return rows
