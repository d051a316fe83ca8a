"""Tests of the AdversarialPerturbation transform (RARL's second player)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_srpo.envs import ACCConfig, ACCEnv
from torchrl_srpo.transforms.adversarial import AdversarialPerturbation

ADVERSARY_ACTION = ("adversary", "action")
ADVERSARY_REWARD = ("adversary", "reward")
RAW = ACCConfig(normalize_observation=False)
STATES = torch.tensor([[30.0, 6.0, 5.0, 0.0], [20.0, 8.0, 3.0, 1.0], [15.0, 4.0, 7.0, -1.0]])


def _acc(bound: float = 1.0, **kwargs) -> TransformedEnv:
    return TransformedEnv(ACCEnv(RAW, batch_size=3, seed=0), AdversarialPerturbation(bound, **kwargs))


def _reset_to_states(env) -> TensorDict:
    return env.reset(initial_state=STATES.clone())


def test_specs_are_extended_without_touching_the_protagonist():
    env = _acc()
    check_env_specs(env)
    adversary_spec = env.full_state_spec[ADVERSARY_ACTION]
    assert isinstance(adversary_spec, Bounded) and adversary_spec.shape == (3, 1)
    assert adversary_spec.space.low.min() == -1 and adversary_spec.space.high.max() == 1
    assert env.full_observation_spec[ADVERSARY_REWARD].shape == (3, 1)
    assert env.action_key == "action" and env.action_spec.shape == (3, 1)
    assert env.reward_key == "reward"


def test_lead_disturbance_is_bounded_and_added_to_the_lead_acceleration():
    bound = 0.7
    env = _acc(bound)
    base = ACCEnv(RAW, batch_size=3, seed=0)
    td, base_td = _reset_to_states(env), _reset_to_states(base)
    td["action"] = base_td["action"] = torch.zeros(3, 1)
    td.set(ADVERSARY_ACTION, torch.tensor([[5.0], [-5.0], [0.5]]))  # two out of bounds
    lead_accel = env.step(td)["next", "state"][:, 3]
    nominal = base.step(base_td)["next", "state"][:, 3]
    torch.testing.assert_close(lead_accel - nominal, torch.tensor([bound, -bound, 0.5 * bound]))


def test_adversary_reward_is_minus_the_unchanged_protagonist_reward():
    env, base = _acc(), ACCEnv(RAW, batch_size=3, seed=0)
    td, base_td = _reset_to_states(env), _reset_to_states(base)
    td["action"] = base_td["action"] = torch.tensor([[0.2], [-0.3], [0.9]])
    out, base_out = env.step(td)["next"], base.step(base_td)["next"]
    torch.testing.assert_close(out[ADVERSARY_REWARD], -out["reward"])
    torch.testing.assert_close(out["reward"], base_out["reward"])  # reset wrote a zero adversary action


def test_without_an_adversary_action_the_transform_is_the_identity():
    env, base = _acc(), ACCEnv(RAW, batch_size=3, seed=0)
    _reset_to_states(env), _reset_to_states(base)
    action = TensorDict({"action": torch.tensor([[1.0], [-1.0], [0.0]])}, batch_size=[3])
    out, base_out = env.step(action.clone())["next"], base.step(action.clone())["next"]
    for key in ("state", "observation", "reward"):
        torch.testing.assert_close(out[key], base_out[key])


def test_generic_mode_adds_a_clipped_disturbance_to_the_ego_action():
    env = _acc(0.5, mode="action")
    base = ACCEnv(RAW, batch_size=3, seed=0)
    td, base_td = _reset_to_states(env), _reset_to_states(base)
    td["action"] = torch.tensor([[0.8], [0.0], [-0.9]])
    td.set(ADVERSARY_ACTION, torch.tensor([[1.0], [3.0], [-1.0]]))
    base_td["action"] = torch.tensor([[1.0], [0.5], [-1.0]])  # 0.8+0.5 -> 1, 0+0.5, -0.9-0.5 -> -1
    out, base_out = env.step(td), base.step(base_td)
    torch.testing.assert_close(out["next", "state"], base_out["next", "state"])
    torch.testing.assert_close(out["action"], torch.tensor([[0.8], [0.0], [-0.9]]))  # the input is untouched


def test_generic_mode_works_on_any_env():
    env = TransformedEnv(GymEnv("Pendulum-v1"), AdversarialPerturbation(0.5, mode="action"))
    check_env_specs(env)
    assert env.full_state_spec[ADVERSARY_ACTION].shape == env.action_spec.shape


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="bound"):
        AdversarialPerturbation(0.0)
    with pytest.raises(ValueError, match="mode"):
        AdversarialPerturbation(1.0, mode="observation")
    env = TransformedEnv(GymEnv("Pendulum-v1"), AdversarialPerturbation(0.5))
    td = env.reset()
    td["action"] = env.action_spec.rand()
    with pytest.raises(ValueError, match="lead_disturbance_key"):
        env.step(td)
