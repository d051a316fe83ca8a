"""The fast PPO and SAC updates compute what the straightforward ones do."""
from __future__ import annotations

import copy

import pytest
import torch
from torch import nn
from torchrl.envs import ExplorationType, InitTracker, TransformedEnv, set_exploration_type
from torchrl.objectives import ClipPPOLoss, SACLoss

from torchrl_srpo import ACCEnv
from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import ConfigError, PPOConfig, PPOTrainConfig, SACConfig, SACTrainConfig, load_config

PPO_CFG = PPOConfig(epochs=3, minibatch_size=32)


def _batch(actor, num_envs: int = 4, steps: int = 25):
    env = TransformedEnv(ACCEnv(batch_size=num_envs, seed=0), InitTracker())
    with torch.no_grad():
        return env, env.rollout(steps, actor, break_when_any_done=False)


def with_advantage(loss, data):
    with torch.no_grad():
        loss.value_estimator(data)
    return data


def test_ppo_epochs_needs_the_advantage_first():
    env = TransformedEnv(ACCEnv(batch_size=2, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPO_CFG)
    loss = builders.make_ppo_loss(actor, critic, PPO_CFG)
    _, data = _batch(actor)
    with pytest.raises(KeyError, match="compute it first"):
        builders.ppo_epochs(loss, torch.optim.Adam(loss.parameters()), data, PPO_CFG)


def _reference_ppo_update(loss, optimizer, data, cfg) -> dict[str, float]:
    """The straightforward update: one TensorDict gather per minibatch, a host sync per term."""
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
    flat = data.reshape(-1)
    params = list(loss.parameters())
    totals, count = {}, 0
    for _ in range(cfg.epochs):
        permutation = torch.randperm(flat.numel())
        for start in range(0, flat.numel() - cfg.minibatch_size + 1, cfg.minibatch_size):
            terms = loss(flat[permutation[start : start + cfg.minibatch_size]])
            optimizer.zero_grad()
            (terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]).backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            for key in updates.PPO_LOGGED_TERMS:
                totals[key] = totals.get(key, 0.0) + float(terms[key].detach())
            count += 1
    return {key: value / count for key, value in totals.items()}


@pytest.mark.parametrize("fused", [False, True])
def test_ppo_epochs_match_the_minibatch_loop_they_replace(fused):
    """Same minibatches, same steps: parameters and logged means agree with the per-step-sync loop."""
    torch.manual_seed(0)
    env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPO_CFG)
    _, data = _batch(actor)
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)

    loss = builders.make_ppo_loss(actor, critic, PPO_CFG)
    assert not loss.functional
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3, fused=fused)
    reference = ClipPPOLoss(ref_actor, ref_critic, clip_epsilon=PPO_CFG.clip_epsilon, entropy_coeff=PPO_CFG.entropy_coef,
                            critic_coeff=PPO_CFG.critic_coef, normalize_advantage=True)
    reference.make_value_estimator(gamma=PPO_CFG.gamma, lmbda=PPO_CFG.gae_lambda)
    ref_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-3)

    torch.manual_seed(1)
    stats = builders.ppo_epochs(loss, optimizer, with_advantage(loss, data.clone()), PPO_CFG)
    torch.manual_seed(1)
    expected = _reference_ppo_update(reference, ref_optimizer, data.clone(), PPO_CFG)

    # fused Adam rounds differently from the per-tensor loop; without it the two agree to float32
    tolerance = dict(rtol=1e-4, atol=1e-5) if fused else dict(rtol=1e-5, atol=1e-7)
    for new, old in zip([*actor.parameters(), *critic.parameters()], [*ref_actor.parameters(), *ref_critic.parameters()]):
        assert not torch.equal(new, old.detach() * 0)  # trained, not zeroed
        torch.testing.assert_close(new, old, **tolerance)
    for key, value in expected.items():
        assert stats[key] == pytest.approx(value, rel=1e-3, abs=1e-5), key
    before = copy.deepcopy(actor.module[0].module[0][0].weight)
    builders.ppo_epochs(loss, optimizer, with_advantage(loss, data.clone()), PPO_CFG)
    assert not torch.equal(before, actor.module[0].module[0][0].weight)  # the update moves the policy


