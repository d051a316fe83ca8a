"""Environments: the ACC simulator (TorchRL + gymnasium twin, oracle) and highway-env."""
from __future__ import annotations

import gymnasium as _gym

from torchrl_srpo.envs._acc_dynamics import ACCConfig, ACCParameters
from torchrl_srpo.envs.acc import ACCEnv
from torchrl_srpo.envs.acc_gym import ACC_GYM_ID, ACCGymEnv
from torchrl_srpo.envs.oracle import (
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
from torchrl_srpo.envs.highway import HighwayConfig, HighwayEnvFactory, make_highway_env, make_highway_parallel_env

if ACC_GYM_ID not in _gym.registry:
    _gym.register(id=ACC_GYM_ID, entry_point="torchrl_srpo.envs.acc_gym:ACCGymEnv")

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
