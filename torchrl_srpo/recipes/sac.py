"""SAC baseline: the SAC+SRPO recipe with the SRPO shaping switched off (same module, same loop).

    python recipes/sac.py [key=value ...]      # = python recipes/sac_srpo.py recipe=sac [key=value ...]
    python -m torchrl_srpo.recipes.sac [key=value ...]   # the same, from an installed package

Its defaults are ``torchrl_srpo/training/configs/sac.yaml``; the recipe registry
(``torchrl_srpo/training/registry.py``) maps ``sac`` to the module that trains it
(:mod:`torchrl_srpo.recipes.sac_srpo`).
"""
from __future__ import annotations

import sys

from torchrl_srpo.recipes import sac_srpo
from torchrl_srpo.training.run import run_cli


def main(argv: list[str] | None = None) -> dict | None:
    """``sac_srpo.main`` with ``recipe=sac`` first (a later ``recipe=`` on the command line wins)."""
    return sac_srpo.main(["recipe=sac", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    run_cli(main)
