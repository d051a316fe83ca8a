"""Former import path of :mod:`torchrl_srpo.eval.highway` (kept so existing code keeps working)."""
from __future__ import annotations

from torchrl_srpo.eval import highway as _module
from torchrl_srpo.eval.highway import *  # noqa: F401,F403


def __getattr__(name: str):
    return getattr(_module, name)
