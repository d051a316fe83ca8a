"""SAC baseline: the SAC+SRPO recipe with the SRPO shaping switched off (same script, same loop).

    python recipes/sac.py [key=value ...]      # = python recipes/sac_srpo.py recipe=sac [key=value ...]

Its defaults are ``torchrl_srpo/training/configs/sac.yaml``; the recipe registry
(``torchrl_srpo/training/recipes.py``) maps ``sac`` to the script that trains it.
"""
from __future__ import annotations

from torchrl_srpo.training.registry import exec_recipe

if __name__ == "__main__":
    exec_recipe("sac")
