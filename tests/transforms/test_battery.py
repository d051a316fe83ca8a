"""Each SRPO batch transform in every place torchrl puts a transform (its ``TransformBase`` battery).

no env (a direct call), compose, inverse, a collector's postproc, a replay buffer (write time:
shaped when written, sampling passes the stored values through), and an env — single, serial,
parallel — where a batch transform is not supposed to work and must raise. The SRPO object has
its own battery in ``tests/modules/test_srpo.py``.
"""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, TransformedEnv

from torchrl_srpo import ACCConfig, ACCEnv, BoundsShaping, RankCreditAssignment, SelfReflectionScore

REFERENCE = SimpleNamespace(j_ref=1.0, sigma_j=2.0)  # fixed J_ref and sigma_J: every call scores alike


def scored(batch: TensorDict) -> TensorDict:
    return SelfReflectionScore(REFERENCE, gamma=0.9)(batch)


# name -> (make the transform, what it reads: prepare a raw batch, the entry it writes)
TRANSFORMS = {
    "SelfReflectionScore": (lambda: SelfReflectionScore(REFERENCE, gamma=0.9), lambda b: b, "srpo_score"),
    "RankCreditAssignment": (lambda: RankCreditAssignment(lam=1.0), scored, ("next", "shaped_reward")),
    "BoundsShaping": (lambda: BoundsShaping(r_min=-20.0, r_max=0.0, lam=1.0, gamma=0.9, reference_return=-50.0,
                                            horizon="episode"), lambda b: b, ("next", "shaped_reward")),
}


def whole_trajectories() -> TensorDict:
    rewards = [[-1.0, -3.0, -2.0], [-0.5, -0.5], [-4.0, -1.0, -1.0, -2.0]]
    flat = torch.tensor([r for traj in rewards for r in traj]).unsqueeze(-1)
    done = torch.zeros_like(flat, dtype=torch.bool)
    done[torch.tensor([len(t) for t in rewards]).cumsum(0) - 1] = True
    return TensorDict({"next": {"reward": flat, "done": done}}, [flat.shape[0]])


@pytest.fixture(params=sorted(TRANSFORMS))
def case(request):
    make, prepare, written = TRANSFORMS[request.param]
    return make, prepare, written


def test_no_env_compose_and_inverse_agree(case):
    make, prepare, written = case
    direct = make()(prepare(whole_trajectories()))[written]
    torch.testing.assert_close(Compose(make())(prepare(whole_trajectories()))[written], direct)
    torch.testing.assert_close(make().inv(prepare(whole_trajectories()))[written], direct)


@pytest.mark.parametrize("how", ["append_transform", "constructor"])
def test_a_replay_buffer_shapes_when_written_and_samples_what_it_stored(case, how):
    make, prepare, written = case
    expected = make()(prepare(whole_trajectories()))[written]
    if how == "constructor":
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=5, transform=make())
    else:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=5).append_transform(make())
    rb.extend(prepare(whole_trajectories()))
    torch.testing.assert_close(rb[:][written], expected)
    sample = rb.sample()
    torch.testing.assert_close(sample[written], expected[sample["index"]])


def test_a_replay_buffer_refuses_it_inverted(case):
    make, prepare, _ = case
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=5).append_transform(make(), invert=True)
    with pytest.raises(ValueError, match="invert=True"):
        rb.extend(prepare(whole_trajectories()))


def test_as_a_collector_postproc(case):
    make, prepare, written = case
    env = TransformedEnv(ACCEnv(ACCConfig(horizon=20), batch_size=2, seed=0), InitTracker())
    transform = make()
    collector = Collector(env, None, frames_per_batch=40, total_frames=40, reset_at_each_iter=True,
                          postproc=lambda batch: transform(prepare(batch)))
    try:
        (batch,) = list(collector)
    finally:
        collector.shutdown()
    assert written in batch.keys(True)


@pytest.mark.parametrize("wrap", ["single", "serial", pytest.param("parallel", marks=pytest.mark.slow)])
def test_an_env_refuses_it(case, wrap):
    make, _, _ = case
    if wrap == "single":
        base = ACCEnv(batch_size=2, seed=0)
    else:
        base = (SerialEnv if wrap == "serial" else ParallelEnv)(2, lambda: ACCEnv(batch_size=1, seed=0))
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(base, make())
    if not base.is_closed:
        base.close()
