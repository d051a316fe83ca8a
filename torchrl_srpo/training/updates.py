"""The update steps of Algorithm 1: PPO epochs on a collected batch, SAC gradient steps on the replay buffer."""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import ClipPPOLoss, SACLoss, SoftUpdate

__all__ = ["PPO_LOGGED_TERMS", "ppo_epochs", "ppo_minibatch_keys", "sac_update", "schedule_learning_rate"]

PPO_LOGGED_TERMS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")


def schedule_learning_rate(optimizer: torch.optim.Optimizer, ppo_cfg: Any, iteration: int, iterations: int) -> float:
    """Sets the learning rate of the update after ``iteration`` batches of ``iterations`` (``ppo.lr_schedule``).

    ``constant``: ``ppo.lr``; ``linear``: ``ppo.lr * (1 - iteration / iterations)``, CleanRL's
    annealing (the last update still moves, at ``lr / iterations``).

    Returns:
        The rate set.

    Examples:
        >>> from torchrl_srpo.training.config import PPOConfig
        >>> optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1.0)
        >>> schedule_learning_rate(optimizer, PPOConfig(lr=3e-4, lr_schedule="linear"), 250, 1000)
        0.000225
    """
    lr = float(ppo_cfg.lr)
    if ppo_cfg.lr_schedule == "linear":
        lr *= 1.0 - iteration / max(1, iterations)
    for group in optimizer.param_groups:
        group["lr"] = lr
    return lr


def ppo_minibatch_keys(loss: ClipPPOLoss) -> list[NestedKey]:
    """The entries of a batch that ``loss`` reads once the advantage is computed.

    Minibatches of only these entries are what :func:`ppo_epochs` indexes each step: the
    collector's batch holds ~3x more (rewards, done flags, ``"next"``, SRPO's entries).
    """
    keys = loss.tensor_keys
    wanted = [*loss.actor_network.in_keys, keys.action, keys.sample_log_prob, keys.advantage, keys.value_target]
    if loss.critic_network is not None:
        wanted += list(loss.critic_network.in_keys)
    if getattr(loss, "clip_value", None):
        wanted.append(keys.value)
    return list(dict.fromkeys(wanted))  # ordered, without duplicates


def ppo_epochs(
    loss: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    data: TensorDictBase,
    ppo_cfg: Any,
) -> dict[str, float]:
    """``epochs`` passes of shuffled minibatches of the clipped objective, on a batch whose advantage is computed.

    Each epoch gathers the batch (only the entries the loss reads) in one random permutation and
    walks it in contiguous ``minibatch_size`` slices (views, not copies). The loss terms are
    stacked on the device and read back once, after the last step: no host sync per step.

    Args:
        loss: a ``ClipPPOLoss`` (:func:`~torchrl_srpo.training.builders.make_ppo_loss`), or its ``torch.compile``'d module
            (:func:`~torchrl_srpo.training.builders.maybe_compile`): attributes are read through it, ``forward`` runs compiled.
        optimizer: the optimizer of ``loss.parameters()``.
        data: the collected batch, holding the advantage and value target (``loss.value_estimator(data)``).
        ppo_cfg: the ``ppo`` config node (``epochs``, ``minibatch_size``, ``max_grad_norm``).

    Returns:
        Mean of each loss term over the update, and the mean and mean absolute advantage before
        normalisation.

    Raises:
        KeyError: the batch has no advantage yet.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from torchrl_srpo.envs import ACCEnv
        >>> from torchrl_srpo.training.builders import make_ppo_actor_critic, make_ppo_loss
        >>> from torchrl_srpo.training.config import PPOConfig
        >>> cfg = PPOConfig(epochs=2, minibatch_size=40)
        >>> env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
        >>> actor, critic = make_ppo_actor_critic(env, cfg)
        >>> loss = make_ppo_loss(actor, critic, cfg)
        >>> optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr, fused=True)
        >>> with torch.no_grad():
        ...     data = env.rollout(20, actor)  # [4, 20], like a collector batch
        ...     _ = loss.value_estimator(data)  # GAE
        >>> stats = ppo_epochs(loss, optimizer, data, cfg)
        >>> sorted(stats)
        ['advantage_abs', 'advantage_mean', 'clip_fraction', 'entropy', 'kl_approx', 'loss_critic', 'loss_entropy', 'loss_objective']
    """
    if loss.tensor_keys.advantage not in data.keys(True):
        raise KeyError(
            f"ppo_epochs: the batch has no {loss.tensor_keys.advantage!r}: compute it first, "
            "`with torch.no_grad(): loss.value_estimator(data)`."
        )
    flat = data.select(*ppo_minibatch_keys(loss)).reshape(-1)
    num_steps = flat.numel()
    minibatch = min(int(ppo_cfg.minibatch_size), num_steps)
    params = list(loss.parameters())
    max_grad_norm = float(ppo_cfg.max_grad_norm)  # read once: a config node's attribute costs ~10 us
    logged = [key for key in PPO_LOGGED_TERMS if key in loss.out_keys]
    history = []
    for _ in range(int(ppo_cfg.epochs)):
        shuffled = flat[torch.randperm(num_steps, device=flat.device)]
        for start in range(0, num_steps - minibatch + 1, minibatch):
            terms = loss(shuffled[start : start + minibatch])
            total = terms["loss_objective"] + terms["loss_critic"] + terms.get("loss_entropy", 0.0)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True)
            optimizer.step()
            history.append(torch.stack([terms[key].detach() for key in logged]))
    means = torch.stack(history).mean(0).tolist() if history else [float("nan")] * len(logged)
    stats = dict(zip(logged, means))
    advantage = data[loss.tensor_keys.advantage]  # |advantage|: the scale SRPO's |lambda g w| is compared with
    stats["advantage_mean"], stats["advantage_abs"] = torch.stack((advantage.mean(), advantage.abs().mean())).tolist()
    return stats


def sac_update(
    loss: SACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    replay_buffer: TensorDictReplayBuffer,
    sac_cfg: Any,
    num_steps: int,
) -> dict[str, float]:
    """``num_steps`` SAC gradient steps on uniform minibatches, each followed by the target soft update.

    The actor, critic and temperature losses are summed under one optimizer: ``SACLoss``
    detaches what each term must not move (the critics in the actor loss, the log-prob in
    the temperature loss), so the sum gives each parameter its own loss's gradient.

    Returns:
        Mean of each loss term over the update (NaN when ``num_steps`` is 0, e.g. in warm-up).
    """
    params = list(loss.parameters())
    max_grad_norm = sac_cfg.max_grad_norm  # read once, not at every step
    logged = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")
    history: dict[str, list[torch.Tensor]] = {key: [] for key in logged}
    for _ in range(int(num_steps)):
        terms = loss(replay_buffer.sample())
        total = terms["loss_actor"] + terms["loss_qvalue"] + terms["loss_alpha"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True)
        optimizer.step()
        target_updater.step()
        for key in logged:
            history[key].append(terms[key].detach())
    return {key: float(torch.stack(values).mean()) if values else float("nan") for key, values in history.items()}
