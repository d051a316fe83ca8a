"""The adaptive-cruise-control task: batched dynamics, the TorchRL env, its gymnasium twin, the oracle."""
from __future__ import annotations

from torchrl_srpo.envs.acc.dynamics import ACCConfig, ACCParameters
from torchrl_srpo.envs.acc.env import ACCEnv
from torchrl_srpo.envs.acc.gym_env import ACC_GYM_ID, ACCGymEnv
from torchrl_srpo.envs.acc.oracle import (
    ACCScenario,
    EpisodeReturns,
    OracleResult,
    constant_policy_return,
    normalized_return,
    oracle_ratio,
    oracle_return,
    policy_return,
    random_policy_return,
    sample_scenarios,
    simulate,
)

__all__ = [
    "ACC_GYM_ID",
    "ACCConfig",
    "ACCEnv",
    "ACCGymEnv",
    "ACCParameters",
    "ACCScenario",
    "EpisodeReturns",
    "OracleResult",
    "constant_policy_return",
    "normalized_return",
    "oracle_ratio",
    "oracle_return",
    "policy_return",
    "random_policy_return",
    "sample_scenarios",
    "simulate",
]
