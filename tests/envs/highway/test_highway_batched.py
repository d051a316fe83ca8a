"""BatchedHighwayEnv: the task contract of make_highway_env, and step-exactness against highway-env.

The alignment tests are a CI-sized slice of ``python scripts/highway_alignment.py`` (the
acceptance run, >= 200 scenes per setting, results in docs/highway_batched.md).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.stats import ks_2samp
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_srpo.envs.highway import simulator as sim
from torchrl_srpo.envs.highway.config import (
    HighwayAdversaryConfig,
    HighwayConfig,
    HighwayRewardConfig,
    task_reward_bounds,
)
from torchrl_srpo.envs.highway import REWARD_TERM_NAMES, make_highway_env
from torchrl_srpo.envs.highway.alignment import align_episodes, spawn_samples
from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv


def _step(env: BatchedHighwayEnv, action) -> TensorDict:
    batch = env.batch_size[0]
    return env.step(TensorDict({"action": torch.as_tensor(action, dtype=torch.float32).expand(batch, 2)}, [batch]))


# ------------------------------------------------------------------------------ contract
@pytest.mark.parametrize("adversarial", [False, True])
def test_specs_match_the_highway_env_backend(adversarial):
    batched = BatchedHighwayEnv(batch_size=3, adversarial=adversarial, seed=0)
    check_env_specs(batched)
    reference = make_highway_env(adversarial=adversarial, seed=0)
    for spec_name in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        ours, theirs = getattr(batched, spec_name), getattr(reference, spec_name)
        assert set(ours.keys(True, True)) == set(theirs.keys(True, True)), spec_name
        for key in theirs.keys(True, True):
            assert ours[key].shape[1:] == theirs[key].shape, (spec_name, key)
            assert ours[key].dtype == theirs[key].dtype, (spec_name, key)
    assert batched.scenes.num_vehicles == 1 + (20 if adversarial else 8)


def test_unflattened_observation_and_reward_is_the_sum_of_its_terms():
    env = BatchedHighwayEnv(HighwayConfig(flatten_observation=False), batch_size=4, seed=1)
    td = env.rollout(3, break_when_any_done=False)
    assert td["observation"].shape == (4, 3, 5, 4)
    terms = torch.stack([td["next", "reward_terms", name] for name in REWARD_TERM_NAMES]).sum(0)
    torch.testing.assert_close(terms, td["next", "reward"])
    assert (td["reward_terms", "crash"][:, 0] == 0).all()  # zeros after a reset, as highway-env's info


def test_done_scenes_reset_alone_and_truncation_follows_the_duration():
    env = BatchedHighwayEnv(HighwayConfig(duration=3), batch_size=6, seed=2)
    td = env.rollout(7, break_when_any_done=False)
    steps_since_reset = torch.zeros(6, dtype=torch.long)
    for t in range(7):
        steps_since_reset += 1
        truncated = td["next", "truncated"][:, t, 0]
        assert (truncated == (steps_since_reset == 3)).all()  # highway-env: time >= duration, crashed or not
        steps_since_reset[td["next", "done"][:, t, 0]] = 0
    # a partial reset leaves the other scenes untouched
    before = env.scenes.clone()
    mask = torch.tensor([True, False, True, False, False, False])
    env.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [6]))
    assert torch.equal(env.scenes.x[~mask], before.x[~mask])
    assert not torch.equal(env.scenes.x[mask], before.x[mask])
    assert (env.scenes.time[mask] == 0).all()


def test_seed_makes_resets_reproducible_and_scenes_differ():
    first = BatchedHighwayEnv(batch_size=5, seed=3).scenes
    second = BatchedHighwayEnv(batch_size=5, seed=3).scenes
    other = BatchedHighwayEnv(batch_size=5, seed=4).scenes
    assert torch.equal(first.x, second.x) and torch.equal(first.lane, second.lane)
    assert not torch.equal(first.x, other.x)
    assert len({tuple(row) for row in first.lane.tolist()}) > 1


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "fields, field",
    [
        ({"vehicles_density": 0.0}, "vehicles_density"),  # refused by HighwayConfig itself
        ({"lanes_count": 2.5}, "lanes_count"),  # refused by HighwayConfig itself
        ({"duration": 400}, "duration"),
        ({"adversary": HighwayAdversaryConfig(noise_resampling="policy_step")}, None),
    ],
)
def test_config_checks_name_the_field(fields, field):
    if field is None:
        BatchedHighwayEnv(HighwayConfig(**fields), batch_size=1)
        return
    with pytest.raises(ValueError, match=f"HighwayConfig.{field}"):
        BatchedHighwayEnv(HighwayConfig(**fields), batch_size=1)


def test_bad_actions_are_refused_naming_the_sub_envs():
    env = BatchedHighwayEnv(batch_size=4, seed=0)
    env.reset()
    action = torch.zeros(4, 2)
    action[2, 1] = math.nan
    with pytest.raises(ValueError, match=r"non-finite 'action' in sub-envs \[2\]"):
        env.step(TensorDict({"action": action}, [4]))
    with pytest.raises(ValueError, match=r"'action' must have shape \[4, 2\]"):
        env._step(TensorDict({"action": torch.zeros(4, 3)}, [4]))
    with pytest.raises(ValueError, match="batch_size"):
        BatchedHighwayEnv(batch_size=0)


# --------------------------------------------------------------------------- fidelity
@pytest.mark.parametrize("policy", ["zero", "lane_keeping", "random"])
@pytest.mark.parametrize("adversarial, vehicles", [(False, 8), (True, 20)])
def test_step_exact_against_highway_env_float64(policy, adversarial, vehicles):
    report = align_episodes(scenes=3, vehicles_count=vehicles, adversarial=adversarial, policy=policy, seed=11)
    assert report.divergences == []
    assert report.agreeing == report.scenes == 3
    assert report.steps >= 3
    state_errors = [v for k, v in report.max_error.items() if k.startswith("state_")]
    assert max(state_errors) < 1e-9


def test_step_exact_on_a_non_default_task():
    config = HighwayConfig(
        lanes_count=3,
        policy_frequency=5,
        observation_normalize=True,
        observation_see_behind=False,
        offroad_terminal=False,
        duration=8,
        adversary=HighwayAdversaryConfig(noise_resampling="policy_step"),
    )
    for adversarial in (False, True):
        report = align_episodes(scenes=2, vehicles_count=10, adversarial=adversarial, policy="lane_keeping",
                                config=config, seed=5)
        assert report.divergences == [] and report.agreeing == 2


def test_alignment_exercises_lane_changes_and_detects_a_divergence():
    report = align_episodes(scenes=4, vehicles_count=20, adversarial=True, policy="lane_keeping", seed=2)
    assert report.events["lane_change_starts"] > 0
    # a perturbed copy must be caught: shift one vehicle's IDM exponent
    import torchrl_srpo.envs.highway.alignment as alignment

    original = alignment.scenes_from_highway_envs

    def perturbed(envs, **kwargs):
        scenes = original(envs, **kwargs)
        scenes.delta[:, 1:] += 0.5
        return scenes

    alignment.scenes_from_highway_envs = perturbed
    try:
        broken = align_episodes(scenes=2, vehicles_count=8, policy="zero", seed=2)
    finally:
        alignment.scenes_from_highway_envs = original
    assert broken.agreeing < 2 and broken.divergences


def test_float32_simulation_stays_close():
    report = align_episodes(scenes=3, vehicles_count=8, policy="lane_keeping", seed=4, dtype=torch.float32,
                            rtol=1e-3, atol=0.05)
    assert report.agreeing == 3, report.divergences
    assert report.max_error["state_x"] < 0.05


@pytest.mark.slow
def test_spawn_statistics_match_highway_env():
    config = HighwayConfig()
    ours = spawn_samples(400, config, backend="batched", seed=21)
    theirs = spawn_samples(400, config, backend="highway_env", seed=21)
    for name in ours:
        assert ks_2samp(ours[name], theirs[name]).pvalue > 0.01, name
    np.testing.assert_allclose(ours["traffic_speed"].min(), 21.0, atol=0.05)
    np.testing.assert_allclose(ours["traffic_speed"].max(), 24.0, atol=0.05)


@pytest.mark.slow
def test_batched_evaluation_agrees_with_highway_env_on_a_fixed_policy():
    from torchrl_srpo.eval.highway import highway_episodes

    def keep_lane(td):
        observation = td["observation"].reshape(*td.batch_size, -1, 4)[..., 0, :]
        lane_y = torch.round(observation[..., 1] / 4) * 4
        steering = (-0.02 * (observation[..., 1] - lane_y) - 0.05 * observation[..., 3]) / 0.2
        acceleration = 0.5 * (27 - observation[..., 2]) / 6
        return td.set("action", torch.stack((acceleration, steering), -1).clamp(-1, 1))

    config = HighwayConfig(duration=10)
    ours = highway_episodes(keep_lane, config, episodes=30, adversarial=False, backend="batched", seed=0)
    theirs = highway_episodes(keep_lane, config, episodes=30, adversarial=False, backend="highway_env", seed=0)
    assert ours["steps"].numel() == theirs["steps"].numel() == 30
    assert (ours["steps"] <= 10).all()
    # different traffic draws, same task: the means agree within a few standard errors
    for name in ("return", "steps", "velocity_violation"):
        a, b = ours[name].double(), theirs[name].double()
        standard_error = (a.var() / a.numel() + b.var() / b.numel()).sqrt()
        assert (a.mean() - b.mean()).abs() <= 4 * standard_error + 1e-9, name


def test_staged_traffic_collisions_match_highway_env():
    """Traffic-traffic crashes and a vehicle in several predicted collisions (the last pair in
    highway-env's loop order sets its impact): rare in random scenes, so staged here."""

    def stage(env, scene):
        road = env.unwrapped.road
        ego, *traffic = road.vehicles
        ego.position[:] = [0.0, 0.0]
        base = 300.0 + 7.0 * scene
        placements = [(base, 4.0, 20.0), (base + 5.2, 4.0, 10.0), (base + 2.0, 6.6, 15.0), (base + 60, 8.0, 30.0)]
        for vehicle, (x, y, speed) in zip(traffic, placements):
            vehicle.position[:] = [x, y]
            vehicle.speed = speed
            vehicle.heading = 0.05 * (scene % 3 - 1)

    report = align_episodes(scenes=4, vehicles_count=4, policy="zero", seed=8, steps=4, prepare=stage)
    assert report.divergences == [] and report.agreeing == 4
    assert report.events["traffic_crashes"] >= 8 and report.events["impacts"] >= 4


# ------------------------------------------------------------------------- normalised reward
NORMALIZED = HighwayConfig(reward=HighwayRewardConfig(normalize=True))


def _extreme_scenes(env: BatchedHighwayEnv, generator: torch.Generator) -> None:
    """Random scenes pushed to the bounds: speeds anywhere in [-40, 40] m/s, headings off the
    lane, traffic packed around the ego (gaps down to overlap)."""
    s = env.scenes
    shape = s.x.shape
    uniform = lambda low, high: torch.rand(shape, generator=generator, dtype=torch.float64) * (high - low) + low  # noqa: E731
    x = s.x[:, :1] + uniform(-40.0, 60.0)
    x[:, 0] = s.x[:, 0]
    lane = torch.randint(env.config.lanes_count, shape, generator=generator)
    y = lane.double() * 4.0 + uniform(-1.5, 1.5)
    speed = uniform(-40.0, 40.0)
    heading = uniform(-0.3, 0.3)
    ego_lane = sim.closest_lane(x, y, heading, env.config.lanes_count)
    previous = torch.rand(shape[0], generator=generator, dtype=torch.float64) * 12 - 6
    env.set_scenes(replace(s, x=x, y=y, speed=speed, heading=heading, lane=ego_lane, target_lane=ego_lane,
                           previous_acceleration=previous))


@pytest.mark.parametrize("adversarial", [False, True])
def test_normalized_reward_is_the_affine_map_of_the_raw_sum_within_its_bounds(adversarial):
    bounds = task_reward_bounds(NORMALIZED)
    generator = torch.Generator().manual_seed(3)
    rewards, crashed, terms_seen = [], [], {name: [] for name in REWARD_TERM_NAMES}
    for round_ in range(6):
        env = BatchedHighwayEnv(NORMALIZED, batch_size=512, adversarial=adversarial, seed=round_)
        if round_ % 2:  # half the rounds from packed, fast, skewed scenes
            _extreme_scenes(env, generator)
        for _ in range(3):
            action = torch.rand(512, 2, generator=generator) * 2.4 - 1.2  # beyond [-1, 1]: clipped
            action[::3] = action[::3].sign()  # a third at the limits
            td = env.step(TensorDict({"action": action}, [512]))["next"]
            rewards.append(td["reward"])
            crashed.append(td["reward_terms", "crash"] < 0)
            for name in REWARD_TERM_NAMES:
                terms_seen[name].append(td["reward_terms", name])
            done = td["done"].squeeze(-1)
            if done.any():
                env.set_scenes(env.scenes.put(done, env._spawn(int(done.sum()))))
    raw = torch.stack([torch.cat(terms_seen[name]) for name in REWARD_TERM_NAMES]).double().sum(0)
    reward, crash = torch.cat(rewards), torch.cat(crashed)
    assert crash.any() and (~crash).sum() > 1000
    assert ((reward >= 0) & (reward <= 1)).all()
    assert (reward[crash] == 0).all()  # exactly 0: ending the episode never pays
    survived = ~crash
    # the bounds hold: every surviving step's raw sum and terms lie within them (the speed may
    # overshoot +-40 m/s by a frame's acceleration, 6 / 15 m/s)
    overshoot = NORMALIZED.acceleration_limit / NORMALIZED.simulation_frequency
    assert (raw[survived] <= bounds.upper + 1e-5).all()
    assert (raw[survived] >= bounds.lower - overshoot - 1e-5).all()
    for name, values in terms_seen.items():
        values = torch.cat(values).double()[survived]
        slack = overshoot if name == "velocity" else 0.0
        assert (values >= bounds.terms[name] - slack - 1e-5).all(), name
    # the terms reach far into their ranges, so the bounds are tight enough to matter
    assert torch.cat(terms_seen["velocity"]).min() < -50 and torch.cat(terms_seen["risk"]).min() < -25
    # the affine map reproduces the raw sum
    inside = survived & (raw > bounds.lower) & (raw < bounds.upper)
    torch.testing.assert_close(bounds.lower + reward[inside].double() * bounds.span, raw[inside], rtol=0, atol=1e-4)


@pytest.mark.parametrize("policy, adversarial", [("random", False), ("lane_keeping", False), ("lane_keeping", True)])
def test_normalized_reward_step_exact_against_highway_env(policy, adversarial):
    report = align_episodes(scenes=3, vehicles_count=20 if adversarial else 8, adversarial=adversarial,
                            policy=policy, seed=13, config=NORMALIZED)
    assert report.divergences == [] and report.agreeing == 3
    assert "reward" in report.max_error and report.max_error["reward"] < 1e-6
