"""Builders shared by the recipes, one category a module: each builds one stock TorchRL piece from a config node.

:mod:`~.runtime` (seeding, threads, compile), :mod:`~.envs` (the task, the RARL adversary),
:mod:`~.models` (actors and critics), :mod:`~.srpo` (off-policy SRPO scored by probes),
:mod:`~.losses` (``ClipPPOLoss``, ``SACLoss``), :mod:`~.collectors` (collector, replay buffer),
:mod:`~.rarl` (the players' keys and turns). The update steps live in
:mod:`torchrl_srpo.training.updates`. A recipe reads top to bottom like its algorithm (see
:mod:`torchrl_srpo.recipes.ppo_srpo`).
"""
from __future__ import annotations

from torchrl_srpo.training.builders.collectors import FrameBudget, make_collector, make_replay_buffer
from torchrl_srpo.training.builders.envs import episode_steps, make_adversary_env, make_env
from torchrl_srpo.training.builders.losses import make_ppo_loss, make_reward_scaling, make_sac_loss
from torchrl_srpo.training.builders.models import (
    make_adversary_actor_critic,
    make_encoder,
    make_ppo_actor_critic,
    make_sac_actor_critic,
    update_observation_statistics,
)
from torchrl_srpo.training.builders.rarl import ADVERSARY_KEYS, PlayerKeys, rarl_player
from torchrl_srpo.training.builders.runtime import maybe_compile, setup_torch
from torchrl_srpo.training.builders.srpo import RECIPE_SRPO_CHECKS, SHAPED_REWARD_KEY, make_probe_srpo
from torchrl_srpo.training.updates import ppo_epochs, ppo_minibatch_keys, sac_update

__all__ = [
    "ADVERSARY_KEYS",
    "FrameBudget",
    "PlayerKeys",
    "RECIPE_SRPO_CHECKS",
    "SHAPED_REWARD_KEY",
    "episode_steps",
    "make_adversary_actor_critic",
    "make_adversary_env",
    "make_collector",
    "make_encoder",
    "make_env",
    "make_ppo_actor_critic",
    "make_ppo_loss",
    "make_reward_scaling",
    "make_probe_srpo",
    "make_replay_buffer",
    "make_sac_actor_critic",
    "make_sac_loss",
    "maybe_compile",
    "ppo_epochs",
    "ppo_minibatch_keys",
    "rarl_player",
    "sac_update",
    "setup_torch",
    "update_observation_statistics",
]
