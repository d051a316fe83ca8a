"""PPO baseline: the PPO+SRPO recipe with the SRPO shaping switched off (same module, same loop).

    python recipes/ppo.py [key=value ...]      # = python recipes/ppo_srpo.py recipe=ppo [key=value ...]
    python -m torchrl_srpo.recipes.ppo [key=value ...]   # the same, from an installed package

Its defaults are ``torchrl_srpo/training/configs/ppo.yaml``; the recipe registry
(``torchrl_srpo/training/registry.py``) maps ``ppo`` to the module that trains it
(:mod:`torchrl_srpo.recipes.ppo_srpo`).
"""
from __future__ import annotations

import sys

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.run import run_cli


def main(argv: list[str] | None = None) -> dict | None:
    """``ppo_srpo.main`` with ``recipe=ppo`` first (a later ``recipe=`` on the command line wins)."""
    return ppo_srpo.main(["recipe=ppo", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    run_cli(main)
