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


def _upgrade_srpo_state(checkpoint: dict) -> None:
    """SRPO's state, before it was one object: the reference policy and the shaping chain apart.

    A run then saved ``reference`` (the :class:`~torchrl_srpo.ReferencePolicy`) and ``shaping``
    (``Compose([AdvantageEstimate,] SelfReflectionScore, RankCreditAssignment)``, whose last
    transform holds the relative clip's running scales), or, off-policy, that chain inverted in
    the replay buffer's transforms; :class:`~torchrl_srpo.SRPO` holds them as ``reference.*`` and
    ``credit.*`` of one state: ``srpo``, or the replay buffer's first transform. Its own running
    sums (the measured shaping scale) start from zero where the old run had none.
    """
    states = checkpoint.get("state", {})
    if "srpo" in states or "reference" not in states:
        return
    inverted = "transforms.0.transform."  # the off-policy chain, appended inverted to the replay buffer
    buffer_transforms = states.get("replay_buffer", {}).get("_transforms", {})
    if "shaping" in states:
        states["srpo"] = _srpo_state(states.pop("reference"), states.pop("shaping"), "transforms.")
    elif any(key.startswith(inverted) for key in buffer_transforms):
        chain = {key[len(inverted):]: value for key, value in buffer_transforms.items() if key.startswith(inverted)}
        srpo = _srpo_state(states.pop("reference"), chain, "transforms.")
        states["replay_buffer"]["_transforms"] = {f"transforms.0.{key}": value for key, value in srpo.items()}


def _srpo_state(reference: dict, chain: dict, prefix: str) -> dict:
    """``reference.*`` from the reference policy's state, ``credit.*`` from the chain's last transform."""
    state = {f"reference.{key}": value for key, value in reference.items()}
    last = max((int(key[len(prefix):].split(".")[0]) for key in chain if key.startswith(prefix)), default=0)
    credit = f"{prefix}{last}."
    state.update({f"credit.{key[len(credit):]}": value for key, value in chain.items() if key.startswith(credit)})
    return state


def upgrade_checkpoint(checkpoint: dict) -> dict:
    """``checkpoint`` (a loaded checkpoint dict) in the current format; returns it.

    Examples:
        >>> ckpt = {"state": {"actor": {"m.log_std": torch.zeros(1), "m.loc_net.0.weight": torch.ones(1, 2)}}}
        >>> sorted(upgrade_checkpoint(ckpt)["state"]["actor"])
        ['m.0.0.weight', 'm.1.state_independent_scale']
    """
    _upgrade_policy_scale(checkpoint)
    _upgrade_srpo_state(checkpoint)
    return checkpoint
