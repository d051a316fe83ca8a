"""Modules: the SRPO reference policy and network builders."""
from __future__ import annotations

from torchrl_srpo.modules.reference import ReferencePolicy

__all__ = ["ReferencePolicy"]
