"""Former import path of :mod:`torchrl_srpo.envs.highway.batched` (kept so existing code keeps working)."""
from __future__ import annotations

from torchrl_srpo.envs.highway import batched as _module
from torchrl_srpo.envs.highway.batched import *  # noqa: F401,F403


def __getattr__(name: str):
    return getattr(_module, name)
