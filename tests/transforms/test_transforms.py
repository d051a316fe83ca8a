"""Tests of SelfReflectionScore and RankCreditAssignment against a plain per-trajectory reference."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.libs.gym import GymEnv

from torchrl_srpo import RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.transforms import average_ranks, segment_batch

GAMMA = 0.9


# ----------------------------------------------------------------------------- plain reference
def reference_ranks(values: list[float]) -> list[float]:
    """Average ascending ranks, the textbook way."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def reference_srpo(trajectories, j_ref, sigma, g_max, lam, power=1.0, eps=1e-8, gamma=GAMMA):
    """Per trajectory: (return, score, weights, shaped rewards), with Python loops."""
    out = []
    for rewards in trajectories:
        ret = sum(gamma**u * r for u, r in enumerate(rewards))
        g = max(-g_max, min(g_max, (ret - j_ref) / (sigma + eps)))
        T = len(rewards)
        ranks = reference_ranks(rewards)
        if g > 0:
            rho = [k**power for k in ranks]
        elif g < 0:
            rho = [(T - k + 1) ** power for k in ranks]
        else:
            rho = [1.0] * T
        w = [x / sum(rho) for x in rho]
        out.append((ret, g, w, [r + lam * g * wi for r, wi in zip(rewards, w)]))
    return out


def flat_batch(trajectories, first_id=0) -> TensorDict:
    """Layout (b): whole trajectories concatenated, with collector trajectory ids."""
    rewards = torch.tensor([r for traj in trajectories for r in traj], dtype=torch.float32)
    ids = torch.cat([torch.full((len(t),), first_id + i) for i, t in enumerate(trajectories)])
    done = torch.zeros(len(rewards), dtype=torch.bool)
    done[torch.tensor([len(t) for t in trajectories]).cumsum(0) - 1] = True
    return TensorDict(
        {
            "next": {"reward": rewards.unsqueeze(-1), "done": done.unsqueeze(-1)},
            "collector": {"traj_ids": ids},
        },
        batch_size=[len(rewards)],
    )


def reference_stub(j_ref=0.0, sigma=1.0):
    return SimpleNamespace(j_ref=j_ref, sigma_j=sigma)


def run_srpo(td, j_ref=0.0, sigma=1.0, g_max=2.0, lam=1.0, **credit_kwargs):
    td = SelfReflectionScore(reference_stub(j_ref, sigma), gamma=GAMMA, g_max=g_max)(td)
    return RankCreditAssignment(lam=lam, **credit_kwargs)(td)


trajectory_lists = st.lists(
    st.lists(st.integers(-3, 3).map(float), min_size=1, max_size=12), min_size=1, max_size=8
)


