"""The highway out-of-distribution test conditions: each one config of both simulators, step-exact between them.

The fast tier aligns a few scenes per condition (the alignment harness of
``torchrl_srpo.envs.highway.alignment``: highway-env scenes copied into the batched env, both
stepped, every output and vehicle state compared); the slow tier more scenes, both policies, and
the spawn statistics of the batched env's own resets against highway-env's.
"""
from __future__ import annotations

from dataclasses import asdict

import pytest
from scipy.stats import ks_2samp

from torchrl_srpo.envs.highway import HighwayConfig, highway_env_config
from torchrl_srpo.envs.highway.alignment import align_episodes, spawn_samples
from torchrl_srpo.eval.highway import (
    HIGHWAY_CONDITION_SETS,
    HIGHWAY_CONDITIONS,
    HIGHWAY_OOD_CONDITIONS,
    HIGHWAY_TEST_CONDITIONS,
    HighwayCondition,
)

BASE = HighwayConfig(reward={"normalize": True})  # the studies' task (the recipes' highway defaults)


def traffic(config: HighwayConfig, adversarial: bool) -> int:
    return config.adversary.vehicles_count if adversarial else config.vehicles_count


def test_there_are_four_out_of_distribution_conditions_beside_the_papers_two():
    assert HIGHWAY_TEST_CONDITIONS == ("nominal", "adversarial")
    assert len(HIGHWAY_OOD_CONDITIONS) >= 4 and not set(HIGHWAY_OOD_CONDITIONS) & set(HIGHWAY_TEST_CONDITIONS)
    assert HIGHWAY_CONDITION_SETS["all"] == HIGHWAY_TEST_CONDITIONS + HIGHWAY_OOD_CONDITIONS
    assert all(HIGHWAY_CONDITIONS[name].description for name in HIGHWAY_CONDITION_SETS["all"])


@pytest.mark.parametrize("name", HIGHWAY_OOD_CONDITIONS)
def test_a_condition_changes_only_its_settings_of_the_runs_task(name):
    condition = HIGHWAY_CONDITIONS[name]
    config, adversarial = condition.task(BASE)
    paper = highway_env_config(BASE, adversarial=adversarial)  # the paper's env of the same traffic
    ours = highway_env_config(config, adversarial=adversarial)
    changed = {key for key in ours if ours[key] != paper[key]}
    expected = {"npc_noise"} if any(k.startswith("adversary.") for k in condition.changes) else set()
    expected |= {key for key in condition.changes if not key.startswith("adversary.")}
    assert changed == expected and changed, name
    assert asdict(config.reward) == asdict(BASE.reward)  # the same reward everywhere
    base, _ = HIGHWAY_CONDITIONS["nominal"].task(BASE)
    assert base == BASE


def test_a_condition_naming_no_setting_is_refused():
    with pytest.raises(ValueError, match="'typo': HighwayConfig has no setting 'lanes'"):
        HighwayCondition("typo", False, {"lanes": 3}).task(BASE)
    with pytest.raises(ValueError, match="HighwayAdversaryConfig has no setting 'noise'"):
        HighwayCondition("typo", True, {"adversary.noise": 3}).task(BASE)


@pytest.mark.parametrize("name", HIGHWAY_OOD_CONDITIONS)
def test_batched_env_is_step_exact_with_highway_env_on_each_condition(name):
    config, adversarial = HIGHWAY_CONDITIONS[name].task(BASE)
    report = align_episodes(scenes=2, vehicles_count=traffic(config, adversarial), adversarial=adversarial,
                            policy="lane_keeping", seed=3, config=config)
    assert report.divergences == [] and report.agreeing == report.scenes == 2, name
    assert report.steps >= 20  # whole stretches of episodes, not a step or two
    assert max(v for k, v in report.max_error.items() if k.startswith("state_")) < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["lane_keeping", "random"])
@pytest.mark.parametrize("name", HIGHWAY_OOD_CONDITIONS)
def test_batched_env_is_step_exact_on_more_scenes_of_each_condition(name, policy):
    config, adversarial = HIGHWAY_CONDITIONS[name].task(BASE)
    report = align_episodes(scenes=24, vehicles_count=traffic(config, adversarial), adversarial=adversarial,
                            policy=policy, seed=100, config=config)
    assert report.divergences == [] and report.agreeing == report.scenes == 24, (name, report.divergences[:3])
    if policy == "lane_keeping":  # the traffic really changes lanes and the episodes see crashes
        assert report.events["lane_change_starts"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", HIGHWAY_OOD_CONDITIONS)
def test_batched_spawns_match_highway_env_on_each_condition(name):
    config, adversarial = HIGHWAY_CONDITIONS[name].task(BASE)
    ours = spawn_samples(300, config, adversarial=adversarial, backend="batched", seed=31)
    theirs = spawn_samples(300, config, adversarial=adversarial, backend="highway_env", seed=31)
    for key in ours:
        assert ks_2samp(ours[key], theirs[key]).pvalue > 0.01, (name, key)
    assert ours["traffic_lane"].max() == config.lanes_count - 1
