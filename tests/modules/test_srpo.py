"""The SRPO object in every place a TorchRL user puts it, and the ways it names a no-op.

The places follow the battery torchrl asks of a new transform (its ``TransformBase`` tests):
no env, compose, env (single / serial / parallel: refused), a collector's postproc, a replay
buffer (and its inverse pass), and the model (a stock loss reading the shaped reward).
"""
from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_srpo import SRPO, ACCConfig, ACCEnv, RankCreditAssignment, ReferencePolicy, SelfReflectionScore, SRPOWarning
from torchrl_srpo.training.builders import make_ppo_actor_critic
from torchrl_srpo.training.config import PPOConfig, SRPOConfig

HORIZON = 20


def acc_env(num_envs: int = 4, horizon: int = HORIZON):
    return TransformedEnv(ACCEnv(ACCConfig(horizon=horizon), batch_size=num_envs, seed=0), InitTracker())


def actor_critic(env):
    return make_ppo_actor_critic(env, PPOConfig())


def collected(env, actor, steps: int = HORIZON):
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def linear_actor():
    return TensorDictModule(nn.Linear(3, 1), ["observation"], ["action"])


def whole_trajectories(rewards: list[list[float]]) -> TensorDict:
    """A flat batch of whole trajectories, concatenated."""
    flat = torch.tensor([r for traj in rewards for r in traj]).unsqueeze(-1)
    done = torch.zeros_like(flat, dtype=torch.bool)
    ends = torch.tensor([len(t) for t in rewards]).cumsum(0) - 1
    done[ends] = True
    return TensorDict({"next": {"reward": flat, "done": done}}, [flat.shape[0]])


# ----------------------------------------------------------------------------- no env, compose, inverse
def test_shapes_a_collected_batch_and_leaves_the_reward():
    env = acc_env()
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99, lam=1.0, lam_units="sigma")
    batch = collected(env, actor)
    reward = batch["next", "reward"].clone()
    batch = srpo(batch)
    torch.testing.assert_close(batch["next", "reward"], reward)
    assert batch["srpo_valid"].all()  # whole episodes: every step shaped
    assert not torch.equal(batch["next", "shaped_reward"], reward)
    assert srpo.reference.initialized
    total = (batch["next", "shaped_reward"] - reward).sum(-2).squeeze(-1)  # per trajectory: lam sigma_J g
    expected = srpo.reference.sigma_j * batch["srpo_score"][:, 0].squeeze(-1)
    torch.testing.assert_close(total, expected, rtol=1e-4, atol=1e-4)


def test_the_same_in_compose_and_as_inverse():
    env = acc_env()
    actor, _ = actor_critic(env)
    batch = collected(env, actor)
    direct = SRPO(actor, gamma=0.99)(batch.clone())
    in_compose = Compose(SRPO(actor, gamma=0.99))(batch.clone())
    inverse = SRPO(actor, gamma=0.99).inv(batch.clone())
    for other in (in_compose, inverse):
        torch.testing.assert_close(other["next", "shaped_reward"], direct["next", "shaped_reward"])


def test_matches_its_pieces():
    actor = linear_actor()
    batch = whole_trajectories([[0.0, 2.0, 1.0], [1.0, 1.0], [0.0, 0.0, 0.0, 3.0]])
    srpo = SRPO(actor, gamma=0.9, lam=0.5, power=2.0)
    reference = ReferencePolicy(actor, gamma=0.9)
    chain = Compose(SelfReflectionScore(reference, gamma=0.9), RankCreditAssignment(lam=0.5, power=2.0))
    ours, theirs = srpo(batch.clone()), chain(batch.clone())
    for key in ("srpo_return", "srpo_score", "srpo_weight", ("next", "shaped_reward")):
        torch.testing.assert_close(ours[key], theirs[key])


# ----------------------------------------------------------------------------- env: refused
def test_refuses_an_env():
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(ACCEnv(batch_size=2, seed=0), SRPO(linear_actor(), gamma=0.99))


def test_refuses_a_serial_env():
    env = SerialEnv(2, lambda: ACCEnv(batch_size=1, seed=0))
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(env, SRPO(linear_actor(), gamma=0.99))
    if not env.is_closed:
        env.close()


@pytest.mark.slow
def test_refuses_a_parallel_env():
    env = ParallelEnv(2, lambda: ACCEnv(batch_size=1, seed=0))
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(env, SRPO(linear_actor(), gamma=0.99))
    if not env.is_closed:
        env.close()


# ----------------------------------------------------------------------------- collector postproc
@pytest.mark.parametrize("inverse", [False, True])
def test_as_a_collector_postproc(inverse):
    env = acc_env()
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99)
    collector = Collector(env, actor, frames_per_batch=4 * HORIZON, total_frames=2 * 4 * HORIZON,
                          reset_at_each_iter=True, postproc=srpo.inv if inverse else srpo)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert all(batch["srpo_valid"].all() for batch in batches)
    assert srpo.reference.initialized and int(srpo.num_batches) == 2


