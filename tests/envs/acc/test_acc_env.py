"""Tests of the ACC simulator: equations, test conditions, TorchRL contract, gymnasium twin."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

from torchrl_srpo.envs import ACC_GYM_ID, ACCConfig, ACCEnv, ACCGymEnv
from torchrl_srpo.envs.acc.dynamics import GRAVITY, ACCParameters, reward_terms, step_dynamics

RAW = ACCConfig(normalize_observation=False)


def _env_from_states(states, config=RAW, **kwargs) -> tuple[ACCEnv, TensorDict]:
    states = torch.as_tensor(states, dtype=torch.float32)
    env = ACCEnv(config, batch_size=states.shape[0], seed=0, **kwargs)
    td = env.reset(TensorDict({"state": states}, batch_size=[states.shape[0]]), set_state=True)
    return env, td


# ----------------------------------------------------------------------------- reward
@pytest.mark.parametrize(
    ("gap", "speed", "action", "safety", "efficiency", "comfort"),
    [
        (12.0, 7.0, 0.0, 0.0, 0.0, 0.0),  # everything inside its band
        (10.0, 5.0, 0.0, 0.0, 0.0, 0.0),  # exactly on the thresholds: no penalty
        (7.0, 7.0, 0.0, -3.0, 0.0, 0.0),  # too close
        (-1.0, 7.0, 0.0, -11.0, 0.0, 0.0),  # crashed: still linear
        (12.0, 4.0, 0.0, 0.0, -1.0, 0.0),  # too slow
        (12.0, 10.0, 0.0, 0.0, 0.0, 0.0),  # at v_max
        (12.0, 12.5, 0.0, 0.0, -2.5, 0.0),  # too fast
        (12.0, 7.0, -0.5, 0.0, 0.0, -0.5),  # braking costs comfort
        (12.0, 7.0, 0.8, 0.0, 0.0, -0.8),  # throttle costs comfort
    ],
)
def test_reward_terms_on_hand_computed_states(gap, speed, action, safety, efficiency, comfort):
    params = ACCParameters.build(ACCConfig(), 1)
    terms = reward_terms(torch.tensor([gap]), torch.tensor([speed]), torch.tensor([action]), params)
    assert [float(t) for t in terms] == pytest.approx([safety, efficiency, comfort], abs=1e-6)


def test_env_reward_uses_post_step_true_state():
    # Ego at 4 m/s, lead at 5 m/s, 8 m gap; brake half: after the step gap < 10 and v < 5.
    env, td = _env_from_states([[8.0, 4.0, 5.0, 0.0]])
    td["action"] = torch.tensor([[-0.5]])
    out = env.step(td)["next"]
    gap, speed = out["state"][0, 0], out["state"][0, 1]
    expected = -(10.0 - gap) + 0.5 * -(5.0 - speed) + 0.3 * -0.5
    assert float(out["reward"]) == pytest.approx(float(expected), abs=1e-5)
    assert float(out["reward_safety"]) == pytest.approx(float(-(10.0 - gap)), abs=1e-5)
    assert float(out["reward_efficiency"]) == pytest.approx(float(-(5.0 - speed)), abs=1e-5)
    assert float(out["reward_comfort"]) == pytest.approx(-0.5)
    assert out["reward"].shape == (1, 1)


def test_reward_is_differentiable_in_the_action():
    params = ACCParameters.build(ACCConfig(), 2)
    action = torch.tensor([0.3, -0.4], requires_grad=True)
    state = torch.tensor([[5.0, 8.0, 5.0, 0.0], [20.0, 3.0, 5.0, 0.0]])
    step_dynamics(state, action, None, params).reward.sum().backward()
    assert torch.isfinite(action.grad).all() and (action.grad != 0).all()


# ----------------------------------------------------------------------------- friction
def test_friction_caps_braking_and_traction_per_sub_env():
    frictions = [0.2, 0.5, 1.0]
    cfg = ACCConfig(normalize_observation=False, rolling_resistance=0.0, drag_coefficient=0.0)
    states = [[50.0, 10.0, 5.0, 0.0]] * 3
    env, td = _env_from_states(states, cfg, overrides={"friction": frictions})
    td["action"] = -torch.ones(3, 1)
    decel = (10.0 - env.step(td)["next", "state"][:, 1]) / cfg.dt
    expected = [min(cfg.max_brake_deceleration, mu * GRAVITY * cfg.brake_load_share) for mu in frictions]
    assert decel.tolist() == pytest.approx(expected, rel=1e-4)  # 1.96, 4.91, 8.0 (brake system)

    env, td = _env_from_states(states, cfg, overrides={"friction": frictions})
    td["action"] = torch.ones(3, 1)
    accel = (env.step(td)["next", "state"][:, 1] - 10.0) / cfg.dt
    expected = [min(cfg.max_drive_acceleration, mu * GRAVITY * cfg.drive_axle_load_share) for mu in frictions]
    assert accel.tolist() == pytest.approx(expected, rel=1e-4)  # 1.18, 2.94, 3.0 (powertrain)


def test_resistance_slows_a_coasting_car_and_speed_never_goes_negative():
    env, td = _env_from_states([[50.0, 10.0, 5.0, 0.0], [50.0, 0.05, 5.0, 0.0]])
    td["action"] = torch.tensor([[0.0], [-1.0]])
    speed = env.step(td)["next", "state"][:, 1]
    assert 9.97 < float(speed[0]) < 10.0
    assert float(speed[1]) == 0.0


# ----------------------------------------------------------------------------- noise
def test_lead_noise_empirical_variance_matches_config():
    variances = [0.0, 1.0, 4.0]
    per_level = 400
    # High grip so the lead's tyre limit never clips the noise.
    cfg = ACCConfig(normalize_observation=False, friction=1.0, drive_axle_load_share=1.0)
    env = ACCEnv(cfg, batch_size=3 * per_level, seed=1, overrides={"lead_noise_variance": np.repeat(variances, per_level)})
    td = env.rollout(40, policy=lambda td: td.set("action", torch.zeros(*td.batch_size, 1)), break_when_any_done=False)
    lead_speed = td["state"][..., 2]
    controller = (cfg.lead_gain * (cfg.lead_desired_speed - lead_speed)).clamp(-1, 1)
    residual = (td["next", "state"][..., 3] - controller).reshape(3, -1)
    assert residual[0].abs().max() < 1e-6
    assert residual[1:].var(dim=1).tolist() == pytest.approx(variances[1:], rel=0.05)
    assert residual[1:].mean(dim=1).abs().max() < 0.05


def test_perfect_perception_observes_the_true_state_and_low_perception_is_noisy():
    states = [[20.0, 7.0, 5.0, 0.0]] * 2000
    env, td = _env_from_states(states, overrides={"perception": [1.0] * 1000 + [0.2] * 1000})
    error = td["observation"] - td["state"]
    assert error[:1000].abs().max() == 0
    gap_std, lead_speed_std = error[1000:, 0].std(), error[1000:, 2].std()
    degradation = 1 / 0.2 - 1
    assert float(gap_std) == pytest.approx(degradation * (0.25 + 0.025 * 20.0), rel=0.1)
    assert float(lead_speed_std) == pytest.approx(degradation * 0.25, rel=0.1)
    assert error[:, [1, 3]].abs().max() == 0  # ego speed and lead acceleration are exact


def test_normalised_observation_is_an_affine_map_of_the_state():
    cfg = ACCConfig()
    env = ACCEnv(cfg, batch_size=5, seed=0)
    td = env.reset()
    center = torch.tensor([cfg.obs_gap_center, cfg.obs_speed_center, cfg.obs_speed_center, 0.0])
    scale = torch.tensor([cfg.obs_gap_scale, cfg.obs_speed_scale, cfg.obs_speed_scale, cfg.obs_acceleration_scale])
    torch.testing.assert_close(td["observation"], (td["state"] - center) / scale)


# ----------------------------------------------------------------------------- episodes
def test_collision_terminates_and_only_that_sub_env_resets():
    states = [[30.0, 6.0, 5.0, 0.0], [0.5, 10.0, 0.0, 0.0], [30.0, 6.0, 5.0, 0.0]]
    env, td = _env_from_states(states)
    td["action"] = torch.zeros(3, 1)
    stepped, following = env.step_and_maybe_reset(td)
    assert stepped["next", "terminated"].squeeze(-1).tolist() == [False, True, False]
    assert stepped["next", "collision"].squeeze(-1).tolist() == [False, True, False]
    assert stepped["next", "done"].squeeze(-1).tolist() == [False, True, False]
    assert not following["done"].any()
    torch.testing.assert_close(following["state"][[0, 2]], stepped["next", "state"][[0, 2]])
    reset_gap = float(following["state"][1, 0])
    assert RAW.init_gap_min <= reset_gap <= RAW.init_gap_max
    torch.testing.assert_close(env.true_state, following["state"])


def test_episodes_truncate_at_the_horizon():
    env = ACCEnv(ACCConfig(horizon=5, init_gap_min=100.0, init_gap_max=100.0), batch_size=2, seed=0)
    td = env.rollout(7, policy=lambda td: td.set("action", torch.zeros(2, 1)), break_when_any_done=False)
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated[:, 4].all() and not truncated[:, :4].any() and not truncated[:, 5:].any()
    assert not td["next", "terminated"].any()


def test_specs_pass_in_nominal_and_noisy_mixed_conditions():
    check_env_specs(ACCEnv(batch_size=3, seed=0))
    check_env_specs(
        ACCEnv(
            batch_size=4,
            seed=0,
            device="cpu",
            overrides={"friction": [0.2, 0.5, 1.0, 0.5], "perception": [1, 1, 1, 0.2], "lead_noise_variance": [0, 1, 2, 4]},
        )
    )
    lean = ACCEnv(batch_size=2, reward_terms_keys=None, collision_key=None, observation_key="obs", reward_key="r")
    check_env_specs(lean)
    assert set(lean.observation_spec.keys()) == {"obs", "state"}


def test_same_seed_same_rollout_different_seed_different_rollout():
    cfg = ACCConfig(lead_noise_variance=2.0, perception=0.5)

    def rollout(seed: int) -> TensorDict:
        torch.manual_seed(123)  # the random policy uses the global RNG, the env its own
        return ACCEnv(cfg, batch_size=4, seed=seed).rollout(30, break_when_any_done=False)

    first, second, other = rollout(7), rollout(7), rollout(8)
    torch.testing.assert_close(first["next", "observation"], second["next", "observation"])
    torch.testing.assert_close(first["next", "reward"], second["next", "reward"])
    assert not torch.allclose(first["next", "state"], other["next", "state"])
    env = ACCEnv(cfg, batch_size=4, seed=0)
    env.set_seed(7)
    torch.manual_seed(123)
    torch.testing.assert_close(env.rollout(30, break_when_any_done=False)["next", "reward"], first["next", "reward"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"config": ACCConfig(friction=0.0)}, "friction"),
        ({"config": ACCConfig(dt=-0.1)}, "dt"),
        ({"config": ACCConfig(perception=0.0)}, "perception"),
        ({"config": ACCConfig(lead_noise_variance=-1.0)}, "lead_noise_variance"),
        ({"config": ACCConfig(init_gap_min=50.0)}, "init_gap_min"),
        ({"overrides": {"friction": [0.5, -0.2]}}, "friction"),
        ({"overrides": {"fricton": 0.5}}, "fricton"),
        ({"overrides": {"friction": [0.5, 0.5, 0.5]}}, "friction"),
        ({"overrides": {"normalize_observation": False}}, "normalize_observation"),
        ({"batch_size": [2, 2]}, "batch_size"),
    ],
)
def test_bad_parameters_raise_naming_the_culprit(kwargs, match):
    kwargs.setdefault("batch_size", 2)
    with pytest.raises(ValueError, match=match):
        ACCEnv(**kwargs)


def test_config_replace_rejects_unknown_fields():
    assert ACCConfig().replace(friction=0.2).friction == 0.2
    with pytest.raises(ValueError, match="horizn"):
        ACCConfig().replace(horizn=3)


# ----------------------------------------------------------------------------- gymnasium twin
def test_gym_twin_passes_the_gymnasium_checker():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unbounded Box warnings are expected
        check_env(gym.make(ACC_GYM_ID).unwrapped)
        check_env(gym.make(ACC_GYM_ID, perception=0.2, lead_noise_variance=1.0).unwrapped)


def test_gym_twin_follows_the_batched_env_exactly():
    initial = [25.0, 9.0, 6.0, -0.5]
    actions = np.linspace(-1, 1, 40, dtype=np.float32)
    twin = ACCGymEnv(RAW)
    twin.reset(options={"state": initial})
    env, td = _env_from_states([initial])
    for action in actions:
        obs, reward, terminated, truncated, info = twin.step(np.array([action]))
        td["action"] = torch.tensor([[action]])
        out = env.step(td)["next"]
        td = env.step_mdp(td.set("next", out))
        np.testing.assert_allclose(obs, out["observation"][0].numpy(), rtol=1e-6, atol=1e-6)
        assert reward == pytest.approx(float(out["reward"]), abs=1e-6)
        assert terminated == bool(out["terminated"])
        np.testing.assert_allclose(info["state"], out["state"][0].numpy(), atol=1e-6)


def test_gym_twin_works_through_torchrl_gymenv_and_rejects_unknown_kwargs():
    env = GymEnv(ACC_GYM_ID, friction=0.2)
    check_env_specs(env)
    assert env._env.unwrapped.config.friction == 0.2
    with pytest.raises(TypeError, match="fricton"):
        gym.make(ACC_GYM_ID, fricton=0.2)


def test_reset_from_given_initial_states():
    states = torch.tensor([[12.0, 3.0, 4.0, 0.5], [30.0, 9.0, 6.0, -0.5]])
    env = ACCEnv(RAW, batch_size=2, seed=0)
    torch.testing.assert_close(env.reset(initial_state=states)["state"], states)
    with pytest.raises(TypeError, match="bogus"):
        env.reset(bogus=1)


def test_fast_partial_reset_matches_torchrl_generic_reset():
    from torchrl.envs import EnvBase

    states = torch.tensor([[30.0, 6.0, 5.0, 0.0], [0.5, 10.0, 0.0, 0.0], [0.3, 9.0, 0.0, 0.0], [30.0, 6.0, 5.0, 0.0]])
    results = []
    for maybe_reset in (ACCEnv.maybe_reset, EnvBase.maybe_reset):
        env = ACCEnv(ACCConfig(perception=0.5), batch_size=4, seed=3)
        td = env.reset(initial_state=states)
        td["action"] = torch.tensor([[0.1], [0.2], [0.3], [0.4]])
        td["policy_extra"] = torch.ones(4, 2)
        following = maybe_reset(env, env.step_mdp(env.step(td)))
        results.append((following, env.true_state))
    (fast, fast_state), (generic, generic_state) = results
    assert set(fast.keys(True, True)) == set(generic.keys(True, True))
    for key in generic.keys(True, True):
        torch.testing.assert_close(fast[key], generic[key], msg=f"mismatch on {key!r}")
    torch.testing.assert_close(fast_state, generic_state)
    assert fast["policy_extra"][:, 0].tolist() == [1.0, 0.0, 0.0, 1.0]
