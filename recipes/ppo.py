"""PPO baseline: the PPO+SRPO recipe with the SRPO shaping switched off (same script, same loop).

    python recipes/ppo.py [key=value ...]      # = python recipes/ppo_srpo.py recipe=ppo [key=value ...]

Its defaults are ``torchrl_srpo/training/configs/ppo.yaml``; the recipe registry
(``torchrl_srpo/training/recipes.py``) maps ``ppo`` to the script that trains it.
"""
from __future__ import annotations

from torchrl_srpo.training.registry import exec_recipe

if __name__ == "__main__":
    exec_recipe("ppo")
