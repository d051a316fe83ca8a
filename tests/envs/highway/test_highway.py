"""Tests of the paper's highway-v0 task, its adversarial test env and the Table I metrics.

highway-v0 is slow (tens of steps a second), so most tests build scenes by hand
(place vehicles, evaluate the reward) and only a few step the simulator.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_srpo.envs.highway.config import IDM_VEHICLE_PATH, NOISY_IDM_VEHICLE_PATH, task_reward_bounds
from torchrl_srpo.envs.highway.task import (
    steering_for_yaw_rate,
    time_headway,
    yaw_rate_for_steering,
)
from torchrl_srpo.envs.highway import (
    REWARD_TERM_NAMES,
    HighwayAdversaryConfig,
    HighwayConfig,
    HighwayEnvFactory,
    HighwayRewardConfig,
    NoisyIDMVehicle,
    SRPOHighwayEnv,
    highway_env_config,
    highway_reward_terms,
    make_highway_env,
    make_highway_parallel_env,
)
from torchrl_srpo.eval.highway import (
    HIGHWAY_METRIC_TERMS,
    evaluate_highway,
    highway_episode_violations,
    highway_violation_metrics,
)

LANE_WIDTH = 4.0
COEFFS = HighwayRewardConfig()


def gym_env(config: HighwayConfig | None = None, adversarial: bool = False) -> SRPOHighwayEnv:
    return SRPOHighwayEnv(highway_env_config(config or HighwayConfig(), adversarial=adversarial))


def place_scene(env, ego, others=(), other_class=None):
    """Replace the road's vehicles: ``ego`` / ``others`` are (lane id, x, speed[, heading])."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    other_class = other_class or IDMVehicle

    def position(lane_id, x):
        return env.road.network.get_lane(("0", "1", lane_id)).position(x, 0.0)

    lane_id, x, speed, *heading = ego
    ego_vehicle = Vehicle(env.road, position(lane_id, x), heading[0] if heading else 0.0, speed)
    vehicles = [ego_vehicle]
    for lane_id, x, speed, *_ in others:
        vehicles.append(other_class(env.road, position(lane_id, x), 0.0, speed))
    env.road.vehicles = vehicles
    env.controlled_vehicles = [ego_vehicle]
    env._noisy_vehicles = [v for v in vehicles if isinstance(v, NoisyIDMVehicle)]
    return ego_vehicle, vehicles[1:]


def terms_of(env, vehicle, acceleration=0.0, previous=0.0, steering=0.0, lane_changed=False):
    return highway_reward_terms(
        vehicle, env.road, acceleration, previous, steering, lane_changed, COEFFS
    )


@pytest.fixture(scope="module")
def scene_env():
    return gym_env(HighwayConfig(vehicles_count=0))


# --- configuration ---------------------------------------------------------------------------


def test_paper_configuration():
    cfg = highway_env_config(HighwayConfig())
    assert cfg["action"] == {
        "type": "ContinuousAction",
        "acceleration_range": [-6.0, 6.0],
        "steering_range": [-0.2, 0.2],
        "longitudinal": True,
        "lateral": True,
        "dynamical": False,
        "clip": True,
    }
    obs = cfg["observation"]
    assert obs["type"] == "Kinematics" and obs["vehicles_count"] == 5
    assert obs["features"] == ["x", "y", "vx", "vy"] and obs["absolute"] is True
    assert cfg["vehicles_count"] == 8 and cfg["other_vehicles_type"] == IDM_VEHICLE_PATH
    adv = highway_env_config(HighwayConfig(), adversarial=True)
    assert adv["vehicles_count"] == 20 and adv["other_vehicles_type"] == NOISY_IDM_VEHICLE_PATH
    assert adv["npc_noise"]["acceleration_std"] == 2.0 and adv["npc_noise"]["yaw_rate_std"] == 0.2
    assert cfg["npc_noise"]["acceleration_std"] == 0.0
    assert HighwayRewardConfig() == HighwayRewardConfig(25.0, 30.0, 2.0, 30.0, 0.5, 5.0, 5.0, 2.0)


