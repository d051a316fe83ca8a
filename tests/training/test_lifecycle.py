"""The run lifecycle: a run directory is never falsified, damaged checkpoints are refused, every exit is clean."""
from __future__ import annotations

import errno
import json
import multiprocessing
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from recipe_helpers import ROOT, TINY_COMMON, read_rows

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.run import CheckpointError, RunDirectory, RunFiles, _atomic_write_bytes, read_checkpoint

TINY = TINY_COMMON + ["ppo.minibatch_size=100", "ppo.epochs=1", "eval.oracle_episodes=0"]
FRAMES_PER_ITERATION = 4 * 50  # env.num_envs=4 x env.acc.horizon=50


def run_files(run_dir: Path) -> dict[str, bytes]:
    """Every file of a run directory and its bytes (the lock file aside)."""
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.name != RunFiles.LOCK}


def recipe(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Runs ``recipes/ppo_srpo.py`` as a command."""
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), *args], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.fixture
def trained(tmp_path) -> Path:
    """A finished 3-iteration PPO+SRPO run (a checkpoint every iteration)."""
    ppo_srpo.main(TINY + [f"collector.total_frames={3 * FRAMES_PER_ITERATION}", f"run.root={tmp_path}", "run.name=run"])
    return tmp_path / "run"


# ---------------------------------------------------------------------------------------- resume
@pytest.mark.parametrize("overrides", [["ppo.hidden_sizes=[32,32]"], ["seed=5"], ["srpo.enabled=false"],
                                       ["env.name=highway", "env.num_envs=2"], ["run.name=other"], ["recipe=ppo"]])
def test_resume_refuses_changes_to_what_was_trained_and_writes_nothing(trained, overrides):
    before = run_files(trained)
    with pytest.raises(ConfigError, match=r"resume: .*would change what .* was trained with"):
        ppo_srpo.main([f"resume={trained}", *overrides])
    assert run_files(trained) == before  # config.yaml, summary.json, metrics, checkpoints untouched
    # a plain resume still works (nothing left to train: it finishes the run again)
    summary = ppo_srpo.main([f"resume={trained}"])
    assert summary["frames"] == 3 * FRAMES_PER_ITERATION and summary["config"]["seed"] == 0


@pytest.mark.slow
def test_failed_highway_resume_command_exits_at_once_with_one_line(trained):
    started = time.time()
    result = recipe(f"resume={trained}", "env.name=highway", "env.num_envs=2")
    assert result.returncode == 1 and time.time() - started < 60
    assert result.stderr.strip().startswith("error: resume: env.name='highway'") and "Traceback" not in result.stderr


def test_resume_records_allowed_changes_as_a_segment(trained):
    first = json.loads((trained / RunFiles.SUMMARY).read_text())
    summary = ppo_srpo.main([f"resume={trained}", f"collector.total_frames={5 * FRAMES_PER_ITERATION}",
                             "eval.episodes=2"])
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3, 4, 5]
    assert "total_frames: 1000" in (trained / RunFiles.CONFIG).read_text()  # config.yaml describes the run
    assert [s["iteration"] for s in summary["segments"]] == [0, 3]
    assert summary["segments"][1]["changes"] == {"collector.total_frames": [600, 1000], "eval.episodes": [4, 2]}
    # the summary of the earlier end is kept under its own name; the clock adds up over segments
    assert json.loads((trained / "summary_at_iteration_3.json").read_text()) == first
    assert summary["wall_time_s"] > first["wall_time_s"] > 0
    assert read_checkpoint(trained / RunFiles.CHECKPOINT)["run_state"]["elapsed_s"] > first["wall_time_s"]


def test_resume_below_the_trained_frames_is_refused(trained):
    before = run_files(trained)
    with pytest.raises(ConfigError, match="collector.total_frames=200 is below the 600 frames"):
        ppo_srpo.main([f"resume={trained}", "collector.total_frames=200"])
    assert run_files(trained) == before


def test_resume_of_a_run_killed_between_its_last_checkpoint_and_its_summary_finishes_it(tmp_path):
    # 550 frames are 3 whole batches (600 frames); the summary never got written
    ppo_srpo.main(TINY + [f"collector.total_frames={3 * FRAMES_PER_ITERATION - 50}", f"run.root={tmp_path}",
                          "run.name=run"])
    run_dir = tmp_path / "run"
    (run_dir / RunFiles.SUMMARY).unlink()
    summary = ppo_srpo.main([f"resume={run_dir}", "eval.episodes=2"])
    assert summary["frames"] == 3 * FRAMES_PER_ITERATION
    assert [int(r["iteration"]) for r in read_rows(run_dir)] == [1, 2, 3]  # nothing trained twice
    assert (run_dir / RunFiles.SUMMARY).is_file()


def test_resume_from_another_recipe_script_is_refused(trained):
    from torchrl_srpo.recipes import rarl

    with pytest.raises(ConfigError, match=r"is a 'ppo_srpo' run: resume it with python -m torchrl_srpo.recipes.ppo_srpo"):
        rarl.main([f"resume={trained}"])


# ---------------------------------------------------------------------------------------- fresh runs
def test_rerun_after_a_death_before_the_first_checkpoint_starts_clean(tmp_path, capsys):
    # What a first attempt killed before its first checkpoint leaves behind: a config and 4 rows.
    dead = RunDirectory.create(tmp_path / "run")
    dead.save_config({"recipe": "ppo_srpo"})
    for iteration in range(1, 5):
        dead.log({"iteration": iteration, "frames": 200 * iteration, "episode_return": -1.0})
    dead.close()
    ppo_srpo.main(TINY + [f"collector.total_frames={2 * FRAMES_PER_ITERATION}", f"run.root={tmp_path}",
                          "run.name=run"])
    assert "removing config.yaml, metrics.csv of an earlier attempt" in capsys.readouterr().out
    assert [int(r["iteration"]) for r in read_rows(tmp_path / "run")] == [1, 2]  # never 1 2 3 4 1 2


def test_fresh_run_into_a_run_is_refused(trained):
    before = run_files(trained)
    with pytest.raises(ConfigError, match="already holds a run; pass resume="):
        ppo_srpo.main(TINY + [f"run.root={trained.parent}", "run.name=run"])
    assert run_files(trained) == before


def test_one_writer_per_run_directory(trained):
    holder = RunDirectory.open(trained)
    try:
        with pytest.raises(ConfigError, match=rf"is in use by another process \(pid {os.getpid()} on "):
            ppo_srpo.main([f"resume={trained}"])
    finally:
        holder.close()


@pytest.mark.parametrize("override, key", [("seed=-1", "seed"), ("device=cuda:7", "device"),
                                           ("env.highway.lanes_count=0", "env.highway")])
@pytest.mark.slow
def test_bad_values_fail_before_the_run_directory_exists(tmp_path, override, key):
    result = recipe(override, f"run.root={tmp_path}", "run.name=never")
    assert result.returncode == 1
    assert result.stderr.strip().startswith(f"error: config key '{key}") and "Traceback" not in result.stderr
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------------------------------- checkpoints
def test_the_last_two_checkpoints_are_kept(trained):
    latest = read_checkpoint(trained / RunFiles.CHECKPOINT)
    previous = read_checkpoint(trained / RunFiles.PREVIOUS_CHECKPOINT)
    assert (latest["run_state"]["iteration"], previous["run_state"]["iteration"]) == (3, 2)
    assert latest["config"]["seed"] == 0 and latest["recipe"] == "ppo_srpo"


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_damaged_checkpoint_is_refused_and_the_previous_one_resumes(trained, damage, capsys):
    path = trained / RunFiles.CHECKPOINT
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2] ^= 0x01  # one flipped bit in the payload
    path.write_bytes(bytes(data))

    with pytest.raises(CheckpointError, match=r"checkpoint '.*checkpoint\.pt' is damaged"):
        load_run(trained)  # evaluation never silently falls back to an older policy
    summary = ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    out = capsys.readouterr().out
    assert "checkpoint.pt' is damaged" in out and "resuming from the previous checkpoint" in out
    assert summary["iterations"] == 4  # lost one interval (iteration 3), redone from iteration 2
    assert [int(r["iteration"]) for r in read_rows(trained)] == [1, 2, 3, 4]
    assert (trained / "checkpoint.pt.damaged").is_file()
    # the summary of the earlier end (iteration 3) is kept under its own iteration, not the checkpoint's (2)
    assert [p.name for p in trained.glob("summary_at_iteration_*.json")] == ["summary_at_iteration_3.json"]
    assert json.loads((trained / "summary_at_iteration_3.json").read_text())["iterations"] == 3


@pytest.mark.slow
def test_both_checkpoints_damaged_is_one_line_naming_the_files(trained):
    for name in (RunFiles.CHECKPOINT, RunFiles.PREVIOUS_CHECKPOINT):
        path = trained / name
        path.write_bytes(path.read_bytes()[:100])
    before = run_files(trained)
    result = recipe(f"resume={trained}")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "checkpoint.pt' is damaged" in lines[0] and "checkpoint.prev.pt' is damaged" in lines[0]
    assert run_files(trained) == before


def test_an_interrupted_write_leaves_no_temp_file(tmp_path):
    def writer(handle):
        handle.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _atomic_write_bytes(tmp_path / "checkpoint.pt", writer)
    assert list(tmp_path.iterdir()) == []


def test_an_orphan_temp_file_is_removed_on_resume(trained):
    orphan = trained / f".{RunFiles.CHECKPOINT}.tmp"  # what a SIGKILL mid-write leaves
    orphan.write_bytes(b"partial")
    ppo_srpo.main([f"resume={trained}"])
    assert not orphan.exists()


# ---------------------------------------------------------------------------------------- exits
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_at_the_next_iteration_with_a_checkpoint(tmp_path, signum):
    run_dir = tmp_path / "run"
    args = [a for a in TINY if not a.startswith("run.checkpoint_interval")] + [
        "run.checkpoint_interval=1000", "collector.total_frames=2000000", f"run.root={tmp_path}", "run.name=run"]
    process = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), *args], text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.time() + 120
        while not ((run_dir / RunFiles.METRICS).is_file() and len(read_rows(run_dir)) >= 3):
            assert time.time() < deadline and process.poll() is None, "the run did not get going"
            time.sleep(0.05)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 128 + signum
    assert "Traceback" not in stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"{signal.Signals(signum).name}: stopped at iteration")
    assert last.endswith(f"resume with: python -m torchrl_srpo.recipes.ppo_srpo resume={run_dir}")
    saved = read_checkpoint(run_dir / RunFiles.CHECKPOINT)["run_state"]["iteration"]
    assert saved == len(read_rows(run_dir)) >= 3  # nothing logged is lost
    assert not list(run_dir.glob(".*.tmp"))


@pytest.mark.slow
def test_an_error_with_highway_workers_running_closes_them(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("boom after the first batch")

    monkeypatch.setattr(ppo_srpo, "batch_metrics", fail)
    started = time.time()
    with pytest.raises(RuntimeError, match="boom"):
        ppo_srpo.main(["env.name=highway", "env.highway.backend=highway_env", "env.num_envs=2",
                       "env.highway.duration=3", "collector.total_frames=12", "run.progress=false", "eval.episodes=1",
                       f"run.root={tmp_path}", "run.name=hw"])
    assert multiprocessing.active_children() == []  # the ParallelEnv workers are gone
    assert time.time() - started < 120
    assert not (tmp_path / "hw" / RunFiles.CHECKPOINT).exists()
    torch.set_num_threads(1)


@pytest.mark.slow
def test_ctrl_c_with_highway_workers_stops_at_a_safe_point(tmp_path):
    """Ctrl-C reaches the whole process group; the workers ignore it and the run stops cleanly."""
    run_dir = tmp_path / "hw"
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), "env.name=highway", "env.highway.backend=highway_env",
         "env.num_envs=2", "env.highway.duration=5", "collector.total_frames=100000", "run.progress=false",
         "eval.episodes=1", "run.checkpoint_interval=1000", f"run.root={tmp_path}", "run.name=hw"],
        text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.time() + 180
        while not ((run_dir / RunFiles.METRICS).is_file() and len(read_rows(run_dir)) >= 2):
            assert time.time() < deadline and process.poll() is None, "the run did not get going"
            time.sleep(0.1)
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1].endswith(f"resume with: python -m torchrl_srpo.recipes.ppo_srpo resume={run_dir}")
    assert read_checkpoint(run_dir / RunFiles.CHECKPOINT)["run_state"]["iteration"] == len(read_rows(run_dir))


def test_a_run_directory_of_the_previous_format_still_loads_and_resumes(trained):
    """Before RunState: an unchecked torch.save with 'progress' and 'rng', a config with the removed keys."""
    checkpoint = read_checkpoint(trained / RunFiles.CHECKPOINT)
    run_state = checkpoint["run_state"]
    legacy = {"state": checkpoint["state"], "rng": run_state["rng"],
              "progress": {"iteration": run_state["iteration"], "frames": run_state["frames"],
                           "initial_eval": run_state["initial_eval"], "elapsed_s": 0.0}}
    torch.save(legacy, trained / RunFiles.CHECKPOINT)
    (trained / RunFiles.PREVIOUS_CHECKPOINT).unlink()
    config = (trained / RunFiles.CONFIG).read_text()
    config = config.replace("  init_log_std:", "  anneal_lr: false\n  init_log_std:")
    config = config.replace("  sigma_beta: 0.9\n", "  sigma_beta: 0.9\n  eval_episodes: 0\n")
    (trained / RunFiles.CONFIG).write_text(config)
    assert "anneal_lr" in config and "eval_episodes: 0" in config
    assert load_run(trained).state.frames == 3 * FRAMES_PER_ITERATION
    summary = ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert summary["iterations"] == 4 and "anneal_lr" not in (trained / RunFiles.CONFIG).read_text()


# ---------------------------------------------------------------------------------------- file-system failures
def _no_dac_override() -> list[str]:
    """A command prefix under which permission bits hold (root bypasses them: its DAC capabilities dropped)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: permission bits cannot be tested")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner"]


