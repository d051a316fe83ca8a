"""Modules: the SRPO reference policy and the networks' fixed observation encoders."""
from __future__ import annotations

from torchrl_srpo.modules.encoders import EgoRelativeKinematics, make_observation_encoder
from torchrl_srpo.modules.reference import ReferencePolicy

__all__ = ["EgoRelativeKinematics", "ReferencePolicy", "make_observation_encoder"]