# ----------------------------------------------------------------------------- properties
@settings(max_examples=60, deadline=None)
@given(trajs=trajectory_lists, j_ref=st.floats(-5, 5), power=st.sampled_from([0.5, 1.0, 2.0]))
def test_matches_per_trajectory_reference(trajs, j_ref, power):
    td = run_srpo(flat_batch(trajs), j_ref=j_ref, sigma=1.5, power=power, lam=0.7)
    expected = reference_srpo(trajs, j_ref, 1.5, 2.0, 0.7, power=power)
    exp_w = torch.tensor([w for e in expected for w in e[2]])
    exp_g = torch.tensor([e[1] for e, t in zip(expected, trajs) for _ in t])
    exp_ret = torch.tensor([e[0] for e, t in zip(expected, trajs) for _ in t])
    exp_shaped = torch.tensor([s for e in expected for s in e[3]])
    torch.testing.assert_close(td["srpo_weight"].squeeze(-1), exp_w, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(td["srpo_score"].squeeze(-1), exp_g, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(td["srpo_return"].squeeze(-1), exp_ret, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(td["next", "shaped_reward"].squeeze(-1), exp_shaped, atol=1e-5, rtol=1e-5)


@settings(max_examples=40, deadline=None)
@given(trajs=trajectory_lists, j_ref=st.floats(-5, 5))
def test_budget_and_sign(trajs, j_ref):
    td = run_srpo(flat_batch(trajs), j_ref=j_ref, lam=0.5)
    seg = segment_batch(td)
    sums = seg.segment_sum(td["srpo_weight"].reshape(-1).double())
    torch.testing.assert_close(sums, torch.ones_like(sums), atol=1e-5, rtol=0)
    assert (td["srpo_weight"] > 0).all()  # rank weights are positive, so lam g w has g's sign
    g = td["srpo_score"]
    shaping = 0.5 * g * td["srpo_weight"]
    assert (torch.sign(shaping) == torch.sign(g)).all()
    # and that term is what the shaped reward adds (up to float32 rounding of r + term)
    torch.testing.assert_close(td["next", "shaped_reward"], td["next", "reward"] + shaping)
    big = shaping.abs() > 1e-4  # where the term survives the rounding of r + term
    assert (torch.sign(td["next", "shaped_reward"] - td["next", "reward"])[big] == torch.sign(g)[big]).all()


@settings(max_examples=30, deadline=None)
@given(trajs=trajectory_lists, scale=st.floats(0.1, 10), shift=st.floats(-10, 10))
def test_weights_invariant_under_monotone_transform(trajs, scale, shift):
    base = run_srpo(flat_batch(trajs), j_ref=0.0)
    score = base["srpo_score"].clone()
    for transform in (lambda r: scale * r + shift, torch.exp, lambda r: r**3):
        td = flat_batch(trajs)
        td["srpo_score"] = score
        td["next", "reward"] = transform(td["next", "reward"])
        td = RankCreditAssignment(lam=1.0)(td)
        torch.testing.assert_close(td["srpo_weight"], base["srpo_weight"])


def test_ties_get_average_ranks():
    td = flat_batch([[1.0, 1.0, 2.0, 0.0, 1.0]])
    ranks = average_ranks(td["next", "reward"].reshape(-1), segment_batch(td))
    assert ranks.tolist() == [3.0, 3.0, 5.0, 1.0, 3.0]


def test_eq8_closed_form_and_reversal():
    rewards = [0.3, -1.0, 2.0, 0.7]
    T = len(rewards)
    ranks = torch.tensor(reference_ranks(rewards))
    pos = run_srpo(flat_batch([rewards]), j_ref=-100.0)  # g > 0
    neg = run_srpo(flat_batch([rewards]), j_ref=100.0)  # g < 0
    torch.testing.assert_close(pos["srpo_weight"].squeeze(-1), 2 * ranks / (T * (T + 1)))
    torch.testing.assert_close(neg["srpo_weight"].squeeze(-1), 2 * (T - ranks + 1) / (T * (T + 1)))
    assert pos["srpo_score"].max() == 2.0 and neg["srpo_score"].min() == -2.0
    # the best step gets the most weight on improvement, the least on regression
    assert pos["srpo_weight"].argmax() == 2 and neg["srpo_weight"].argmin() == 2


def test_zero_score_is_uniform_and_uniform_credit():
    rewards = [1.0, 0.0, 3.0]
    ret = float(run_srpo(flat_batch([rewards]))["srpo_return"][0])  # G exactly as computed
    td = run_srpo(flat_batch([rewards]), j_ref=ret)
    assert td["srpo_score"].abs().max() < 1e-6
    torch.testing.assert_close(td["srpo_weight"].squeeze(-1), torch.full((3,), 1 / 3))
    td = run_srpo(flat_batch([rewards]), j_ref=-10.0, credit="uniform")
    torch.testing.assert_close(td["srpo_weight"].squeeze(-1), torch.full((3,), 1 / 3))


def test_length_one_and_all_equal_rewards():
    td = run_srpo(flat_batch([[5.0], [2.0, 2.0, 2.0, 2.0], [-1.0]]), j_ref=0.0)
    w = td["srpo_weight"].squeeze(-1)
    torch.testing.assert_close(w, torch.tensor([1.0, 0.25, 0.25, 0.25, 0.25, 1.0]))


def test_raw_reward_never_modified():
    td = flat_batch([[1.0, 2.0], [3.0]])
    raw = td["next", "reward"].clone()
    td = run_srpo(td, j_ref=0.0, lam=3.0)
    assert torch.equal(td["next", "reward"], raw)
    assert not torch.equal(td["next", "shaped_reward"], raw)


def test_max_shaping_clips():
    td = run_srpo(flat_batch([[0.0, 1.0, 2.0]]), j_ref=-100.0, lam=10.0, max_shaping=0.5)
    shaping = td["next", "shaped_reward"] - td["next", "reward"]
    assert shaping.max() <= 0.5 + 1e-6 and shaping.min() > 0


def test_return_to_go_and_advantage_proxies():
    rewards = [3.0, 0.0, 0.0, 1.0]
    rtg = [sum(GAMMA ** (v - u) * rewards[v] for v in range(u, 4)) for u in range(4)]
    td = run_srpo(flat_batch([rewards]), j_ref=-10.0, proxy="return_to_go", gamma=GAMMA)
    expected = torch.tensor(reference_ranks(rtg))
    torch.testing.assert_close(td["srpo_weight"].squeeze(-1), expected / expected.sum())
    td = flat_batch([rewards])
    td["advantage"] = torch.tensor([[0.1], [0.4], [0.2], [0.3]])
    td = run_srpo(td, j_ref=-10.0, proxy="advantage")
    torch.testing.assert_close(td["srpo_weight"].squeeze(-1), torch.tensor([1.0, 4.0, 2.0, 3.0]) / 10)


# ----------------------------------------------------------------------------- layouts
def time_major_batch(rows):
    """Layout (a): [B, T] with done flags; each row a list of trajectories filling it exactly."""
    rewards = torch.tensor([[r for t in row for r in t] for row in rows]).unsqueeze(-1)
    done = torch.zeros_like(rewards, dtype=torch.bool)
    for b, row in enumerate(rows):
        ends = np.cumsum([len(t) for t in row]) - 1
        done[b, torch.as_tensor(ends)] = True
    return TensorDict({"next": {"reward": rewards, "done": done}}, batch_size=rewards.shape[:2])


def test_both_layouts_agree():
    rows = [[[1.0, 2.0, 0.0], [1.0, 1.0, 5.0]], [[0.0], [2.0, -1.0, 3.0, 1.0, 0.5]]]
    td_a = run_srpo(time_major_batch(rows), j_ref=1.0)
    td_b = run_srpo(flat_batch([t for row in rows for t in row]), j_ref=1.0)
    for key in ("srpo_weight", "srpo_score", "srpo_return", ("next", "shaped_reward")):
        torch.testing.assert_close(td_a[key].reshape(-1), td_b[key].reshape(-1))
    assert td_a["srpo_weight"].shape == td_a["next", "reward"].shape == (2, 6, 1)


def test_traj_ids_define_trajectories_when_present():
    td = flat_batch([[1.0, 2.0], [3.0, 4.0, 5.0]])
    td["next", "done"].zero_()  # ids alone must suffice...
    td["next", "done"][-1] = True  # ...except that the last one must end to be complete
    td["next", "done"][1] = True
    td_ids = run_srpo(td.clone(), j_ref=0.0)
    td_ref = run_srpo(flat_batch([[1.0, 2.0], [3.0, 4.0, 5.0]]), j_ref=0.0)
    torch.testing.assert_close(td_ids["srpo_weight"], td_ref["srpo_weight"])


def test_incomplete_trajectories_left_unshaped_and_tracked_across_batches():
    score = SelfReflectionScore(reference_stub(0.0, 1.0), gamma=GAMMA)
    credit = RankCreditAssignment(lam=1.0)
    # batch 1: row 0 = complete traj (2 steps) + open traj (2 steps); row 1 = open traj (4 steps)
    rewards = torch.tensor([[1.0, 1.0, 5.0, 5.0], [2.0, 2.0, 2.0, 2.0]]).unsqueeze(-1)
    done = torch.tensor([[0, 1, 0, 0], [0, 0, 0, 0]]).bool().unsqueeze(-1)
    td = credit(score(TensorDict({"next": {"reward": rewards, "done": done}}, [2, 4])))
    valid = td["srpo_valid"].squeeze(-1)
    assert valid.tolist() == [[True, True, False, False], [False] * 4]
    assert (td["srpo_weight"][~td["srpo_valid"]] == 0).all()
    assert torch.equal(td["next", "shaped_reward"][~td["srpo_valid"]], rewards[~td["srpo_valid"]])
    assert score.last_returns.numel() == 1
    # batch 2: both rows first finish the trajectory begun in batch 1, then run a complete one
    done2 = torch.tensor([[1, 0, 0, 1], [0, 1, 0, 1]]).bool().unsqueeze(-1)
    td2 = credit(score(TensorDict({"next": {"reward": rewards.clone(), "done": done2}}, [2, 4])))
    assert td2["srpo_valid"].squeeze(-1).tolist() == [
        [False, True, True, True],
        [False, False, True, True],
    ]


def test_incomplete_tracking_by_traj_id():
    score = SelfReflectionScore(reference_stub(), gamma=GAMMA)
    td1 = flat_batch([[1.0], [2.0, 3.0]])
    td1["next", "done"][-1] = False  # traj 1 continues in the next batch
    score(td1)
    td2 = flat_batch([[4.0], [5.0]], first_id=1)  # traj 1 ends here, traj 2 is whole
    td2 = score(td2)
    assert td2["srpo_valid"].squeeze(-1).tolist() == [False, True]


# ----------------------------------------------------------------------------- integration points
def test_inside_compose_and_replay_buffer_write_time():
    trajs = [[1.0, 2.0, 0.0], [3.0], [0.0, 0.0]]
    expected = run_srpo(flat_batch(trajs), j_ref=1.0)
    chain = Compose(
        SelfReflectionScore(reference_stub(1.0, 1.0), gamma=GAMMA), RankCreditAssignment(lam=1.0)
    )
    torch.testing.assert_close(chain(flat_batch(trajs))["srpo_weight"], expected["srpo_weight"])

    # Reward2GoTransform's direction: the write pass (inverse) shapes; torchrl runs the inverse
    # passes of a buffer's transforms last to first, so the credit is appended before the score
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=6)
    rb.append_transform(RankCreditAssignment(lam=1.0))
    rb.append_transform(SelfReflectionScore(reference_stub(1.0, 1.0), gamma=GAMMA))
    rb.extend(flat_batch(trajs))
    stored = rb[:]
    torch.testing.assert_close(stored["next", "shaped_reward"], expected["next", "shaped_reward"])
    sample = rb.sample()  # sampling must not recompute on a shuffled minibatch: the stored values come back
    weights = stored["srpo_weight"].squeeze(-1).tolist()
    assert all(round(w, 5) in {round(x, 5) for x in weights} for w in sample["srpo_weight"].squeeze(-1).tolist())


def test_a_replay_buffer_refuses_them_inverted():
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=6)
    rb.append_transform(SelfReflectionScore(reference_stub(1.0, 1.0), gamma=GAMMA), invert=True)
    with pytest.raises(ValueError, match="without invert"):
        rb.extend(flat_batch([[1.0, 2.0]]))


@pytest.mark.parametrize("make", [
    lambda: SelfReflectionScore(reference_stub(), gamma=0.9),
    lambda: RankCreditAssignment(lam=1.0),
    lambda: Compose(RankCreditAssignment(lam=1.0)),
])
def test_refuses_env(make):
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(GymEnv("Pendulum-v1"), make())


# ----------------------------------------------------------------------------- bad input
def test_nonfinite_reward_names_key():
    td = flat_batch([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="reward"):
        run_srpo(td)
    td = flat_batch([[1.0, float("inf")]])
    with pytest.raises(ValueError, match="non-finite"):
        run_srpo(td)


def test_missing_keys_named():
    td = flat_batch([[1.0]])
    del td["next", "reward"]
    with pytest.raises(KeyError, match="reward"):
        run_srpo(td)
    td = flat_batch([[1.0]])
    with pytest.raises(KeyError, match="srpo_score"):
        RankCreditAssignment(lam=1.0)(td)
    td = flat_batch([[1.0, 2.0]])
    with pytest.raises(KeyError, match="advantage"):
        run_srpo(td, proxy="advantage")


def test_no_time_dim_and_no_boundaries():
    td = TensorDict({"next": {"reward": torch.ones(1), "done": torch.ones(1, dtype=torch.bool)}}, [])
    with pytest.raises(ValueError, match="time dimension"):
        run_srpo(td)
    td = TensorDict({"next": {"reward": torch.ones(4, 1)}}, [4])
    with pytest.raises(ValueError, match="trajectory boundaries"):
        run_srpo(td)


@pytest.mark.parametrize("kwargs, match", [
    (dict(lam=-0.1), "lam"),
    (dict(lam=1.0, power=0.0), "power"),
    (dict(lam=1.0, proxy="value"), "proxy"),
    (dict(lam=1.0, credit="greedy"), "credit"),
    (dict(lam=1.0, proxy="return_to_go"), "gamma"),
    (dict(lam=1.0, max_shaping=-1.0), "max_shaping"),
])
def test_credit_construction_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RankCreditAssignment(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(gamma=0.9, g_max=-1.0), "g_max"),
    (dict(gamma=0.9, g_max=0.0), "g_max"),
    (dict(gamma=1.5), "gamma"),
    (dict(gamma=0.9, eps=0.0), "eps"),
])
def test_score_construction_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SelfReflectionScore(reference_stub(), **kwargs)
    with pytest.raises(TypeError, match="j_ref"):
        SelfReflectionScore(object(), gamma=0.9)


