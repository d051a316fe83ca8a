"""Tests of the ACC oracle (best achievable return through the differentiable simulator)."""
from __future__ import annotations

import pytest
import torch

from torchrl_srpo.envs import (
    ACCConfig,
    ACCEnv,
    constant_policy_return,
    normalized_return,
    oracle_ratio,
    oracle_return,
    policy_return,
    random_policy_return,
    sample_scenarios,
    simulate,
)

NOISY = ACCConfig(lead_noise_variance=1.0, perception=0.5)


@pytest.fixture(scope="module")
def scenario():
    return sample_scenarios(NOISY, num_episodes=8, seed=0)


@pytest.fixture(scope="module")
def oracle(scenario):
    return oracle_return(scenario, iterations=40)


def test_oracle_beats_random_and_constant_policies_on_every_episode(scenario, oracle):
    for baseline in (
        random_policy_return(scenario, seed=0),
        constant_policy_return(scenario, 0.0),
        constant_policy_return(scenario, 0.3),
        constant_policy_return(scenario, -1.0),
    ):
        assert (oracle.returns > baseline.returns).all()
    assert oracle.actions.shape == (8, NOISY.horizon) and oracle.actions.abs().max() <= 1


def test_oracle_improves_on_its_starting_controller(scenario, oracle):
    start = oracle_return(scenario, iterations=0)
    assert (oracle.discounted_returns >= start.discounted_returns).all()
    assert oracle.returns.mean() > start.returns.mean()


def test_oracle_return_is_the_return_of_its_actions(scenario, oracle):
    replay = simulate(scenario, oracle.actions)
    torch.testing.assert_close(replay.returns, oracle.returns)


def test_open_loop_fast_path_matches_the_step_by_step_dynamics(scenario):
    actions = torch.rand(scenario.lead_noise.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
    step = iter(range(scenario.horizon))
    closed = simulate(scenario, policy=lambda obs: actions[:, next(step)])
    fast = simulate(scenario, actions)
    torch.testing.assert_close(fast.returns, closed.returns, rtol=1e-4, atol=1e-2)
    assert torch.equal(fast.collided, closed.collided) and torch.equal(fast.lengths, closed.lengths)


def test_open_loop_gradient_matches_the_step_by_step_dynamics(scenario):
    """The oracle optimises through the open-loop path (the pedal's share of the ego acceleration
    taken for all steps at once): its gradient must be that of the env's step function."""
    actions = torch.rand(scenario.lead_noise.shape, generator=torch.Generator().manual_seed(0)) * 2.4 - 1.2
    actions[:, ::7] = 0.0  # where the pedal switches from brake to throttle limit
    fast_actions, closed_actions = actions.clone().requires_grad_(True), actions.clone().requires_grad_(True)
    simulate(scenario, fast_actions).returns.sum().backward()
    step = iter(range(scenario.horizon))
    simulate(scenario, policy=lambda obs: closed_actions[:, next(step)]).returns.sum().backward()
    assert (fast_actions.grad[actions.abs() > 1] == 0).all()  # clipped actions get no gradient
    assert fast_actions.grad.abs().max() > 1
    torch.testing.assert_close(fast_actions.grad, closed_actions.grad, rtol=1e-4, atol=1e-3)


def test_simulation_matches_the_env_on_the_same_episodes():
    cfg = ACCConfig()
    scenario = sample_scenarios(cfg, num_episodes=4, seed=3)
    actions = torch.linspace(-1, 1, cfg.horizon).expand(4, -1) * torch.tensor([[0.2], [0.5], [-0.1], [1.0]])
    env = ACCEnv(cfg, batch_size=4, seed=0)
    td = env.reset(initial_state=scenario.initial_states)
    rewards = []
    for t in range(cfg.horizon):
        td["action"] = actions[:, t : t + 1]
        td = env.step(td)
        rewards.append(td["next", "reward"].squeeze(-1))
        if t == 0:
            alive = torch.ones(4, dtype=torch.bool)
        rewards[-1] = rewards[-1] * alive
        alive = alive & ~td["next", "terminated"].squeeze(-1)
        td = env.step_mdp(td)
    torch.testing.assert_close(simulate(scenario, actions).returns, torch.stack(rewards, -1).sum(-1), rtol=1e-4, atol=1e-2)


def test_collisions_end_the_return_and_discounting_is_applied():
    scenario = sample_scenarios(ACCConfig(init_gap_min=10.0, init_gap_max=11.0), num_episodes=4, seed=0)
    crash = constant_policy_return(scenario, 1.0)
    assert crash.collided.all() and (crash.lengths < scenario.horizon).all()
    discounted = constant_policy_return(scenario, 1.0, gamma=0.9)
    assert (discounted.discounted_returns > crash.returns).all()
    torch.testing.assert_close(discounted.returns, crash.returns)


def test_scenarios_are_reproducible_and_accept_overrides():
    first = sample_scenarios(NOISY, 5, seed=1, overrides={"friction": [0.2, 0.5, 1.0, 0.5, 0.5]})
    second = sample_scenarios(NOISY, 5, seed=1, overrides={"friction": [0.2, 0.5, 1.0, 0.5, 0.5]})
    torch.testing.assert_close(first.initial_states, second.initial_states)
    torch.testing.assert_close(first.lead_noise, second.lead_noise)
    assert first.params.brake_limit[0] < first.params.brake_limit[2]


def test_normalised_scores(scenario, oracle):
    random = random_policy_return(scenario, seed=0).returns
    assert normalized_return(random, oracle.returns, random) == pytest.approx(0.0)
    assert normalized_return(oracle.returns, oracle.returns, random) == pytest.approx(1.0)
    halfway = 0.5 * (random + oracle.returns)
    assert normalized_return(halfway, oracle.returns, random) == pytest.approx(0.5, abs=1e-6)
    assert oracle_ratio(oracle.returns, oracle.returns) == pytest.approx(1.0)
    assert oracle_ratio(2 * oracle.returns, oracle.returns) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="beat random"):
        normalized_return(random, random, oracle.returns)


def test_policy_return_runs_a_closed_loop_policy(scenario, oracle):
    def brake_when_close(observation):
        return torch.where(observation[:, 0] < 0, -1.0, 0.2)  # normalised gap < 0 <=> gap < 15 m

    result = policy_return(scenario, brake_when_close)
    assert result.returns.shape == (8,) and (result.returns <= oracle.returns + 1e-3).all()
