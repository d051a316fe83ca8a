"""The stock TorchRL losses the recipes train: ``ClipPPOLoss`` with GAE and ``SACLoss``."""
from __future__ import annotations

from typing import Any

from torch import nn
from torchrl.objectives import ClipPPOLoss, SACLoss

from torchrl_srpo.training.builders.rarl import PlayerKeys
from torchrl_srpo.transforms import RunningReturnScaling
from torchrl_srpo.transforms.segments import key_under_next

__all__ = ["make_ppo_loss", "make_reward_scaling", "make_sac_loss"]


def make_ppo_loss(actor: nn.Module, critic: nn.Module, ppo_cfg: Any, *, keys: PlayerKeys | None = None) -> ClipPPOLoss:
    """``ClipPPOLoss`` with GAE, reading the environment's reward (``SRPO.wire(loss)`` points it at the shaped one).

    The critic's distance is ``ppo.critic_loss``, weighted by ``ppo.critic_coef``; with
    ``ppo.clip_value`` the value update is clipped as the policy ratio is.

    The loss is not functional (``functional=False``: PPO has no target networks, so there are
    no parameter copies to swap into the modules at each call) and does not compute the
    explained variance we do not log; the objective is the stock one.

    ``keys`` (e.g. :data:`ADVERSARY_KEYS`) points the loss and its GAE at another player's
    action, log-prob, reward, value, advantage and value-target entries.
    """
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=ppo_cfg.clip_epsilon,
        entropy_bonus=ppo_cfg.entropy_coef > 0,
        entropy_coeff=ppo_cfg.entropy_coef,
        critic_coeff=ppo_cfg.critic_coef,
        loss_critic_type=ppo_cfg.critic_loss,
        clip_value=bool(ppo_cfg.clip_value),  # True: clipped at clip_epsilon
        normalize_advantage=True,
        functional=False,  # no target networks: skip swapping parameter copies in at every call
        log_explained_variance=False,  # a diagnostic we do not log
    )
    if keys is not None:
        loss.set_keys(action=keys.action, sample_log_prob=keys.log_prob, reward=keys.reward, value=keys.value,
                      advantage=keys.advantage, value_target=keys.value_target)
    loss.make_value_estimator(gamma=ppo_cfg.gamma, lmbda=ppo_cfg.gae_lambda)
    return loss


def make_reward_scaling(loss: ClipPPOLoss, ppo_cfg: Any) -> RunningReturnScaling | None:
    """The loss's reward scaling when ``ppo.reward_scaling`` is on (``None`` otherwise), wired into ``loss``.

    Call it after ``srpo.wire(loss)``: the scaling divides the reward the loss reads (SRPO's shaped
    one) by the running scale of the environment's returns, and points the loss and its GAE at
    the scaled reward.
    """
    if not ppo_cfg.reward_scaling:
        return None
    scaling = RunningReturnScaling(ppo_cfg.gamma, clip=ppo_cfg.reward_clip, reward=("next", loss.tensor_keys.reward))
    loss.set_keys(reward=key_under_next(scaling.tensor_keys.scaled_reward, "ppo.reward_scaling: the scaled_reward key"))
    return scaling


def make_sac_loss(actor: nn.Module, qvalue: nn.Module, sac_cfg: Any) -> SACLoss:
    """``SACLoss`` (v2, twin Q, learned temperature) on the environment's reward (``SRPO.wire(loss)``: the shaped one).

    The twin critics run one after the other (``deactivate_vmap=True``): on CPU a ``vmap``'d
    pair of small MLPs costs about twice two plain calls (batched matmuls), and the result is
    the same.
    """
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, alpha_init=sac_cfg.alpha_init, loss_function="l2",
                   deactivate_vmap=True)
    loss.make_value_estimator(gamma=sac_cfg.gamma)
    return loss
