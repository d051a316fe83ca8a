"""Edge cases of the transforms, the envs and the configs: each gets a clear error naming the key, shape or value."""
from __future__ import annotations

import re
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_srpo import BoundsShaping, RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.envs import ACC_GYM_ID, ACCConfig, ACCEnv
from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.eval.metrics import complete_episode_returns
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config


def batch(shape, reward_dtype=torch.float32) -> TensorDict:
    done = torch.zeros(*shape, 1, dtype=torch.bool)
    if len(shape) and shape[-1]:
        done[..., -1, :] = True
    return TensorDict({("next", "done"): done, ("next", "reward"): torch.ones(*shape, 1).to(reward_dtype),
                       "srpo_score": torch.zeros(*shape, 1), "srpo_valid": torch.ones(*shape, 1, dtype=torch.bool)},
                      batch_size=shape)


TRANSFORMS = {
    "SelfReflectionScore": lambda: SelfReflectionScore(SimpleNamespace(j_ref=0.0, sigma_j=1.0), gamma=0.9),
    "RankCreditAssignment": lambda: RankCreditAssignment(lam=1.0),
    "BoundsShaping": lambda: BoundsShaping(-1.0, 1.0, lam=1.0, gamma=0.9, reference_return=0.0),
    "complete_episode_returns": lambda: complete_episode_returns,
}


@pytest.mark.parametrize("name", sorted(TRANSFORMS))
@pytest.mark.parametrize("shape", [[0, 5], [3, 0], [0]])
def test_an_empty_batch_is_named(name, shape):
    with pytest.raises(ValueError, match=re.escape(f"empty batch (batch_size={list(shape)})")):
        TRANSFORMS[name]()(batch(shape))


@pytest.mark.parametrize("name", sorted(TRANSFORMS))
@pytest.mark.parametrize("dtype", [torch.int64, torch.bool])
def test_a_non_float_reward_is_named(name, dtype):
    with pytest.raises(TypeError, match=rf"key \('next', 'reward'\) holds {dtype}"):
        TRANSFORMS[name]()(batch([2, 4], dtype))


# ---------------------------------------------------------------------------------------- ACC
def test_acc_non_finite_action_names_the_sub_envs():
    env = ACCEnv(ACCConfig(), batch_size=8, seed=0)
    td = env.reset()
    action = torch.zeros(8, 1)
    action[3], action[5] = float("nan"), float("inf")
    with pytest.raises(ValueError, match=r"non-finite 'action' in sub-env\(s\) \[3, 5\] \(2 of 8\)"):
        env.step(td.set("action", action))
    assert torch.isfinite(env.true_state).all()  # the state was not advanced with NaN
    with pytest.raises(ValueError, match=r"'action' must have shape \(8, 1\), got shape \(8, 2\)"):
        env.step(td.set("action", torch.zeros(8, 2)))


def test_acc_gym_twin_refuses_non_finite_and_misshaped_actions():
    env = gym.make(ACC_GYM_ID).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"ACC-v0: non-finite action \[nan\]"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match=r"must have shape \(1,\).*got shape \(2,\)"):
        env.step(np.zeros(2, dtype=np.float32))
    assert np.isfinite(env.step(np.zeros(1, dtype=np.float32))[0]).all()


# ---------------------------------------------------------------------------------------- highway
@pytest.mark.slow
def test_highway_non_finite_and_misshaped_actions_are_named():
    from torchrl_srpo.envs.highway import make_highway_env, make_highway_parallel_env

    env = make_highway_env(HighwayConfig(vehicles_count=3), seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match=r"non-finite action \[nan, 0.0\]"):
        env.step(td.set("action", torch.tensor([float("nan"), 0.0])))
    with pytest.raises(ValueError, match=r"must have shape \(2,\).*got shape \(3,\)"):
        env.step(env.reset().set("action", torch.zeros(3)))
    env.close()

    penv = make_highway_parallel_env(2, HighwayConfig(vehicles_count=3), seed=0)
    try:
        td = penv.reset()
        with pytest.raises(ValueError, match=r"highway: non-finite 'action' in sub-env\(s\) \[1\] \(1 of 2\)"):
            penv.step(td.set("action", torch.tensor([[0.0, 0.0], [float("nan"), 0.0]])))
        with pytest.raises(ValueError, match=r"'action' must have shape \(2, 2\), got shape \(2, 3\)"):
            penv.step(td.set("action", torch.zeros(2, 3)))
        assert penv.step(td.set("action", torch.zeros(2, 2)))["next", "reward"].shape == (2, 1)  # workers alive
    finally:
        penv.close()


