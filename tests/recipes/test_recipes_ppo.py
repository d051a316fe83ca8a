"""The PPO / PPO+SRPO recipes: smoke runs, config errors, resume determinism, SIGKILL safety."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from recipe_helpers import ROOT, RUN_FILES, TINY_COMMON, read_rows, train_straight_and_split

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config
from torchrl_srpo.training.run import read_checkpoint

TINY = TINY_COMMON + [
    "ppo.minibatch_size=100",
    "ppo.epochs=2",
]


def test_ppo_srpo_smoke(tmp_path):
    summary = ppo_srpo.main(TINY + ["collector.total_frames=600", f"run.root={tmp_path}", "run.name=smoke"])
    run_dir = tmp_path / "smoke"
    for name in RUN_FILES:
        assert (run_dir / name).is_file(), name
    rows = read_rows(run_dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert all(float(r["srpo_shaping_abs"]) > 0 for r in rows)  # the shaping was applied
    saved = json.loads((run_dir / "summary.json").read_text())
    assert saved["frames"] == 600 and saved["method"] == "PPO+SRPO"  # ACC's default: the paper's lambda
    # the summary states SRPO's strength and what it measured: mean |lambda g w| over mean |A|
    shaping = sum(float(r["srpo_shaping_abs"]) for r in rows) / sum(float(r["advantage_abs"]) for r in rows)
    assert saved["srpo"]["lam"] == 1.0 and saved["srpo"]["lam_units"] == "reward"
    assert saved["srpo"]["shaping_scale"] == pytest.approx(shaping)
    assert "normalized" in summary["final_eval"]
    checkpoint = read_checkpoint(run_dir / "checkpoint.pt")
    assert set(checkpoint["state"]) == {"actor", "critic", "optimizer", "srpo"}


def test_ppo_baseline_has_no_shaping(tmp_path):
    summary = ppo_srpo.main(
        TINY + ["collector.total_frames=200", f"run.root={tmp_path}", "run.name=ppo", "recipe=ppo"])
    assert summary["method"] == "PPO" and "srpo" not in summary
    rows = read_rows(tmp_path / "ppo")
    assert "srpo_shaping_abs" not in rows[0]


@pytest.mark.parametrize(
    "override, key",
    [
        ("srpo.lamda=1.0", "srpo.lamda"),
        ("srpo.lam=abc", "srpo.lam"),
        ("srpo.lam=-0.5", "srpo.lam"),
        ("collector.total_frames=-10", "collector.total_frames"),
        ("env.acc.friction=0", "friction"),
        ("env.name=carla", "env.name"),
        ("ppo.epochs=0", "ppo.epochs"),
    ],
)
def test_config_errors_name_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        ppo_srpo.main([override, f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())  # nothing was created


def test_tensorboard_logger_needs_its_package(tmp_path):
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        with pytest.raises(ConfigError, match="run.logger.*tensorboard package"):
            ppo_srpo.main(["run.logger=tensorboard", f"run.root={tmp_path}"])
        assert not any(tmp_path.iterdir())
    else:
        cfg = load_config(PPOTrainConfig, overrides=["run.logger=tensorboard"])
        assert cfg.run.logger == "tensorboard"


def test_bad_yaml_file_is_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("srpo:\n  lam: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(PPOTrainConfig, bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(PPOTrainConfig, tmp_path / "missing.yaml")


def test_print_config_does_nothing_else(tmp_path, capsys):
    assert ppo_srpo.main(["print_config=true", "srpo.lam=0.25", f"run.root={tmp_path}"]) is None
    assert "lam: 0.25" in capsys.readouterr().out
    assert not any(tmp_path.iterdir())


def test_resume_is_deterministic(tmp_path):
    a, b = train_straight_and_split(ppo_srpo.main, TINY, tmp_path, frames=2000)
    assert len(a) == len(b) == 10 and a == b
    with pytest.raises(ConfigError, match="already holds a run"):
        ppo_srpo.main(TINY + [f"run.root={tmp_path}", "run.name=straight", "collector.total_frames=2000"])


def test_resume_errors(tmp_path):
    with pytest.raises(ConfigError, match="not a run directory"):
        ppo_srpo.main([f"resume={tmp_path / 'nowhere'}"])


@pytest.mark.slow
def test_sigkill_loses_at_most_one_interval(tmp_path):
    args = [a for a in TINY if not a.startswith("run.checkpoint_interval")] + [
        "run.checkpoint_interval=3",
        "collector.total_frames=200000",
        f"run.root={tmp_path}",
        "run.name=killed",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir = tmp_path / "killed"
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if (run_dir / "metrics.csv").is_file() and len(read_rows(run_dir)) >= 8:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the run did not get going")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    logged = len(read_rows(run_dir))
    saved_iteration = read_checkpoint(run_dir / "checkpoint.pt")["run_state"]["iteration"]
    assert logged - saved_iteration <= 3  # at most one checkpoint interval lost
    frames_per_iteration = 4 * 50
    ppo_srpo.main([f"resume={run_dir}", f"collector.total_frames={(saved_iteration + 2) * frames_per_iteration}"])
    rows = read_rows(run_dir)
    assert [int(r["iteration"]) for r in rows] == list(range(1, saved_iteration + 3))


@pytest.mark.parametrize("backend, num_envs", [("highway_env", 1), ("batched", 4)])
def test_ppo_srpo_on_highway_smoke(tmp_path, backend, num_envs):
    summary = ppo_srpo.main([
        "env.name=highway", f"env.num_envs={num_envs}", "env.highway.duration=5",
        f"env.highway.backend={backend}", f"collector.total_frames={5 * num_envs}",
        "eval.episodes=1", "run.progress=false", f"run.root={tmp_path}", "run.name=highway",
    ])
    assert summary["env"] == "highway" and summary["frames"] == 5 * num_envs
    trained_on = "batched highway-v0 simulator" if backend == "batched" else "highway-env (evaluated"
    assert trained_on in summary["simulator"] and "evaluated on highway-env" in summary["simulator"]
    assert set(summary["final_eval"]) == {"nominal", "adversarial"}
    for metrics in summary["final_eval"].values():
        assert metrics["episodes"] == 1 and metrics["distance_violation_mean"] >= 0


def test_advantage_relative_clip_in_the_recipe(tmp_path):
    ppo_srpo.main(TINY + ["collector.total_frames=400", "srpo.lam=100", "srpo.max_shaping_advantage_multiple=0.05",
                          f"run.root={tmp_path}", "run.name=clip"])
    state = read_checkpoint(tmp_path / "clip" / "checkpoint.pt")["state"]["srpo"]
    credit = {key.rsplit(".", 1)[-1]: value for key, value in state.items() if key.startswith("credit.")}
    assert int(credit["advantage_scale_count"]) == 2 and float(credit["advantage_scale"]) > 0  # fed after GAE
    rows = read_rows(tmp_path / "clip")
    # batch 2 is clipped to 0.05 x |A| of batch 1, which is <= (running |A| after batch 2) / 0.9
    assert 0 < float(rows[1]["srpo_shaping_abs"]) <= 0.05 * float(credit["advantage_scale"]) / 0.9 + 1e-6


def test_advantage_proxy_ranks_by_the_env_reward_advantage(tmp_path):
    """srpo.proxy=advantage: GAE of the env reward runs before the shaping (it would otherwise find no advantage)."""
    summary = ppo_srpo.main(["srpo.proxy=advantage", "env.num_envs=4", "env.acc.horizon=50",
                             "collector.total_frames=400", "eval.episodes=4", "eval.oracle_episodes=0",
                             "run.progress=false", f"run.root={tmp_path}", "run.name=advantage"])
    assert summary["frames"] == 400
    rows = read_rows(tmp_path / "advantage")
    assert all(float(r["srpo_shaping_abs"]) > 0 for r in rows)
    state = read_checkpoint(tmp_path / "advantage" / "checkpoint.pt")["state"]
    assert not any("value" in key or "estimator" in key for key in state["srpo"])  # the critic is saved once
    assert any(v.dim() == 2 for v in state["critic"].values())


def test_advantage_estimate_loads_a_state_that_still_holds_the_critic():
    from torch import nn
    from torchrl.modules import ValueOperator
    from torchrl.objectives.value import GAE

    from torchrl_srpo.transforms import AdvantageEstimate

    critic = ValueOperator(nn.Linear(3, 1), in_keys=["observation"])
    estimate = AdvantageEstimate(GAE(gamma=0.99, lmbda=0.95, value_network=critic))
    old_format = {f"estimator.value_network.module.{k}": v for k, v in critic.module.state_dict().items()}
    assert estimate.load_state_dict(old_format) is not None and estimate.state_dict() == {}


def test_sac_refuses_the_advantage_proxy():
    from torchrl_srpo.training.config import ConfigError, SACTrainConfig, load_config

    with pytest.raises(ConfigError, match="srpo.proxy.*SAC does not estimate"):
        load_config(SACTrainConfig, CONFIGS_DIR / "sac_srpo.yaml", ["srpo.proxy=advantage"])


def test_an_annealed_lambda_decays_to_zero_over_the_budget(tmp_path):
    summary = ppo_srpo.main(TINY + ["collector.total_frames=800", "srpo.lam=10", "srpo.lam_units=sigma",
                                    "srpo.lam_schedule=linear", f"run.root={tmp_path}", "run.name=annealed"])
    assert summary["method"] == "PPO+SRPO (lambda=10 sigma_J, linear decay)"
    lams = [float(row["srpo_lam"]) for row in read_rows(tmp_path / "annealed")]
    frames = [int(row["frames"]) for row in read_rows(tmp_path / "annealed")]
    # batch i is shaped with lam x (1 - frames before it / budget)
    assert lams == pytest.approx([10 * (1 - before / 800) for before in [0, *frames[:-1]]])
    assert lams[0] == 10 and lams[-1] < lams[0]


def test_a_bad_lambda_schedule_is_named(tmp_path):
    with pytest.raises(ConfigError, match="srpo.lam_schedule"):
        ppo_srpo.main(TINY + ["srpo.lam_schedule=step", f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())
