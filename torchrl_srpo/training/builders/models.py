"""The policy and value networks: PPO's Gaussian actor and critic, SAC's actor and Q network, the RARL adversary's."""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_srpo.modules.encoders import make_observation_encoder
from torchrl_srpo.training.builders.rarl import ADVERSARY_KEYS, PlayerKeys

__all__ = ["make_adversary_actor_critic", "make_encoder", "make_ppo_actor_critic", "make_sac_actor_critic",
           "update_observation_statistics"]


def make_encoder(env_cfg: Any, env: EnvBase, observation_key: NestedKey = "observation", *,
                 running_statistics: bool = True) -> nn.Module | None:
    """The observation encoder ``env.observation_encoder`` names, sized by ``env``'s observation
    (:func:`~torchrl_srpo.modules.encoders.make_observation_encoder`).

    ``running_statistics=False`` (the SAC recipes, which never update them): ``auto`` gives no
    running normalisation.
    """
    if not running_statistics and env_cfg.observation_encoder == "auto" and env_cfg.name == "gym":
        return None
    return make_observation_encoder(env_cfg, observation_size=env.observation_spec[observation_key].shape[-1])


@torch.no_grad()
def update_observation_statistics(encoder: nn.Module | None, data: Any, observation_key: NestedKey = "observation") -> None:
    """Merges a collected batch's observations into the encoder's running statistics, where it keeps any
    (:class:`~torchrl_srpo.modules.encoders.RunningObservationNorm`); the recipes call it after a batch's update."""
    if encoder is not None and callable(getattr(encoder, "update", None)):
        encoder.update(data[observation_key])


def _mlp(in_features: int, out_features: int, hidden_sizes, device) -> MLP:
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden_sizes),
        activation_class=nn.Tanh,
        device=device,
    )


@torch.no_grad()
def _orthogonal_init(net: nn.Module, output_gain: float) -> None:
    """CleanRL's layer init: orthogonal weights of gain sqrt(2) (``output_gain`` for the last layer), zero biases."""
    layers = [module for module in net.modules() if isinstance(module, nn.Linear)]
    for layer in layers:
        nn.init.orthogonal_(layer.weight, gain=output_gain if layer is layers[-1] else math.sqrt(2.0))
        nn.init.zeros_(layer.bias)


def _state_independent_gaussian(loc_net: nn.Module, action_dim: int, init_log_std: float) -> nn.Sequential:
    """``obs -> (loc, scale)`` with a learned, state-independent log standard deviation (floored at e^-5).

    Checkpoints of the policy net written before it was built from tensordict's module load
    through :mod:`torchrl_srpo.training.checkpoint_format`.
    """
    return nn.Sequential(
        loc_net,
        AddStateIndependentNormalScale(action_dim, scale_mapping="exp", scale_lb=math.exp(-5.0), init_value=init_log_std),
    )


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
    """A Gaussian actor (``ppo.action_distribution``: TanhNormal, or a Normal the env clips) and a
    value critic, both MLPs on ``"observation"``, initialised as ``ppo.init`` says.

    Args:
        env: the env (its observation and action specs size the networks).
        ppo_cfg: the ``ppo`` config node.
        device: the networks' device.
        encoder: a fixed module both networks apply to the observation first
            (:func:`~torchrl_srpo.modules.encoders.make_observation_encoder`); ``None``: the raw observation.

    Returns:
        ``(actor, critic)``: a :class:`~torchrl.modules.ProbabilisticActor` writing
        ``"action"`` and ``"action_log_prob"``, and a :class:`~torchrl.modules.ValueOperator`.
    """
    obs_dim = _input_size(env, "observation", encoder)
    action_spec = env.action_spec_unbatched if hasattr(env, "action_spec_unbatched") else env.action_spec
    action_dim = action_spec.shape[-1]
    loc_net = _mlp(obs_dim, action_dim, ppo_cfg.hidden_sizes, device)
    value_net = _mlp(obs_dim, 1, ppo_cfg.hidden_sizes, device)
    if ppo_cfg.init == "orthogonal":
        _orthogonal_init(loc_net, output_gain=0.01)
        _orthogonal_init(value_net, output_gain=1.0)
    else:
        with torch.no_grad():  # small initial actions: the policy starts near "coast"
            loc_net[-1].weight.mul_(0.01)
            loc_net[-1].bias.zero_()
    policy_net = _state_independent_gaussian(loc_net, action_dim, ppo_cfg.init_log_std).to(device)
    if ppo_cfg.action_distribution == "clipped_normal":  # the env clips the sample into the bounds
        distribution_class, distribution_kwargs = IndependentNormal, {}
    else:
        distribution_class = TanhNormal
        distribution_kwargs = {"low": action_spec.space.low, "high": action_spec.space.high}
    actor = ProbabilisticActor(
        TensorDictModule(_encoded(policy_net, encoder), in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=distribution_class,
        distribution_kwargs=distribution_kwargs,
        spec=action_spec,
        return_log_prob=True,
    )
    critic = ValueOperator(_encoded(value_net, encoder), in_keys=["observation"])
    return actor, critic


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
    policy_net = _state_independent_gaussian(loc_net, action_dim, rarl_cfg.adversary_init_log_std).to(device)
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
