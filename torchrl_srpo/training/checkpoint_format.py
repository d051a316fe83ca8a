"""Reading checkpoints written by earlier versions of the package in today's format.

Each upgrade names what changed and rewrites a loaded checkpoint dict in place, so
:func:`~torchrl_srpo.training.run.read_checkpoint` hands every caller (resume, evaluation)
the current format; nothing on disk is rewritten.
"""
from __future__ import annotations

from typing import Any

import torch

__all__ = ["upgrade_checkpoint"]

LEGACY_SCALE = "log_std"
LEGACY_MEAN = "loc_net."
SCALE = "1.state_independent_scale"
MEAN = "0."


def _upgrade_policy_scale(checkpoint: dict) -> None:
    """The PPO policies' state-independent scale, before it was tensordict's ``AddStateIndependentNormalScale``.

    The policy net was one module holding ``log_std`` and the mean network ``loc_net``; it is
    now ``Sequential(mean network, AddStateIndependentNormalScale)``, so the same values are
    ``0.*`` and ``1.state_independent_scale``. The parameter order changed with it (the scale
    came first, now it comes after the mean network), so every optimizer over such a policy
    has the state of that run of parameters rotated back into place. The run is found by the
    shapes of the policy's parameters, in the order the old module listed them.
    """
    states = checkpoint.get("state", {})
    legacy_runs = []  # per legacy policy: the shapes of [log_std, loc_net params...], old order
    for name, state in list(states.items()):
        if not isinstance(state, dict):
            continue
        prefixes = [key[: -len(LEGACY_SCALE)] for key in state
                    if key.endswith("." + LEGACY_SCALE) or key == LEGACY_SCALE]
        if not prefixes:
            continue
        renamed = {}
        for key, value in state.items():
            prefix = next((p for p in prefixes if key.startswith(p)), None)
            rest = key[len(prefix):] if prefix is not None else None
            if rest == LEGACY_SCALE:
                key = prefix + SCALE
            elif rest is not None and rest.startswith(LEGACY_MEAN):
                key = prefix + MEAN + rest[len(LEGACY_MEAN):]
            renamed[key] = value
        states[name] = renamed
        if name in ("actor", "adversary"):  # the trained policies (a reference holds a copy of one)
            for prefix in prefixes:
                run = [state[prefix + LEGACY_SCALE]] + [v for k, v in state.items() if k.startswith(prefix + LEGACY_MEAN)]
                legacy_runs.append([tuple(t.shape) for t in run])
    for state in states.values():
        if isinstance(state, dict) and "param_groups" in state and "state" in state:
            for shapes in legacy_runs:
                _rotate_optimizer_run(state, shapes)


def _rotate_optimizer_run(optimizer_state: dict, shapes: list[tuple]) -> None:
    """Moves the state of the parameter run with ``shapes`` (old order) to the new order (scale last)."""
    per_param = optimizer_state["state"]

    def shape_of(index: int) -> tuple | None:
        entry = per_param.get(index, {})
        tensor = next((v for k, v in entry.items() if k != "step" and isinstance(v, torch.Tensor)), None)
        return tuple(tensor.shape) if tensor is not None else None

    for group in optimizer_state["param_groups"]:
        ids = list(group["params"])
        for start in range(len(ids) - len(shapes) + 1):
            run = ids[start:start + len(shapes)]
            if [shape_of(i) for i in run] == shapes:
                old = {i: per_param[i] for i in run}
                for new_index, old_index in zip(run, run[1:] + run[:1]):  # scale state to the end
                    per_param[new_index] = old[old_index]
                return


def upgrade_checkpoint(checkpoint: dict) -> dict:
    """``checkpoint`` (a loaded checkpoint dict) in the current format; returns it.

    Examples:
        >>> ckpt = {"state": {"actor": {"m.log_std": torch.zeros(1), "m.loc_net.0.weight": torch.ones(1, 2)}}}
        >>> sorted(upgrade_checkpoint(ckpt)["state"]["actor"])
        ['m.0.0.weight', 'm.1.state_independent_scale']
    """
    _upgrade_policy_scale(checkpoint)
    return checkpoint