def test_ppo_minibatches_hold_only_what_the_loss_reads():
    env = TransformedEnv(ACCEnv(batch_size=2, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPO_CFG)
    loss = builders.make_ppo_loss(actor, critic, PPO_CFG)
    loss.set_keys(reward="shaped_reward")
    keys = builders.ppo_minibatch_keys(loss)
    assert set(keys) == {"observation", "action", "action_log_prob", "advantage", "value_target"}
    clipped = ClipPPOLoss(actor, critic, clip_value=0.2, functional=False)  # reads the old value too
    assert "state_value" in builders.ppo_minibatch_keys(clipped)


def test_ppo_epochs_read_one_host_value_per_term(monkeypatch):
    """The loss terms come back to the host once per update, not once per step."""
    env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPO_CFG)
    _, data = _batch(actor)
    loss = builders.make_ppo_loss(actor, critic, PPO_CFG)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    calls = {"__float__": 0, "tolist": 0}
    for name in calls:
        original = getattr(torch.Tensor, name)

        def counting(self, *args, _original=original, _name=name, **kwargs):
            calls[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counting)
    data = with_advantage(loss, data)
    builders.ppo_epochs(loss, optimizer, data, PPO_CFG)
    steps = PPO_CFG.epochs * (data.numel() // PPO_CFG.minibatch_size)
    # one tolist() of the stacked terms, one of the advantage's mean and mean |.| (was 6 floats a step)
    assert steps >= 9 and calls["tolist"] == 2 and calls["__float__"] == 0


def test_sac_loss_without_vmap_is_the_vmapped_loss():
    """``deactivate_vmap=True`` (twin critics called in turn) gives the losses and gradients of the vmap."""
    torch.manual_seed(0)
    cfg = SACConfig(hidden_sizes=[32, 32])
    env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
    actor, qvalue = builders.make_sac_actor_critic(env, cfg)
    _, data = _batch(actor)
    data = data.reshape(-1)
    ours = builders.make_sac_loss(actor, qvalue, cfg)
    vmapped = SACLoss(actor, qvalue, num_qvalue_nets=2, alpha_init=cfg.alpha_init, loss_function="l2")
    vmapped.make_value_estimator(gamma=cfg.gamma)
    vmapped.load_state_dict(ours.state_dict())
    results = []
    for loss in (ours, vmapped):
        torch.manual_seed(3)
        terms = loss(data.clone())
        (terms["loss_actor"] + terms["loss_qvalue"] + terms["loss_alpha"]).backward()
        results.append((terms, [p.grad.clone() for p in loss.parameters()]))
        loss.zero_grad()
    (terms_a, grads_a), (terms_b, grads_b) = results
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(terms_a[key], terms_b[key])
    assert len(grads_a) == len(grads_b)
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b)


def test_compile_key():
    assert load_config(PPOTrainConfig).compile is False
    assert load_config(PPOTrainConfig, overrides=["compile=true"]).compile is True
    with pytest.raises(ConfigError, match="compile"):
        load_config(PPOTrainConfig, overrides=["compile=sometimes"])
    with pytest.raises(ConfigError, match="config key 'compile'"):
        load_config(SACTrainConfig, overrides=["compile=true"])
    assert load_config(SACTrainConfig).compile is False
    module = nn.Linear(3, 1)
    compiled = builders.maybe_compile(module, True)  # compiles lazily, on the first call
    assert compiled is not module and compiled._orig_mod is module
    assert builders.maybe_compile(module, False) is module
    assert list(compiled.parameters()) == list(module.parameters())


def test_training_env_leaves_out_the_acc_reward_terms():
    cfg = load_config(PPOTrainConfig, overrides=["env.num_envs=2"])
    env = builders.make_env(cfg.env, seed=0)
    keys = env.rollout(3).keys(True)
    assert ("next", "reward") in keys and ("next", "collision") in keys
    assert not any("reward_safety" in str(key) for key in keys)


def test_plain_torch_ppo_baseline_computes_our_loss_terms():
    """``benchmarks/bench_updates.py``'s plain-torch PPO does the math of ``ClipPPOLoss`` (a fair baseline).

    Same minibatch, same networks, same noise for the one-sample entropy estimate: every term
    our update logs (objective, critic, entropy bonus, entropy, KL estimate, clip fraction) and
    the gradients of the total agree.
    """
    import importlib.util

    from pathlib import Path

    bench_path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_updates.py"
    spec = importlib.util.spec_from_file_location("bench_updates", bench_path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    torch.manual_seed(0)
    env = TransformedEnv(ACCEnv(batch_size=4, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPO_CFG)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # sampled actions, as a collector's
        data = env.rollout(25, actor, break_when_any_done=False)
        actor.module[0].module[0][-1].bias.add_(0.3)  # a policy that moved since: ratios != 1, some clipped
    loss = builders.make_ppo_loss(actor, critic, PPO_CFG)
    with_advantage(loss, data)
    minibatch = data.reshape(-1)[:64]
    plain = bench.PlainPPO(actor, critic, data, PPO_CFG)

    torch.manual_seed(5)
    terms = loss(minibatch)
    ours_total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
    ours_grads = torch.autograd.grad(ours_total, [*actor.parameters(), *critic.parameters()])
    torch.manual_seed(5)
    columns = [minibatch[key] for key in ("observation", "action", "action_log_prob", "advantage", "value_target")]
    plain_total, plain_terms = plain.loss(*columns)
    plain_grads = torch.autograd.grad(plain_total, [*plain.policy.parameters(), *plain.value.parameters()])

    assert 0 < float(terms["clip_fraction"]) < 1  # the clipped branch is exercised
    for key, value in zip(updates.PPO_LOGGED_TERMS, plain_terms):
        torch.testing.assert_close(value, terms[key].detach().reshape(()), rtol=1e-4, atol=1e-6, msg=key)
    torch.testing.assert_close(plain_total, ours_total, rtol=1e-4, atol=1e-6)
    for a, b in zip(ours_grads, plain_grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