def test_padded_layout_matches_cat_layout():
    trajs = [[1.0, 2.0, 0.0], [3.0], [0.0, -1.0]]
    td_cat = run_srpo(flat_batch(trajs), j_ref=1.0)
    T = max(map(len, trajs))
    rewards = torch.zeros(3, T, 1)
    done = torch.zeros(3, T, 1, dtype=torch.bool)
    mask = torch.zeros(3, T, dtype=torch.bool)
    for i, t in enumerate(trajs):
        rewards[i, : len(t), 0] = torch.tensor(t)
        done[i, len(t) - 1] = True
        mask[i, : len(t)] = True
    ids = torch.arange(3).unsqueeze(-1).expand(3, T)
    td_pad = TensorDict(
        {"next": {"reward": rewards, "done": done}, "collector": {"traj_ids": ids, "mask": mask}}, [3, T]
    )
    td_pad = run_srpo(td_pad, j_ref=1.0)
    for key in ("srpo_weight", "srpo_score", ("next", "shaped_reward")):
        torch.testing.assert_close(td_pad[key][mask], td_cat[key])
    assert (td_pad["srpo_weight"][~mask] == 0).all()
    assert not td_pad["srpo_valid"][~mask].any()


@settings(max_examples=60, deadline=None)
@given(
    trajs=st.lists(
        st.lists(st.floats(-1e6, 1e6, width=32, allow_subnormal=False) | st.sampled_from([0.0, -0.0]), min_size=1, max_size=10),
        min_size=1,
        max_size=6,
    )
)
def test_average_ranks_on_arbitrary_floats(trajs):
    td = flat_batch(trajs)
    segments = segment_batch(td)
    rewards = td["next", "reward"].reshape(-1)
    expected = torch.tensor([k for t in trajs for k in reference_ranks([float(np.float32(x)) for x in t])])
    torch.testing.assert_close(average_ranks(rewards, segments), expected)
    torch.testing.assert_close(average_ranks(rewards.double(), segments), expected.double())


