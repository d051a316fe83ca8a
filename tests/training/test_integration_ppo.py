"""A short PPO loop from stock TorchRL pieces, with the SRPO transforms and reference policy."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.libs.gym import GymEnv
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_srpo import RankCreditAssignment, ReferencePolicy, SelfReflectionScore

GAMMA, LMBDA = 0.95, 0.9


def build(seed=0):
    torch.manual_seed(seed)
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=20))
    env.set_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        spec=env.action_spec,
        return_log_prob=True,
    )
    critic = ValueOperator(torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1)), ["observation"])
    return env, actor, critic


@pytest.mark.parametrize("collector_kwargs", [
    dict(frames_per_batch=80),
    dict(frames_per_batch=40, trajs_per_batch=4, traj_format="cat"),
])
def test_ppo_srpo_loop(collector_kwargs):
    env, actor, critic = build()
    reference = ReferencePolicy(actor, mode="hard", update_interval=2)
    srpo = Compose(
        SelfReflectionScore(reference, gamma=GAMMA, update_reference=True),
        RankCreditAssignment(lam=5.0),
    )
    loss = ClipPPOLoss(actor, critic)
    loss.set_keys(reward="shaped_reward")
    loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    collector = Collector(env, actor, total_frames=4 * 80, auto_register_policy_transforms=False, **collector_kwargs)
    start = [p.detach().clone() for p in actor.parameters()]
    shaped_seen = False
    for iteration, data in enumerate(collector):
        raw_reward = data["next", "reward"].clone()
        data = srpo(data)
        assert torch.equal(data["next", "reward"], raw_reward)  # the env's reward is never rewritten
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
            # the shaping reaches the advantage: A(r + s) - A(r) is the GAE of s (zero values)
            raw = data.clone()
            raw["next", "shaped_reward"] = raw["next", "reward"]
            loss.value_estimator(raw, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        shaping = (data["next", "shaped_reward"] - data["next", "reward"])
        if shaping.abs().max() > 0:
            shaped_seen = True
            zeros = torch.zeros_like(shaping)
            done = data["next", "done"]
            # flat batch: time is the only dim; GAE functional expects time at -2
            expected, _ = generalized_advantage_estimate(
                GAMMA, LMBDA, zeros, zeros, shaping, done, data["next", "terminated"], time_dim=-2
            )
            torch.testing.assert_close(data["advantage"] - raw["advantage"], expected, atol=1e-4, rtol=1e-4)
        loss_td = loss(data)
        total = loss_td["loss_objective"] + loss_td["loss_critic"] + loss_td["loss_entropy"]
        optim.zero_grad()
        total.backward()
        optim.step()
        reference.step()
    collector.shutdown()
    assert shaped_seen
    assert int(reference.num_copies) >= 1
    assert any(not torch.equal(a, b) for a, b in zip(start, actor.parameters()))
