"""``python recipes/ppo.py [...]`` = ``python -m torchrl_srpo.recipes.ppo [...]`` (``--help``: its usage)."""
from __future__ import annotations

from torchrl_srpo.recipes import ppo as recipe
from torchrl_srpo.training.run import run_cli

if __name__ == "__main__":
    run_cli(recipe.main, usage=recipe.__doc__)
