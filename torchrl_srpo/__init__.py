"""torchrl-srpo: Self-Reflection Policy Optimization (SRPO) as TorchRL components."""
from __future__ import annotations

from torchrl_srpo.modules import ReferencePolicy
from torchrl_srpo.transforms import BoundsShaping, RankCreditAssignment, SelfReflectionScore

__version__ = "0.1.0"

__all__ = [
    "BoundsShaping",
    "RankCreditAssignment",
    "ReferencePolicy",
    "SelfReflectionScore",
]
