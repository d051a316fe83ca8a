"""Short on-policy probe rollouts that score the current policy for off-policy SRPO (paper note ii).

Used by :mod:`torchrl_srpo.recipes.sac_srpo` with ``srpo.probe_episodes > 0``; a loop of one's own needs
only the three calls of :meth:`OnPolicyProbes.__call__` (see docs/training.md).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_srpo.transforms import ProbeScoreShaping, SelfReflectionScore

__all__ = ["OnPolicyProbes"]

PROBE_SEED_OFFSET = 1_000_000  # probe scenarios never coincide with training (seed + i) or evaluation ones


class OnPolicyProbes:
    """Every ``interval`` iterations, ``episodes`` on-policy episodes of the current policy score it.

    A probe rolls the stochastic policy out for ``steps`` steps in its own env (re-seeded with
    ``seed + 1_000_000 + iteration``, so a resumed run probes the same scenarios), scores the
    batch with ``score`` (a :class:`~torchrl_srpo.SelfReflectionScore` with
    ``update_reference=True``: the probe's returns also feed ``J_ref`` and ``sigma_J``) and hands
    it to ``shaping`` (:meth:`~torchrl_srpo.ProbeScoreShaping.observe_probe`), whose score the
    replayed data is shaped with until the next probe.

    Schedule: one probe before the first update, while the reference has no ``J_ref`` (that of
    ``pi_0``, Algorithm 1 line 1), then one after every ``interval``-th iteration's update and
    before the reference steps, except after the last iteration. With ``interval`` equal to the
    reference's hard-copy interval, each probe scores the policy about to be copied against the
    outgoing reference, and its returns are the new reference's ``J_ref`` exactly.

    Args:
        env: the probe env (e.g. a batched ACC env of ``episodes`` sub-envs).
        score: scores the probe batch.
        shaping: keeps the probe's score.
        episodes: episodes per probe (rounded up to whole env batches).
        steps: steps per episode (a full episode, so every probe trajectory is complete).
        interval: iterations between probes.
        seed: base seed of the probe scenarios.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_srpo import ACCConfig, ACCEnv, ProbeScoreShaping, ReferencePolicy, SelfReflectionScore
        >>> env = TransformedEnv(ACCEnv(ACCConfig(horizon=20), batch_size=4, seed=0), InitTracker())
        >>> policy = TensorDictModule(torch.nn.Linear(4, 1), ["observation"], ["action"])
        >>> reference = ReferencePolicy(policy)
        >>> probes = OnPolicyProbes(env, SelfReflectionScore(reference, gamma=0.99, update_reference=True),
        ...                         ProbeScoreShaping(lam=1.0), episodes=4, steps=20, interval=5)
        >>> probes.frames_per_probe, probes.planned_iterations(total_frames=1000, frames_per_batch=100)
        (80, 9)
        >>> probes(policy, iteration=0).batch_size  # scored probe batch; the reference now has J_ref
        torch.Size([4, 20])
        >>> reference.initialized
        True
    """

    def __init__(
        self,
        env: EnvBase,
        score: SelfReflectionScore,
        shaping: ProbeScoreShaping,
        *,
        episodes: int,
        steps: int,
        interval: int,
        seed: int = 0,
    ) -> None:
        if episodes < 1 or steps < 1 or interval < 1:
            raise ValueError(
                f"OnPolicyProbes: episodes, steps and interval must be >= 1, got {episodes}, {steps}, {interval}."
            )
        self.env, self.score, self.shaping = env, score, shaping
        self.envs_per_rollout = max(1, env.batch_size.numel())
        self.rollouts = math.ceil(episodes / self.envs_per_rollout)
        self.steps, self.interval, self.seed = int(steps), int(interval), int(seed)

    @property
    def frames_per_probe(self) -> int:
        return self.rollouts * self.envs_per_rollout * self.steps

    def num_probes(self, iterations: int) -> int:
        """Probes of a fresh run of ``iterations`` iterations: the initial one and one after every
        ``interval``-th iteration but the last."""
        return 1 + max(0, iterations - 1) // self.interval

    def planned_iterations(self, total_frames: int, frames_per_batch: int) -> int:
        """The fewest iterations whose collected and probe frames reach ``total_frames``."""
        iterations = 1
        while iterations * frames_per_batch + self.num_probes(iterations) * self.frames_per_probe < total_frames:
            iterations += 1
        return iterations

    def due_after(self, iteration: int, total_iterations: int) -> bool:
        """Whether a probe follows the update of 0-based ``iteration``."""
        return (iteration + 1) % self.interval == 0 and iteration + 1 < total_iterations

    @torch.no_grad()
    def __call__(self, policy: nn.Module, iteration: int) -> TensorDictBase:
        """Rolls out, scores and records one probe; returns the scored probe batch ``[episodes, steps]``."""
        self.env.set_seed(self.seed + PROBE_SEED_OFFSET + int(iteration))
        with set_exploration_type(ExplorationType.RANDOM):
            batches = [self.env.rollout(self.steps, policy, break_when_any_done=False) for _ in range(self.rollouts)]
        probe = torch.cat([batch.reshape(-1, self.steps) for batch in batches], 0)
        probe = self.score(probe)
        self.shaping.observe_probe(probe)
        return probe
