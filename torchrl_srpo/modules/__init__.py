"""Modules: SRPO as one object, its reference policy, and the networks' fixed observation encoders."""
from __future__ import annotations

from torchrl_srpo.modules.encoders import EgoRelativeKinematics, make_observation_encoder
from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.modules.srpo import SRPO, SRPOWarning

__all__ = ["SRPO", "EgoRelativeKinematics", "ReferencePolicy", "SRPOWarning", "make_observation_encoder"]