@pytest.mark.parametrize("kwargs, match", [
    ({"lanes_count": 2.5}, "lanes_count must be an integer, got 2.5"),
    ({"vehicles_density": -1}, "vehicles_density must be > 0, got -1"),
    ({"vehicles_density": 0}, "vehicles_density must be > 0, got 0"),
    ({"vehicles_density": float("nan")}, "vehicles_density must be a finite number"),
    ({"duration": True}, "duration must be an integer, got True"),
])
def test_highway_config_checks_its_fields(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HighwayConfig(**kwargs)


@pytest.mark.parametrize("override, key", [
    ("env.highway.lanes_count=2.5", "env.highway.lanes_count"),
    ("env.highway.vehicles_density=0", "env.highway.vehicles_density"),
    ("env.highway.reward.min_speed=40", "env.highway.reward.min_speed"),  # a key two levels down
    ("seed=-1", "seed"),
    ("device=tpu", "device"),
    ("device=cuda:99", "device"),
    ("ppo.anneal_lr=true", "ppo.anneal_lr"),  # a removed key: it did nothing
    ("srpo.eval_episodes=4", "srpo.eval_episodes"),
])
def test_config_values_are_checked_at_load(override, key):
    with pytest.raises(ConfigError, match=rf"config key '{key}'"):
        load_config(PPOTrainConfig, overrides=[override])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_on_a_machine_without_it_is_refused_at_load():
    with pytest.raises(ConfigError, match="config key 'device' = 'cuda': CUDA is not available"):
        load_config(PPOTrainConfig, overrides=["device=cuda"])


# ---------------------------------------------------------------------------------------- non-finite settings
def _float_keys(schema) -> list[str]:
    from torchrl_srpo.training.config import _float_settings

    return [key for key, _ in _float_settings(load_config(schema))]


@pytest.mark.parametrize("schema", ["PPOTrainConfig", "SACTrainConfig", "RARLTrainConfig"])
def test_every_float_setting_of_every_recipe_refuses_inf_and_nan(schema):
    """One rule walks every float field (nested env configs included), so a new one is covered too."""
    from torchrl_srpo.training import config as config_module

    schema = getattr(config_module, schema)
    keys = _float_keys(schema)
    assert {"srpo.lam", "env.acc.init_gap_max", "env.highway.reward.crash_penalty"} <= set(keys)
    assert ("ppo.lr" in keys) != ("sac.lr" in keys)
    for index, key in enumerate(keys):
        value = ("inf", "-inf", "nan")[index % 3]
        with pytest.raises(ConfigError, match=rf"config key '{re.escape(key)}' = -?{value.lstrip('-')}: must be a finite"):
            load_config(schema, overrides=[f"{key}={value}"])
    for key in ("srpo.max_shaping", "srpo.max_shaping_advantage_multiple"):  # optional floats: null is allowed
        with pytest.raises(ConfigError, match=rf"config key '{key}' = inf"):
            load_config(schema, overrides=[f"{key}=inf"])
        load_config(schema, overrides=[f"{key}=null"])


def test_an_infinite_learning_rate_stops_the_recipe_before_its_run_directory(tmp_path):
    from torchrl_srpo.recipes import ppo_srpo

    for override in ("ppo.lr=inf", "srpo.lam=inf"):
        with pytest.raises(ConfigError, match=rf"'{re.escape(override.split('=')[0])}' = inf"):
            ppo_srpo.main(["env.num_envs=4", override, f"run.root={tmp_path}"])
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan")])
def test_env_configs_refuse_non_finite_numbers_in_any_field(value):
    from torchrl_srpo.envs.highway.config import HighwayAdversaryConfig, HighwayRewardConfig

    acc_floats = [f.name for f in ACCConfig.__dataclass_fields__.values() if f.type in ("float", float)]
    assert len(acc_floats) > 30
    for name in acc_floats:
        with pytest.raises(ValueError, match=rf"ACCConfig.{name} must be a finite number"):
            ACCConfig(**{name: value}).validate()
    for config, names in ((HighwayConfig, ("vehicles_density", "ego_spacing")),
                          (HighwayRewardConfig, ("max_speed", "crash_penalty", "survival_bonus")),
                          (HighwayAdversaryConfig, ("acceleration_noise_std",))):
        for name in names:
            with pytest.raises(ValueError, match=rf"{config.__name__}.{name} must be a finite number"):
                config(**{name: value})
    with pytest.raises(ValueError, match="ACCConfig.init_gap_max must be a finite number"):
        ACCEnv(ACCConfig(init_gap_max=value), batch_size=2)


@pytest.mark.parametrize("value", [float("inf"), float("nan")])
def test_transforms_refuse_non_finite_arguments(value):
    from torchrl_srpo import AdversarialPerturbation

    reference = SimpleNamespace(j_ref=0.0, sigma_j=1.0)
    cases = [
        (lambda: RankCreditAssignment(lam=value), "lam must be finite"),
        (lambda: RankCreditAssignment(lam=1.0, power=value), "power must be finite"),
        (lambda: RankCreditAssignment(lam=1.0, max_shaping=value), "max_shaping must be finite"),
        (lambda: RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=value),
         "max_shaping_advantage_multiple must be finite"),
        (lambda: SelfReflectionScore(reference, gamma=0.9, g_max=value), "g_max must be finite"),
        (lambda: SelfReflectionScore(reference, gamma=0.9, eps=value), "eps must be finite"),
        (lambda: BoundsShaping(-1.0, value, lam=1.0, gamma=0.9, reference_return=0.0), "r_max must be finite"),
        (lambda: BoundsShaping(-1.0, 1.0, lam=value, gamma=0.9, reference_return=0.0), "lam must be finite"),
        (lambda: AdversarialPerturbation(value), "bound must be finite"),
    ]
    for make, match in cases:
        with pytest.raises(ValueError, match=match):
            make()


