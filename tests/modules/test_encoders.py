"""The networks' fixed observation encoders (highway's ego-relative Kinematics features)."""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv
from torchrl_srpo.modules.encoders import EgoRelativeKinematics, make_observation_encoder
from torchrl_srpo.training import builders
from torchrl_srpo.training.config import ConfigError, EnvConfig, PPOConfig, PPOTrainConfig, load_config
from torchrl_srpo.training.registry import get_recipe


def test_features_are_relative_to_the_ego_and_zero_for_missing_rows():
    encoder = EgoRelativeKinematics(observed_vehicles=3)
    ego, behind, missing = [500.0, 8.0, 30.0, 1.0], [480.0, 4.0, 35.0, -1.0], [0.0] * 4
    out = encoder(torch.tensor([ego + behind + missing]))
    assert out.shape == (1, encoder.out_features) == (1, 13)
    torch.testing.assert_close(out[0, :3], torch.tensor([(8.0 - 6.0) / 4, 30.0 / 25, 1.0 / 5]))
    torch.testing.assert_close(out[0, 3:8], torch.tensor([1.0, -20.0 / 50, -4.0 / 4, 5.0 / 10, -2.0 / 5]))
    assert torch.equal(out[0, 8:], torch.zeros(5))


def test_flat_and_row_observations_agree_and_absolute_x_does_not_matter():
    encoder = EgoRelativeKinematics(observed_vehicles=5)
    rows = torch.rand(7, 5, 4) * 30 + 1.0
    shifted = rows.clone()
    shifted[..., 0] += 1234.0  # the same scene further down the road
    torch.testing.assert_close(encoder(rows), encoder(rows.flatten(-2)))
    torch.testing.assert_close(encoder(shifted), encoder(rows), atol=1e-4, rtol=0)


def test_wrong_observation_shape_names_the_expected_shape():
    with pytest.raises(ValueError, match=r"\[\.\.\., 20\]"):
        EgoRelativeKinematics(observed_vehicles=5)(torch.zeros(3, 16))


def test_auto_picks_ego_relative_on_highway_and_nothing_on_acc():
    highway = OmegaConf.structured(EnvConfig(name="highway"))
    acc = OmegaConf.structured(EnvConfig(name="acc"))
    assert isinstance(make_observation_encoder(highway), EgoRelativeKinematics)
    assert make_observation_encoder(acc) is None
    highway.observation_encoder = "none"
    assert make_observation_encoder(highway) is None


@pytest.mark.parametrize("value, message", [("ego_relative", "needs env.name=highway"), ("pixels", "must be one of")])
def test_bad_encoder_choice_names_the_key(value, message):
    recipe = get_recipe("ppo_srpo")
    with pytest.raises(ConfigError, match=rf"env.observation_encoder.*{message}"):
        load_config(recipe.schema, recipe.defaults, [f"env.observation_encoder={value}"])


def test_encoded_networks_read_the_batched_env_observation():
    env = BatchedHighwayEnv(HighwayConfig(), batch_size=4, seed=0)
    encoder = EgoRelativeKinematics(observed_vehicles=5)
    actor, critic = builders.make_ppo_actor_critic(env, PPOConfig(hidden_sizes=[16]), encoder=encoder)
    td = critic(actor(env.reset()))
    assert td["action"].shape == (4, 2) and td["state_value"].shape == (4, 1)
    assert actor.module[0].module[0] is encoder  # ProbabilisticActor -> TensorDictModule -> Sequential
    assert not list(encoder.parameters())  # fixed: SRPO's reference copy and EMA see only the MLPs

    cfg = OmegaConf.structured(PPOTrainConfig)
    sac_actor, qvalue = builders.make_sac_actor_critic(env, OmegaConf.structured(
        get_recipe("sac").schema).sac, encoder=encoder)
    td = qvalue(sac_actor(env.reset()))
    assert td["state_action_value"].shape == (4, 1)
    assert cfg.env.observation_encoder == "auto"


def test_without_an_encoder_parameter_names_are_unchanged():
    """Runs saved before the encoder existed (ACC: always ``none``) load into today's networks."""
    env = BatchedHighwayEnv(HighwayConfig(), batch_size=2, seed=0)
    actor, critic = builders.make_ppo_actor_critic(env, PPOConfig(hidden_sizes=[16]))
    assert any(name.startswith("module.0.module.0.") for name in actor.state_dict())
    assert "module.0.weight" in critic.state_dict()
