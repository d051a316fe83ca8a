"""The ACC oracle: the best return achievable, by gradient through the differentiable simulator.

The oracle is clairvoyant: for a batch of *scenarios* (initial state + the whole lead-noise
realisation, drawn up front and then fixed) it optimises the open-loop action sequence of
every episode with projected Adam on the exact episode return, computed by the same
dynamics functions the envs use (:mod:`torchrl_srpo.envs.acc.dynamics`). It sees the true
state, so perception noise does not affect it. Its return upper-bounds (up to optimisation
error) what any policy can achieve on those scenarios: our "physical limit" for learning.

**Normalisation.** ACC rewards are costs (<= 0, 0 = perfect), so we report, on batch means,

- ``oracle_ratio(R) = R_oracle / R`` (**recommended** for ACC): the fraction of the oracle's
  performance in cost terms, in (0, 1] for ``R <= R_oracle < 0`` (1 = oracle, 0.5 = twice the
  oracle's cost). It resolves differences between good policies: on 64 nominal scenarios the
  oracle scores -6.4, a tuned feedback controller -7.4 (ratio 0.86), uniform random -350
  (0.02). It is undefined only if a batch's mean oracle return is 0 (never in practice);
- ``normalized_return(R) = (R - R_random) / (R_oracle - R_random)``: 0 = uniform random,
  1 = oracle; affine-invariant and comparable across tasks, but compressed near 1 here
  because random is so poor (the controller above scores 0.997).

Examples:
    >>> scenario = sample_scenarios(ACCConfig(lead_noise_variance=1.0), num_episodes=8, seed=0)
    >>> oracle = oracle_return(scenario, iterations=20)
    >>> baseline = random_policy_return(scenario, seed=0)
    >>> bool((oracle.returns > baseline.returns).all())
    True
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import torch

from torchrl_srpo.envs.acc.dynamics import (
    STATE_SIZE,
    ACCConfig,
    ACCParameters,
    ParameterOverride,
    driving_resistance,
    lead_acceleration,
    observe,
    pedal_acceleration,
    sample_initial_state,
    step_dynamics,
)

__all__ = [
    "ACCScenario",
    "EpisodeReturns",
    "OracleResult",
    "constant_policy_return",
    "normalized_return",
    "oracle_ratio",
    "oracle_return",
    "policy_return",
    "random_policy_return",
    "lead_trajectory",
    "sample_scenarios",
    "simulate",
]

Policy = Callable[[torch.Tensor], torch.Tensor]
"""A closed-loop policy: observation ``[N, 4]`` -> action ``[N]`` or ``[N, 1]`` in [-1, 1]."""


class ACCScenario(NamedTuple):
    """A batch of ACC episodes with all randomness drawn up front.

    Attributes:
        params: Per-episode parameters (``N`` = number of episodes).
        initial_states: True initial states ``[N, 4]``.
        lead_noise: Standard-normal lead-noise draws ``[N, T]`` (``T`` = the longest horizon).
        perception_noise: Standard-normal perception draws ``[N, T, 2]`` (closed-loop policies).
    """

    params: ACCParameters
    initial_states: torch.Tensor
    lead_noise: torch.Tensor
    perception_noise: torch.Tensor

    @property
    def horizon(self) -> int:
        """The number of simulated steps ``T``."""
        return self.lead_noise.shape[1]


class EpisodeReturns(NamedTuple):
    """Per-episode results of :func:`simulate` (tensors of shape ``[N]``)."""

    returns: torch.Tensor
    discounted_returns: torch.Tensor
    collided: torch.Tensor
    lengths: torch.Tensor


class OracleResult(NamedTuple):
    """Per-episode results of :func:`oracle_return`.

    Attributes:
        returns: Undiscounted return of the best action sequence found ``[N]``.
        discounted_returns: Its discounted return (with the ``gamma`` optimised for) ``[N]``.
        actions: The best action sequences ``[N, T]``.
        collided: Whether the best sequence still collides ``[N]``.
    """

    returns: torch.Tensor
    discounted_returns: torch.Tensor
    actions: torch.Tensor
    collided: torch.Tensor


def sample_scenarios(
    config: ACCConfig | None = None,
    num_episodes: int = 64,
    *,
    overrides: Mapping[str, ParameterOverride] | None = None,
    initial_states: torch.Tensor | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> ACCScenario:
    """Draws ``num_episodes`` scenarios (initial states and noise) reproducibly from ``seed``.

    Args:
        config: Task parameters; defaults to the nominal :class:`ACCConfig`.
        num_episodes: Number of episodes ``N`` (ignored if ``initial_states`` is given).
        overrides: Per-episode parameter values, as for :class:`~torchrl_srpo.envs.acc.env.ACCEnv`.
        initial_states: Optional fixed initial states ``[N, 4]`` instead of sampled ones.
        seed: Seed of the generator that draws states and noise.
        device: Device of the tensors.
    """
    config = config if config is not None else ACCConfig()
    if initial_states is not None:
        initial_states = torch.as_tensor(initial_states, dtype=torch.float32, device=device)
        if initial_states.ndim != 2 or initial_states.shape[-1] != STATE_SIZE:
            raise ValueError(f"initial_states must have shape [N, {STATE_SIZE}], got {list(initial_states.shape)}")
        num_episodes = initial_states.shape[0]
    params = ACCParameters.build(config, num_episodes, overrides, device=device)
    generator = torch.Generator(device=params.dt.device).manual_seed(int(seed))
    sampled = sample_initial_state(params, generator)
    horizon = int(params.horizon.max())
    lead_noise = torch.randn((num_episodes, horizon), generator=generator, device=params.dt.device)
    perception_noise = torch.randn((num_episodes, horizon, 2), generator=generator, device=params.dt.device)
    states = initial_states if initial_states is not None else sampled
    return ACCScenario(params, states, lead_noise, perception_noise)


def simulate(
    scenario: ACCScenario,
    actions: torch.Tensor | None = None,
    *,
    policy: Policy | None = None,
    gamma: float = 1.0,
) -> EpisodeReturns:
    """Runs every episode of ``scenario`` to its horizon, stopping the return at a collision.

    Exactly one of ``actions`` (open loop ``[N, T]``, differentiable) and ``policy``
    (closed loop on the noisy observation, through :func:`step_dynamics`) must be given.
    """
    if (actions is None) == (policy is None):
        raise ValueError("simulate() needs exactly one of `actions` and `policy`")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if actions is not None:
        if actions.shape != scenario.lead_noise.shape:
            raise ValueError(f"actions must have shape {list(scenario.lead_noise.shape)}, got {list(actions.shape)}")
        rewards, collisions = _open_loop_rewards(scenario, actions, lead_trajectory(scenario))
    else:
        rewards, collisions = _closed_loop_rewards(scenario, policy)
    return _episode_returns(rewards, collisions, scenario.params, gamma)


def lead_trajectory(scenario: ACCScenario) -> tuple[torch.Tensor, torch.Tensor]:
    """The lead's speeds ``[N, T + 1]`` and accelerations ``[N, T]``: they do not depend on the ego."""
    params = scenario.params
    lead_speed = scenario.initial_states[:, 2]
    speeds, accelerations = [lead_speed], []
    with torch.no_grad():
        for t in range(scenario.horizon):
            noise = scenario.lead_noise[:, t] if params.has_lead_noise else None
            acceleration = lead_acceleration(lead_speed, noise, params)
            lead_speed = torch.addcmul(lead_speed, acceleration, params.dt).clamp_min_(0.0)
            speeds.append(lead_speed)
            accelerations.append(acceleration)
    return torch.stack(speeds, -1), torch.stack(accelerations, -1)


