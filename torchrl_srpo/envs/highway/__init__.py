"""The paper's highway task: its config, the batched step-exact simulator, and highway-env itself.

:class:`BatchedHighwayEnv` and the config load without highway-env or pygame; the names that
wrap highway-env (``make_highway_env``, ``SRPOHighwayEnv``, ...) import it on first use.
"""
from __future__ import annotations

from torchrl_srpo.envs.highway.batched import KERNELS, BatchedHighwayEnv, HighwayScenes
from torchrl_srpo.envs.highway.config import (
    HIGHWAY_BACKENDS,
    REWARD_TERM_NAMES,
    HighwayAdversaryConfig,
    HighwayConfig,
    HighwayRewardConfig,
    highway_env_config,
)

_HIGHWAY_ENV_NAMES = {  # name -> the submodule that imports highway-env
    "HighwayEnvFactory": "env",
    "HighwayParallelEnv": "env",
    "HighwayRewardTermsReader": "env",
    "make_highway_env": "env",
    "make_highway_parallel_env": "env",
    "NoisyIDMVehicle": "task",
    "SRPOHighwayEnv": "task",
    "highway_reward_terms": "task",
}


def __getattr__(name: str):
    if name in _HIGHWAY_ENV_NAMES:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_HIGHWAY_ENV_NAMES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "HIGHWAY_BACKENDS",
    "KERNELS",
    "REWARD_TERM_NAMES",
    "BatchedHighwayEnv",
    "HighwayAdversaryConfig",
    "HighwayConfig",
    "HighwayRewardConfig",
    "HighwayScenes",
    "highway_env_config",
    *sorted(_HIGHWAY_ENV_NAMES),
]