# ----------------------------------------------------------------------------- replay buffer
@pytest.mark.parametrize("how", ["append_transform", "constructor"])
def test_replay_buffer_shapes_when_written(how):
    actor = linear_actor()
    trajectories = [[0.0, 2.0, 1.0], [1.0, 1.0], [0.0, 0.0, 0.0, 3.0]]
    expected = SRPO(actor, gamma=0.9)(whole_trajectories(trajectories))
    srpo = SRPO(actor, gamma=0.9)
    if how == "constructor":
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4, transform=srpo)
    else:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4).append_transform(srpo)
    rb.extend(whole_trajectories(trajectories))
    torch.testing.assert_close(rb[:]["next", "shaped_reward"], expected["next", "shaped_reward"])
    sample = rb.sample()  # sampling passes the stored values through: no re-scoring of a minibatch
    torch.testing.assert_close(sample["next", "shaped_reward"], expected["next", "shaped_reward"][sample["index"]])
    assert int(srpo.num_batches) == 1


def test_replay_buffer_refuses_invert():
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
    rb.append_transform(SRPO(linear_actor(), gamma=0.9), invert=True)
    with pytest.raises(ValueError, match="invert=True"):
        rb.extend(whole_trajectories([[0.0, 1.0]]))


def test_a_chain_of_pieces_in_a_replay_buffer_says_what_to_do():
    chain = Compose(SelfReflectionScore(ReferencePolicy(linear_actor()), gamma=0.9), RankCreditAssignment(lam=1.0))
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=4).append_transform(chain)
    with pytest.raises(KeyError, match="last to first"):
        rb.extend(whole_trajectories([[0.0, 1.0]]))


# ----------------------------------------------------------------------------- the model: a stock loss reads it
def test_wire_reaches_a_standalone_gae_and_a_loss():
    env = acc_env()
    actor, critic = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    assert srpo.wire(loss, gae) is gae
    assert gae.tensor_keys.reward == loss.tensor_keys.reward == loss.value_estimator.tensor_keys.reward == "shaped_reward"

    batch = srpo(collected(env, actor))
    with torch.no_grad():
        before = gae(batch.clone())["advantage"]
        batch["next", "shaped_reward"] += 100.0  # the wired GAE sees the shaped reward
        after = gae(batch.clone())["advantage"]
    assert (after - before).abs().min() > 1.0


def test_wire_refuses_what_reads_no_reward():
    with pytest.raises(TypeError, match="neither a torchrl LossModule nor a value estimator"):
        SRPO(linear_actor(), gamma=0.9).wire(nn.Linear(2, 2))


def test_step_names_a_missing_wire_once():
    srpo = SRPO(linear_actor(), gamma=0.9)
    srpo(whole_trajectories([[0.0, 1.0], [2.0, 2.0]]))
    with pytest.warns(SRPOWarning, match="wire"):
        srpo.step()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        srpo.step()  # named once


# ----------------------------------------------------------------------------- the traps, named
def test_a_batch_without_a_whole_trajectory_is_named():
    env = acc_env(horizon=50)
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99)
    with pytest.warns(SRPOWarning, match="no complete trajectory"):
        batch = srpo(collected(env, actor, steps=25))
    assert not batch["srpo_valid"].any() and not srpo.reference.initialized


def test_a_batch_with_many_cut_trajectories_is_named():
    env = acc_env(horizon=20)
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99)
    with pytest.warns(SRPOWarning, match="cut by the batch"):
        batch = srpo(collected(env, actor, steps=30))  # 20 shaped steps, 10 cut: a third unshaped
    assert srpo.batch_metrics(batch)["srpo_unshaped_fraction"] == pytest.approx(1 / 3)


def test_a_shaping_too_small_to_matter_is_named():
    srpo = SRPO(linear_actor(), gamma=0.9, lam=1e-4, warmup_batches=2)
    trajectories = [[0.0, 2.0, 1.0], [1.0, 1.0], [0.0, 3.0]]
    srpo(whole_trajectories(trajectories))
    with pytest.warns(SRPOWarning, match="barely change learning"):
        srpo(whole_trajectories(trajectories))
    assert srpo.shaping_scale["reward"] < 1e-3


