"""Where the data comes from: the on-policy collector and SAC's replay buffer."""
from __future__ import annotations

import math
from typing import Any

from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, Transform

from torchrl_srpo.training.builders.envs import episode_steps

__all__ = ["make_collector", "make_replay_buffer"]


def make_collector(
    env: EnvBase, policy: nn.Module, collector_cfg: Any, env_cfg: Any, device, frames_done: int = 0
) -> Collector | None:
    """A ``Collector`` whose every batch is ``[num_envs, rollout_steps]`` of freshly reset envs.

    Resetting at each batch makes every trajectory start inside its batch (SRPO scores whole
    trajectories) and makes a run resumable from any iteration boundary. ``frames_done`` frames
    (of a resumed run) are deducted from ``collector_cfg.total_frames``; ``None`` is returned
    when none are left.
    """
    rollout_steps = collector_cfg.rollout_steps or episode_steps(env_cfg)
    frames_per_batch = rollout_steps * max(1, env.batch_size.numel())
    iterations = math.ceil(collector_cfg.total_frames / frames_per_batch) - frames_done // frames_per_batch
    if iterations < 1:
        return None  # a resumed run that has trained all its frames: nothing left to collect
    total_frames = iterations * frames_per_batch
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        reset_at_each_iter=True,
        device=device,
        auto_register_policy_transforms=False,
    )


def make_replay_buffer(sac_cfg: Any, shaping: Transform | None = None, *, invert: bool = True) -> TensorDictReplayBuffer:
    """A uniform replay buffer of ``sac.buffer_size`` transitions, sampling ``sac.batch_size``.

    With ``shaping`` (the SRPO chain of :func:`make_srpo`), the chain runs when a batch is
    *written* (``append_transform(..., invert=True)``): it scores the whole on-policy
    trajectories just collected, and the stored ``("next", "shaped_reward")`` is never
    recomputed on sampled minibatches (scores of on-policy data only, never of replayed data). Extend it with whole
    trajectories: a flattened ``[num_envs * rollout_steps]`` collector batch.

    ``invert=False`` appends ``shaping`` as is: a :class:`~torchrl_srpo.ProbeScoreShaping`
    then stores rank weights at write time and shapes with the latest probe score at sample time.
    """
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(sac_cfg.buffer_size)),
        batch_size=int(sac_cfg.batch_size),
    )
    if shaping is not None:
        replay_buffer.append_transform(shaping, invert=invert)
    return replay_buffer
