"""Faults that would lose a run's history silently: its curve, its checkpoint, settings that fail late."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_srpo.recipes import ppo_srpo
from recipe_helpers import ROOT, TINY_COMMON, read_rows

from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config
from torchrl_srpo.training.run import CheckpointError, RunFiles, encode_checkpoint, read_checkpoint, read_metrics_file

TINY = TINY_COMMON + ["ppo.minibatch_size=100", "ppo.epochs=1", "eval.oracle_episodes=0"]
FRAMES_PER_ITERATION = 4 * 50


@pytest.fixture
def trained(tmp_path) -> Path:
    """A finished 3-iteration PPO+SRPO run (a checkpoint every iteration)."""
    ppo_srpo.main(TINY + [f"collector.total_frames={3 * FRAMES_PER_ITERATION}", f"run.root={tmp_path}", "run.name=run"])
    return tmp_path / "run"


def _metrics_bytes(run_dir: Path) -> bytes:
    return (run_dir / RunFiles.METRICS).read_bytes()


# ---------------------------------------------------------------------------------------- the curve
def test_the_checkpoint_carries_the_curve(trained):
    checkpoint = read_checkpoint(trained / RunFiles.CHECKPOINT)
    assert checkpoint["metrics_csv"].encode() == _metrics_bytes(trained)


@pytest.mark.parametrize("damage", ["delete", "cut_rows", "cut_mid_line", "edit"])
def test_resume_restores_a_missing_or_damaged_curve_from_the_checkpoint(trained, damage, capsys):
    whole = _metrics_bytes(trained)
    path = trained / RunFiles.METRICS
    if damage == "delete":
        path.unlink()
    elif damage == "cut_rows":
        path.write_bytes(b"".join(whole.splitlines(keepends=True)[:2]))  # header + iteration 1
    elif damage == "cut_mid_line":
        path.write_bytes(whole[:-15])
    else:
        path.write_bytes(whole.replace(b"\r\n2,", b"\r\n7,", 1))
    capsys.readouterr()
    summary = ppo_srpo.main([f"resume={trained}", f"collector.total_frames={5 * FRAMES_PER_ITERATION}"])
    out = capsys.readouterr().out
    assert f"{path} " in out and "restored its 3 row(s) from the checkpoint" in out
    rows = read_rows(trained)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5]
    assert _metrics_bytes(trained).startswith(whole)  # the first three rows as they were logged
    # the summary's shaping scale is that of the whole curve
    from torchrl_srpo.training.reporting import shaping_scale

    assert summary["srpo"]["shaping_scale"] == pytest.approx(shaping_scale(rows))


def test_resume_of_an_intact_curve_says_nothing(trained, capsys):
    capsys.readouterr()
    ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert "restored" not in capsys.readouterr().out
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3, 4]


def _strip_curve(checkpoint_path: Path) -> None:
    """Makes ``checkpoint_path`` a checkpoint written before checkpoints carried the curve."""
    checkpoint = read_checkpoint(checkpoint_path, upgrade=False)
    checkpoint.pop("metrics_csv")
    checkpoint_path.write_bytes(encode_checkpoint(checkpoint))


def test_an_older_checkpoint_refuses_a_damaged_curve_in_one_line_naming_it(trained):
    _strip_curve(trained / RunFiles.CHECKPOINT)
    path = trained / RunFiles.METRICS
    path.write_bytes(_metrics_bytes(trained)[:-15])
    before = path.read_bytes()
    with pytest.raises(CheckpointError, match=rf"resume: '{path}' line 4 is cut short .* cannot restore it"):
        ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert path.read_bytes() == before
    path.unlink()
    with pytest.raises(CheckpointError, match=rf"'{path}' is missing"):
        ppo_srpo.main([f"resume={trained}"])


def test_an_older_checkpoint_resumes_an_intact_curve(trained):
    _strip_curve(trained / RunFiles.CHECKPOINT)
    ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3, 4]


def test_read_metrics_file_names_the_damaged_line(tmp_path):
    path = tmp_path / RunFiles.METRICS
    path.write_text("iteration,frames\n1,100\n2\n3,300\n")
    with pytest.raises(ConfigError, match=r"line 3 is cut short or damaged"):
        read_metrics_file(path)
    path.write_text("iteration,frames\n1,100\n2,200\n")
    assert [r["frames"] for r in read_metrics_file(path)] == ["100", "200"]


def test_a_deleted_latest_checkpoint_resumes_from_the_previous_one_and_says_so(trained, capsys):
    (trained / RunFiles.CHECKPOINT).unlink()
    capsys.readouterr()
    summary = ppo_srpo.main([f"resume={trained}"])
    out = capsys.readouterr().out
    assert f"checkpoint '{trained / RunFiles.CHECKPOINT}' is missing; resuming from the previous checkpoint" in out
    assert "(iteration 2)" in out and summary["iterations"] == 3
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3]


# ---------------------------------------------------------------------------------------- the trusted config
def test_labels_come_from_the_checkpoints_config_and_an_edited_config_yaml_is_named(tmp_path, capsys):
    from torchrl_srpo.training.checkpoints import load_run

    ppo_srpo.main(TINY + [f"collector.total_frames={FRAMES_PER_ITERATION}", f"run.root={tmp_path}", "run.name=run",
                          "srpo.lam=0.5"])
    config = tmp_path / "run" / RunFiles.CONFIG
    assert load_run(tmp_path / "run").method == "PPO+SRPO (lambda=0.5)"
    capsys.readouterr()
    config.write_text("".join(line for line in config.read_text().splitlines(keepends=True)
                              if not line.strip().startswith("lam:")))
    run = load_run(tmp_path / "run")
    assert run.method == "PPO+SRPO (lambda=0.5)" and run.cfg.srpo.lam == 0.5
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [f"warning: '{config}' differs from the config its checkpoint was trained with at ['srpo.lam']; "
                   "the checkpoint's is used"]


# ---------------------------------------------------------------------------------------- settings, before any run
@pytest.mark.parametrize("override, message", [
    ("eval.oracle_iterations=-3", r"config key 'eval.oracle_iterations' = -3: must be >= 0"),
    ("eval.oracle_episodes=2 eval.oracle_iterations=0", r"config key 'eval.oracle_iterations' = 0: must be >= 1"),
    ("ppo.critic_coef=0", r"config key 'ppo.critic_coef' = 0.0: must be > 0"),
    ("ppo.critic_coef=-1", r"config key 'ppo.critic_coef' = -1.0: must be > 0"),
    ("run.name=../escape", r"config key 'run.name' = '../escape': must stay inside run.root"),
])
def test_settings_read_late_are_refused_before_a_run_directory_exists(tmp_path, override, message):
    with pytest.raises(ConfigError, match=message):
        ppo_srpo.main(TINY + [f"run.root={tmp_path / 'runs'}", "run.name=run", *override.split()])
    assert not (tmp_path / "runs").exists() and not (tmp_path / "escape").exists()


def test_a_file_as_run_root_is_one_line(tmp_path):
    root = tmp_path / "file"
    root.write_text("not a folder")
    with pytest.raises(ConfigError, match=rf"config key 'run.root' = '{root}': '{root}' is a file, not a folder"):
        load_config(PPOTrainConfig, overrides=[f"run.root={root}"])


def test_a_bad_environment_variable_is_one_line_before_a_run_directory_exists(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), *TINY, f"run.root={tmp_path}",
                             "run.name=run"], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "TORCHRL_SRPO_HIGHWAY_SIMD": "2"})
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip() == ("error: environment variable TORCHRL_SRPO_HIGHWAY_SIMD='2': must be 0 (scalar "
                                     "kernel only) or 1 (the default), or unset")
    assert not (tmp_path / "run").exists()


def test_a_row_cut_after_the_checkpoint_is_redone_silently(trained, capsys):
    path = trained / RunFiles.METRICS
    whole = path.read_bytes()
    last = whole.splitlines(keepends=True)[-1]
    path.write_bytes(whole + last.replace(b"3,", b"4,", 1)[:-10])  # a kill -9 while iteration 4's row was appended
    capsys.readouterr()
    ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert "restored" not in capsys.readouterr().out
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3, 4]