def test_no_warning_where_the_shaping_is_whole_and_sized():
    srpo = SRPO(linear_actor(), gamma=0.9, lam=1.0, warmup_batches=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        srpo(whole_trajectories([[0.0, 2.0, 1.0], [1.0, 1.0], [0.0, 3.0]]))


def test_the_score_updates_its_reference_by_default():
    actor = linear_actor()
    reference = ReferencePolicy(actor, update_interval=1)
    score = SelfReflectionScore(reference, gamma=1.0)  # the default moves J_ref and sigma_J
    score(whole_trajectories([[1.0], [1.0]]))
    reference.step()
    score(whole_trajectories([[5.0], [7.0]]))
    reference.step()  # hard copy: J_ref from the batch that made it
    assert float(reference.j_ref) == pytest.approx(6.0)


def test_a_lazy_actor_gets_a_clear_message():
    actor = TensorDictModule(nn.LazyLinear(1), ["observation"], ["action"])
    with pytest.raises(ValueError, match="run the actor once"):
        SRPO(actor, gamma=0.9)
    actor(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    SRPO(actor, gamma=0.9)  # initialised: fine


# ----------------------------------------------------------------------------- keys, specs, state
def test_set_keys_reach_every_piece():
    srpo = SRPO(linear_actor(), gamma=0.9).set_keys(reward=("next", "cost"), shaped_reward=("next", "mine"),
                                                    score="g")
    batch = whole_trajectories([[0.0, 2.0, 1.0], [1.0, 1.0]])
    batch.rename_key_(("next", "reward"), ("next", "cost"))
    batch = srpo(batch)
    assert ("next", "mine") in batch.keys(True) and "g" in batch.keys()
    assert srpo.in_keys == [("next", "cost")] and ("next", "mine") in srpo.out_keys
    loss_gae = GAE(gamma=0.9, lmbda=0.95, value_network=ValueOperator(nn.Linear(3, 1), in_keys=["observation"]))
    assert srpo.wire(loss_gae).tensor_keys.reward == "mine"


def test_a_shaped_reward_outside_next_is_refused_by_wire():
    srpo = SRPO(linear_actor(), gamma=0.9).set_keys(shaped_reward="shaped")
    gae = GAE(gamma=0.9, lmbda=0.95, value_network=ValueOperator(nn.Linear(3, 1), in_keys=["observation"]))
    with pytest.raises(ValueError, match="shaped_reward key must sit under 'next'"):
        srpo.wire(gae)


def test_written_spec_holds_what_it_writes():
    env = acc_env()
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99)
    batch = srpo(collected(env, actor))
    spec = srpo.written_spec(env.reward_spec)
    assert set(spec.keys(True, True)) == {k for k in srpo.out_keys}
    for key in spec.keys(True, True):
        assert spec[key].is_in(batch[key][:, 0]), key  # one step of every env


def test_state_dict_round_trip():
    env = acc_env()
    actor, _ = actor_critic(env)
    srpo = SRPO(actor, gamma=0.99, max_shaping_advantage_multiple=2.0)
    batch = srpo(collected(env, actor))
    batch["advantage"] = torch.randn(batch.shape + (1,))
    srpo.step(batch)
    restored = SRPO(actor, gamma=0.99, max_shaping_advantage_multiple=2.0)
    restored.load_state_dict(srpo.state_dict())
    assert float(restored.reference.j_ref) == float(srpo.reference.j_ref)
    assert restored.shaping_scale == srpo.shaping_scale
    assert float(restored.credit.advantage_scale) == float(srpo.credit.advantage_scale)


def test_the_config_builds_it():
    actor = linear_actor()
    srpo = SRPOConfig(lam=3.0, lam_units="sigma", update_interval=7, credit="uniform").build(actor, gamma=0.97)
    assert (srpo.lam, srpo.lam_units, srpo.reference.update_interval, srpo.credit.credit) == (3.0, "sigma", 7, "uniform")
    assert srpo.score.gamma == 0.97
    defaults = SRPOConfig()
    plain = SRPO(actor, gamma=0.9)
    assert (plain.reference.update_interval, plain.reference.beta) == (defaults.update_interval, defaults.beta)


# ----------------------------------------------------------------------------- an annealed lambda
@pytest.mark.parametrize("schedule, factors", [("linear", [1.0, 0.5, 0.0]), ("cosine", [1.0, 0.5, 0.0]),
                                               ("constant", [1.0, 1.0, 1.0])])
def test_lam_decays_over_the_frames_shaped(schedule, factors):
    batch = whole_trajectories([[0.0, 2.0, 1.0], [1.0, 1.0, 3.0]])  # 6 frames a batch
    srpo = SRPO(linear_actor(), gamma=0.9, lam=4.0, lam_schedule=schedule, lam_horizon_frames=12)
    used = []
    for _ in range(3):
        shaped = srpo(batch.clone())
        used.append(srpo.batch_metrics(shaped)["srpo_lam"])
        total = (shaped["next", "shaped_reward"] - shaped["next", "reward"]).reshape(2, 3).sum(-1)
        torch.testing.assert_close(total, used[-1] * shaped["srpo_score"].reshape(2, 3)[:, 0])  # lam g per trajectory
    assert used == pytest.approx([4.0 * f for f in factors])
    assert srpo.lam == 4.0 and int(srpo.frames_shaped) == 18


def test_a_decaying_lam_needs_its_horizon():
    with pytest.raises(ValueError, match="lam_horizon_frames"):
        SRPO(linear_actor(), gamma=0.9, lam_schedule="linear")
    with pytest.raises(ValueError, match="lam_schedule must be one of"):
        SRPO(linear_actor(), gamma=0.9, lam_schedule="step", lam_horizon_frames=10)
