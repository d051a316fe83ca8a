"""Evaluation on a gymnasium task: the policy's episode return on seeded episodes, deterministic or sampled."""
from __future__ import annotations

from typing import Any

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_srpo.envs.gym import GymTaskConfig, close_env, gym_episode_steps, make_gym_env

__all__ = ["evaluate_gym", "first_episode_returns"]


def first_episode_returns(rewards: torch.Tensor, done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of each env's first episode in a ``[num_envs, steps]`` rollout.

    An env whose first episode does not end inside the rollout counts its whole rollout (the
    rollout is one episode horizon long, so that only happens for a task without a time limit).

    Examples:
        >>> rewards = torch.ones(2, 4)
        >>> done = torch.tensor([[0, 1, 0, 1], [0, 0, 0, 0]]).bool()
        >>> first_episode_returns(rewards, done)
        (tensor([2., 4.]), tensor([2, 4]))
    """
    steps = rewards.shape[-1]
    ended = done.any(-1)
    first_done = torch.where(ended, done.int().argmax(-1), torch.full_like(ended, steps - 1, dtype=torch.long))
    inside = torch.arange(steps, device=rewards.device) <= first_done.unsqueeze(-1)
    return (rewards * inside).sum(-1), first_done + 1


@torch.no_grad()
def evaluate_gym(
    actor: nn.Module,
    cfg: GymTaskConfig,
    *,
    episodes: int,
    seed: int,
    device: str | torch.device = "cpu",
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    deterministic: bool = True,
) -> dict[str, Any]:
    """The ``actor``'s return on ``episodes`` episodes of the task, seeded ``seed, seed + 1, ...``.

    The episodes run side by side, one copy of the task each (a ``SerialEnv``), until each copy's
    first episode has ended (at most one episode horizon); each copy's first episode is scored.
    Torch's thread count is left as it was (closing a ``SerialEnv`` raises it).

    ``deterministic=False`` samples the actions, as training does: the policy whose return a
    training curve shows, here on whole fresh episodes. Its draws come from torch's generator
    seeded with ``seed`` in a forked RNG state, so the score is reproducible and the caller's
    random stream is left as it was.

    Returns:
        ``return_mean``, ``return_std``, ``return_min``, ``return_max``, ``episode_length_mean``,
        ``episodes`` and ``eval_seed`` (the seed of the first episode).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"])
        >>> result = evaluate_gym(actor, GymTaskConfig(id="Pendulum-v1"), episodes=2, seed=0)
        >>> result["episodes"], result["episode_length_mean"], result["eval_seed"]
        (2, 200.0, 0)
    """
    env = make_gym_env(cfg, num_envs=int(episodes), seed=int(seed), device=device)
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    on = torch.device(device)
    forked = [on.index or 0] if on.type == "cuda" else []  # the generators the draws come from
    try:
        with torch.random.fork_rng(devices=forked), set_exploration_type(exploration):
            torch.manual_seed(int(seed))
            rollout = env.rollout(gym_episode_steps(cfg), actor, break_when_any_done=False, break_when_all_done=True)
    finally:
        close_env(env)
    rollout = rollout.reshape(int(episodes), -1)
    returns, lengths = first_episode_returns(rollout[reward_key].squeeze(-1).double(),
                                             rollout[done_key].squeeze(-1))
    return {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()) if returns.numel() > 1 else 0.0,
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "episode_length_mean": float(lengths.double().mean()),
        "episodes": int(episodes),
        "eval_seed": int(seed),
    }
