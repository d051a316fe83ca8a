"""The SAC / SAC+SRPO recipes: smoke runs, write-time SRPO shaping, resume determinism, config errors."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from recipe_helpers import ROOT, RUN_FILES, TINY_COMMON, read_rows, train_straight_and_split

from torchrl_srpo.recipes import sac_srpo
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo.training import builders
from torchrl_srpo.training.config import ConfigError, SACTrainConfig, load_config, to_dataclass
from torchrl_srpo.training.run import read_checkpoint

TINY = TINY_COMMON + [
    "sac.batch_size=64",
    "sac.utd_ratio=0.05",
    "sac.warmup_frames=200",
    "sac.hidden_sizes=[32,32]",
]


def test_sac_srpo_smoke(tmp_path):
    summary = sac_srpo.main(TINY + ["collector.total_frames=600", f"run.root={tmp_path}", "run.name=smoke"])
    run_dir = tmp_path / "smoke"
    for name in RUN_FILES:
        assert (run_dir / name).is_file(), name
    rows = read_rows(run_dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert [int(r["gradient_steps"]) for r in rows] == [10, 10, 10]  # 0.05 x 200 frames, warm after batch 1
    assert all(float(r["srpo_shaping_abs"]) > 0 for r in rows)  # the shaping was applied
    assert all(float(r["loss_qvalue"]) == float(r["loss_qvalue"]) for r in rows)  # logged, not NaN
    saved = json.loads((run_dir / "summary.json").read_text())
    assert saved["frames"] == 600 and saved["method"] == "SAC+SRPO"
    assert "normalized" in summary["final_eval"]
    checkpoint = read_checkpoint(run_dir / "checkpoint.pt")
    assert set(checkpoint["state"]) == {"actor", "loss", "optimizer", "replay_buffer"}
    srpo_state = checkpoint["state"]["replay_buffer"]["_transforms"]  # SRPO lives in the buffer, saved with it
    assert bool(srpo_state["transforms.0.reference._initialized"]) and "transforms.0.credit.reward_scale" in srpo_state
    assert checkpoint["state"]["replay_buffer"]["_storage"]["_len"] == 600  # the buffer is checkpointed


def test_sac_baseline_has_no_shaping(tmp_path):
    summary = sac_srpo.main(
        TINY + ["collector.total_frames=200", "sac.warmup_frames=0", f"run.root={tmp_path}", "run.name=sac",
                "recipe=sac"])
    assert summary["method"] == "SAC"
    rows = read_rows(tmp_path / "sac")
    assert "srpo_shaping_abs" not in rows[0] and int(rows[0]["gradient_steps"]) == 10


def _tiny_sac_pieces(lam: float):
    cfg = load_config(SACTrainConfig, CONFIGS_DIR / "sac_srpo.yaml", TINY + [f"srpo.lam={lam}"])
    env = builders.make_env(cfg.env, seed=0)
    actor, qvalue = builders.make_sac_actor_critic(env, cfg.sac)
    srpo = to_dataclass(cfg.srpo).build(actor, cfg.sac.gamma)
    reference = srpo.reference
    replay_buffer = builders.make_replay_buffer(cfg.sac, srpo)
    loss = srpo.wire(builders.make_sac_loss(actor, qvalue, cfg.sac))
    collector = builders.make_collector(env, actor, cfg.collector, cfg.env, "cpu")
    return cfg, env, reference, replay_buffer, loss, collector


def test_srpo_shaping_happens_at_buffer_write_time_on_whole_trajectories():
    lam = 0.5
    cfg, env, reference, replay_buffer, loss, collector = _tiny_sac_pieces(lam)
    assert loss.tensor_keys.reward == builders.SHAPED_REWARD_KEY  # SACLoss reads the stored shaped reward
    reference.observe(torch.tensor([-40.0, -20.0]))  # J_ref = -30, sigma_J = 10, held fixed in the write
    j_ref, sigma_j = float(reference.j_ref), float(reference.sigma_j)
    data = next(iter(collector))  # [num_envs, horizon] on-policy batch; a collision makes a cut trajectory
    collector.shutdown()
    replay_buffer.extend(data.reshape(-1))
    stored = replay_buffer[:]
    assert len(replay_buffer) == data.numel()

    reward, shaped = stored["next", "reward"].squeeze(-1), stored["next", "shaped_reward"].squeeze(-1)
    traj_ids = stored["collector", "traj_ids"]
    complete = stored["srpo_valid"].squeeze(-1)
    gamma, g_max = cfg.sac.gamma, cfg.srpo.g_max
    for traj in traj_ids.unique():  # a few trajectories: an independent, readable re-computation
        steps = traj_ids == traj
        if not complete[steps].all():  # cut by the batch end: stored unshaped
            torch.testing.assert_close(shaped[steps], reward[steps])
            continue
        discounts = gamma ** torch.arange(int(steps.sum()), dtype=torch.float64)
        g = max(-g_max, min(g_max, (float((discounts * reward[steps].double()).sum()) - j_ref) / (sigma_j + 1e-8)))
        # lambda g w with sum_u w_u = 1: the whole trajectory's budget is lambda g (Eqs. 4, 9)
        assert float((shaped[steps] - reward[steps]).sum()) == pytest.approx(lam * g, rel=1e-4, abs=1e-5)
    assert complete.any()

    sigma_after_write = float(reference.sigma_j)
    sample = replay_buffer.sample()
    index = sample["index"]
    for key in (("next", "shaped_reward"), "srpo_score", "srpo_weight"):
        torch.testing.assert_close(sample[key], stored[key][index])  # read back, not recomputed
    assert float(reference.sigma_j) == sigma_after_write  # sampling did not feed the reference


def test_resume_is_deterministic(tmp_path):
    a, b = train_straight_and_split(sac_srpo.main, TINY, tmp_path, frames=400)
    assert len(a) == len(b) == 2 and a == b
    assert int(b[1]["gradient_steps"]) > 0  # the resumed iteration trained on the restored buffer


@pytest.mark.parametrize(
    "override, key",
    [
        ("sac.utd_ratio=0", "sac.utd_ratio"),
        ("sac.buffer_size=10", "sac.buffer_size"),
        ("sac.warmup_frames=-1", "sac.warmup_frames"),
        ("sac.warmup_frames=10000000", "sac.warmup_frames"),
        ("sac.tau=1.5", "sac.tau"),
        ("sac.alpha_init=0", "sac.alpha_init"),
        ("sac.max_grad_norm=-1", "sac.max_grad_norm"),
        ("sac.hidden_sizes=[]", "sac.hidden_sizes"),
        ("sac.init_random_frames=5", "sac.init_random_frames"),
        ("sac.batch_size=many", "sac.batch_size"),
        ("num_threads=0", "num_threads"),
    ],
)
def test_config_errors_name_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        sac_srpo.main([override, f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())  # nothing was created
