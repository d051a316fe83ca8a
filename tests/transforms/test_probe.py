"""Off-policy SRPO scored by on-policy probes: ProbeScoreShaping, OnPolicyProbes, the SAC recipe option."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv

from recipe_helpers import ROOT, TINY_COMMON, read_rows
from test_transforms import flat_batch

from torchrl_srpo.recipes import sac_srpo
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo import ACCEnv, ProbeScoreShaping, RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, SACTrainConfig, load_config
from torchrl_srpo.training.probes import OnPolicyProbes
from torchrl_srpo.training.run import read_checkpoint

TINY = TINY_COMMON + ["sac.batch_size=64", "sac.utd_ratio=0.05", "sac.warmup_frames=200", "sac.hidden_sizes=[32,32]"]
PROBE = ["srpo.probe_episodes=2", "srpo.update_interval=2"]


def stub(j_ref=0.0, sigma=1.0):
    return SimpleNamespace(j_ref=j_ref, sigma_j=sigma)


def buffer_with(shaping, data, size=100):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=8)
    rb.append_transform(shaping)
    rb.extend(data)
    return rb


TRAJS = [[0.0, 2.0, 1.0, 1.0], [3.0, -1.0], [5.0]]


def test_write_time_weights_are_the_rank_weights_of_both_signs():
    rb = buffer_with(ProbeScoreShaping(lam=1.0, power=2.0), flat_batch(TRAJS))
    stored = rb[:]
    for sign in (1.0, -1.0):
        scored = flat_batch(TRAJS)
        scored["srpo_score"] = torch.full_like(scored["next", "reward"], sign)
        expected = RankCreditAssignment(lam=1.0, power=2.0)(scored)["srpo_weight"]
        key = "srpo_weight_pos" if sign > 0 else "srpo_weight_neg"
        torch.testing.assert_close(stored[key], expected)
    assert torch.equal(stored["next", "reward"], flat_batch(TRAJS)["next", "reward"])  # never rewritten


@pytest.mark.parametrize("probe_return, expected_sign", [(10.0, 1.0), (-10.0, -1.0)])
def test_sampled_data_is_shaped_with_the_latest_probe_score(probe_return, expected_sign):
    shaping = ProbeScoreShaping(lam=0.5)
    rb = buffer_with(shaping, flat_batch(TRAJS))
    before = rb[:]
    torch.testing.assert_close(before["next", "shaped_reward"], before["next", "reward"])  # no probe yet: g = 0
    # Probe: two trajectories of unequal length, scores clip(G - 0, +-2) = +-2 and +-1: the mean
    # over *trajectories* is +-1.5 (a per-step mean would weight the long one 3:1).
    probe = SelfReflectionScore(stub(), gamma=1.0)(flat_batch([[probe_return, 0.0, 0.0], [expected_sign * 1.0]]))
    shaping.observe_probe(probe)
    g = 1.5 * expected_sign
    assert float(shaping.probe_score) == pytest.approx(g) and int(shaping.num_probes) == 1
    after = rb[:]
    weights = before["srpo_weight_pos" if g > 0 else "srpo_weight_neg"]
    torch.testing.assert_close(after["next", "shaped_reward"], after["next", "reward"] + 0.5 * g * weights)
    sample = rb.sample()  # minibatches too, at sample time, from the stored weights
    torch.testing.assert_close(sample["next", "shaped_reward"], sample["next", "reward"] + 0.5 * g * sample[
        "srpo_weight_pos" if g > 0 else "srpo_weight_neg"])
    # A later probe replaces the score for everything already stored.
    shaping.observe_probe(SelfReflectionScore(stub(), gamma=1.0)(flat_batch([[0.25]])))
    torch.testing.assert_close(rb[:]["next", "shaped_reward"], after["next", "reward"] + 0.5 * 0.25 * before["srpo_weight_pos"])


def test_cut_trajectories_stay_unshaped_and_probe_without_complete_trajectory_keeps_score():
    data = flat_batch(TRAJS)
    data["next", "done"][-1] = False  # the last trajectory was cut by the batch end
    shaping = ProbeScoreShaping(lam=1.0)
    rb = buffer_with(shaping, data)
    shaping.probe_score.fill_(2.0)
    stored = rb[:]
    assert (stored["srpo_weight_pos"][-1] == 0) and (stored["srpo_weight_neg"][-1] == 0)
    assert stored["next", "shaped_reward"][-1] == stored["next", "reward"][-1]
    assert (stored["next", "shaped_reward"][:-1] != stored["next", "reward"][:-1]).any()
    cut_probe = flat_batch([[1.0, 2.0]])
    cut_probe["next", "done"][:] = False
    shaping.observe_probe(SelfReflectionScore(stub(), gamma=1.0)(cut_probe))
    assert float(shaping.probe_score) == 2.0 and int(shaping.num_probes) == 0


def test_probe_score_round_trips_with_the_replay_buffer():
    shaping = ProbeScoreShaping(lam=1.0)
    rb = buffer_with(shaping, flat_batch(TRAJS))
    shaping.observe_probe(SelfReflectionScore(stub(), gamma=1.0)(flat_batch([[-0.7]])))
    restored_shaping = ProbeScoreShaping(lam=1.0)
    restored = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    restored.append_transform(restored_shaping)
    restored.load_state_dict(rb.state_dict())
    assert float(restored_shaping.probe_score) == pytest.approx(-0.7)
    torch.testing.assert_close(restored[:]["next", "shaped_reward"], rb[:]["next", "shaped_reward"])


def test_probe_shaping_construction_errors_and_env_refusal():
    with pytest.raises(ValueError, match="proxy"):
        ProbeScoreShaping(lam=1.0, proxy="advantage")
    with pytest.raises(ValueError, match="lam"):
        ProbeScoreShaping(lam=-1.0)
    with pytest.raises(ValueError, match="cannot be appended to an environment"):
        TransformedEnv(ACCEnv(batch_size=2, seed=0), ProbeScoreShaping(lam=1.0))


def test_probe_schedule_and_budget():
    env = SimpleNamespace(batch_size=torch.Size([4]))
    probes = OnPolicyProbes(env, None, None, episodes=6, steps=10, interval=3)
    assert probes.frames_per_probe == 80  # 6 episodes -> 2 rollouts of 4 sub-envs
    assert [probes.due_after(i, 7) for i in range(7)] == [False, False, True, False, False, True, False]
    assert probes.num_probes(7) == 3  # before training, after iterations 2 and 5
    # 100 frames per batch: 7 iterations = 700 + 3 x 80 = 940 >= 900 > 6 iterations = 600 + 2 x 80
    assert probes.planned_iterations(900, 100) == 7


def test_sac_recipe_with_probes_counts_their_frames(tmp_path):
    summary = sac_srpo.main(TINY + PROBE + ["collector.total_frames=1500", f"run.root={tmp_path}", "run.name=probe"])
    rows = read_rows(tmp_path / "probe")
    probe_frames = [int(r["probe_frames"]) for r in rows]
    # 4 envs x 50 steps = 200 per batch, a probe = 2 x 50 = 100: before training (iteration 1),
    # then after every second iteration (2, 4) but the last (6); 6 iterations: 1200 + 300 frames.
    assert probe_frames == [100, 100, 0, 100, 0, 0]
    assert [int(r["frames"]) for r in rows] == [300, 600, 800, 1100, 1300, 1500] and summary["frames"] == 1500
    assert float(rows[0]["probe_score"]) == pytest.approx(0.0, abs=1e-5)  # pi_0 against its own J_ref
    assert any(float(r["probe_score"]) != 0 for r in rows[2:])  # a later probe scores the new policy
    assert all(float(r["srpo_shaping_abs"]) == 0 for r in rows[:2])
    checkpoint = read_checkpoint(tmp_path / "probe" / "checkpoint.pt")
    transforms = checkpoint["state"]["replay_buffer"]["_transforms"]
    assert any(key.endswith("probe_score") for key in transforms)  # saved with the buffer


def test_sac_recipe_with_probes_resumes_exactly(tmp_path):
    straight = TINY + PROBE + [f"run.root={tmp_path}", "run.name=straight", "collector.total_frames=1000"]
    sac_srpo.main(straight)
    sac_srpo.main(TINY + PROBE + [f"run.root={tmp_path}", "run.name=split", "collector.total_frames=600"])
    sac_srpo.main([f"resume={tmp_path / 'split'}", "collector.total_frames=1000"])
    a, b = read_rows(tmp_path / "straight"), read_rows(tmp_path / "split")
    assert len(a) == len(b) >= 3
    for row_a, row_b in zip(a, b):
        row_a.pop("update_s"), row_b.pop("update_s")
        assert row_a == row_b


@pytest.mark.parametrize("schema, override, key", [
    (SACTrainConfig, "srpo.probe_episodes=-1", "srpo.probe_episodes"),
    (SACTrainConfig, "srpo.probe_interval=0", "srpo.probe_interval"),
    (PPOTrainConfig, "srpo.probe_episodes=4", "srpo.probe_episodes"),
    (SACTrainConfig, "srpo.proxy=advantage", "srpo.proxy"),
    (SACTrainConfig, "srpo.max_shaping_advantage_multiple=1", "srpo.max_shaping_advantage_multiple"),
])
def test_probe_config_errors_name_the_key(schema, override, key):
    overrides = [override] if schema is PPOTrainConfig or "probe_episodes" in override else [override, *PROBE]
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(schema, CONFIGS_DIR / ("sac_srpo.yaml" if schema is SACTrainConfig else "ppo_srpo.yaml"),
                    overrides)


def test_observe_probe_reads_configured_keys():
    shaping = ProbeScoreShaping(lam=1.0, probe_keys=["my_score", "my_valid"])
    probe = TensorDict({"next": {"done": torch.tensor([[True]])}, "my_score": torch.tensor([[0.4]]),
                        "my_valid": torch.tensor([[True]])}, [1])
    shaping.observe_probe(probe)
    assert float(shaping.probe_score) == pytest.approx(0.4)


def test_lam_in_units_of_sigma_at_sample_time():
    reference = stub(sigma=4.0)
    relative = ProbeScoreShaping(lam=0.5, lam_scale=reference)
    absolute = ProbeScoreShaping(lam=2.0)
    for shaping in (relative, absolute):
        shaping.probe_score.fill_(-1.0)
    a, b = buffer_with(relative, flat_batch(TRAJS)), buffer_with(absolute, flat_batch(TRAJS))
    torch.testing.assert_close(a[:]["next", "shaped_reward"], b[:]["next", "shaped_reward"])
    reference.sigma_j = 2.0  # read when sampled
    torch.testing.assert_close(a[:]["next", "shaped_reward"] - a[:]["next", "reward"],
                               (b[:]["next", "shaped_reward"] - b[:]["next", "reward"]) / 2)