def _open_loop_rewards(
    scenario: ACCScenario, actions: torch.Tensor, lead: tuple[torch.Tensor, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step rewards and collisions ``[N, T]`` of open-loop ``actions``.

    The same equations as :func:`step_dynamics`, reorganised for the optimiser: only the ego
    speed recursion runs step by step, and of the ego's acceleration only its speed-dependent
    resistance (the pedal's share is evaluated for all steps at once: 6 ops per step instead
    of 10, forward and backward); the lead is precomputed and the gap, reward and collision are
    evaluated for all steps at once (the gap by a cumulative sum).
    """
    params = scenario.params
    lead_speeds, _ = lead
    column = lambda x: x.unsqueeze(-1)  # noqa: E731 -- broadcast [N] parameters over time
    actions = actions.clamp(-1.0, 1.0)
    pedal = pedal_acceleration(actions, column(params.drive_limit), column(params.brake_limit))
    speed = scenario.initial_states[:, 1]
    speeds = [speed]
    for t in range(scenario.horizon):
        speed = torch.addcmul(speed, pedal[:, t] - driving_resistance(speed, params), params.dt).clamp_min(0.0)
        speeds.append(speed)
    speeds = torch.stack(speeds, -1)
    closing = (lead_speeds[:, :-1] + lead_speeds[:, 1:]) - (speeds[:, :-1] + speeds[:, 1:])
    gaps = scenario.initial_states[:, :1] + torch.cumsum(closing * params.half_dt.unsqueeze(-1), -1)
    safety = (gaps - column(params.safe_distance)).clamp_max(0.0)
    efficiency = -(torch.clamp(speeds[:, 1:], min=column(params.min_speed), max=column(params.max_speed)) - speeds[:, 1:]).abs()
    comfort = -actions.abs()
    rewards = safety + column(params.efficiency_weight) * efficiency + column(params.comfort_weight) * comfort
    collisions = gaps <= 0
    if params.has_collision_penalty:
        rewards = rewards - column(params.collision_penalty) * collisions
    return rewards, collisions


def _closed_loop_rewards(scenario: ACCScenario, policy: Policy) -> tuple[torch.Tensor, torch.Tensor]:
    params = scenario.params
    state = scenario.initial_states
    rewards, collisions = [], []
    for t in range(scenario.horizon):
        observation = observe(state, scenario.perception_noise[:, t], params)
        action = policy(observation).reshape(state.shape[0])
        noise = scenario.lead_noise[:, t] if params.has_lead_noise else None
        result = step_dynamics(state, action, noise, params)
        rewards.append(result.reward)
        collisions.append(result.collision)
        state = result.next_state
    return torch.stack(rewards, -1), torch.stack(collisions, -1)


def _episode_returns(
    rewards: torch.Tensor, collisions: torch.Tensor, params: ACCParameters, gamma: float
) -> EpisodeReturns:
    """Sums per-step rewards ``[N, T]`` up to (and including) the first collision or the horizon."""
    horizon = rewards.shape[1]
    steps = torch.arange(horizon, device=rewards.device)
    collided_before = (torch.cumsum(collisions.long(), -1) - collisions.long()) > 0
    active = ~collided_before & (steps < params.horizon.unsqueeze(-1))
    rewards = torch.where(active, rewards, torch.zeros_like(rewards))
    discounts = gamma ** steps.to(rewards.dtype)
    return EpisodeReturns(
        returns=rewards.sum(-1),
        discounted_returns=(rewards * discounts).sum(-1),
        collided=(collisions & active).any(-1),
        lengths=active.sum(-1),
    )


def policy_return(scenario: ACCScenario, policy: Policy, *, gamma: float = 1.0) -> EpisodeReturns:
    """Returns of a closed-loop ``policy`` (observation ``[N, 4]`` -> action) on ``scenario``."""
    with torch.no_grad():
        return simulate(scenario, policy=policy, gamma=gamma)


def random_policy_return(scenario: ACCScenario, *, gamma: float = 1.0, seed: int = 0) -> EpisodeReturns:
    """Returns of i.i.d. uniform actions in [-1, 1] on ``scenario``."""
    generator = torch.Generator(device=scenario.lead_noise.device).manual_seed(int(seed))
    actions = torch.rand(scenario.lead_noise.shape, generator=generator, device=scenario.lead_noise.device)
    with torch.no_grad():
        return simulate(scenario, actions * 2 - 1, gamma=gamma)


def constant_policy_return(scenario: ACCScenario, value: float = 0.0, *, gamma: float = 1.0) -> EpisodeReturns:
    """Returns of the constant action ``value`` on ``scenario``."""
    with torch.no_grad():
        return simulate(scenario, torch.full_like(scenario.lead_noise, float(value)), gamma=gamma)


def _following_controller(observation: torch.Tensor, params: ACCParameters) -> torch.Tensor:
    """A hand-tuned gap/speed feedback law on the true state: the oracle's starting point."""
    gap, speed, lead_speed = observation[:, 0], observation[:, 1], observation[:, 2]
    target_gap = params.safe_distance + 2.0
    target_speed = torch.clamp(lead_speed, min=params.min_speed, max=params.max_speed)
    return (0.15 * (gap - target_gap) + 0.8 * (lead_speed - speed) + 0.3 * (target_speed - speed)).clamp(-1, 1)


def oracle_return(
    scenario: ACCScenario,
    *,
    gamma: float = 1.0,
    iterations: int = 200,
    learning_rate: float = 0.05,
    initial_actions: torch.Tensor | None = None,
) -> OracleResult:
    """The best return found for each episode of ``scenario`` by projected Adam on its actions.

    The optimisation starts from a feedback controller run on the true state (or from
    ``initial_actions``), maximises the (``gamma``-discounted) return of each episode through
    the differentiable simulator, clips actions to [-1, 1] after every step and keeps the best
    sequence seen per episode. About 3 s for 64 episodes of 200 steps on one CPU core. Being
    a local optimiser it returns a lower bound of the true optimum: on noisy scenarios 300
    iterations still gain ~10 % over 200, so raise ``iterations`` where tightness matters.

    Args:
        scenario: The episodes (from :func:`sample_scenarios`).
        gamma: Discount of the optimised objective (1.0 = undiscounted).
        iterations: Adam steps.
        learning_rate: Adam learning rate (actions live in [-1, 1]).
        initial_actions: Optional starting sequences ``[N, T]``.

    Returns:
        An :class:`OracleResult` with the best per-episode returns and actions.
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if initial_actions is None:
        truth = scenario._replace(params=scenario.params._replace(normalize_observation=False, perfect_perception=True))
        with torch.no_grad():
            initial_actions = _recorded_actions(truth, lambda obs: _following_controller(obs, truth.params))
    actions = initial_actions.detach().clone().clamp(-1, 1).requires_grad_(True)
    optimizer = torch.optim.Adam([actions], lr=learning_rate)
    best_objective = torch.full_like(actions[:, 0], -float("inf"))
    best_actions = actions.detach().clone()
    lead = lead_trajectory(scenario)
    for iteration in range(iterations + 1):
        rewards, collisions = _open_loop_rewards(scenario, actions, lead)
        result = _episode_returns(rewards, collisions, scenario.params, gamma)
        objective = result.discounted_returns.detach()
        improved = objective > best_objective
        best_objective = torch.where(improved, objective, best_objective)
        best_actions = torch.where(improved.unsqueeze(-1), actions.detach(), best_actions)
        if iteration == iterations:
            break
        optimizer.zero_grad(set_to_none=True)
        (-result.discounted_returns.sum()).backward()
        optimizer.step()
        with torch.no_grad():
            actions.clamp_(-1.0, 1.0)
    with torch.no_grad():
        final = simulate(scenario, best_actions, gamma=gamma)
    return OracleResult(final.returns, final.discounted_returns, best_actions, final.collided)


def _recorded_actions(scenario: ACCScenario, policy: Policy) -> torch.Tensor:
    """The open-loop action sequence a closed-loop ``policy`` produces on ``scenario``."""
    recorded: list[torch.Tensor] = []

    def recording_policy(observation: torch.Tensor) -> torch.Tensor:
        action = policy(observation).reshape(-1)
        recorded.append(action)
        return action

    simulate(scenario, policy=recording_policy)
    return torch.stack(recorded, -1)


def normalized_return(
    returns: torch.Tensor | float, oracle_returns: torch.Tensor | float, random_returns: torch.Tensor | float
) -> float:
    """``(R - R_random) / (R_oracle - R_random)`` on batch means: 0 = random, 1 = oracle."""
    mean = _mean(returns)
    oracle, random = _mean(oracle_returns), _mean(random_returns)
    if oracle <= random:
        raise ValueError(f"normalized_return needs the oracle ({oracle:.4g}) to beat random ({random:.4g})")
    return (mean - random) / (oracle - random)


def oracle_ratio(returns: torch.Tensor | float, oracle_returns: torch.Tensor | float) -> float:
    """``R_oracle / R`` on batch means: 1 = oracle, 0.5 = twice the oracle's cost (recommended for ACC)."""
    mean, oracle = _mean(returns), _mean(oracle_returns)
    if mean >= 0 or oracle >= 0:
        raise ValueError(f"oracle_ratio needs negative mean returns, got R={mean:.4g}, R_oracle={oracle:.4g}")
    return oracle / mean


def _mean(values: torch.Tensor | float) -> float:
    return float(torch.as_tensor(values, dtype=torch.float64).mean())
