"""SRPO as TorchRL transforms: the self-reflection score, rank credit assignment, probe-score shaping, bounds shaping;
the reward scaling of MuJoCo PPO."""
from __future__ import annotations

from torchrl_srpo.transforms._base import TensorKeysTransform, TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import TrajectorySegments, segment_batch
from torchrl_srpo.transforms.adversarial import AdversarialPerturbation
from torchrl_srpo.transforms.advantage import AdvantageEstimate
from torchrl_srpo.transforms.bounds import BoundsShaping
from torchrl_srpo.transforms.probe import ProbeScoreShaping
from torchrl_srpo.transforms.rank_credit import RankCreditAssignment, average_ranks, rank_weights
from torchrl_srpo.transforms.return_scaling import RunningReturnScaling, accumulated_returns
from torchrl_srpo.transforms.self_reflection import ReturnReference, SelfReflectionScore

__all__ = [
    "AdvantageEstimate",
    "AdversarialPerturbation",
    "BoundsShaping",
    "ProbeScoreShaping",
    "RankCreditAssignment",
    "ReturnReference",
    "RunningReturnScaling",
    "SelfReflectionScore",
    "TensorKeysTransform",
    "TrajectoryBatchTransform",
    "TrajectorySegments",
    "accumulated_returns",
    "average_ranks",
    "rank_weights",
    "segment_batch",
]
