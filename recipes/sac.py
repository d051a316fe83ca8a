"""SAC baseline: the SAC+SRPO recipe with the SRPO shaping switched off (same pieces, same loop).

    python recipes/sac.py [key=value ...]      # e.g. seed=3 env.name=highway
"""
from __future__ import annotations

from pathlib import Path

from sac_srpo import main

from torchrl_srpo.training.run import run_cli

if __name__ == "__main__":
    run_cli(main, defaults=Path(__file__).parent / "configs" / "sac.yaml")
