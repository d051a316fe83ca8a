"""ReferencePolicy statistics and updates; BoundsShaping against Theorem 1."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.libs.gym import GymEnv

from torchrl_srpo import BoundsShaping, ReferencePolicy, SelfReflectionScore


def make_actor():
    torch.manual_seed(0)
    return TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])


def perturb(module):
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p))


def params(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def test_first_batch_initialises_statistics():
    ref = ReferencePolicy(make_actor())
    assert not ref.initialized
    returns = torch.tensor([1.0, 2.0, 6.0])
    ref.observe(returns)
    assert ref.initialized
    torch.testing.assert_close(ref.j_ref, returns.mean())
    torch.testing.assert_close(ref.sigma_j, returns.std(unbiased=False))


def test_score_initialises_uninitialised_reference():
    ref = ReferencePolicy(make_actor())
    done = torch.tensor([0, 1, 0, 1]).bool().unsqueeze(-1)
    td = TensorDict({"next": {"reward": torch.tensor([[1.0], [1.0], [3.0], [3.0]]), "done": done}}, [4])
    td = SelfReflectionScore(ref, gamma=1.0)(td)
    torch.testing.assert_close(ref.j_ref, torch.tensor(4.0))  # returns 2 and 6
    torch.testing.assert_close(td["srpo_score"].squeeze(-1), torch.tensor([-1.0, -1.0, 1.0, 1.0]), atol=1e-6, rtol=0)


def test_sigma_is_ema_of_recent_dispersion():
    ref = ReferencePolicy(make_actor(), sigma_beta=0.5, window=4)
    ref.observe(torch.tensor([0.0, 2.0]))  # sigma = 1
    ref.observe(torch.tensor([10.0, 10.0]))  # window [0, 2, 10, 10] -> std
    window_std = torch.tensor([0.0, 2.0, 10.0, 10.0]).std(unbiased=False)
    torch.testing.assert_close(ref.sigma_j, 0.5 * 1.0 + 0.5 * window_std)
    assert ref.j_ref == 1.0  # J_ref is only moved by step()


def test_hard_copy_every_k():
    actor = make_actor()
    ref = ReferencePolicy(actor, mode="hard", update_interval=3)
    initial = params(ref.module)
    ref.observe(torch.tensor([1.0]))
    for i in range(1, 7):
        perturb(actor)
        ref.observe(torch.tensor([float(i)]))
        copied = ref.step()
        assert copied == (i % 3 == 0)
        if i < 3:
            assert torch.equal(params(ref.module), initial)
        if copied:
            assert torch.equal(params(ref.module), params(actor))
            assert ref.j_ref == float(i)  # the batch that created it
    assert int(ref.num_copies) == 2
    assert not any(p.requires_grad for p in ref.module.parameters())


def test_ema_update():
    actor = make_actor()
    ref = ReferencePolicy(actor, mode="ema", beta=0.9)
    ref.observe(torch.tensor([0.0, 2.0]))
    before = params(ref.module)
    perturb(actor)
    ref.observe(torch.tensor([11.0]))
    ref.step()
    torch.testing.assert_close(params(ref.module), 0.9 * before + 0.1 * params(actor))
    torch.testing.assert_close(ref.j_ref, torch.tensor(0.9 * 1.0 + 0.1 * 11.0))


def test_state_dict_round_trip():
    actor = make_actor()
    ref = ReferencePolicy(actor, mode="hard", update_interval=2)
    for i in range(5):
        perturb(actor)
        ref.observe(torch.randn(4) + i)
        ref.step()
    clone = ReferencePolicy(make_actor(), mode="hard", update_interval=2)
    clone.load_state_dict(ref.state_dict())
    assert clone.initialized
    torch.testing.assert_close(clone.j_ref, ref.j_ref)
    torch.testing.assert_close(clone.sigma_j, ref.sigma_j)
    assert torch.equal(params(clone.module), params(ref.module))
    assert int(clone.num_steps) == 5
    # both continue identically
    new = torch.tensor([3.0, 4.0])
    for r in (ref, clone):
        r.observe(new)
    torch.testing.assert_close(clone.sigma_j, ref.sigma_j)
    assert "actor" not in dict(ref.named_children())


def test_eval_refresh_uses_reference_rollouts():
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=5))
    env.set_seed(0)
    actor = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
    ref = ReferencePolicy(actor, update_interval=1, eval_env=env, eval_episodes=3, eval_max_steps=10, gamma=0.9)
    ref.observe(torch.tensor([100.0, 200.0]))
    assert ref.step()
    count = int(ref._reference_count)
    assert count == 6  # 3 rollouts of 10 steps (one per episode asked), 2 episodes each
    assert ref.j_ref < 0  # Pendulum's rewards are negative: the buffer was refreshed
    torch.testing.assert_close(ref.j_ref, ref.reference_returns[:count].mean().float())


@pytest.mark.parametrize("kwargs, match", [
    (dict(mode="soft"), "mode"),
    (dict(update_interval=0), "update_interval"),
    (dict(beta=1.0), "beta"),
    (dict(min_sigma=0.0), "min_sigma"),
])
def test_reference_construction_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ReferencePolicy(make_actor(), **kwargs)


def test_observe_rejects_nonfinite():
    ref = ReferencePolicy(make_actor())
    with pytest.raises(ValueError, match="NaN"):
        ref.observe(torch.tensor([1.0, float("nan")]))


# ----------------------------------------------------------------------------- Theorem 1
def bernoulli_mdp_batch(n_traj, horizon, p, low, high, generator):
    """Episodes of a fixed horizon; each step pays `high` w.p. p (the policy's choice) else `low`."""
    hits = torch.rand(n_traj, horizon, generator=generator) < p
    rewards = torch.where(hits, torch.tensor(high), torch.tensor(low)).unsqueeze(-1)
    done = torch.zeros(n_traj, horizon, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict({"next": {"reward": rewards, "done": done}}, [n_traj, horizon])


@pytest.mark.parametrize("lam", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("c_offset", [-0.8, 0.6])  # both signs of Delta = J - c
@pytest.mark.parametrize("horizon_mode, gamma, horizon", [("episode", 0.9, 6), ("infinite", 0.5, 60)])
def test_theorem1_shaped_return(lam, c_offset, horizon_mode, gamma, horizon):
    low, high, p = -1.0, 2.0, 0.3
    expected_step = p * high + (1 - p) * low
    discount_sum = (1 - gamma**horizon) / (1 - gamma)
    J = expected_step * discount_sum
    c = J - c_offset
    gen = torch.Generator().manual_seed(1234)
    td = bernoulli_mdp_batch(20000, horizon, p, low, high, gen)
    shaping = BoundsShaping(
        r_min=low, r_max=high, lam=lam, gamma=gamma, reference_return=c, policy_return=J, horizon=horizon_mode
    )
    td = shaping(td)
    discounts = gamma ** torch.arange(horizon, dtype=torch.float64)
    shaped_returns = (td["next", "shaped_reward"].squeeze(-1).double() * discounts).sum(-1)
    target = (1 + lam) * J - lam * c
    stderr = shaped_returns.std() / shaped_returns.numel() ** 0.5
    assert abs(shaped_returns.mean() - target) < 4 * stderr + 1e-9, (shaped_returns.mean(), target)
    # and with J(pi) estimated from the batch, the identity holds for the batch mean itself
    td_est = BoundsShaping(r_min=low, r_max=high, lam=lam, gamma=gamma, reference_return=c, horizon="episode")(
        bernoulli_mdp_batch(20000, horizon, p, low, high, gen)
    )
    raw = (td_est["next", "reward"].squeeze(-1).double() * discounts).sum(-1)
    shaped = (td_est["next", "shaped_reward"].squeeze(-1).double() * discounts).sum(-1)
    torch.testing.assert_close(shaped.mean(), (1 + lam) * raw.mean() - lam * c, atol=1e-6, rtol=1e-6)


def test_bounds_errors():
    with pytest.raises(ValueError, match="r_max"):
        BoundsShaping(r_min=1.0, r_max=0.0, lam=1.0, gamma=0.9, reference_return=0.0)
    with pytest.raises(ValueError, match="lam"):
        BoundsShaping(r_min=0.0, r_max=1.0, lam=-1.0, gamma=0.9, reference_return=0.0)
    with pytest.raises(ValueError, match="reference"):
        BoundsShaping(r_min=0.0, r_max=1.0, lam=1.0, gamma=0.9)
    td = bernoulli_mdp_batch(4, 3, 0.5, 0.0, 5.0, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="outside the declared bounds"):
        BoundsShaping(r_min=0.0, r_max=1.0, lam=1.0, gamma=0.9, reference_return=0.0)(td)
