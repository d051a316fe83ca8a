"""Episode statistics of collected batches."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_srpo.transforms.segments import complete_trajectories, read_step_tensor, segment_batch

__all__ = ["complete_episode_returns"]


def complete_episode_returns(
    tensordict: TensorDictBase,
    *,
    gamma: float = 1.0,
    reward_key: NestedKey = ("next", "reward"),
    init_key: NestedKey = "is_init",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns of the episodes that start and end inside the batch.

    An episode is complete when its last step is done and, if the batch carries
    ``InitTracker``'s ``init_key``, its first step is flagged as an episode start.

    Returns:
        ``(returns, discounted_returns, lengths)``, one entry per complete episode.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.ones(5, 1),
        ...                           "done": torch.tensor([0, 1, 0, 0, 0]).bool().unsqueeze(-1)}}, [5])
        >>> complete_episode_returns(td)[0]
        tensor([2.])
    """
    segments = segment_batch(tensordict)
    rewards = read_step_tensor(tensordict, reward_key)
    complete = complete_trajectories(tensordict, segments, init_key)
    returns = segments.segment_sum(rewards.double()).to(rewards.dtype)
    discounted = segments.discounted_returns(rewards, gamma)
    return returns[complete], discounted[complete], segments.lengths[complete]
