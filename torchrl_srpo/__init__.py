"""torchrl-srpo: Self-Reflection Policy Optimization (SRPO) as TorchRL components.

SRPO as one object (:class:`SRPO`), its pieces (transforms and the reference policy) and the ACC simulator are importable
from here; highway-env lives in :mod:`torchrl_srpo.envs.highway.env` (it imports pygame), the
recipes' builders in :mod:`torchrl_srpo.training`, evaluation in :mod:`torchrl_srpo.eval`.
"""
from __future__ import annotations

from torchrl_srpo.envs import ACC_GYM_ID, ACCConfig, ACCEnv, oracle_return
from torchrl_srpo.modules import SRPO, ReferencePolicy, SRPOWarning
from torchrl_srpo.transforms import (
    AdversarialPerturbation,
    BoundsShaping,
    ProbeScoreShaping,
    RankCreditAssignment,
    SelfReflectionScore,
)

__version__ = "0.1.0"

__all__ = [
    "ACC_GYM_ID",
    "ACCConfig",
    "ACCEnv",
    "AdversarialPerturbation",
    "BoundsShaping",
    "ProbeScoreShaping",
    "RankCreditAssignment",
    "ReferencePolicy",
    "SRPO",
    "SRPOWarning",
    "SelfReflectionScore",
    "oracle_return",
]