def test_is_init_flag_decides_where_trajectories_start():
    score = SelfReflectionScore(reference_stub(), gamma=GAMMA)
    rewards = torch.ones(2, 4, 1)
    done = torch.tensor([[0, 1, 0, 1], [0, 0, 0, 1]]).bool().unsqueeze(-1)
    is_init = torch.tensor([[1, 0, 1, 0], [0, 0, 0, 0]]).bool().unsqueeze(-1)  # row 1 continues
    td = TensorDict({"is_init": is_init, "next": {"reward": rewards, "done": done}}, [2, 4])
    for _ in range(2):  # no memory involved: the same answer every time
        assert score(td.clone())["srpo_valid"].squeeze(-1).tolist() == [[True] * 4, [False] * 4]


def test_segmentation_cache_sees_in_place_and_replaced_inputs():
    td = flat_batch([[1.0, 2.0, 3.0, 4.0]])
    del td["collector"]
    assert segment_batch(td).lengths.tolist() == [4]
    assert segment_batch(td) is segment_batch(td)  # reused while the inputs are unchanged
    td["next", "done"][1] = True  # in place
    assert segment_batch(td).lengths.tolist() == [2, 2]
    done = torch.zeros(4, 1, dtype=torch.bool)
    done[[0, 3]] = True
    td["next", "done"] = done  # replaced
    assert segment_batch(td).lengths.tolist() == [1, 3]