def test_a_non_finite_ray_resource_is_refused():
    from torchrl_srpo.studies.backends import parse_backend_options

    for key in ("ray.num_cpus", "ray.num_gpus"):
        with pytest.raises(ConfigError, match=rf"option '{key}' = 'inf': expected a finite number"):
            parse_backend_options({"backend": "ray", key: "inf"})


def test_batched_highway_set_scenes_refuses_non_finite_states():
    import dataclasses

    from torchrl_srpo.envs.highway import BatchedHighwayEnv

    env = BatchedHighwayEnv(batch_size=4, seed=0, kernel="torch")
    env.reset()
    before = env.scenes
    for name, value in (("x", float("nan")), ("speed", float("inf")), ("time", float("nan"))):
        field = getattr(before, name).clone()
        field[2] = value
        with pytest.raises(ValueError, match=rf"non-finite scenes.{name} in scene\(s\) \[2\]"):
            env.set_scenes(dataclasses.replace(before, **{name: field}))
        assert env.scenes is before  # unchanged
    env.set_scenes(before)


def test_a_step_without_an_action_is_a_key_error_naming_it():
    from torchrl_srpo.envs.highway import BatchedHighwayEnv

    for env, name, shape in ((ACCEnv(ACCConfig(), batch_size=2, seed=0), "ACCEnv", "(2, 1)"),
                             (BatchedHighwayEnv(batch_size=2, seed=0), "BatchedHighwayEnv", "(2, 2)")):
        td = env.reset()
        with pytest.raises(KeyError, match=rf"{name}.step: the input tensordict has no 'action' entry .*{re.escape(shape)}"):
            env.step(td)
