"""The highway planner reference: exact on highway-env in nominal traffic, better than the fixed controllers."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase

from torchrl_srpo.envs.highway.config import HighwayConfig, HighwayRewardConfig, highway_env_config
from torchrl_srpo.envs.highway.task import SRPOHighwayEnv
from torchrl_srpo.envs.highway.alignment import scenes_from_highway_envs
from torchrl_srpo.envs.highway.planner import (
    HighwayPlanner,
    lane_steering,
    normalized_score,
    policy_episodes,
    random_policy,
    sample_highway_scenarios,
)

SMALL = dict(horizon=3, samples=8, iterations=2, elites=4)


def replay(actions: torch.Tensor):
    """A TensorDict policy playing back ``[E, T, 2]`` actions, one step per call."""
    step = {"t": 0}

    def policy(td: TensorDictBase) -> TensorDictBase:
        t, step["t"] = step["t"], step["t"] + 1
        return td.set("action", actions[:, t])

    return policy


@pytest.mark.parametrize("normalize", [False, True])
def test_planned_actions_replayed_on_highway_env_reproduce_the_returns(normalize):
    config = HighwayConfig(duration=12, reward=HighwayRewardConfig(normalize=normalize))
    envs = [SRPOHighwayEnv(highway_env_config(config)) for _ in range(2)]
    for k, env in enumerate(envs):
        env.reset(seed=100 + k)
    scenario = sample_highway_scenarios(config, scenes=scenes_from_highway_envs(envs), seed=0)
    planned = HighwayPlanner(config, **SMALL).run(scenario)
    assert (planned.lengths == 12).all() and not planned.crashed.any()  # it drives the whole episodes
    for k, env in enumerate(envs):
        returns, raw, steps = 0.0, 0.0, 0
        for action in planned.actions[k, : planned.lengths[k]].numpy():
            _, reward, terminated, truncated, info = env.step(action)
            returns += reward
            raw += sum(info["rewards"].values())
            steps += 1
            if terminated or truncated:
                break
        assert steps == planned.lengths[k] and truncated and not terminated
        assert returns == pytest.approx(float(planned.returns[k]), rel=1e-6, abs=1e-6)
        assert raw == pytest.approx(float(planned.raw_returns[k]), rel=1e-6, abs=1e-6)
        expected = planned.normalized_returns if normalize else planned.raw_returns
        assert float(planned.returns[k]) == float(expected[k])
        env.close()


def recording(policy, seen: list):
    """``policy``, appending every observation it is given to ``seen``."""

    def wrapped(td: TensorDictBase) -> TensorDictBase:
        seen.append(td["observation"].clone())
        return policy(td)

    return wrapped


def test_a_policy_sees_highway_envs_observations_from_the_first_step():
    from torchrl_srpo.envs.highway.controllers import idm_policy

    config = HighwayConfig(duration=4)
    envs = [SRPOHighwayEnv(highway_env_config(config)) for _ in range(3)]
    expected = [[env.reset(seed=200 + k)[0]] for k, env in enumerate(envs)]
    scenario = sample_highway_scenarios(config, scenes=scenes_from_highway_envs(envs), seed=0)
    seen: list[torch.Tensor] = []
    episodes = policy_episodes(recording(idm_policy(config), seen), scenario)
    assert (episodes.lengths == 4).all() and not episodes.crashed.any()
    for k, env in enumerate(envs):
        for action in episodes.actions[k, :-1].numpy():
            expected[k].append(env.step(action)[0])
        env.close()
    # the observation of step t, the reset's (t = 0) included, is highway-env's of the same scene
    for t, observation in enumerate(seen):
        theirs = np.stack([expected[k][t] for k in range(len(envs))]).astype(np.float64)
        np.testing.assert_allclose(observation.double().numpy(), theirs, rtol=1e-6, atol=1e-4, err_msg=f"step {t}")


@pytest.mark.parametrize("adversarial", [False, True])
def test_the_first_observation_is_the_sampled_scenes(adversarial):
    config = HighwayConfig(duration=2)
    scenario = sample_highway_scenarios(config, episodes=3, adversarial=adversarial, seed=10_000)
    seen: list[torch.Tensor] = []
    policy_episodes(recording(random_policy(0), seen), scenario)
    s = scenario.scenes
    ego = torch.stack((s.x[:, 0], s.y[:, 0], s.speed[:, 0] * torch.cos(s.heading[:, 0]),
                       s.speed[:, 0] * torch.sin(s.heading[:, 0])), -1)
    torch.testing.assert_close(seen[0].view(3, config.observed_vehicles, 4)[:, 0].double(), ego, rtol=1e-6, atol=1e-4)
    # the other rows are the nearest vehicles: none of them is a missing (zero) row on a full road
    assert (seen[0].view(3, config.observed_vehicles, 4)[:, 1:].abs().sum(-1) > 0).all()


def test_known_noise_plans_are_reproduced_on_the_adversarial_scenario():
    config = HighwayConfig(duration=8)
    scenario = sample_highway_scenarios(config, episodes=3, adversarial=True, seed=4)
    planned = HighwayPlanner(config, noise="known", **SMALL).run(scenario)
    again = policy_episodes(replay(planned.actions), scenario)
    torch.testing.assert_close(again.returns, planned.returns)
    torch.testing.assert_close(again.lengths, planned.lengths)
    # the noise is part of the scenario: without it the same actions score differently
    quiet = replace(scenario, noise=torch.zeros_like(scenario.noise))
    assert not torch.allclose(policy_episodes(replay(planned.actions), quiet).returns, planned.returns)


def test_planner_beats_the_idm_controller_and_random_driving():
    from torchrl_srpo.envs.highway.controllers import idm_policy

    config = HighwayConfig(duration=20)
    scenario = sample_highway_scenarios(config, episodes=4, seed=10_000)
    planned = HighwayPlanner(config).run(scenario)
    idm = policy_episodes(idm_policy(config), scenario)
    random = policy_episodes(random_policy(0), scenario)
    assert not planned.crashed.any() and random.crashed.all()
    assert (planned.normalized_returns > idm.normalized_returns).all()
    assert planned.raw_returns.mean() > idm.raw_returns.mean() + 20  # the paper's reward agrees
    score = normalized_score(idm.normalized_returns, planned.normalized_returns, random.normalized_returns)
    assert 0.5 < score < 1.0


def test_lane_steering_reaches_the_target_lane():
    from tensordict import TensorDict

    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    config = HighwayConfig(vehicles_count=0)
    env = BatchedHighwayEnv(config, batch_size=3, seed=0)
    scenes = env.scenes
    env.set_scenes(replace(scenes, y=torch.full_like(scenes.y, 4.0), lane=torch.ones_like(scenes.lane)))
    target = torch.tensor([0.0, 8.0, 12.0])
    for _ in range(6):
        steering = lane_steering(env.scenes, target, config.policy_frequency) / config.steering_limit
        env.step(TensorDict({"action": torch.stack((torch.zeros(3), steering.float()), -1)}, [3]))
    np.testing.assert_allclose(env.scenes.y[:, 0].numpy(), target.numpy(), atol=0.2)
    assert env.scenes.lane[:, 0].tolist() == [0, 2, 3]


@pytest.mark.parametrize("kwargs, match", [
    (dict(horizon=0), "horizon"),
    (dict(samples=2, elites=7), "elites"),
    (dict(noise="perfect"), "noise"),
    (dict(initial_std=0.0), "initial_std"),
])
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HighwayPlanner(HighwayConfig(), **kwargs)


def test_scenarios_refuse_mismatched_scenes_and_configs():
    scenario = sample_highway_scenarios(HighwayConfig(vehicles_count=3), episodes=2)
    with pytest.raises(ValueError, match="vehicles"):
        sample_highway_scenarios(HighwayConfig(), scenes=scenario.scenes)
    with pytest.raises(ValueError, match="config"):
        HighwayPlanner(HighwayConfig()).run(scenario)