def test_lam_in_units_of_sigma():
    trajs = [[1.0, 2.0, 0.0], [3.0, -1.0]]
    ref = reference_stub(j_ref=0.5, sigma=4.0)
    td = SelfReflectionScore(ref, gamma=GAMMA)(flat_batch(trajs))
    absolute = RankCreditAssignment(lam=8.0)(td.clone())
    relative = RankCreditAssignment(lam=2.0, lam_scale=ref)(td.clone())  # 2 sigma_J = 8 reward units
    torch.testing.assert_close(relative["next", "shaped_reward"], absolute["next", "shaped_reward"])
    ref.sigma_j = 1.0  # read at call time: sigma_J is held fixed within an iteration, not forever
    again = RankCreditAssignment(lam=2.0, lam_scale=ref)(td.clone())
    torch.testing.assert_close(
        again["next", "shaped_reward"] - again["next", "reward"],
        (relative["next", "shaped_reward"] - relative["next", "reward"]) / 4,
    )
    with pytest.raises(TypeError, match="sigma_j"):
        RankCreditAssignment(lam=1.0, lam_scale=object())


# ----------------------------------------------------------------------------- advantage-relative clip
def _shaping(td):
    return (td["next", "shaped_reward"] - td["next", "reward"]).squeeze(-1)


