"""Reward scaling by a running standard deviation of the discounted return, for the loss's reward only."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_srpo.transforms._base import TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import TrajectorySegments, read_step_tensor, write_step_tensor

__all__ = ["RunningReturnScaling", "accumulated_returns"]

_MAX_LOG_DISCOUNT = 300.0  # gamma**-position stays below 1e130: float64 sums keep their precision


def accumulated_returns(segments: TrajectorySegments, rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """``[M]`` discounted sum of the rewards so far at every step, ``R_t = gamma R_{t-1} + r_t``, 0 at each segment's start.

    Vectorised over the whole batch: within a segment ``R_t = gamma**p_t sum_{k <= t} gamma**-p_k r_k``
    (``p`` the step's position), one cumulative sum in float64.

    Raises:
        ValueError: a segment is so long that ``gamma**-length`` leaves float64's precision.
    """
    position = segments.position.to(torch.float64)
    r = rewards.to(torch.float64)
    if gamma == 0.0:
        return r
    if gamma == 1.0:
        weighted, undo = r, None
    else:
        log_discount = -math.log(gamma)
        longest = float(position.max()) if position.numel() else 0.0
        if longest * log_discount > _MAX_LOG_DISCOUNT:
            raise ValueError(
                f"accumulated_returns: a trajectory of {int(longest) + 1} steps at gamma={gamma} is too long for "
                f"one float64 pass (gamma**-{int(longest)} overflows its precision); collect shorter batches."
            )
        undo = torch.exp(-log_discount * position)  # gamma**p
        weighted = r / undo
    total = weighted.cumsum(0)
    before_start = total[segments.starts] - weighted[segments.starts]
    within = total - segments.broadcast(before_start)
    return within if undo is None else within * undo


class RunningReturnScaling(TrajectoryBatchTransform):
    """Divides the loss's reward by a running standard deviation of the discounted return, then clips it.

    This is the reward scaling of CleanRL's MuJoCo PPO and Stable-Baselines3's ``VecNormalize``
    (gymnasium's ``NormalizeReward``): at every step the discounted sum of the rewards so far,
    ``R_t = gamma R_{t-1} + r_t`` (0 at an episode's start), feeds a running variance, and the
    reward the loss sees is ``clip(r_t / sqrt(var + eps), -clip, clip)``. It keeps the value
    targets near unit scale whatever the task's reward scale, so the critic's gradient does not
    swamp the actor's under a shared gradient-norm clip.

    Two rewards are read: ``return_reward`` (the environment's) feeds the statistics, and
    ``reward`` (the one the loss reads, e.g. SRPO's shaped reward) is the one divided. Dividing
    the shaped reward ``r + lambda g w`` by the same scale as ``r`` keeps SRPO's strength relative
    to the task's reward. The environment's reward is left as it is, and so are the logged and
    evaluated returns.

    The statistics are updated with every step of a batch before that batch is scaled (gymnasium
    updates them step by step). An episode starts at each done or truncated flag, and at the first
    step of a batch row: a trajectory carried over from an earlier batch restarts its sum there.
    They are buffers, saved and restored with :meth:`state_dict`.

    Args:
        gamma: discount of the accumulated return (the loss's ``gamma``).
        clip: bound of the scaled reward (> 0; ``math.inf``: no clip).
        eps: added to the variance before its square root.
        return_reward: the reward whose accumulated returns set the scale. Defaults to ``("next", "reward")``.
        reward: the reward that is scaled. Defaults to ``("next", "reward")``.
        scaled_reward: where the scaled reward is written. Defaults to ``("next", "scaled_reward")``.
        done_keys: keys marking the last step of a trajectory.
        traj_key: per-step trajectory ids, used when present.
        mask_key: valid-step mask of padded trajectory batches; padding neither counts nor is scaled.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.full((1, 4, 1), 2.0),
        ...                           "done": torch.zeros(1, 4, 1, dtype=torch.bool)}}, [1, 4])
        >>> scaling = RunningReturnScaling(gamma=0.5)
        >>> scaling(td)["next", "scaled_reward"].squeeze(-1)  # returns 2, 3, 3.5, 3.75 set the scale
        tensor([[2.9832, 2.9832, 2.9832, 2.9832]])
        >>> round(scaling.scale.item(), 4)
        0.6704
    """

    @dataclass
    class _AcceptedKeys(TrajectoryBatchTransform._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            return_reward (NestedKey): the reward whose accumulated returns set the scale.
                Defaults to ``("next", "reward")``.
            reward (NestedKey): the reward that is divided by the scale. Defaults to ``("next", "reward")``.
            scaled_reward (NestedKey): where the scaled reward is written.
                Defaults to ``("next", "scaled_reward")``.
            done (sequence of NestedKey): the keys marking the last step of a trajectory.
                Defaults to ``(("next", "done"), ("next", "truncated"))``.
            traj_ids (NestedKey): per-step trajectory ids, used when present (``None``: not read).
                Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): valid-step mask of padded trajectory batches (``None``: not read).
                Defaults to ``("collector", "mask")``.
        """

        return_reward: NestedKey = ("next", "reward")
        reward: NestedKey = ("next", "reward")
        scaled_reward: NestedKey = ("next", "scaled_reward")

    _in_key_fields = ("return_reward", "reward")
    _out_key_fields = ("scaled_reward",)

    def __init__(
        self,
        gamma: float,
        *,
        clip: float = 10.0,
        eps: float = 1e-8,
        return_reward: NestedKey | None = None,
        reward: NestedKey | None = None,
        scaled_reward: NestedKey | None = None,
        done_keys: Sequence[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        mask_key: NestedKey | None = ("collector", "mask"),
    ) -> None:
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"RunningReturnScaling: gamma must be in [0, 1], got gamma={gamma}.")
        if not clip > 0:
            raise ValueError(f"RunningReturnScaling: clip must be > 0, got clip={clip}.")
        if not (math.isfinite(eps) and eps > 0):
            raise ValueError(f"RunningReturnScaling: eps must be finite and > 0, got eps={eps}.")
        super().__init__()
        self._init_tensor_keys(return_reward=return_reward, reward=reward, scaled_reward=scaled_reward,
                               done=done_keys, traj_ids=traj_key, mask=mask_key)
        self.gamma, self.clip, self.eps = float(gamma), float(clip), float(eps)
        # gymnasium's RunningMeanStd starts from a count of 1e-4 at mean 0, variance 1.
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))

    @property
    def scale(self) -> torch.Tensor:
        """The divisor of the next batch's rewards so far, ``sqrt(var + eps)``."""
        return (self.var + self.eps).sqrt()

    def _update(self, values: torch.Tensor) -> None:
        """Merges a batch's mean and variance into the running ones (Chan et al.'s parallel update)."""
        n = values.numel()
        if n == 0:
            return
        batch_mean = values.mean()
        batch_var = values.var(unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        source = read_step_tensor(tensordict, keys.return_reward)
        rewards = read_step_tensor(tensordict, keys.reward)
        segments = self.segments(tensordict)
        real = ~segments.broadcast(segments.padding)
        self._update(accumulated_returns(segments, source, self.gamma)[real])
        scaled = (rewards.to(torch.float64) / self.scale).clamp(-self.clip, self.clip)
        scaled = torch.where(real, scaled, torch.zeros_like(scaled))
        write_step_tensor(tensordict, keys.scaled_reward, scaled.to(rewards.dtype), like=keys.reward)
        return tensordict
