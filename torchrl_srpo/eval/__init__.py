"""Evaluation: ACC test conditions against the oracle, highway Table I metrics, episode statistics."""
from __future__ import annotations

from torchrl_srpo.eval.acc import (
    ACC_CONDITIONS,
    ACC_NOISE_CONDITIONS,
    ACC_OOD_CONDITIONS,
    ACCTestSuite,
    actor_as_policy,
    evaluate_acc,
)
from torchrl_srpo.eval.highway_metrics import (
    HIGHWAY_METRIC_TERMS,
    evaluate_highway,
    highway_episode_violations,
    highway_violation_metrics,
)
from torchrl_srpo.eval.metrics import complete_episode_returns

__all__ = [
    "ACC_CONDITIONS",
    "ACC_NOISE_CONDITIONS",
    "ACC_OOD_CONDITIONS",
    "ACCTestSuite",
    "HIGHWAY_METRIC_TERMS",
    "actor_as_policy",
    "complete_episode_returns",
    "evaluate_acc",
    "evaluate_highway",
    "highway_episode_violations",
    "highway_violation_metrics",
]
