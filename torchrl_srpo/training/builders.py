"""Builders shared by the recipes: envs, networks, collectors, losses, the SRPO shaping.

Each function builds one stock TorchRL piece from a config node, so a recipe reads top to
bottom like its algorithm (see ``recipes/ppo_srpo.py``).
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss

from torchrl_srpo.envs.acc import ACCEnv
from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.transforms import RankCreditAssignment, SelfReflectionScore

__all__ = [
    "SHAPED_REWARD_KEY",
    "episode_steps",
    "make_collector",
    "make_env",
    "make_ppo_actor_critic",
    "make_ppo_loss",
    "make_srpo",
    "ppo_update",
]

SHAPED_REWARD_KEY = "shaped_reward"


def episode_steps(env_cfg: Any) -> int:
    """Steps of one full episode of the configured task (the truncation horizon)."""
    if env_cfg.name == "acc":
        return int(env_cfg.acc.horizon)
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

    Args:
        env_cfg: the ``env`` config node.
        seed: seed of the env's randomness.
        device: device of the env's tensors.
        adversarial: highway only: the perturbed test environment.
        num_envs: overrides ``env_cfg.num_envs``.
        overrides: ACC only: per-sub-env parameter values (see :class:`ACCEnv`).
    """
    num_envs = int(num_envs if num_envs is not None else env_cfg.num_envs)
    if env_cfg.name == "acc":
        base = ACCEnv(to_dataclass(env_cfg.acc), batch_size=num_envs, overrides=overrides, device=device, seed=seed)
    else:
        from torchrl_srpo.envs.highway import make_highway_env, make_highway_parallel_env

        highway_cfg = to_dataclass(env_cfg.highway)
        if num_envs > 1:
            base = make_highway_parallel_env(num_envs, highway_cfg, adversarial=adversarial, device=device, seed=seed)
        else:
            base = make_highway_env(highway_cfg, adversarial=adversarial, device=device, seed=seed)
    return TransformedEnv(base, InitTracker())


def _mlp(in_features: int, out_features: int, hidden_sizes, device) -> MLP:
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden_sizes),
        activation_class=nn.Tanh,
        device=device,
    )


class _StateIndependentScale(nn.Module):
    """``obs -> (loc, scale)`` with a learned, state-independent log standard deviation."""

    def __init__(self, loc_net: nn.Module, action_dim: int, init_log_std: float) -> None:
        super().__init__()
        self.loc_net = loc_net
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.loc_net(observation)
        return loc, self.log_std.clamp(-5.0, 2.0).exp().expand_as(loc)


def make_ppo_actor_critic(env: EnvBase, ppo_cfg: Any, device: str | torch.device = "cpu"):
    """A TanhNormal Gaussian actor and a value critic, both MLPs on ``"observation"``.

    Returns:
        ``(actor, critic)``: a :class:`~torchrl.modules.ProbabilisticActor` writing
        ``"action"`` and ``"sample_log_prob"``, and a :class:`~torchrl.modules.ValueOperator`.
    """
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec_unbatched if hasattr(env, "action_spec_unbatched") else env.action_spec
    action_dim = action_spec.shape[-1]
    loc_net = _mlp(obs_dim, action_dim, ppo_cfg.hidden_sizes, device)
    with torch.no_grad():  # small initial actions: the policy starts near "coast"
        loc_net[-1].weight.mul_(0.01)
        loc_net[-1].bias.zero_()
    policy_net = _StateIndependentScale(loc_net, action_dim, ppo_cfg.init_log_std).to(device)
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        spec=action_spec,
        return_log_prob=True,
    )
    critic = ValueOperator(_mlp(obs_dim, 1, ppo_cfg.hidden_sizes, device), in_keys=["observation"])
    return actor, critic


