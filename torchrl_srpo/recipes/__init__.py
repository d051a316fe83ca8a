"""The recipes: the training, evaluation and study commands, each a module with a ``main``.

Each runs as ``python -m torchrl_srpo.recipes.<name>`` from an installed package (``--help``
prints its usage), and as ``python recipes/<name>.py`` from a source checkout (a shim that calls
the same ``main``):

==================  ===================================================================
module              what it does
==================  ===================================================================
``ppo_srpo``        trains PPO+SRPO (the main job); ``recipe=ppo``: the PPO baseline
``ppo``             the PPO baseline (``ppo_srpo`` with ``recipe=ppo``)
``sac_srpo``        trains SAC+SRPO; ``recipe=sac``: the SAC baseline
``sac``             the SAC baseline (``sac_srpo`` with ``recipe=sac``)
``rarl``            trains RARL (robust adversarial RL) with PPO
``evaluate``        scores trained runs on the paper's test conditions
``study``           reruns one of the paper's studies: every method, several seeds
``study_report``    writes a study's statistics report from its results
==================  ===================================================================

The recipe registry (:mod:`torchrl_srpo.training.registry`) names the module that trains each
recipe; a study starts it as ``python -m <module>``, in its own process.
"""
from __future__ import annotations

import sys

__all__ = ["command"]


def command(name: str) -> str:
    """The command that runs recipe module ``name`` as this process was started, for what a
    study records and prints: ``python -m torchrl_srpo.recipes.<name>`` when it runs as that
    module, else the source checkout's ``python recipes/<name>.py`` (also for an in-process call).

    Examples:
        >>> command("study")
        'python recipes/study.py'
    """
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name == f"{__name__}.{name}":
        return f"python -m {__name__}.{name}"
    return f"python recipes/{name}.py"