def test_advantage_relative_clip_binds_at_c_times_running_abs_advantage():
    scored = SelfReflectionScore(reference_stub(j_ref=-100.0), gamma=GAMMA)(flat_batch([[0.0, 1.0, 2.0, 3.0], [5.0, 4.0]]))
    unclipped = _shaping(RankCreditAssignment(lam=1.0)(scored.clone()))  # g = 2: lam g w = 2 w
    credit = RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=0.5)
    credit.observe_advantage(torch.tensor([0.6, -0.6, 0.3, -0.3]))  # mean |A| = 0.45: bound 0.225
    clipped = _shaping(credit(scored.clone()))
    bound = 0.5 * 0.45
    binds = unclipped > bound
    assert binds.any() and (~binds).any()  # the case exercises both sides of the bound
    torch.testing.assert_close(clipped[binds], torch.full_like(clipped[binds], bound))
    torch.testing.assert_close(clipped[~binds], unclipped[~binds])
    # negative scores are clipped from below, symmetrically
    scored_neg = SelfReflectionScore(reference_stub(j_ref=100.0), gamma=GAMMA)(flat_batch([[0.0, 1.0, 2.0, 3.0]]))
    negative = _shaping(credit(scored_neg))
    assert negative.min() == pytest.approx(-bound) and (negative < 0).all()