def make_srpo(srpo_cfg: Any, actor: nn.Module, gamma: float, eval_env: EnvBase | None = None):
    """The SRPO shaping chain and its reference policy, or ``(None, None)`` when disabled.

    Returns:
        ``(shaping, reference)``: ``Compose(SelfReflectionScore, RankCreditAssignment)``,
        which writes ``("next", "shaped_reward")``, and the :class:`ReferencePolicy`.
    """
    if not srpo_cfg.enabled:
        return None, None
    reference = ReferencePolicy(
        actor,
        mode=srpo_cfg.reference_mode,
        update_interval=srpo_cfg.update_interval,
        beta=srpo_cfg.beta,
        sigma_beta=srpo_cfg.sigma_beta,
        eval_env=eval_env,
        eval_episodes=srpo_cfg.eval_episodes,
        gamma=gamma,
    )
    shaping = Compose(
        SelfReflectionScore(reference, gamma=gamma, g_max=srpo_cfg.g_max, eps=srpo_cfg.eps, update_reference=True),
        RankCreditAssignment(
            lam=srpo_cfg.lam,
            proxy=srpo_cfg.proxy,
            power=srpo_cfg.power,
            credit=srpo_cfg.credit,
            gamma=gamma,
            max_shaping=srpo_cfg.max_shaping,
            out_keys=["srpo_weight", ("next", SHAPED_REWARD_KEY)],
        ),
    )
    return shaping, reference


def make_ppo_loss(actor: nn.Module, critic: nn.Module, ppo_cfg: Any, *, shaped: bool) -> ClipPPOLoss:
    """``ClipPPOLoss`` with GAE; with ``shaped=True`` GAE reads ``("next", "shaped_reward")``."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=ppo_cfg.clip_epsilon,
        entropy_bonus=ppo_cfg.entropy_coef > 0,
        entropy_coeff=ppo_cfg.entropy_coef,
        critic_coeff=ppo_cfg.critic_coef,
        normalize_advantage=True,
    )
    if shaped:
        loss.set_keys(reward=SHAPED_REWARD_KEY)
    loss.make_value_estimator(gamma=ppo_cfg.gamma, lmbda=ppo_cfg.gae_lambda)
    return loss


def make_collector(
    env: EnvBase, policy: nn.Module, collector_cfg: Any, env_cfg: Any, device, frames_done: int = 0
) -> Collector:
    """A ``Collector`` whose every batch is ``[num_envs, rollout_steps]`` of freshly reset envs.

    Resetting at each batch makes every trajectory start inside its batch (SRPO scores whole
    trajectories) and makes a run resumable from any iteration boundary. ``frames_done`` frames
    (of a resumed run) are deducted from ``collector_cfg.total_frames``.
    """
    rollout_steps = collector_cfg.rollout_steps or episode_steps(env_cfg)
    frames_per_batch = rollout_steps * max(1, env.batch_size.numel())
    iterations = math.ceil(collector_cfg.total_frames / frames_per_batch) - frames_done // frames_per_batch
    if iterations < 1:
        raise ValueError(
            f"collector.total_frames={collector_cfg.total_frames} is already reached ({frames_done} frames done); "
            "raise it to continue the run"
        )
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


def ppo_update(
    loss: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    data: TensorDictBase,
    ppo_cfg: Any,
) -> dict[str, float]:
    """GAE on the batch, then ``epochs`` passes of shuffled minibatches of the clipped objective.

    Returns:
        Mean of each loss term over the update, and the mean advantage before normalisation.
    """
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
    flat = data.reshape(-1)
    num_steps = flat.numel()
    minibatch = min(int(ppo_cfg.minibatch_size), num_steps)
    params = list(loss.parameters())
    totals: dict[str, float] = {}
    count = 0
    for _ in range(int(ppo_cfg.epochs)):
        permutation = torch.randperm(num_steps, device=flat.device)
        for start in range(0, num_steps - minibatch + 1, minibatch):
            batch = flat[permutation[start : start + minibatch]]
            terms = loss(batch)
            total = terms["loss_objective"] + terms["loss_critic"] + terms.get("loss_entropy", 0.0)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, ppo_cfg.max_grad_norm)
            optimizer.step()
            for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction"):
                if key in terms.keys():
                    totals[key] = totals.get(key, 0.0) + float(terms[key].detach().mean())
            count += 1
    stats = {key: value / max(count, 1) for key, value in totals.items()}
    stats["advantage_mean"] = float(data["advantage"].mean())
    return stats
