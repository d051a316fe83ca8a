"""The recipes on gymnasium tasks (env.name=gym): a bad id, learning, exact resume, the MuJoCo path."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from recipe_helpers import ROOT, read_rows, train_straight_and_split, untimed

from torchrl_srpo.modules.encoders import RunningObservationNorm
from torchrl_srpo.recipes import ppo_srpo, rarl, sac_srpo
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, SACTrainConfig, load_config
from torchrl_srpo.training.experiment import Experiment
from torchrl_srpo.training.registry import get_recipe
from torchrl_srpo.training.run import RunInterrupted, read_checkpoint

QUIET = ["run.progress=false", "run.checkpoint_interval=1"]
# InvertedPendulum-v5 (MuJoCo) capped at 200 steps: an untrained policy drops the pole in ~25 steps
PENDULUM = ["env.name=gym", "env.gym.id=InvertedPendulum-v5", "env.gym.max_episode_steps=200", "env.num_envs=2",
            "collector.rollout_steps=512", "eval.episodes=10", "eval.curve_episodes=10", *QUIET]


def test_bad_gym_id_fails_in_one_line_before_a_run_directory(tmp_path):
    command = [sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), "env.name=gym", "env.gym.id=NoSuchEnv-v0",
               f"run.root={tmp_path / 'runs'}"]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 1
    assert result.stdout == ""
    assert result.stderr.strip().splitlines() == [
        "error: config key 'env.gym.id' = 'NoSuchEnv-v0': is not a registered gymnasium environment "
        "(Environment `NoSuchEnv` doesn't exist.)"]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("overrides, match", [
    (["env.gym.id=CartPole-v1"], "env.gym.id.*Discrete.*continuous control"),
    (["env.gym.max_episode_steps=0"], "env.gym.max_episode_steps"),
    (["ppo.lr_schedule=cosine"], r"ppo.lr_schedule.*must be one of \('constant', 'linear'\)"),
    (["ppo.reward_scaling=true", "ppo.reward_clip=0"], "ppo.reward_clip"),
    (["ppo.reward_scaling=true", "srpo.max_shaping_advantage_multiple=2"],
     "srpo.max_shaping_advantage_multiple.*scaled units"),
])
def test_gym_config_errors(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(PPOTrainConfig, overrides=["env.name=gym", *overrides])


def test_rarl_and_sac_running_norm_refuse_gym_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="env.name.*RARL's adversary"):
        rarl.main(["env.name=gym", f"run.root={tmp_path}"])
    with pytest.raises(ConfigError, match="env.observation_encoder.*running_norm is for the PPO recipes"):
        sac_srpo.main(["env.name=gym", "env.observation_encoder=running_norm", f"run.root={tmp_path}"])
    with pytest.raises(ConfigError, match="ppo.reward_scaling.*rarl does not scale rewards"):
        rarl.main(["ppo.reward_scaling=true", f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())


def test_gym_defaults_are_cleanrl_mujoco_ppo():
    spec = get_recipe("ppo_srpo")
    cfg = load_config(spec.schema, spec.defaults_files("gym"), ["env.name=gym"])
    assert (cfg.env.num_envs, cfg.collector.rollout_steps, cfg.ppo.minibatch_size, cfg.ppo.epochs) == (1, 2048, 64, 10)
    assert (cfg.ppo.lr, cfg.ppo.entropy_coef, cfg.ppo.init_log_std, cfg.env.gym.id) == (3e-4, 0.0, 0.0, "Hopper-v5")
    assert (cfg.srpo.enabled, cfg.srpo.lam, cfg.srpo.lam_units) == (True, 1.0, "sigma")
    assert (cfg.ppo.lr_schedule, cfg.ppo.reward_scaling, cfg.ppo.reward_clip) == ("linear", True, 10.0)
    assert (cfg.ppo.init, cfg.ppo.adam_eps, cfg.ppo.critic_loss, cfg.ppo.critic_coef, cfg.ppo.clip_value,
            cfg.ppo.action_distribution) == ("orthogonal", 1e-5, "l2", 0.25, True, "clipped_normal")
    acc = load_config(PPOTrainConfig).ppo
    assert (acc.init, acc.adam_eps, acc.critic_loss, acc.clip_value, acc.action_distribution) == (
        "default", 1e-8, "smooth_l1", False, "tanh_normal")  # what ACC and highway runs trained with
    assert (load_config(PPOTrainConfig).ppo.lr_schedule, load_config(PPOTrainConfig).ppo.reward_scaling) == (
        "constant", False)  # ACC and highway keep theirs
    sac = get_recipe("sac")
    cfg = load_config(SACTrainConfig, sac.defaults_files("gym"), ["env.name=gym"])
    assert (cfg.env.observation_encoder, cfg.sac.batch_size, cfg.sac.utd_ratio, cfg.srpo.enabled) == ("none", 256, 1.0, False)


def test_ppo_learns_inverted_pendulum(tmp_path):
    """A few thousand frames of PPO+SRPO lift the deterministic return on the same ten evaluation episodes.

    Measured at this budget on seeds 0-3: the untrained policy holds the pole 23-25 steps, the
    trained one 2.5x-3.7x as long on the final evaluation (2.6x-3.8x on the curve's episodes). The
    assertion asks for 1.5x on both, which a policy that did not learn (about 1x) fails.
    """
    summary = ppo_srpo.main(PENDULUM + ["collector.total_frames=3072", "eval.curve_interval=1024",
                                        f"run.root={tmp_path}", "run.name=ip"])
    initial, final = summary["initial_eval"], summary["final_eval"]
    assert initial["episodes"] == final["episodes"] == 10 and final["eval_seed"] == 10_000
    assert final["return_mean"] >= 1.5 * initial["return_mean"], (initial, final)
    assert json.loads((tmp_path / "ip" / "summary.json").read_text())["final_eval"] == final
    rows = (tmp_path / "ip" / "eval_curve.csv").read_text().splitlines()[1:]
    returns = [float(row.split(",")[5]) for row in rows]
    assert len(returns) == 4 and returns[-1] >= 1.5 * returns[0]
    # the observation statistics were learned from every batch and saved with the networks
    state = read_checkpoint(tmp_path / "ip" / "checkpoint.pt")["state"]["actor"]
    counts = [value for key, value in state.items() if key.endswith("count")]
    assert counts and all(float(count) == 3072 for count in counts)


TINY_PENDULUM = ["env.name=gym", "env.gym.id=Pendulum-v1", "env.num_envs=1", "collector.rollout_steps=200",
                 "ppo.epochs=2", "ppo.minibatch_size=100", "eval.episodes=2", "eval.curve_interval=400",
                 "eval.curve_episodes=2", *QUIET]


def test_gym_resume_is_exact_with_the_observation_statistics(tmp_path):
    # A run extended to a larger budget: a linear rate would stretch its schedule over the new budget
    a, b = train_straight_and_split(ppo_srpo.main, [*TINY_PENDULUM, "ppo.lr_schedule=constant"], tmp_path, frames=800)
    assert len(a) == len(b) == 4 and a == b
    states = [read_checkpoint(tmp_path / name / "checkpoint.pt")["state"] for name in ("straight", "split")]
    for name in ("actor", "critic"):
        assert states[0][name].keys() == states[1][name].keys()
        for key in states[0][name]:
            assert torch.equal(states[0][name][key], states[1][name][key]), (name, key)
    assert any(key.endswith(".mean") for key in states[0]["actor"])  # the statistics are among them
    assert (tmp_path / "straight" / "eval_curve.csv").read_text() == (tmp_path / "split" / "eval_curve.csv").read_text()


def test_an_interrupted_gym_run_resumes_on_its_rate_schedule_and_reward_scale(tmp_path, monkeypatch):
    tiny = [*TINY_PENDULUM, f"run.root={tmp_path}", "collector.total_frames=800"]  # the gym defaults: both on
    ppo_srpo.main([*tiny, "run.name=straight"])
    log = Experiment.log

    def log_then_interrupt(self, frames, row, **postfix):  # Ctrl-C during the second batch's update
        log(self, frames, row, **postfix)
        if self.state.iteration == 2:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(Experiment, "log", log_then_interrupt)
    with pytest.raises(RunInterrupted, match="stopped at iteration 2"):
        ppo_srpo.main([*tiny, "run.name=split"])
    monkeypatch.undo()
    ppo_srpo.main([f"resume={tmp_path / 'split'}"])
    a, b = untimed(read_rows(tmp_path / "straight")), untimed(read_rows(tmp_path / "split"))
    assert len(a) == 4 and a == b
    assert [float(row["lr"]) for row in a] == pytest.approx([3e-4 * (1 - i / 4) for i in range(4)])
    scales = [float(row["reward_scale"]) for row in a]
    assert all(scale > 0 for scale in scales) and len(set(scales)) == 4  # a running statistic, batch by batch
    states = [read_checkpoint(tmp_path / name / "checkpoint.pt")["state"] for name in ("straight", "split")]
    assert float(states[0]["reward_scaling"]["count"]) == pytest.approx(800 + 1e-4)
    for key, value in states[0]["reward_scaling"].items():
        assert torch.equal(value, states[1]["reward_scaling"][key]), key


def test_the_loss_reads_the_scaled_shaped_reward():
    spec = get_recipe("ppo_srpo")
    cfg = load_config(spec.schema, spec.defaults_files("gym"), ["env.name=gym", "env.gym.id=Pendulum-v1"])
    from torchrl_srpo.training import builders
    from torchrl_srpo.training.config import to_dataclass

    env = builders.make_env(cfg.env, seed=0, device="cpu")
    try:
        actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo, "cpu", encoder=builders.make_encoder(cfg.env, env))
        loss = builders.make_ppo_loss(actor, critic, cfg.ppo)
        srpo = to_dataclass(cfg.srpo).build(actor, cfg.ppo.gamma, critic=critic, gae_lambda=cfg.ppo.gae_lambda)
        srpo.wire(loss)
        scaling = builders.make_reward_scaling(loss, cfg.ppo)
    finally:
        env.close()
    assert scaling.tensor_keys.reward == ("next", "shaped_reward")  # SRPO's shaping, divided
    assert scaling.tensor_keys.return_reward == ("next", "reward")  # by the scale of the env's returns
    assert loss.tensor_keys.reward == "scaled_reward" and loss.value_estimator.tensor_keys.reward == "scaled_reward"
    assert builders.make_reward_scaling(loss, load_config(PPOTrainConfig).ppo) is None  # off outside gym


def test_running_observation_norm_matches_the_batch_statistics():
    torch.manual_seed(0)
    data = torch.randn(1000, 3) * torch.tensor([1.0, 10.0, 0.1]) + torch.tensor([5.0, -3.0, 0.0])
    norm = RunningObservationNorm(3)
    for chunk in data.split(137):  # uneven chunks: the merged statistics are the whole batch's
        norm.update(chunk)
    torch.testing.assert_close(norm.mean, data.mean(0))
    torch.testing.assert_close(norm.var, data.var(0, unbiased=False), rtol=1e-4, atol=1e-6)
    assert int(norm.count) == 1000
    assert norm(torch.tensor([1e6, 0.0, 0.0]))[0] == norm.clip  # clipped


@pytest.mark.slow
def test_hopper_trains_evaluates_and_resumes(tmp_path):
    common = ["env.name=gym", "env.gym.id=Hopper-v5", "collector.rollout_steps=1024", "eval.curve_interval=2048",
              "eval.episodes=4", "eval.curve_episodes=4", *QUIET]
    first = ppo_srpo.main(common + [f"run.root={tmp_path}", "run.name=hopper", "collector.total_frames=2048"])
    assert first["frames"] == 2048 and first["simulator"] == "gymnasium Hopper-v5"
    assert first["final_eval"]["episodes"] == 4 and first["final_eval"]["return_mean"] > 0
    resumed = ppo_srpo.main([f"resume={tmp_path / 'hopper'}", "collector.total_frames=4096"])
    assert resumed["frames"] == 4096 and resumed["iterations"] == 4
    assert len(resumed["segments"]) == 2
    rows = read_rows(tmp_path / "hopper")
    assert [int(row["iteration"]) for row in rows] == [1, 2, 3, 4]
    state = read_checkpoint(tmp_path / "hopper" / "checkpoint.pt")["state"]["actor"]
    assert [float(v) for k, v in state.items() if k.endswith("count")] == [4096.0]
    sac = sac_srpo.main(["env.name=gym", "env.gym.id=Hopper-v5", "collector.total_frames=1000",
                         "sac.warmup_frames=500", "sac.utd_ratio=0.05", "eval.episodes=2", "eval.curve_interval=0",
                         *QUIET, f"run.root={tmp_path}", "run.name=sac"])
    assert sac["frames"] == 1000 and sac["final_eval"]["episodes"] == 2
