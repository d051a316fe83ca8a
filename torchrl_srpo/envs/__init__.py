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
from torchrl_srpo.envs._highway_config import HighwayConfig

# highway-env (and pygame) load only when a highway builder is first used.
_HIGHWAY_NAMES = ("HighwayEnvFactory", "make_highway_env", "make_highway_parallel_env")


def __getattr__(name: str):
    if name in _HIGHWAY_NAMES:
        from torchrl_srpo.envs import highway

        return getattr(highway, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    "HighwayConfig",
    "HighwayEnvFactory",
    "OracleResult",
    "constant_policy_return",
    "make_highway_env",
    "make_highway_parallel_env",
    "normalized_return",
    "oracle_ratio",
    "oracle_return",
    "policy_return",
    "random_policy_return",
    "sample_scenarios",
    "simulate",
]
