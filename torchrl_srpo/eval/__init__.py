"""Evaluation: ACC test conditions against the oracle, highway Table I metrics, episode statistics,
and what a policy does, drawn: highway clips (:mod:`~torchrl_srpo.eval.render`), ACC episode
figures (:mod:`~torchrl_srpo.eval.episode_plots`)."""
from __future__ import annotations

from torchrl_srpo.eval.acc import (
    ACC_CONDITIONS,
    ACC_NOISE_CONDITIONS,
    ACC_OOD_CONDITIONS,
    ACCTestSuite,
    actor_as_policy,
    evaluate_acc,
)
from torchrl_srpo.eval.episode_plots import plot_acc_episodes, trace_acc_episode, write_acc_episode_figure
from torchrl_srpo.eval.highway import (
    HIGHWAY_CONDITION_SETS,
    HIGHWAY_CONDITIONS,
    HIGHWAY_OOD_CONDITIONS,
    HIGHWAY_TEST_CONDITIONS,
    HighwayCondition,
    HIGHWAY_METRIC_TERMS,
    evaluate_highway,
    highway_episode_violations,
    highway_violation_metrics,
)
from torchrl_srpo.eval.metrics import complete_episode_returns
from torchrl_srpo.envs.highway.drawing import highway_road, render_highway_scene
from torchrl_srpo.eval.render import record_highway_episodes

__all__ = [
    "ACC_CONDITIONS",
    "ACC_NOISE_CONDITIONS",
    "ACC_OOD_CONDITIONS",
    "ACCTestSuite",
    "HIGHWAY_CONDITION_SETS",
    "HIGHWAY_CONDITIONS",
    "HIGHWAY_METRIC_TERMS",
    "HIGHWAY_OOD_CONDITIONS",
    "HIGHWAY_TEST_CONDITIONS",
    "HighwayCondition",
    "actor_as_policy",
    "complete_episode_returns",
    "evaluate_acc",
    "evaluate_highway",
    "highway_episode_violations",
    "highway_road",
    "highway_violation_metrics",
    "plot_acc_episodes",
    "record_highway_episodes",
    "render_highway_scene",
    "trace_acc_episode",
    "write_acc_episode_figure",
]
