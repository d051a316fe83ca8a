"""Shared test setup: the recipes are importable as modules; tiny networks run on one thread."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
torch.set_num_threads(1)  # tiny networks: extra threads only contend with each other
