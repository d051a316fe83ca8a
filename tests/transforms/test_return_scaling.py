"""RunningReturnScaling: the accumulated returns, the running statistics, the scaled reward, its keys and state."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_srpo.transforms import RunningReturnScaling, accumulated_returns, segment_batch


def batch(rows=3, steps=50, seed=0, scale=5.0):
    generator = torch.Generator().manual_seed(seed)
    reward = torch.randn(rows, steps, 1, generator=generator) * scale + 1.0
    done = torch.rand(rows, steps, 1, generator=generator) < 0.05
    truncated = torch.rand(rows, steps, 1, generator=generator) < 0.03
    return TensorDict({"next": {"reward": reward, "done": done | truncated, "truncated": truncated}}, [rows, steps])


def looped_returns(td, gamma):
    """R_t = gamma R_{t-1} + r_t, restarted after every done or truncated step and at each row's start."""
    reward, done = td["next", "reward"].squeeze(-1), td["next", "done"].squeeze(-1)
    out = torch.zeros_like(reward, dtype=torch.float64)
    for row in range(reward.shape[0]):
        running = 0.0
        for t in range(reward.shape[1]):
            running = gamma * running + float(reward[row, t])
            out[row, t] = running
            if done[row, t]:
                running = 0.0
    return out.reshape(-1)


@pytest.mark.parametrize("gamma", [0.0, 0.9, 0.99, 1.0])
def test_accumulated_returns_match_the_step_by_step_sum(gamma):
    td = batch()
    segments = segment_batch(td)
    torch.testing.assert_close(accumulated_returns(segments, td["next", "reward"].reshape(-1), gamma),
                               looped_returns(td, gamma))


def test_the_statistics_are_those_of_every_accumulated_return_and_the_reward_is_divided_by_their_std():
    gamma, first, second = 0.99, batch(seed=1), batch(seed=2)
    scaling = RunningReturnScaling(gamma, clip=math.inf)
    scaling(first)
    out = scaling(second)
    returns = torch.cat([looped_returns(first, gamma), looped_returns(second, gamma)])
    # gymnasium's RunningMeanStd starts from mean 0, variance 1 at a count of 1e-4
    prior = 1e-4
    mean = returns.sum() / (prior + returns.numel())
    second_moment = (prior * 1.0 + (returns**2).sum()) / (prior + returns.numel())
    var = second_moment - mean**2
    torch.testing.assert_close(scaling.mean, mean)
    torch.testing.assert_close(scaling.var, var)
    torch.testing.assert_close(out["next", "scaled_reward"], (second["next", "reward"].double() / (var + 1e-8).sqrt()).float())
    assert torch.equal(out["next", "reward"], batch(seed=2)["next", "reward"])  # the env's reward is untouched


def test_the_scaled_reward_is_clipped():
    td = batch(scale=1.0)
    td["next", "reward"][0, 5] = 1e6
    out = RunningReturnScaling(0.99, clip=3.0)(td)["next", "scaled_reward"]
    assert out.abs().max() == 3.0 and out[0, 5] == 3.0


def test_the_return_reward_sets_the_scale_and_the_reward_is_divided():
    td = batch(seed=3)
    td["next", "shaped_reward"] = td["next", "reward"] * 100  # e.g. a strongly shaped reward
    scaling = RunningReturnScaling(0.99, clip=math.inf, reward=("next", "shaped_reward"))
    out = scaling(td)
    reference = RunningReturnScaling(0.99, clip=math.inf)
    reference(batch(seed=3))
    torch.testing.assert_close(scaling.var, reference.var)  # the statistics come from the env's reward
    torch.testing.assert_close(out["next", "scaled_reward"], (td["next", "shaped_reward"].double() / scaling.scale).float())
    assert scaling.in_keys == [("next", "reward"), ("next", "shaped_reward")]
    assert scaling.set_keys(scaled_reward=("next", "r")).out_keys == [("next", "r")]


def test_padding_neither_counts_nor_is_scaled():
    td = batch(rows=2, steps=20, seed=4)
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1, 10:] = False
    td["collector", "mask"] = mask
    td["next", "done"][1, 9] = True
    scaling = RunningReturnScaling(0.99, clip=math.inf)
    out = scaling(td)
    assert torch.all(out["next", "scaled_reward"][1, 10:] == 0)
    assert scaling.count.item() == pytest.approx(30 + 1e-4)


def test_state_round_trip_gives_the_same_scale():
    scaling = RunningReturnScaling(0.99)
    scaling(batch(seed=5))
    restored = RunningReturnScaling(0.99)
    restored.load_state_dict(scaling.state_dict())
    torch.testing.assert_close(restored.scale, scaling.scale)
    torch.testing.assert_close(restored(batch(seed=6))["next", "scaled_reward"], scaling(batch(seed=6))["next", "scaled_reward"])


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": 1.5}, "gamma must be in"),
    ({"gamma": 0.99, "clip": 0.0}, "clip must be > 0"),
    ({"gamma": 0.99, "eps": 0.0}, "eps must be finite"),
])
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RunningReturnScaling(**kwargs)


def test_a_trajectory_too_long_for_one_float64_pass_is_refused():
    td = TensorDict({"next": {"reward": torch.ones(1, 40_000, 1), "done": torch.zeros(1, 40_000, 1, dtype=torch.bool)}},
                    [1, 40_000])
    with pytest.raises(ValueError, match="40000 steps at gamma=0.99"):
        RunningReturnScaling(0.99)(td)
