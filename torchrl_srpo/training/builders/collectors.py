"""Where the data comes from: the on-policy collector and SAC's replay buffer."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, Transform

from torchrl_srpo.training.builders.envs import episode_steps

__all__ = ["FrameBudget", "make_collector", "make_replay_buffer"]


@dataclass(frozen=True)
class FrameBudget:
    """How a run collects its ``collector.total_frames``: ``iterations`` batches of ``frames_per_batch``.

    A batch is ``rollout_steps`` (default: one full episode) steps of every env. With on-policy
    probes (SAC+SRPO's ``srpo.probe_episodes``) the probes' frames come out of the budget too,
    so fewer batches are collected.

    Examples:
        >>> from types import SimpleNamespace
        >>> collector_cfg = SimpleNamespace(total_frames=1000, rollout_steps=30)
        >>> FrameBudget.plan(collector_cfg, env_cfg=None, num_envs=4)
        FrameBudget(frames_per_batch=120, iterations=9)
    """

    frames_per_batch: int
    iterations: int

    @classmethod
    def plan(cls, collector_cfg: Any, env_cfg: Any, num_envs: int, probes: Any = None) -> FrameBudget:
        """The budget of ``collector_cfg`` on ``num_envs`` envs of the ``env_cfg`` task (``probes``: an
        :class:`~torchrl_srpo.training.probes.OnPolicyProbes` whose frames count too)."""
        frames_per_batch = int(collector_cfg.rollout_steps or episode_steps(env_cfg)) * max(1, int(num_envs))
        total = int(collector_cfg.total_frames)
        if probes is None:
            iterations = math.ceil(total / frames_per_batch)
        else:
            iterations = probes.planned_iterations(total, frames_per_batch)
        return cls(frames_per_batch, iterations)

    def planned_frames(self, probes: Any = None) -> int:
        """The frames a fresh run of this budget collects, the probes' included: ``collector.total_frames``
        rounded up to whole batches.

        Examples:
            >>> FrameBudget(frames_per_batch=120, iterations=9).planned_frames()
            1080
        """
        probe_frames = 0 if probes is None else probes.num_probes(self.iterations) * probes.frames_per_probe
        return self.iterations * self.frames_per_batch + probe_frames


def make_collector(
    env: EnvBase,
    policy: nn.Module,
    collector_cfg: Any,
    env_cfg: Any,
    device,
    *,
    iterations_done: int = 0,
    budget: FrameBudget | None = None,
) -> Collector | None:
    """A ``Collector`` whose every batch is ``[num_envs, rollout_steps]`` of freshly reset envs.

    Resetting at each batch makes every trajectory start inside its batch (SRPO scores whole
    trajectories) and makes a run resumable from any iteration boundary. It collects the
    batches of ``budget`` (default: :meth:`FrameBudget.plan` of the configs) that are left after
    ``iterations_done`` (of a resumed run); ``None`` is returned when none are left.
    """
    if budget is None:
        budget = FrameBudget.plan(collector_cfg, env_cfg, env.batch_size.numel())
    iterations = budget.iterations - int(iterations_done)
    if iterations < 1:
        return None  # a resumed run that has trained all its frames: nothing left to collect
    return Collector(
        env,
        policy,
        frames_per_batch=budget.frames_per_batch,
        total_frames=iterations * budget.frames_per_batch,
        reset_at_each_iter=True,
        device=device,
        auto_register_policy_transforms=False,
    )


def make_replay_buffer(sac_cfg: Any, shaping: Transform | None = None) -> TensorDictReplayBuffer:
    """A uniform replay buffer of ``sac.buffer_size`` transitions, sampling ``sac.batch_size``.

    ``shaping`` is appended as torchrl's ``Reward2GoTransform`` is, to work when data is
    written: an :class:`~torchrl_srpo.SRPO` scores the whole on-policy trajectories just
    collected, and the stored ``("next", "shaped_reward")`` is never recomputed on sampled
    minibatches (scores of on-policy data only, never of replayed data); a
    :class:`~torchrl_srpo.ProbeScoreShaping` stores rank weights then and shapes with the latest
    probe score at sample time. Extend it with whole trajectories: a flattened
    ``[num_envs * rollout_steps]`` collector batch. The buffer's ``state_dict`` holds the
    shaping's.
    """
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(sac_cfg.buffer_size)),
        batch_size=int(sac_cfg.batch_size),
    )
    if shaping is not None:
        replay_buffer.append_transform(shaping)
    return replay_buffer
