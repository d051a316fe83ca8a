"""Shared test setup: the test helpers are importable; tiny networks run on one thread."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
torch.set_num_threads(1)  # tiny networks: extra threads only contend with each other

# Doctests of the modules that start highway-env (its worker processes, its task): the slow tier.
SLOW_DOCTEST_MODULES = ("torchrl_srpo/envs/highway/env.py", "torchrl_srpo/envs/highway/task.py")


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        path = str(getattr(item, "path", ""))
        if item.__class__.__name__ == "DoctestItem" and path.endswith(SLOW_DOCTEST_MODULES):
            item.add_marker(pytest.mark.slow)
