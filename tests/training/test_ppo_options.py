"""PPO's CleanRL options: orthogonal init, an env-clipped Normal actor, the l2 and clipped value loss, Adam's eps."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torchrl.envs import Compose, DoubleToFloat, ExplorationType, GymEnv, TransformedEnv, set_exploration_type
from torchrl.modules import IndependentNormal, TanhNormal

from torchrl_srpo.envs.gym import ClipAction
from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config
from torchrl_srpo.training.registry import get_recipe
from torchrl_srpo.training.run import read_checkpoint


def _gym_cfg(*overrides):
    spec = get_recipe("ppo")
    return load_config(spec.schema, spec.defaults_files("gym"), ["recipe=ppo", "env.name=gym", *overrides])


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [layer for layer in module.modules() if isinstance(layer, nn.Linear)]


def _actor_critic(cfg):
    env = builders.make_env(cfg.env, seed=0, device="cpu")
    try:
        actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo, "cpu", encoder=builders.make_encoder(cfg.env, env))
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # sampled, as the collector does
            data = env.rollout(64, actor, break_when_any_done=False)
    finally:
        env.close()
    return actor, critic, data


def test_clip_action_steps_the_env_with_the_clipped_action_and_keeps_the_sample():
    # MountainCarContinuous charges 0.1 a^2 on the action it is given: 2.5 unclipped, 0.1 clipped at 1
    def stepped(clip: bool, action: float):
        env = TransformedEnv(GymEnv("MountainCarContinuous-v0"),
                             Compose(DoubleToFloat(), *([ClipAction()] if clip else [])))
        env.set_seed(0)
        td = env.reset()
        td["action"] = torch.tensor([action])
        out = env.step(td)
        env.close()
        return out["action"].item(), out["next", "reward"].item()

    assert stepped(True, 5.0) == pytest.approx((5.0, -0.1), abs=1e-6)
    assert stepped(False, 5.0) == pytest.approx((5.0, -2.5), abs=1e-6)
    assert stepped(True, 1.0) == stepped(False, 1.0)  # inside the bounds: untouched
    assert stepped(True, -7.0) == pytest.approx((-7.0, -0.1), abs=1e-6)


def test_orthogonal_init_is_cleanrls():
    actor, critic, _ = _actor_critic(_gym_cfg("env.gym.id=Hopper-v5", "ppo.init=orthogonal"))
    for net, output_gain in ((actor, 0.01), (critic, 1.0)):
        layers = _linears(net)
        assert len(layers) == 3
        for layer in layers:
            gain = output_gain if layer is layers[-1] else math.sqrt(2.0)
            weight = layer.weight.detach()
            rows, cols = weight.shape
            gram = weight @ weight.T if rows <= cols else weight.T @ weight  # gain^2 I on the smaller side
            torch.testing.assert_close(gram, gain**2 * torch.eye(min(rows, cols)), atol=1e-5, rtol=1e-4)
            assert torch.count_nonzero(layer.bias) == 0


def test_default_init_is_pytorchs_with_a_small_actor_output():
    cfg = _gym_cfg("env.gym.id=Hopper-v5", "ppo.init=default")
    actor, critic, _ = _actor_critic(cfg)
    hidden = _linears(critic)[0].weight.detach()
    bound = 1 / math.sqrt(hidden.shape[1])  # PyTorch's kaiming-uniform(a=sqrt(5)) bound
    assert hidden.abs().max() <= bound and hidden.abs().max() > 0.8 * bound
    out = _linears(actor)[-1]
    assert out.weight.abs().max() <= 0.01 * 1 / math.sqrt(out.weight.shape[1]) and torch.count_nonzero(out.bias) == 0


def test_clipped_normal_actor_samples_beyond_the_bounds_and_scores_its_own_sample():
    actor, _, data = _actor_critic(_gym_cfg("env.gym.id=Hopper-v5", "ppo.action_distribution=clipped_normal"))
    action = data["action"]
    assert (action.abs() > 1).any()  # std 1 at the start: a third of the draws lie beyond +-1, which the env clips
    dist = actor.get_dist(data)
    assert isinstance(dist, IndependentNormal)
    expected = torch.distributions.Normal(data["loc"], data["scale"]).log_prob(action).sum(-1)
    torch.testing.assert_close(data["action_log_prob"], expected)
    tanh_actor, _, tanh_data = _actor_critic(_gym_cfg("env.gym.id=Hopper-v5", "ppo.action_distribution=tanh_normal"))
    assert isinstance(tanh_actor.get_dist(tanh_data), TanhNormal) and (tanh_data["action"].abs() <= 1).all()


def test_the_loss_takes_the_critic_distance_and_clips_the_value_update():
    cfg = _gym_cfg("env.gym.id=Hopper-v5", "ppo.critic_loss=l2", "ppo.clip_value=true", "ppo.epochs=1")
    actor, critic, data = _actor_critic(cfg)
    loss = builders.make_ppo_loss(actor, critic, cfg.ppo)
    assert loss.loss_critic_type == "l2" and float(loss.clip_value) == pytest.approx(cfg.ppo.clip_epsilon)
    assert loss.tensor_keys.value in updates.ppo_minibatch_keys(loss)  # the collecting critic's value
    with torch.no_grad():
        loss.value_estimator(data)
    old_value = data[loss.tensor_keys.value].clone()
    with torch.no_grad():  # a critic far from the old one: the clipped update is the larger error
        for layer in _linears(critic):
            layer.bias.add_(3.0)
    terms = loss(data)
    target = data[loss.tensor_keys.value_target]
    new_value = critic(data.clone())[loss.tensor_keys.value]
    clipped = old_value + (new_value - old_value).clamp(-cfg.ppo.clip_epsilon, cfg.ppo.clip_epsilon)
    expected = torch.maximum((new_value - target) ** 2, (clipped - target) ** 2).mean() * cfg.ppo.critic_coef
    torch.testing.assert_close(terms["loss_critic"], expected, rtol=1e-4, atol=1e-6)
    plain = builders.make_ppo_loss(actor, critic, load_config(PPOTrainConfig).ppo)
    assert plain.loss_critic_type == "smooth_l1" and not plain.clip_value  # ACC and highway keep torchrl's
    updates.ppo_epochs(loss, torch.optim.Adam(loss.parameters()), data, cfg.ppo)  # minibatches carry the value


@pytest.mark.parametrize("overrides, match", [
    (["ppo.init=xavier"], r"ppo.init.*must be one of \('default', 'orthogonal'\)"),
    (["ppo.adam_eps=0"], "ppo.adam_eps.*must be > 0"),
    (["ppo.critic_loss=huber"], r"ppo.critic_loss.*must be one of \('smooth_l1', 'l2'\)"),
    (["ppo.action_distribution=beta"], "ppo.action_distribution.*must be one of"),
])
def test_bad_ppo_options_fail_naming_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(PPOTrainConfig, overrides=overrides)


def test_clipped_normal_outside_gym_is_refused_before_a_run_directory(tmp_path):
    with pytest.raises(ConfigError, match="ppo.action_distribution.*needs env.name=gym"):
        ppo_srpo.main(["ppo.action_distribution=clipped_normal", f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())


def test_a_gym_run_trains_with_adams_eps_and_the_env_clipped_actor(tmp_path):
    ppo_srpo.main(["recipe=ppo", "env.name=gym", "env.gym.id=Pendulum-v1", "collector.rollout_steps=200",
                   "collector.total_frames=400", "ppo.epochs=1", "ppo.minibatch_size=100", "eval.episodes=1",
                   "eval.curve_interval=0", "run.progress=false", f"run.root={tmp_path}", "run.name=p"])
    checkpoint = read_checkpoint(tmp_path / "p" / "checkpoint.pt")
    groups = checkpoint["state"]["optimizer"]["param_groups"]
    assert [group["eps"] for group in groups] == [1e-5]
    rows = (tmp_path / "p" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3
