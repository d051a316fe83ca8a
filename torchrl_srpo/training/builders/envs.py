"""The configured task as a TorchRL env, and the RARL adversary appended to it."""
from __future__ import annotations

from typing import Any

import torch
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from torchrl_srpo.envs.acc.env import ACCEnv
from torchrl_srpo.envs.gym import gym_episode_steps, make_gym_env
from torchrl_srpo.training.builders.rarl import ADVERSARY_KEYS, PlayerKeys
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.transforms.adversarial import AdversarialPerturbation

__all__ = ["episode_steps", "make_adversary_env", "make_env"]


def episode_steps(env_cfg: Any) -> int:
    """Steps of one full episode of the configured task (the truncation horizon)."""
    if env_cfg.name == "acc":
        return int(env_cfg.acc.horizon)
    if env_cfg.name == "gym":
        return gym_episode_steps(to_dataclass(env_cfg.gym))
    return int(env_cfg.highway.duration * env_cfg.highway.policy_frequency)


def make_env(
    env_cfg: Any,
    *,
    seed: int,
    device: str | torch.device = "cpu",
    adversarial: bool = False,
    num_envs: int | None = None,
    overrides: dict | None = None,
) -> EnvBase:
    """The configured task as a TorchRL env, with ``InitTracker`` (episode starts for SRPO).

    A gymnasium task (``env.name=gym``) is ``num_envs`` copies of TorchRL's ``GymEnv`` (see
    :func:`~torchrl_srpo.envs.gym.make_gym_env`). Highway trains on ``env.highway.backend``: ``"batched"`` (one :class:`BatchedHighwayEnv` of
    ``num_envs`` scenes) or ``"highway_env"`` (``num_envs`` highway-env worker processes).

    The ACC env leaves out its reward terms (``reward_terms_keys=None``): training reads the
    reward only, and each leaf costs every step of the collector and every replay-buffer write
    and sample (``ACCEnv`` itself writes them by default).

    Args:
        env_cfg: the ``env`` config node.
        seed: seed of the env's randomness.
        device: device of the env's tensors.
        adversarial: highway only: the perturbed test environment.
        num_envs: overrides ``env_cfg.num_envs``.
        overrides: ACC only: per-sub-env parameter values (see :class:`ACCEnv`).
    """
    num_envs = int(num_envs if num_envs is not None else env_cfg.num_envs)
    if env_cfg.name == "gym":
        base = make_gym_env(to_dataclass(env_cfg.gym), num_envs=num_envs, seed=seed, device=device)
    elif env_cfg.name == "acc":
        base = ACCEnv(to_dataclass(env_cfg.acc), batch_size=num_envs, overrides=overrides, device=device, seed=seed,
                      reward_terms_keys=None)
    elif env_cfg.highway.backend == "batched":
        from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

        base = BatchedHighwayEnv(to_dataclass(env_cfg.highway), batch_size=num_envs, adversarial=adversarial,
                                 device=device, seed=seed)
    else:
        from torchrl_srpo.envs.highway import make_highway_env, make_highway_parallel_env

        highway_cfg = to_dataclass(env_cfg.highway)
        if num_envs > 1:
            base = make_highway_parallel_env(num_envs, highway_cfg, adversarial=adversarial, device=device, seed=seed)
        else:
            base = make_highway_env(highway_cfg, adversarial=adversarial, device=device, seed=seed)
    # A single GymEnv is already a TransformedEnv: extend its transforms rather than nest a second one.
    return TransformedEnv(base, InitTracker(), auto_unwrap=True)


def make_adversary_env(env: EnvBase, env_cfg: Any, rarl_cfg: Any, keys: PlayerKeys = ADVERSARY_KEYS) -> EnvBase:
    """Appends the RARL adversary's :class:`AdversarialPerturbation` to ``env``.

    ACC: the adversary adds up to ``rarl.disturbance_scale`` m/s^2 to the lead vehicle's
    acceleration (``mode="lead"``); highway: it adds up to that much to the ego action
    (generic ``mode="action"``). Its reward, ``-reward``, is written at
    ``("next", keys.reward)``. Without an adversary in the policy its action stays at the
    reset value 0, i.e. the nominal task.
    """
    env.append_transform(
        AdversarialPerturbation(
            rarl_cfg.disturbance_scale,
            mode="lead" if env_cfg.name == "acc" else "action",
            adversary_action_key=keys.action,
            adversary_reward_key=keys.reward,
        )
    )
    return env