def test_advantage_relative_clip_statistics_update():
    credit = RankCreditAssignment(lam=50.0, max_shaping_advantage_multiple=1.0, advantage_scale_beta=0.9)
    assert credit.shaping_bound_scale is None
    rewards = [0.0, 1.0, 2.0, 5.0]
    td = SelfReflectionScore(reference_stub(j_ref=-100.0), gamma=GAMMA)(flat_batch([rewards]))
    # No advantage yet: the running per-step reward scale, mean |r - mean r| = 1.5, bounds the shaping.
    out = _shaping(credit(td.clone()))
    assert float(credit.reward_scale) == pytest.approx(1.5) and int(credit.advantage_scale_count) == 0
    assert out.max() == pytest.approx(1.5)
    credit(td.clone())  # same batch again: EMA of equal values stays put, the count moves
    assert float(credit.reward_scale) == pytest.approx(1.5) and int(credit.reward_scale_count) == 2
    # A batch carrying the advantage feeds the running |A|, which then takes over from the reward scale.
    with_adv = td.clone()
    with_adv["advantage"] = torch.tensor([[2.0], [-2.0], [2.0], [-2.0]])
    out = _shaping(credit(with_adv))
    assert float(credit.advantage_scale) == pytest.approx(2.0) and out.max() == pytest.approx(2.0)
    credit.observe_advantage(TensorDict({"advantage": torch.full((3, 1), 4.0)}, [3]))  # EMA: 0.9 * 2 + 0.1 * 4
    assert float(credit.advantage_scale) == pytest.approx(2.2) and int(credit.advantage_scale_count) == 2
    assert _shaping(credit(td.clone())).max() == pytest.approx(2.2)
    # Off by default: no statistic is kept and nothing is clipped.
    plain = RankCreditAssignment(lam=50.0)
    assert _shaping(plain(td.clone())).max() > 10 and int(plain.reward_scale_count) == 0


def test_advantage_relative_clip_state_round_trips():
    from torchrl_srpo.training import builders
    from torchrl_srpo.training.config import PPOTrainConfig, load_config, to_dataclass

    cfg = load_config(PPOTrainConfig, overrides=["srpo.lam=50", "srpo.max_shaping_advantage_multiple=0.25"])
    actor = torch.nn.Linear(1, 1)
    shaping = to_dataclass(cfg.srpo).build(actor, GAMMA)
    assert shaping.credit.max_shaping_advantage_multiple == 0.25
    shaping.reference.observe(torch.tensor([-100.0, -90.0]))
    batch = flat_batch([[0.0, 1.0, 2.0, 5.0], [1.0, 1.5]])
    shaping(batch.clone())
    shaping.credit.observe_advantage(torch.tensor([3.0, -1.0]))
    restored = to_dataclass(cfg.srpo).build(actor, GAMMA)
    restored.load_state_dict(shaping.state_dict())
    for name in ("advantage_scale", "advantage_scale_count", "reward_scale", "reward_scale_count"):
        assert torch.equal(getattr(restored.credit, name), getattr(shaping.credit, name)), name
    torch.testing.assert_close(restored(batch.clone())["next", "shaped_reward"],
                               shaping(batch.clone())["next", "shaped_reward"])


@pytest.mark.parametrize("override, key", [
    ("srpo.max_shaping_advantage_multiple=0", "srpo.max_shaping_advantage_multiple"),
    ("srpo.max_shaping_advantage_multiple=-2", "srpo.max_shaping_advantage_multiple"),
    ("srpo.advantage_scale_beta=1.0", "srpo.advantage_scale_beta"),
    ("srpo.max_shaping_advantage_multiple=large", "srpo.max_shaping_advantage_multiple"),
])
def test_advantage_relative_clip_config_errors_name_the_key(override, key):
    from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(PPOTrainConfig, overrides=[override])