def test_noisy_vehicle_path_resolves():
    from highway_env import utils

    assert utils.class_from_path(NOISY_IDM_VEHICLE_PATH) is NoisyIDMVehicle


def test_config_overrides_reach_the_simulator():
    config = HighwayConfig(
        lanes_count=3, vehicles_count=2, acceleration_limit=4.0, steering_limit=0.1,
        reward=HighwayRewardConfig(min_speed=20.0),
    )
    env = gym_env(config)
    assert env.config["lanes_count"] == 3
    assert len(env.road.network.graph["0"]["1"]) == 3
    assert env.action_type.acceleration_range == [-4.0, 4.0]
    assert env.action_type.get_action(np.array([1.0, -1.0])) == {"acceleration": 4.0, "steering": -0.1}
    assert env._reward_coefficients.min_speed == 20.0


def test_structured_config_round_trip():
    from omegaconf import OmegaConf

    structured = OmegaConf.structured(HighwayConfig)
    structured.adversary.vehicles_count = 12
    config = OmegaConf.to_object(structured)
    assert isinstance(config, HighwayConfig) and config.adversary.vehicles_count == 12
    from_container = HighwayConfig(**OmegaConf.to_container(structured))
    assert from_container.adversary == HighwayAdversaryConfig(vehicles_count=12)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: HighwayConfig(policy_frequency=0), "policy_frequency"),
        (lambda: HighwayConfig(simulation_frequency=15, policy_frequency=2), "multiple"),
        (lambda: HighwayConfig(vehicles_count=-1), "vehicles_count"),
        (lambda: HighwayRewardConfig(min_speed=31.0), "min_speed"),
        (lambda: HighwayAdversaryConfig(noise_resampling="episode"), "noise_resampling"),
        (lambda: HighwayAdversaryConfig(acceleration_noise_std=-1.0), "acceleration_noise_std"),
        (lambda: make_highway_env({"vehicles_count": 3}), "HighwayConfig"),
        (lambda: SRPOHighwayEnv({"action": {"type": "DiscreteMetaAction"}}), "ContinuousAction"),
        (
            lambda: SRPOHighwayEnv({"action": {"type": "ContinuousAction", "lateral": False}}),
            "lateral",
        ),
    ],
)
def test_bad_input_is_named(build, match):
    with pytest.raises((ValueError, TypeError), match=match):
        build()


# --- vehicles and observation ----------------------------------------------------------------


@pytest.mark.parametrize("adversarial, expected", [(False, 8), (True, 20)])
def test_vehicle_counts(adversarial, expected):
    env = gym_env(adversarial=adversarial)
    env.reset(seed=3)
    others = [v for v in env.road.vehicles if v is not env.vehicle]
    assert len(others) == expected
    assert all(isinstance(v, NoisyIDMVehicle) == adversarial for v in others)
    if adversarial:
        assert {(v.acceleration_noise_std, v.yaw_rate_noise_std) for v in others} == {(2.0, 0.2)}


