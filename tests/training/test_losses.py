"""SRPO under every loss family the paper names: PPO, A2C (on-policy), SAC, TD3 (off-policy).

Each loss is stock TorchRL, pointed at the shaped reward with ``set_keys(reward="shaped_reward")``.
For each one the tests prove that its value target reads ``("next", "shaped_reward")`` and not
the environment's reward (perturb one and the other, compare the targets), and that a short
training run with SRPO shaping lowers its critic loss.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ExplorationType, InitTracker, TransformedEnv, set_exploration_type
from torchrl.modules import MLP, TanhModule, ValueOperator
from torchrl.objectives import A2CLoss, SoftUpdate, TD3Loss

from torchrl_srpo import ACCEnv, RankCreditAssignment, ReferencePolicy, SelfReflectionScore
from torchrl_srpo.envs.acc.dynamics import ACCConfig
from torchrl_srpo.training import builders
from torchrl_srpo.training.config import PPOConfig, SACConfig

GAMMA, LMBDA = 0.99, 0.95
SHAPED = ("next", "shaped_reward")
ON_POLICY = ("ppo", "a2c")
CRITIC_LOSS = {"ppo": "loss_critic", "a2c": "loss_critic", "sac": "loss_qvalue", "td3": "loss_qvalue"}


def make_env(num_envs: int = 4, seed: int = 0) -> TransformedEnv:
    return TransformedEnv(ACCEnv(ACCConfig(horizon=50), batch_size=num_envs, seed=seed), InitTracker())


def make_td3_actor_critic(env, hidden=(32, 32)):
    """A deterministic tanh-bounded actor and a Q(s, a) critic, for TD3."""
    action_spec = env.action_spec_unbatched
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], action_spec.shape[-1]
    actor = TensorDictSequential(
        TensorDictModule(MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden)),
                         in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=action_spec),
    )
    qvalue = ValueOperator(MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden)),
                           in_keys=["observation", "action"])
    return actor, qvalue


def make_loss(name: str, env):
    """``(loss, behaviour policy)``: the stock TorchRL loss reading the shaped reward."""
    small = {"hidden_sizes": [32, 32]}
    if name in ON_POLICY:
        actor, critic = builders.make_ppo_actor_critic(env, PPOConfig(**small))
        if name == "ppo":
            loss = builders.make_ppo_loss(actor, critic, PPOConfig(**small))
            loss.set_keys(reward="shaped_reward")
            return loss, actor
        loss = A2CLoss(actor, critic, entropy_coeff=1e-3)
        loss.set_keys(reward="shaped_reward")
        loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
        return loss, actor
    if name == "sac":
        actor, qvalue = builders.make_sac_actor_critic(env, SACConfig(**small))
        loss = builders.make_sac_loss(actor, qvalue, SACConfig(gamma=GAMMA, **small))
        loss.set_keys(reward="shaped_reward")
        return loss, actor
    actor, qvalue = make_td3_actor_critic(env)
    loss = TD3Loss(actor, qvalue, action_spec=env.action_spec_unbatched)
    loss.set_keys(reward="shaped_reward")
    loss.make_value_estimator(gamma=GAMMA)
    return loss, None  # TD3 learns from random behaviour here (off-policy)


def srpo_chain(actor, lam: float = 5.0) -> Compose:
    reference = ReferencePolicy(actor if actor is not None else torch.nn.Linear(1, 1))
    return Compose(SelfReflectionScore(reference, gamma=GAMMA, update_reference=True), RankCreditAssignment(lam=lam))


def collect(env, policy, steps: int = 50) -> TensorDictBase:
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def value_target(name: str, loss, td: TensorDictBase) -> torch.Tensor:
    """The loss's value target on ``td``: GAE's ``value_target`` (on-policy) or the TD(0) Q target."""
    td = td.clone()
    torch.manual_seed(0)  # SAC samples a', TD3 adds target-policy noise: the same draws every call
    with torch.no_grad():
        if name in ON_POLICY:
            loss.value_estimator(td)
            return td["value_target"].squeeze(-1)
        if name == "td3":
            return loss(td)["target_value"]
        return loss._compute_target_v2(td)  # SACLoss v2's target: r + gamma (1 - d) (min Q' - alpha log pi)


@pytest.mark.parametrize("name", ["ppo", "a2c", "sac", "td3"])
def test_shaped_reward_reaches_the_value_target(name):
    torch.manual_seed(0)
    env = make_env()
    loss, policy = make_loss(name, env)
    assert loss.tensor_keys.reward == "shaped_reward"
    data = srpo_chain(policy)(collect(env, policy))
    assert not torch.equal(data[SHAPED], data["next", "reward"])  # SRPO shaped this batch
    if name not in ON_POLICY:
        data = data.reshape(-1)  # off-policy losses see flat transitions
    base = value_target(name, loss, data)

    # The environment's reward moves; the shaped one does not: the target does not move.
    env_moved = data.clone()
    env_moved["next", "reward"] += 100.0
    torch.testing.assert_close(value_target(name, loss, env_moved), base, rtol=0, atol=0)

    # The shaped reward of one step moves by delta: the target moves at that step by exactly delta,
    # (GAE) at the earlier steps of its trajectory by (gamma lambda)^k delta, and nowhere else.
    delta, row, step = 3.0, 1, 20
    assert not data["next", "done"].reshape(4, 50)[row, step - 2 : step + 1].any()  # one trajectory there
    shaped_moved = data.clone()
    index = (row, step) if name in ON_POLICY else (row * 50 + step,)
    shaped_moved[SHAPED][index] += delta
    change = (value_target(name, loss, shaped_moved) - base).reshape(4, 50)
    expected = torch.zeros(4, 50)
    expected[row, step] = delta
    if name in ON_POLICY:
        expected[row, step - 1] = GAMMA * LMBDA * delta
        expected[row, step - 2] = (GAMMA * LMBDA) ** 2 * delta
        expected[row, : step - 2] = change[row, : step - 2]  # further back: discounted, not checked here
        assert (change[row, : step - 2] >= 0).all()
    torch.testing.assert_close(change, expected, rtol=0, atol=1e-4)


@pytest.mark.parametrize("name", ["ppo", "a2c", "sac", "td3"])
def test_short_srpo_training_run_lowers_the_critic_loss(name):
    """5 iterations of 10 gradient steps on one SRPO-shaped batch (GAE recomputed each iteration)."""
    torch.manual_seed(0)
    env = make_env(num_envs=8)
    loss, policy = make_loss(name, env)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    data = srpo_chain(policy)(collect(env, policy))
    if name not in ON_POLICY:
        replay_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000), batch_size=128)
        replay_buffer.extend(data.reshape(-1))
        target_updater = SoftUpdate(loss, tau=0.05)
    iteration_means = []
    for _ in range(5):
        if name in ON_POLICY:
            with torch.no_grad():
                loss.value_estimator(data)
        critic_losses = []
        for _ in range(10):
            terms = loss(data.reshape(-1) if name in ON_POLICY else replay_buffer.sample())
            total = sum(value for key, value in terms.items() if key.startswith("loss_"))
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            if name not in ON_POLICY:
                target_updater.step()
            critic_losses.append(float(terms[CRITIC_LOSS[name]].detach()))
        iteration_means.append(sum(critic_losses) / len(critic_losses))
    assert all(b < a for a, b in zip(iteration_means, iteration_means[1:])), iteration_means
    # on-policy critics regress smooth-L1 / L2 on returns of ~ -10: slower than the TD(0) Q fits
    assert iteration_means[-1] < (0.95 if name in ON_POLICY else 0.75) * iteration_means[0], iteration_means


@pytest.mark.parametrize("name", ["sac", "td3"])
def test_probe_scored_replay_reaches_the_off_policy_target(name):
    """With ProbeScoreShaping in the buffer, the sampled target moves by lam g_probe w exactly."""
    from torchrl_srpo import ProbeScoreShaping

    torch.manual_seed(0)
    env = make_env()
    loss, policy = make_loss(name, env)
    shaping = ProbeScoreShaping(lam=2.0)
    replay_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000), batch_size=64)
    replay_buffer.append_transform(shaping)  # weights at write time, the probe's score at sample time
    replay_buffer.extend(collect(env, policy).reshape(-1))
    unshaped = value_target(name, loss, replay_buffer[:])  # no probe yet: g_probe = 0
    shaping.probe_score.fill_(-1.5)
    stored = replay_buffer[:]
    change = value_target(name, loss, stored) - unshaped
    torch.testing.assert_close(change, 2.0 * -1.5 * stored["srpo_weight_neg"].squeeze(-1), rtol=0, atol=1e-4)
    assert (change < 0).any()
