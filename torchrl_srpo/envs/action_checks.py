"""The action check of the batched envs: a wrong shape or a NaN / inf action fails, naming the sub-envs."""
from __future__ import annotations

import torch
from tensordict.utils import NestedKey

__all__ = ["check_batched_action"]


def check_batched_action(action: torch.Tensor | None, shape: tuple[int, ...], env_name: str, key: NestedKey) -> None:
    """Checks a batch of actions: present, exactly ``shape``, every value finite.

    The finite check is one ``isfinite().all()`` reduction; the sub-envs at fault are only
    looked up when it fails.

    Args:
        action: the batch of actions (``None``: the input tensordict has none).
        shape: the expected shape, batch dimensions first.
        env_name: names the env in the message.
        key: the action's key, for the message.

    Raises:
        KeyError: no action, naming its key.
        ValueError: naming the key and the expected and actual shapes, or the sub-envs
            holding a non-finite value.

    Examples:
        >>> check_batched_action(torch.tensor([[0.0], [float("nan")]]), (2, 1), "ACCEnv", "action")
        Traceback (most recent call last):
        ...
        ValueError: ACCEnv: non-finite 'action' in sub-env(s) [1] (1 of 2), e.g. nan
    """
    if action is None:
        raise KeyError(f"{env_name}.step: the input tensordict has no {key!r} entry (the action to step with, "
                       f"shape {tuple(shape)})")
    if tuple(action.shape) != tuple(shape):
        raise ValueError(f"{env_name}: {key!r} must have shape {tuple(shape)}, got shape {tuple(action.shape)}")
    if not torch.isfinite(action).all():
        num_envs = int(torch.Size(shape[:-1]).numel()) if len(shape) > 1 else 1
        bad_value = ~torch.isfinite(action.reshape(num_envs, -1))
        bad = bad_value.any(-1).nonzero().squeeze(-1)
        example = action.reshape(num_envs, -1)[bad_value][0].item()
        more = " ..." if bad.numel() > 10 else ""
        raise ValueError(f"{env_name}: non-finite {key!r} in sub-env(s) {bad[:10].tolist()}{more} "
                         f"({bad.numel()} of {num_envs}), e.g. {example}")
