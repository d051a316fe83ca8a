"""Torch set-up of a run: seeding, threads, ``torch.compile``."""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["maybe_compile", "setup_torch"]


def setup_torch(cfg: Any) -> None:
    """Seeds torch and sets its thread count from a recipe config (``seed``, ``num_threads``)."""
    torch.manual_seed(cfg.seed)
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)


def maybe_compile(loss: nn.Module, enabled: bool) -> nn.Module:
    """``torch.compile(loss)`` when ``enabled`` (the ``compile`` config key), else ``loss`` itself.

    Only the loss's ``forward`` (and, through AOTAutograd, its backward) is compiled: the
    compiled module reads and writes the same parameters, and its attributes
    (``value_estimator``, ``tensor_keys``, ...) are those of ``loss``, so the update functions
    take either. Keep checkpointing ``loss`` itself (the compiled module's ``state_dict`` keys
    carry a ``_orig_mod.`` prefix). The first call compiles (tens of seconds on CPU), and that
    counts in the run's wall time; ``benchmarks/bench_updates.py`` measures when it pays off.

    Examples:
        >>> loss = nn.Linear(2, 1)
        >>> maybe_compile(loss, False) is loss
        True
    """
    return torch.compile(loss) if enabled else loss
