"""Environments: the ACC task (:mod:`~torchrl_srpo.envs.acc`) and the highway task (:mod:`~torchrl_srpo.envs.highway`).

The bottom layer of the package: nothing here imports the rest of torchrl_srpo. Every public
name of :mod:`~torchrl_srpo.envs.acc` is re-exported here, with highway's config, batched env
and highway-env builders.
"""
from __future__ import annotations

import gymnasium as _gym

from torchrl_srpo.envs import acc as _acc
from torchrl_srpo.envs.acc import *  # noqa: F401,F403  (the ACC task's public names)
from torchrl_srpo.envs.acc import ACC_GYM_ID
from torchrl_srpo.envs.highway import BatchedHighwayEnv, HighwayConfig

# highway-env (and pygame) load only when a highway-env builder is first used.
_HIGHWAY_NAMES = ("HighwayEnvFactory", "make_highway_env", "make_highway_parallel_env")


def __getattr__(name: str):
    if name in _HIGHWAY_NAMES:
        from torchrl_srpo.envs import highway

        return getattr(highway, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if ACC_GYM_ID not in _gym.registry:
    _gym.register(id=ACC_GYM_ID, entry_point="torchrl_srpo.envs.acc.gym_env:ACCGymEnv")

__all__ = sorted([*_acc.__all__, "BatchedHighwayEnv", "HighwayConfig", *_HIGHWAY_NAMES])
