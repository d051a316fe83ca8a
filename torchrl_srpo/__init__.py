"""torchrl-srpo: Self-Reflection Policy Optimization (SRPO) as TorchRL components."""
from __future__ import annotations

__version__ = "0.1.0"