def _command(prefix: list[str], *args: str, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    def limit() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([*prefix, sys.executable, str(ROOT / "recipes" / "ppo_srpo.py"), *args],
                          capture_output=True, text=True, timeout=300, preexec_fn=limit,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _one_error_line(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    return line


def test_a_full_disk_mid_training_is_one_line_and_the_run_resumes(tmp_path, monkeypatch):
    """The second checkpoint's write fails with ENOSPC: the first one is intact, the command says how to resume."""
    from torchrl_srpo.training import run as run_module
    from torchrl_srpo.training.run import run_cli

    original, saves = run_module._atomic_write_bytes, []

    def filling_up(path, writer):
        if path.name == f".{RunFiles.CHECKPOINT}.tmp":
            saves.append(path)
            if len(saves) == 2:
                def half_then_full(handle):
                    handle.write(b"half a checkpoint")
                    raise OSError(errno.ENOSPC, "No space left on device")  # a write to an open file: no name
                return original(path, half_then_full)
        return original(path, writer)

    monkeypatch.setattr(run_module, "_atomic_write_bytes", filling_up)
    argv = TINY + [f"collector.total_frames={3 * FRAMES_PER_ITERATION}", f"run.root={tmp_path}", "run.name=run"]
    with pytest.raises(SystemExit) as stopped:
        run_cli(ppo_srpo.main, argv=argv)
    run_dir = tmp_path / "run"
    assert stopped.value.code == (
        f"error: cannot write '{run_dir / ('.' + RunFiles.CHECKPOINT + '.tmp')}': no space left on the device; "
        f"free disk space, then resume from the checkpoint of iteration 1: "
        f"python -m torchrl_srpo.recipes.ppo_srpo resume={run_dir}")
    assert read_checkpoint(run_dir / RunFiles.CHECKPOINT)["run_state"]["iteration"] == 1
    assert not list(run_dir.glob(".*.tmp")) and not (run_dir / RunFiles.SUMMARY).exists()
    monkeypatch.undo()
    summary = ppo_srpo.main([f"resume={run_dir}"])
    assert summary["frames"] == 3 * FRAMES_PER_ITERATION
    assert [int(r["iteration"]) for r in read_rows(run_dir)] == [1, 2, 3]


def test_a_failed_metrics_append_leaves_no_half_row(tmp_path, monkeypatch):
    run = RunDirectory.create(tmp_path / "run")
    run.log({"iteration": 1, "frames": 100, "episode_return": -1.0})
    before = run.metrics_path.read_bytes()

    real_open = open

    def open_then_fill(path, mode="r", *args, **kwargs):
        handle = real_open(path, mode, *args, **kwargs)
        if str(path).endswith(RunFiles.METRICS) and "a" in mode:
            real_write = handle.write

            def write(text):
                real_write(text[: len(text) // 2])
                handle.flush()
                raise OSError(errno.EFBIG, "File too large")
            handle.write = write
        return handle

    monkeypatch.setattr("builtins.open", open_then_fill)
    with pytest.raises(OSError) as failed:
        run.log({"iteration": 2, "frames": 200, "episode_return": -2.0})
    monkeypatch.undo()
    assert failed.value.filename == str(run.metrics_path)
    assert run.metrics_path.read_bytes() == before
    run.close()


def test_a_read_only_run_is_named_read_only_on_resume(trained, monkeypatch):
    before = run_files(trained)
    monkeypatch.setattr("torchrl_srpo.training.run.os.access", lambda path, mode: False)
    with pytest.raises(ConfigError, match=rf"resume: run directory '{trained}' is read-only .*resume a writable copy"):
        ppo_srpo.main([f"resume={trained}", f"collector.total_frames={4 * FRAMES_PER_ITERATION}"])
    assert run_files(trained) == before


@pytest.mark.slow
def test_an_unwritable_run_root_is_one_line(tmp_path):
    root = tmp_path / "read_only_root"
    root.mkdir()
    root.chmod(0o555)
    try:
        line = _one_error_line(_command(_no_dac_override(), *TINY, f"run.root={root / 'runs'}"))
    finally:
        root.chmod(0o755)
    assert line == (f"error: run.root: cannot write '{root / 'runs'}': permission denied; make it writable, "
                    "or write elsewhere (pass another run.root=)")
    assert list(root.iterdir()) == []


@pytest.mark.slow
def test_resuming_a_read_only_run_says_so_and_changes_nothing(trained):
    before = run_files(trained)
    paths = [trained, *trained.rglob("*")]
    for path in paths:
        path.chmod(path.stat().st_mode & ~0o222)
    try:
        line = _one_error_line(_command(_no_dac_override(), f"resume={trained}",
                                        f"collector.total_frames={4 * FRAMES_PER_ITERATION}"))
    finally:
        for path in paths:
            path.chmod(path.stat().st_mode | 0o200)
    assert line.startswith(f"error: resume: run directory '{trained}' is read-only")
    assert run_files(trained) == before


@pytest.mark.slow
def test_a_file_size_limit_is_one_line_and_a_rerun_starts_clean(tmp_path):
    """``ulimit -f`` below a checkpoint's size: the first checkpoint cannot be written (EFBIG)."""
    argv = [*TINY, f"collector.total_frames={2 * FRAMES_PER_ITERATION}", f"run.root={tmp_path}", "run.name=run"]
    line = _one_error_line(_command([], *argv, limit_bytes=100_000))
    run_dir = tmp_path / "run"
    assert line == (f"error: cannot write '{run_dir / ('.' + RunFiles.CHECKPOINT + '.tmp')}': file too large for "
                    "the file-size limit (ulimit -f); raise the limit, then run the same command again "
                    "(no checkpoint was saved)")
    assert not list(run_dir.glob(".*.tmp")) and not (run_dir / RunFiles.CHECKPOINT).exists()
    result = _command([], *argv)
    assert result.returncode == 0, result.stderr[-3000:]
    assert [int(r["iteration"]) for r in read_rows(run_dir)] == [1, 2]
