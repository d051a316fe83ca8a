"""Builders shared by the recipes: envs, networks, collectors, losses, the SRPO shaping.

Each function builds one stock TorchRL piece from a config node, so a recipe reads top to
bottom like its algorithm (see ``recipes/ppo_srpo.py``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, InitTracker, Transform, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, SACLoss, SoftUpdate
from torchrl.objectives.value import GAE

from torchrl_srpo.envs.acc import ACCEnv
from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.transforms import AdvantageEstimate, ProbeScoreShaping, RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.transforms.adversarial import AdversarialPerturbation

__all__ = [
    "ADVERSARY_KEYS",
    "PlayerKeys",
    "SHAPED_REWARD_KEY",
    "episode_steps",
    "setup_torch",
    "make_adversary_actor_critic",
    "make_adversary_env",
    "make_collector",
    "make_env",
    "make_ppo_actor_critic",
    "make_ppo_loss",
    "make_probe_srpo",
    "make_replay_buffer",
    "make_sac_actor_critic",
    "make_sac_loss",
    "make_srpo",
    "maybe_compile",
    "ppo_minibatch_keys",
    "ppo_update",
    "rarl_player",
    "sac_update",
]

SHAPED_REWARD_KEY = "shaped_reward"
PPO_LOGGED_TERMS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction")


def setup_torch(cfg: Any) -> None:
    """Seeds torch and sets its thread count from a recipe config (``seed``, ``num_threads``)."""
    torch.manual_seed(cfg.seed)
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)


def maybe_compile(loss: nn.Module, enabled: bool) -> nn.Module:
    """``torch.compile(loss)`` when ``enabled`` (the ``compile`` config key), else ``loss`` itself.

    Only the loss's ``forward`` (and, through AOTAutograd, its backward) is compiled: the
    compiled module reads and writes the same parameters, and its attributes
    (``value_estimator``, ``tensor_keys``, ...) are those of ``loss``, so the update functions
    take either. Keep checkpointing ``loss`` itself (the compiled module's ``state_dict`` keys
    carry a ``_orig_mod.`` prefix). The first call compiles (tens of seconds on CPU), and that
    counts in the run's wall time; ``benchmarks/bench_updates.py`` measures when it pays off.

    Examples:
        >>> loss = nn.Linear(2, 1)
        >>> maybe_compile(loss, False) is loss
        True
    """
    return torch.compile(loss) if enabled else loss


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

    Highway trains on ``env.highway.backend``: ``"batched"`` (one :class:`BatchedHighwayEnv` of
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
    if env_cfg.name == "acc":
        base = ACCEnv(to_dataclass(env_cfg.acc), batch_size=num_envs, overrides=overrides, device=device, seed=seed,
                      reward_terms_keys=None)
    elif env_cfg.highway.backend == "batched":
        from torchrl_srpo.envs.highway_batched import BatchedHighwayEnv

        base = BatchedHighwayEnv(to_dataclass(env_cfg.highway), batch_size=num_envs, adversarial=adversarial,
                                 device=device, seed=seed)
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


def _input_size(env: EnvBase, observation_key: NestedKey, encoder: nn.Module | None) -> int:
    return encoder.out_features if encoder is not None else env.observation_spec[observation_key].shape[-1]


def _encoded(net: nn.Module, encoder: nn.Module | None) -> nn.Module:
    """``net`` reading the encoded observation (``net`` itself without an encoder: same parameter names)."""
    return net if encoder is None else nn.Sequential(encoder, net)


class _EncodedQValue(nn.Module):
    """``Q(encoder(obs), a)``: the Q network's MLP concatenates the encoded observation and the action."""

    def __init__(self, encoder: nn.Module, net: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.net = net

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(self.encoder(observation), action)


def make_ppo_actor_critic(
    env: EnvBase, ppo_cfg: Any, device: str | torch.device = "cpu", *, encoder: nn.Module | None = None
):
    """A TanhNormal Gaussian actor and a value critic, both MLPs on ``"observation"``.

    Args:
        env: the env (its observation and action specs size the networks).
        ppo_cfg: the ``ppo`` config node.
        device: the networks' device.
        encoder: a fixed module both networks apply to the observation first
            (:func:`~torchrl_srpo.modules.encoders.make_observation_encoder`); ``None``: the raw observation.

    Returns:
        ``(actor, critic)``: a :class:`~torchrl.modules.ProbabilisticActor` writing
        ``"action"`` and ``"sample_log_prob"``, and a :class:`~torchrl.modules.ValueOperator`.
    """
    obs_dim = _input_size(env, "observation", encoder)
    action_spec = env.action_spec_unbatched if hasattr(env, "action_spec_unbatched") else env.action_spec
    action_dim = action_spec.shape[-1]
    loc_net = _mlp(obs_dim, action_dim, ppo_cfg.hidden_sizes, device)
    with torch.no_grad():  # small initial actions: the policy starts near "coast"
        loc_net[-1].weight.mul_(0.01)
        loc_net[-1].bias.zero_()
    policy_net = _StateIndependentScale(loc_net, action_dim, ppo_cfg.init_log_std).to(device)
    actor = ProbabilisticActor(
        TensorDictModule(_encoded(policy_net, encoder), in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        spec=action_spec,
        return_log_prob=True,
    )
    critic = ValueOperator(_encoded(_mlp(obs_dim, 1, ppo_cfg.hidden_sizes, device), encoder), in_keys=["observation"])
    return actor, critic


def _make_reference(srpo_cfg: Any, actor: nn.Module, gamma: float) -> ReferencePolicy:
    return ReferencePolicy(
        actor,
        mode=srpo_cfg.reference_mode,
        update_interval=srpo_cfg.update_interval,
        beta=srpo_cfg.beta,
        sigma_beta=srpo_cfg.sigma_beta,
        gamma=gamma,
    )


def _make_score(srpo_cfg: Any, reference: ReferencePolicy, gamma: float) -> SelfReflectionScore:
    return SelfReflectionScore(reference, gamma=gamma, g_max=srpo_cfg.g_max, eps=srpo_cfg.eps, update_reference=True)


def _credit_arguments(srpo_cfg: Any, reference: ReferencePolicy, gamma: float) -> dict:
    """The rank-weight arguments shared by ``RankCreditAssignment`` and ``ProbeScoreShaping``."""
    return {
        "lam": srpo_cfg.lam,
        "proxy": srpo_cfg.proxy,
        "power": srpo_cfg.power,
        "credit": srpo_cfg.credit,
        "gamma": gamma,
        "lam_scale": reference if srpo_cfg.lam_units == "sigma" else None,
        "max_shaping": srpo_cfg.max_shaping,
    }


def make_srpo(srpo_cfg: Any, actor: nn.Module, gamma: float, *, critic: nn.Module | None = None,
              gae_lambda: float = 0.95):
    """The SRPO shaping chain and its reference policy, or ``(None, None)`` when disabled.

    With ``srpo.proxy=advantage`` the chain starts with an :class:`AdvantageEstimate`: GAE of the
    env reward under ``critic`` (required then), which the rank proxy reads.

    ``J_ref`` is taken from the batch that made the reference (Algorithm 1); the reference's
    optional evaluation rollouts (``ReferencePolicy(eval_env=...)``) are not used by the recipes.

    Returns:
        ``(shaping, reference)``: ``Compose(SelfReflectionScore, RankCreditAssignment)``,
        which writes ``("next", "shaped_reward")``, and the :class:`ReferencePolicy`. The
        chain's ``state_dict`` holds the running scales of ``srpo.max_shaping_advantage_multiple``
        (checkpoint it); ``shaping[-1].observe_advantage(batch)`` after GAE feeds the running
        ``|A|``.
    """
    if not srpo_cfg.enabled:
        return None, None
    reference = _make_reference(srpo_cfg, actor, gamma)
    proxy = []
    if srpo_cfg.proxy == "advantage":
        if critic is None:
            raise ValueError("srpo.proxy=advantage ranks steps by an advantage: make_srpo needs the critic")
        proxy = [AdvantageEstimate(GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic))]
    shaping = Compose(
        *proxy,
        _make_score(srpo_cfg, reference, gamma),
        RankCreditAssignment(
            **_credit_arguments(srpo_cfg, reference, gamma),
            max_shaping_advantage_multiple=srpo_cfg.max_shaping_advantage_multiple,
            advantage_scale_beta=srpo_cfg.advantage_scale_beta,
            out_keys=["srpo_weight", ("next", SHAPED_REWARD_KEY)],
        ),
    )
    return shaping, reference


def make_probe_srpo(srpo_cfg: Any, actor: nn.Module, gamma: float):
    """Off-policy SRPO scored by on-policy probes (``srpo.probe_episodes > 0``), or ``None``s when disabled.

    Returns:
        ``(score, shaping, reference)``: the :class:`SelfReflectionScore` that scores each probe
        batch (and feeds the probe's returns to the reference), the
        :class:`~torchrl_srpo.ProbeScoreShaping` that goes in the replay buffer *not*
        inverted (``make_replay_buffer(..., invert=False)``), and the :class:`ReferencePolicy`.
    """
    if not srpo_cfg.enabled:
        return None, None, None
    reference = _make_reference(srpo_cfg, actor, gamma)
    score = _make_score(srpo_cfg, reference, gamma)
    shaping = ProbeScoreShaping(
        **_credit_arguments(srpo_cfg, reference, gamma),
        out_keys=["srpo_weight_pos", "srpo_weight_neg", ("next", SHAPED_REWARD_KEY)],
    )
    return score, shaping, reference


def make_ppo_loss(
    actor: nn.Module, critic: nn.Module, ppo_cfg: Any, *, shaped: bool, keys: PlayerKeys | None = None
) -> ClipPPOLoss:
    """``ClipPPOLoss`` with GAE; with ``shaped=True`` GAE reads ``("next", "shaped_reward")``.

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
        normalize_advantage=True,
        functional=False,  # no target networks: skip swapping parameter copies in at every call
        log_explained_variance=False,  # a diagnostic we do not log
    )
    if keys is not None:
        loss.set_keys(action=keys.action, sample_log_prob=keys.log_prob, reward=keys.reward, value=keys.value,
                      advantage=keys.advantage, value_target=keys.value_target)
    if shaped:
        loss.set_keys(reward=SHAPED_REWARD_KEY)
    loss.make_value_estimator(gamma=ppo_cfg.gamma, lmbda=ppo_cfg.gae_lambda)
    return loss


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


def _estimate_advantage(loss: ClipPPOLoss, data: TensorDictBase) -> None:
    """Writes the loss's value estimator's advantage and value target into ``data``, without gradients."""
    with torch.no_grad():
        if loss.functional:
            loss.value_estimator(data, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        else:
            loss.value_estimator(data)


def ppo_minibatch_keys(loss: ClipPPOLoss) -> list[NestedKey]:
    """The entries of a batch that ``loss`` reads once the advantage is computed.

    Minibatches of only these entries are what :func:`ppo_update` indexes each step: the
    collector's batch holds ~3x more (rewards, done flags, ``"next"``, SRPO's entries).
    """
    keys = loss.tensor_keys
    wanted = [*loss.actor_network.in_keys, keys.action, keys.sample_log_prob, keys.advantage, keys.value_target]
    if loss.critic_network is not None:
        wanted += list(loss.critic_network.in_keys)
    if getattr(loss, "clip_value", None):
        wanted.append(keys.value)
    return list(dict.fromkeys(wanted))  # ordered, without duplicates


def ppo_update(
    loss: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    data: TensorDictBase,
    ppo_cfg: Any,
) -> dict[str, float]:
    """GAE on the batch, then ``epochs`` passes of shuffled minibatches of the clipped objective.

    Each epoch gathers the batch (only the entries the loss reads) in one random permutation and
    walks it in contiguous ``minibatch_size`` slices (views, not copies). The loss terms are
    stacked on the device and read back once, after the last step: no host sync per step.

    Args:
        loss: a ``ClipPPOLoss`` (:func:`make_ppo_loss`), or its ``torch.compile``'d module
            (:func:`maybe_compile`): attributes are read through it, ``forward`` runs compiled.
        optimizer: the optimizer of ``loss.parameters()``.
        data: the collected batch; the advantage and value target are written into it.
        ppo_cfg: the ``ppo`` config node (``epochs``, ``minibatch_size``, ``max_grad_norm``).

    Returns:
        Mean of each loss term over the update, and the mean and mean absolute advantage before
        normalisation.

    Examples:
        >>> from torchrl_srpo.training.config import PPOConfig
        >>> cfg = PPOConfig(epochs=2, minibatch_size=40)
        >>> env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
        >>> actor, critic = make_ppo_actor_critic(env, cfg)
        >>> loss = make_ppo_loss(actor, critic, cfg, shaped=False)
        >>> optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr, fused=True)
        >>> with torch.no_grad():
        ...     data = env.rollout(20, actor)  # [4, 20], like a collector batch
        >>> stats = ppo_update(loss, optimizer, data, cfg)
        >>> sorted(stats)
        ['advantage_abs', 'advantage_mean', 'clip_fraction', 'entropy', 'kl_approx', 'loss_critic', 'loss_entropy', 'loss_objective']
    """
    _estimate_advantage(loss, data)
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


# ---------------------------------------------------------------------------------------- SAC
def make_sac_actor_critic(
    env: EnvBase,
    sac_cfg: Any,
    device: str | torch.device = "cpu",
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    encoder: nn.Module | None = None,
):
    """SAC's TanhNormal actor (state-dependent scale) and a Q-value network ``Q(s, a)``.

    ``encoder`` (see :func:`make_ppo_actor_critic`) is applied to the observation by both.

    Returns:
        ``(actor, qvalue)``: a :class:`~torchrl.modules.ProbabilisticActor` writing
        ``action_key``, and a :class:`~torchrl.modules.ValueOperator` reading
        ``(observation_key, action_key)`` and writing ``"state_action_value"``. ``SACLoss``
        makes its own twin copies of ``qvalue``.
    """
    obs_dim = _input_size(env, observation_key, encoder)
    action_spec = env.action_spec_unbatched
    action_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        *([encoder] if encoder is not None else []),
        MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=list(sac_cfg.hidden_sizes),
            activation_class=nn.ReLU, device=device),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[observation_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        spec=action_spec,
    )
    qvalue_net = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(sac_cfg.hidden_sizes),
                     activation_class=nn.ReLU, device=device)  # MLP concatenates its inputs
    if encoder is not None:
        qvalue_net = _EncodedQValue(encoder, qvalue_net)
    qvalue = ValueOperator(qvalue_net, in_keys=[observation_key, action_key])
    return actor, qvalue


def make_sac_loss(actor: nn.Module, qvalue: nn.Module, sac_cfg: Any, *, shaped: bool) -> SACLoss:
    """``SACLoss`` (v2, twin Q, learned temperature); ``shaped=True`` reads ``("next", "shaped_reward")``.

    The twin critics run one after the other (``deactivate_vmap=True``): on CPU a ``vmap``'d
    pair of small MLPs costs about twice two plain calls (batched matmuls), and the result is
    the same.
    """
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, alpha_init=sac_cfg.alpha_init, loss_function="l2",
                   deactivate_vmap=True)
    if shaped:
        loss.set_keys(reward=SHAPED_REWARD_KEY)
    loss.make_value_estimator(gamma=sac_cfg.gamma)
    return loss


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


# --------------------------------------------------------------------------------------- RARL
@dataclass(frozen=True)
class PlayerKeys:
    """Where one player of the two-player game reads and writes in a batch.

    The protagonist uses TorchRL's defaults; the adversary (:data:`ADVERSARY_KEYS`) has its own
    entries, so both actors, critics and PPO losses work on the same collected batch.
    """

    action: NestedKey = "action"
    log_prob: NestedKey = "action_log_prob"
    reward: NestedKey = "reward"
    value: NestedKey = "state_value"
    advantage: NestedKey = "advantage"
    value_target: NestedKey = "value_target"
    loc: NestedKey = "loc"
    scale: NestedKey = "scale"


ADVERSARY_KEYS = PlayerKeys(
    action=("adversary", "action"),
    log_prob=("adversary", "action_log_prob"),
    reward=("adversary", "reward"),
    value=("adversary", "state_value"),
    advantage=("adversary", "advantage"),
    value_target=("adversary", "value_target"),
    loc=("adversary", "loc"),
    scale=("adversary", "scale"),
)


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


def make_adversary_actor_critic(
    env: EnvBase,
    ppo_cfg: Any,
    rarl_cfg: Any,
    device: str | torch.device = "cpu",
    keys: PlayerKeys = ADVERSARY_KEYS,
    observation_key: NestedKey = "observation",
    encoder: nn.Module | None = None,
):
    """The adversary's Gaussian actor on ``[-1, 1]`` and its own value critic (PPO networks).

    ``encoder`` (see :func:`make_ppo_actor_critic`) is applied to the observation by both.

    Returns:
        ``(actor, critic)``: a :class:`~torchrl.modules.ProbabilisticActor` writing
        ``keys.action`` and ``keys.log_prob``, and a :class:`~torchrl.modules.ValueOperator`
        writing ``keys.value``, both reading the protagonist's observation.
    """
    obs_dim = _input_size(env, observation_key, encoder)
    action_spec = env.full_state_spec_unbatched[keys.action]
    action_dim = action_spec.shape[-1]
    loc_net = _mlp(obs_dim, action_dim, ppo_cfg.hidden_sizes, device)
    with torch.no_grad():  # start near "no disturbance"
        loc_net[-1].weight.mul_(0.01)
        loc_net[-1].bias.zero_()
    policy_net = _StateIndependentScale(loc_net, action_dim, rarl_cfg.adversary_init_log_std).to(device)
    actor = ProbabilisticActor(
        TensorDictModule(_encoded(policy_net, encoder), in_keys=[observation_key], out_keys=[keys.loc, keys.scale]),
        in_keys={"loc": keys.loc, "scale": keys.scale},
        out_keys=[keys.action],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        spec=action_spec,
        return_log_prob=True,
        log_prob_key=keys.log_prob,
    )
    critic = ValueOperator(_encoded(_mlp(obs_dim, 1, ppo_cfg.hidden_sizes, device), encoder),
                           in_keys=[observation_key], out_keys=[keys.value])
    return actor, critic


def rarl_player(iteration: int, rarl_cfg: Any) -> str:
    """Whose turn iteration ``iteration`` (0-based) is: ``"protagonist"`` or ``"adversary"``.

    Turns repeat with period ``protagonist_iterations + adversary_iterations``, protagonist first.
    """
    period = int(rarl_cfg.protagonist_iterations) + int(rarl_cfg.adversary_iterations)
    return "protagonist" if iteration % period < int(rarl_cfg.protagonist_iterations) else "adversary"