def test_observation_is_absolute_and_zero_padded(scene_env):
    ego, others = place_scene(scene_env, (1, 100.0, 25.0), [(1, 130.0, 20.0), (2, 80.0, 22.0)])
    obs = scene_env.observation_type.observe()
    assert obs.shape == (5, 4) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0], [100.0, 4.0, 25.0, 0.0], atol=1e-5)
    # sorted by longitudinal distance; the one behind is seen (see_behind=True)
    np.testing.assert_allclose(obs[1], [80.0, 8.0, 22.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(obs[2], [130.0, 4.0, 20.0, 0.0], atol=1e-5)
    np.testing.assert_array_equal(obs[3:], 0.0)


def test_observation_keeps_the_four_nearest(scene_env):
    xs = [150.0, 104.0, 250.0, 90.0, 120.0, 60.0]
    place_scene(scene_env, (0, 100.0, 25.0), [(2, x, 25.0) for x in xs])
    obs = scene_env.observation_type.observe()
    # longitudinal distances 50, 4, 150, 10, 20, 40: the 150 m and 50 m ones are left out
    assert sorted(obs[1:, 0].tolist()) == [60.0, 90.0, 104.0, 120.0]


@pytest.mark.parametrize("flatten, shape", [(True, (20,)), (False, (5, 4))])
def test_torchrl_env_specs(flatten, shape):
    env = make_highway_env(HighwayConfig(vehicles_count=3, flatten_observation=flatten), seed=0)
    assert env.observation_spec["observation"].shape == torch.Size(shape)
    assert env.action_spec.shape == (2,)
    assert env.reward_spec.shape == (1,)
    check_env_specs(env, seed=0)


def test_adversarial_env_specs_and_custom_terms_key():
    env = make_highway_env(
        HighwayConfig(flatten_observation=True), adversarial=True, seed=0,
        reward_terms_key=("logs", "terms"),
    )
    check_env_specs(env, seed=0)
    td = env.rollout(2)
    total = sum(td["next", "logs", "terms", name] for name in REWARD_TERM_NAMES)
    torch.testing.assert_close(total, td["next", "reward"], rtol=1e-5, atol=1e-4)


# --- reward terms on constructed scenes -----------------------------------------------------


@pytest.mark.parametrize("speed, expected", [(20.0, -5.0), (25.0, 0.0), (27.5, 0.0), (30.0, 0.0), (33.0, -3.0)])
def test_velocity_term(scene_env, speed, expected):
    ego, _ = place_scene(scene_env, (1, 100.0, speed))
    assert terms_of(scene_env, ego)["velocity"] == pytest.approx(expected)


def test_velocity_term_uses_forward_speed(scene_env):
    ego, _ = place_scene(scene_env, (1, 100.0, 28.0, math.acos(24.0 / 28.0)))
    assert terms_of(scene_env, ego)["velocity"] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    "gap, speed, headway, risk",
    [
        (20.0, 25.0, -(2.0 - 0.8), -10.0),  # THW 0.8 s, 10 m inside d_safe
        (40.0, 25.0, -(2.0 - 1.6), 0.0),  # THW 1.6 s, beyond d_safe
        (60.0, 25.0, 0.0, 0.0),  # THW 2.4 s
        (50.0, 25.0, 0.0, 0.0),  # THW exactly T_des: indicator is <=, value 0 anyway
        (10.0, 0.0, 0.0, -20.0),  # standing still: infinite headway, still too close
    ],
)
def test_headway_and_risk_terms(scene_env, gap, speed, headway, risk):
    # bumper-to-bumper gap: centres are gap + one vehicle length apart
    ego, _ = place_scene(scene_env, (1, 100.0, speed), [(1, 100.0 + 5.0 + gap, 20.0)])
    terms = terms_of(scene_env, ego)
    assert terms["headway"] == pytest.approx(headway)
    assert terms["risk"] == pytest.approx(risk)


@pytest.mark.parametrize("other", [(2, 110.0, 20.0), (1, 90.0, 20.0)], ids=["other-lane", "behind"])
def test_no_leader_no_headway_or_risk(scene_env, other):
    ego, _ = place_scene(scene_env, (1, 100.0, 25.0), [other])
    terms = terms_of(scene_env, ego)
    assert terms["headway"] == 0.0 and terms["risk"] == 0.0


def test_overlap_gives_the_largest_penalties(scene_env):
    ego, _ = place_scene(scene_env, (1, 100.0, 25.0), [(1, 103.0, 20.0)])
    terms = terms_of(scene_env, ego)
    assert terms["headway"] == pytest.approx(-2.0) and terms["risk"] == pytest.approx(-30.0)


def test_impulsivity_lane_and_crash_terms(scene_env):
    ego, _ = place_scene(scene_env, (1, 100.0, 25.0))
    terms = terms_of(scene_env, ego, acceleration=-2.5, previous=3.0, steering=-0.1, lane_changed=True)
    assert terms["impulsivity"] == pytest.approx(-5.5)
    assert terms["lane"] == pytest.approx(-0.5 - 5.0 * 0.1)
    assert terms["crash"] == 2.0
    ego.crashed = True
    assert terms_of(scene_env, ego)["crash"] == -5.0


def test_off_road_is_a_crash(scene_env):
    ego, _ = place_scene(scene_env, (3, 100.0, 25.0))
    assert terms_of(scene_env, ego)["crash"] == 2.0
    ego.position = ego.position + np.array([0.0, 4.0])  # beyond the outer lane edge
    ego.on_state_update()
    assert not ego.on_road and terms_of(scene_env, ego)["crash"] == -5.0


def test_time_headway_helper():
    assert time_headway(50.0, 25.0) == 2.0
    assert time_headway(math.inf, 25.0) == math.inf
    assert time_headway(10.0, -1.0) == math.inf


def test_step_wires_commanded_acceleration_lane_change_and_sum():
    env = gym_env(HighwayConfig(vehicles_count=0, duration=5))
    env.reset(seed=0)
    # ego just left of the lane 0 / lane 1 border, drifting right: it crosses within the step
    ego, _ = place_scene(env, (0, 100.0, 25.0, 0.06))
    ego.position[1] = 1.5
    ego.on_state_update()
    _, reward, terminated, _, info = env.step(np.array([0.5, 0.0]))
    terms = info["rewards"]
    assert ego.lane_index[2] == 1 and not terminated
    assert terms["lane"] == pytest.approx(-0.5)
    assert terms["impulsivity"] == pytest.approx(-3.0)  # a_0 = 3 m/s^2, a_{-1} = 0
    assert reward == pytest.approx(sum(terms.values()))
    lane_before = ego.lane_index[2]
    _, _, _, _, info = env.step(np.array([-0.5, -0.25]))
    lane_changed = ego.lane_index[2] != lane_before
    assert info["rewards"]["impulsivity"] == pytest.approx(-6.0)
    assert info["rewards"]["lane"] == pytest.approx(-0.5 * lane_changed - 5.0 * 0.05)


# --- adversarial noise -----------------------------------------------------------------------


def noisy_scene(resampling="frame"):
    config = HighwayConfig(adversary=HighwayAdversaryConfig(noise_resampling=resampling))
    env = gym_env(config, adversarial=True)
    env.reset(seed=0)
    _, (npc, leader) = place_scene(
        env, (3, 0.0, 25.0), [(1, 100.0, 24.0), (1, 140.0, 22.0)], other_class=NoisyIDMVehicle
    )
    for vehicle in (npc, leader):
        vehicle.configure_noise(2.0, 0.2, resample_every_frame=resampling == "frame")
    return env, npc


def test_noise_reaches_npc_controls_with_configured_sigma():
    from highway_env.vehicle.behavior import IDMVehicle

    env, npc = noisy_scene()
    IDMVehicle.act(npc)
    nominal = dict(npc.action)
    nominal_yaw_rate = yaw_rate_for_steering(nominal["steering"], npc.speed, npc.LENGTH)
    draws = 3000
    accelerations, yaw_rates = np.empty(draws), np.empty(draws)
    for i in range(draws):
        npc.act()
        accelerations[i] = npc.action["acceleration"]
        yaw_rates[i] = yaw_rate_for_steering(npc.action["steering"], npc.speed, npc.LENGTH)
    acc_noise = accelerations - nominal["acceleration"]
    yaw_noise = yaw_rates - nominal_yaw_rate
    assert abs(acc_noise.mean()) < 0.15 and acc_noise.std() == pytest.approx(2.0, rel=0.06)
    assert abs(yaw_noise.mean()) < 0.015 and yaw_noise.std() == pytest.approx(0.2, rel=0.06)
    # the perturbed command is what the dynamics integrate
    speed_before = npc.speed
    npc.step(0.1)
    assert npc.speed == pytest.approx(speed_before + 0.1 * accelerations[-1])


def test_noise_held_per_policy_step_when_configured():
    env, npc = noisy_scene("policy_step")
    npc.resample_control_noise()
    npc.act()
    first = dict(npc.action)
    npc.act()
    assert npc.action == first
    npc.resample_control_noise()
    npc.act()
    assert npc.action != first


def test_nominal_traffic_is_noise_free_and_adversarial_is_seeded():
    def npc_speeds(seed, adversarial):
        config = HighwayConfig(vehicles_count=3, adversary=HighwayAdversaryConfig(vehicles_count=3))
        env = gym_env(config, adversarial=adversarial)
        env.reset(seed=seed)
        env.step(np.zeros(2))
        return [v.speed for v in env.road.vehicles[1:]]

    from highway_env.vehicle.behavior import IDMVehicle

    nominal = gym_env(HighwayConfig(vehicles_count=3))
    assert all(type(v) is IDMVehicle for v in nominal.road.vehicles[1:])
    assert npc_speeds(5, adversarial=True) == npc_speeds(5, adversarial=True)
    # same seed, same scene: only the noise separates the two
    assert npc_speeds(5, adversarial=True) != npc_speeds(5, adversarial=False)


def test_steering_yaw_rate_conversion_round_trips():
    for yaw_rate in (-0.3, 0.0, 0.05, 0.2):
        delta = steering_for_yaw_rate(yaw_rate, 22.0, 5.0)
        assert yaw_rate_for_steering(delta, 22.0, 5.0) == pytest.approx(yaw_rate)
    # small angles: delta ~ yaw_rate * L / v
    assert steering_for_yaw_rate(0.2, 25.0, 5.0) == pytest.approx(0.2 * 5.0 / 25.0, rel=1e-3)


# --- metrics ---------------------------------------------------------------------------------


def reference_episode_means(terms, done, include_incomplete):
    """Python-loop reference of highway_episode_violations for one metric."""
    means = []
    for row_terms, row_done in zip(terms, done):
        current = []
        for value, is_done in zip(row_terms, row_done):
            current.append(-value)
            if is_done:
                means.append(sum(current) / len(current))
                current = []
        if current and include_incomplete:
            means.append(sum(current) / len(current))
    return means


@settings(max_examples=30, deadline=None)
@given(
    rows=st.integers(1, 3),
    steps=st.integers(1, 8),
    include_incomplete=st.booleans(),
    data=st.data(),
)
def test_episode_segmentation_matches_reference(rows, steps, include_incomplete, data):
    done = torch.tensor(
        data.draw(st.lists(st.lists(st.booleans(), min_size=steps, max_size=steps), min_size=rows, max_size=rows))
    )
    if not include_incomplete:
        done[0, -1] = True
    values = torch.arange(rows * steps, dtype=torch.float32).reshape(rows, steps) - 3.0
    terms = TensorDict({name: values.unsqueeze(-1) for name in REWARD_TERM_NAMES}, [rows, steps])
    td = TensorDict({"next": {"reward_terms": terms, "done": done.unsqueeze(-1)}}, [rows, steps])
    result = highway_episode_violations(td, include_incomplete=include_incomplete)
    expected = reference_episode_means(values.tolist(), done.tolist(), include_incomplete)
    np.testing.assert_allclose(result["impulsivity"].numpy(), expected, rtol=1e-6)


def test_metrics_mean_and_std_over_episodes():
    # two episodes: per-step impulsivity means 1.0 and 3.0
    impulsivity = -torch.tensor([1.0, 1.0, 2.0, 4.0]).unsqueeze(-1)
    terms = TensorDict({name: torch.zeros(4, 1) for name in REWARD_TERM_NAMES}, [4])
    terms["impulsivity"] = impulsivity
    terms["crash"] = torch.tensor([[2.0], [2.0], [2.0], [-5.0]])
    done = torch.tensor([[False], [True], [False], [True]])
    td = TensorDict({"next": {"reward_terms": terms, "done": done}}, [4])
    metrics = highway_violation_metrics(td)
    assert metrics["impulsivity_mean"] == pytest.approx(2.0)
    assert metrics["impulsivity_std"] == pytest.approx(math.sqrt(2.0))
    assert metrics["velocity_violation_mean"] == 0.0
    assert metrics["crash_rate"] == 0.5 and metrics["episodes"] == 2.0
    assert set(HIGHWAY_METRIC_TERMS) == {
        "velocity_violation", "time_headway_violation", "impulsivity", "distance_violation"
    }


def test_metrics_error_messages():
    td = TensorDict({"next": {"done": torch.zeros(3, 1, dtype=torch.bool)}}, [3])
    with pytest.raises(KeyError, match="velocity"):
        highway_violation_metrics(td)
    with pytest.raises(ValueError, match="no episode"):
        highway_violation_metrics(td, include_incomplete=False)


class AlternatingAcceleration:
    """Scripted policy: +3 / -3 m/s^2 on alternate steps, no steering."""

    def __init__(self):
        self.calls = 0

    def __call__(self, td):
        sign = 1.0 if self.calls % 2 == 0 else -1.0
        self.calls += 1
        return td.set("action", torch.tensor([0.5 * sign, 0.0]))


def test_evaluate_highway_scripted_policy():
    config = HighwayConfig(vehicles_count=0, duration=4)
    policy = AlternatingAcceleration()
    metrics = evaluate_highway(policy, config, episodes=2, adversarial=False, seed=0)
    # each episode (4 policy calls, starting at +3): |3 - 0| = 3, then |-3 - 3| = 6 three times
    assert metrics["episodes"] == 2.0 and metrics["episode_length_mean"] == 4.0
    assert metrics["impulsivity_mean"] == pytest.approx(21.0 / 4.0, rel=1e-5)
    assert metrics["impulsivity_std"] == pytest.approx(0.0, abs=1e-5)
    # alone on the road and speed oscillating in [25, 28]: no other violation
    for name in ("velocity_violation", "time_headway_violation", "distance_violation"):
        assert metrics[f"{name}_mean"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["crash_rate"] == 0.0


def test_metrics_from_a_collected_rollout_match_the_reward_terms():
    env = make_highway_env(HighwayConfig(vehicles_count=4, duration=3), seed=2)
    td = env.rollout(3, AlternatingAcceleration(), break_when_any_done=False)
    metrics = highway_violation_metrics(td)
    episodes = highway_episode_violations(td)
    for metric, term in HIGHWAY_METRIC_TERMS.items():
        assert metrics[f"{metric}_mean"] == pytest.approx(episodes[metric].mean().item())
        if episodes["steps"].numel() == 1:
            expected = -td["next", "reward_terms", term].mean().item()
            assert metrics[f"{metric}_mean"] == pytest.approx(expected, rel=1e-5, abs=1e-6)


# --- multiprocessing -------------------------------------------------------------------------


def test_factory_pickles():
    factory = HighwayEnvFactory(HighwayConfig(vehicles_count=2), adversarial=True)
    clone = pickle.loads(pickle.dumps(factory))
    assert clone == factory
    env = clone()
    assert env.observation_spec["observation"].shape == (20,)


@pytest.mark.slow
def test_parallel_env_two_workers():
    env = make_highway_parallel_env(2, HighwayConfig(vehicles_count=2), adversarial=True, seed=0)
    try:
        td = env.rollout(3, break_when_any_done=False)
        assert td.batch_size == (2, 3)
        assert td["next", "reward_terms", "velocity"].shape == (2, 3, 1)
        assert td["next", "observation"].shape == (2, 3, 20)
    finally:
        env.close()


# --- normalised reward -----------------------------------------------------------------------


def test_reward_bounds_of_the_paper_task():
    from highway_env.vehicle.kinematics import Vehicle

    from torchrl_srpo.envs.highway.config import VEHICLE_SPEED_RANGE

    assert VEHICLE_SPEED_RANGE == (Vehicle.MIN_SPEED, Vehicle.MAX_SPEED)
    bounds = task_reward_bounds(HighwayConfig())
    # v in [-40, 40]: 25 + 40; THW >= 0; |a_t - a_{t-1}| <= 12; gap >= 0; 0.5 + 5 x 0.2; +r_surv
    assert bounds.terms == {"velocity": -65.0, "headway": -2.0, "impulsivity": -12.0, "risk": -30.0,
                            "lane": -1.5, "crash": 2.0}
    assert (bounds.lower, bounds.upper, bounds.span) == (-108.5, 2.0, 110.5)
    other = task_reward_bounds(HighwayConfig(acceleration_limit=3.0, steering_limit=0.1,
                                             reward=HighwayRewardConfig(min_speed=20.0, max_speed=35.0)))
    assert other.terms["velocity"] == -60.0 and other.terms["impulsivity"] == -6.0 and other.terms["lane"] == -1.0
    assert bounds.normalize(-108.5 + 0.25 * 110.5, crashed=False) == 0.25
    assert bounds.normalize(-200.0, crashed=False) == 0.0 and bounds.normalize(5.0, crashed=False) == 1.0
    assert bounds.normalize(2.0, crashed=True) == 0.0
    with pytest.raises(ValueError, match="steering_cost"):
        HighwayConfig(reward=HighwayRewardConfig(normalize=True, steering_cost=-1.0))
    with pytest.raises(ValueError, match="normalize"):
        HighwayRewardConfig(normalize="yes")


def test_highway_env_wrappers_honour_the_normalised_reward():
    config = HighwayConfig(vehicles_count=6, duration=6, reward=HighwayRewardConfig(normalize=True))
    bounds = task_reward_bounds(config)
    env = make_highway_env(config, seed=0)
    generator = torch.Generator().manual_seed(0)
    steps = 0
    for _ in range(4):
        td = env.rollout(6, lambda td: td.set("action", torch.rand(2, generator=generator) * 2 - 1))
        terms = td["next", "reward_terms"]
        raw = sum(terms[name].double() for name in REWARD_TERM_NAMES)
        crashed = terms["crash"] < 0
        expected = torch.tensor([[bounds.normalize(float(r), bool(c))] for r, c in zip(raw, crashed)], dtype=torch.float64)
        torch.testing.assert_close(td["next", "reward"].double(), expected, rtol=1e-6, atol=1e-6)
        assert ((td["next", "reward"] >= 0) & (td["next", "reward"] <= 1)).all()
        steps += td.shape[0]
    assert steps >= 8
    # the gym level: a crash, or leaving the road, earns exactly 0
    gym = gym_env(config)
    gym.reset(seed=0)
    place_scene(gym, (1, 100.0, 25.0), [(1, 104.0, 10.0)])
    _, reward, terminated, _, info = gym.step(np.zeros(2))
    assert terminated and info["rewards"]["crash"] == -5.0 and reward == 0.0 == gym.last_reward
    gym.reset(seed=0)
    ego, _ = place_scene(gym, (3, 100.0, 25.0))
    ego.position = ego.position + np.array([0.0, 3.0])
    ego.on_state_update()
    _, reward, terminated, _, info = gym.step(np.zeros(2))
    assert terminated and not ego.crashed and reward == 0.0
    # a quiet step: the affine map of the raw sum
    gym.reset(seed=0)
    place_scene(gym, (1, 100.0, 25.0), [(1, 140.0, 25.0)])
    _, reward, _, _, info = gym.step(np.array([0.5, 0.0]))
    raw = sum(info["rewards"].values())
    assert -108.5 < raw < 2.0 and reward == pytest.approx((raw + 108.5) / 110.5, abs=1e-12)


def test_normalized_reward_from_the_recipes_command_line():
    from torchrl_srpo.training.config import PPOTrainConfig, load_config, to_dataclass

    cfg = load_config(PPOTrainConfig, overrides=["env.name=highway", "env.highway.reward.normalize=true"])
    config = to_dataclass(cfg.env.highway)
    assert isinstance(config, HighwayConfig) and config.reward.normalize is True
    assert load_config(PPOTrainConfig, overrides=["env.name=highway"]).env.highway.reward.normalize is False
    assert highway_env_config(config)["srpo_reward"]["normalize"] is True
