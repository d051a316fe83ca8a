"""``make_env`` on a gymnasium task: one TransformedEnv, no torchrl nesting warning."""
from __future__ import annotations

import warnings

import pytest
import torchrl.envs.transforms._base as transforms_base
from torchrl.envs import DoubleToFloat, GymEnv, InitTracker, SerialEnv, TransformedEnv

from torchrl_srpo.envs.gym import ClipAction, close_env
from torchrl_srpo.training.builders.envs import make_env
from torchrl_srpo.training.config import PPOTrainConfig, load_config


def _gym_cfg(num_envs: int):
    overrides = ["env.name=gym", "env.gym.id=Pendulum-v1", f"env.num_envs={num_envs}"]
    return load_config(PPOTrainConfig, overrides=overrides).env


@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_gym_env_is_one_transformed_env_and_warns_nothing(monkeypatch, num_envs):
    # torchrl warns about nesting once per process: re-arm it so an earlier test cannot hide it here
    monkeypatch.setattr(transforms_base, "_AUTO_UNWRAP_WARNING_EMITTED", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = make_env(_gym_cfg(num_envs), seed=0)
    try:
        assert [str(w.message) for w in caught if "Nested TransformedEnvs" in str(w.message)] == []
        assert type(env) is TransformedEnv
        assert not isinstance(env.base_env, TransformedEnv)
        if num_envs == 1:
            assert isinstance(env.base_env, GymEnv)
            assert [type(t) for t in env.transform] == [DoubleToFloat, ClipAction, InitTracker]
        else:
            assert isinstance(env.base_env, SerialEnv)
            assert type(env.transform) is InitTracker
        rollout = env.rollout(3)
        assert rollout["is_init"][..., 0, 0].all() and not rollout["is_init"][..., 1:, 0].any()
    finally:
        close_env(env)
