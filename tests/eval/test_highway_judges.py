"""The two highway judges agree: highway-env and the batched env score the same episodes the same.

The highway-env judge (``evaluate_highway(backend="highway_env")``) plays its episodes as it
always does; the test records each episode's initial scene (every vehicle's state, as the
alignment harness copies it) and, on the adversarial envs, every noise draw highway-env's
traffic takes. The batched judge (``backend="batched"``) then plays those scenes with those
draws (:class:`~torchrl_srpo.envs.highway.alignment.NoiseTable`), and every per-episode value
the judges report (return, crash, length, the four Table I metrics) must agree. The batched
simulator is step-exact in float64, so the tolerance is float32 rounding summed over an episode.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchrl_srpo.envs.highway as highway_pkg
from torchrl_srpo.envs.highway import HighwayConfig
from torchrl_srpo.envs.highway.alignment import NoiseTable, scenes_from_highway_envs
from torchrl_srpo.envs.highway.controllers import idm_policy, lane_keeping_policy
from torchrl_srpo.envs.highway.task import NoisyIDMVehicle
from torchrl_srpo.eval.highway import HIGHWAY_CONDITIONS, HIGHWAY_METRIC_TERMS, highway_episodes

VALUES = ("return", "steps", "crashed", *HIGHWAY_METRIC_TERMS)
RTOL, ATOL = 1e-5, 1e-4  # float32 outputs summed over at most 40 steps


def _cat(scenes: list):
    """One :class:`HighwayScenes` of single-scene copies, in order."""
    from dataclasses import fields

    return type(scenes[0])(**{f.name: torch.cat([getattr(s, f.name) for s in scenes]) for f in fields(scenes[0])})


def judge_both(policy, config: HighwayConfig, adversarial: bool, episodes: int, seed: int):
    """Per-episode values of both judges on highway-env's own episodes: ``(highway_env, batched)``."""
    made = []
    real_make = highway_pkg.make_highway_env
    starts: list = []  # each episode's initial scene, copied as the alignment harness copies it
    frames_per_step = config.simulation_frequency // config.policy_frequency
    steps = config.duration * config.policy_frequency
    vehicles = 1 + (config.adversary.vehicles_count if adversarial else config.vehicles_count)
    draws = np.zeros((episodes, steps * frames_per_step, vehicles, 2))

    def recording_policy(td):
        gym_env = made[-1]._env.unwrapped
        if gym_env.steps == 0:  # the first step of an episode: its initial scene
            starts.append(scenes_from_highway_envs([gym_env]))
        return policy(td)

    real_resample = NoisyIDMVehicle.resample_control_noise

    def recording_resample(vehicle):
        real_resample(vehicle)
        gym_env = made[-1]._env.unwrapped
        draws[len(starts) - 1, gym_env.steps, gym_env.road.vehicles.index(vehicle)] = (
            vehicle.acceleration_noise, vehicle.yaw_rate_noise)

    with pytest.MonkeyPatch.context() as patch:  # highway-env's judge, watched
        patch.setattr(highway_pkg, "make_highway_env", lambda *a, **k: made.append(real_make(*a, **k)) or made[-1])
        patch.setattr(NoisyIDMVehicle, "resample_control_noise", recording_resample)
        theirs = highway_episodes(recording_policy, config, episodes, adversarial=adversarial, seed=seed)
    assert len(starts) == episodes
    noise = None
    if adversarial:
        a = config.adversary
        noise = NoiseTable(episodes, steps * frames_per_step, vehicles,
                           (a.acceleration_noise_std, a.yaw_rate_noise_std), seed=0, frames_per_step=frames_per_step)
        noise.values = draws
        assert np.abs(draws).sum() > 0  # the adversary did draw
    ours = highway_episodes(policy, config, episodes, adversarial=adversarial, backend="batched",
                            scenes=_cat(starts), noise_source=noise)
    return theirs, ours


def assert_same_episodes(theirs: dict, ours: dict) -> None:
    for name in VALUES:
        torch.testing.assert_close(ours[name], theirs[name], rtol=RTOL, atol=ATOL, msg=lambda m: f"{name}: {m}")


POLICIES = {
    "lane_keeping_fast": lambda config: lane_keeping_policy(config, target_speed=35.0),  # tailgates, crashes
    "idm": lambda config: idm_policy(config),
}


@pytest.mark.parametrize("condition", ["nominal", "adversarial"])
def test_both_judges_score_the_same_episodes_the_same(condition):
    config, adversarial = HIGHWAY_CONDITIONS[condition].task(HighwayConfig(duration=12))
    theirs, ours = judge_both(POLICIES["lane_keeping_fast"](config), config, adversarial, episodes=3, seed=10_000)
    assert_same_episodes(theirs, ours)
    assert theirs["return"].std() > 0  # three different episodes, not one repeated


@pytest.mark.slow
@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize("condition", sorted(HIGHWAY_CONDITIONS))
def test_both_judges_agree_on_every_condition(condition, policy):
    config, adversarial = HIGHWAY_CONDITIONS[condition].task(HighwayConfig())
    theirs, ours = judge_both(POLICIES[policy](config), config, adversarial, episodes=8, seed=10_000)
    assert_same_episodes(theirs, ours)


def test_the_batched_judge_refuses_scenes_on_highway_env():
    with pytest.raises(ValueError, match="batched backend"):
        highway_episodes(lane_keeping_policy(), HighwayConfig(duration=2), 1, scenes=object())


def test_scenes_of_another_count_are_refused():
    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    scenes = BatchedHighwayEnv(HighwayConfig(duration=2), batch_size=2, seed=0).scenes
    with pytest.raises(ValueError, match="2 scenes for 3 episodes"):
        highway_episodes(lane_keeping_policy(), HighwayConfig(duration=2), 3, adversarial=False, backend="batched",
                         scenes=scenes)
