"""recipes/study.py on the pool and Ray backends: the same runs as in-process, errors before training, resume."""
from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time

import pytest
from recipe_helpers import ROOT

from torchrl_srpo.recipes import study
from torchrl_srpo.studies import cell_process
from torchrl_srpo.studies.cell_process import GridCell
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.run import RunFiles, RunInterrupted, read_checkpoint
from torchrl_srpo.studies.backends import BackendOptions, make_backend, run_grid

# 2 methods x 1 seed, 20 iterations of 200 frames (long enough for a Ctrl-C to land mid-run); no oracle
GRID = [
    "seeds=0",
    "methods=srpo,ppo",
    "episodes=4",
    "oracle_episodes=0",
    "render_episodes=0",
    "env.num_envs=4",
    "env.acc.horizon=50",
    "collector.total_frames=4000",
    "eval.episodes=4",
    "eval.oracle_episodes=0",
    "report_reps=20",
]


def results(root):
    """What a backend must not change: every run's metrics and evaluations, the study's eval.csv and report."""
    found = {}
    for run_dir in sorted(path for path in root.iterdir() if (path / RunFiles.METRICS).is_file()):
        with open(run_dir / RunFiles.METRICS, newline="") as handle:  # timings (*_s) left out
            rows = [{k: v for k, v in row.items() if not k.endswith("_s")} for row in csv.DictReader(handle)]
        summary = json.loads((run_dir / RunFiles.SUMMARY).read_text())
        found[run_dir.name] = rows, {key: summary[key] for key in ("frames", "iterations", "initial_eval",
                                                                   "final_eval")}
    with open(root / "eval.csv", newline="") as handle:
        found["eval.csv"] = [{k: v for k, v in row.items() if k != "run"} for row in csv.DictReader(handle)]
    found["report"] = sorted(path.name for path in (root / "report").iterdir())
    return found


@pytest.fixture(scope="module")
def inprocess_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("inprocess")
    study.main(["acc", f"root={root}", *GRID])
    return results(root / "acc")


@pytest.fixture(scope="module")
def local_ray():
    """One local 2-CPU Ray for the module (``ray.init`` costs seconds); the study reuses it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_pool_trains_the_same_runs_as_inprocess(tmp_path, inprocess_results):
    study.main(["acc", f"root={tmp_path}", *GRID, "backend=pool", "workers=2"])
    assert results(tmp_path / "acc") == inprocess_results


@pytest.mark.slow
def test_ray_grid_interrupted_then_continued_trains_the_same_runs(tmp_path, local_ray, inprocess_results, capsys):
    argv = ["acc", f"root={tmp_path}", *GRID, "backend=ray", "workers=2"]
    root = tmp_path / "acc"

    def interrupt_once_training():  # Ctrl-C once a cell has logged its first iteration
        deadline = time.monotonic() + 300
        while not any(root.glob(f"*/{RunFiles.METRICS}")) and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    previous = signal.signal(signal.SIGINT, lambda signum, frame: None)  # a late signal must not end pytest
    try:
        watcher = threading.Thread(target=interrupt_once_training, daemon=True)
        watcher.start()
        with pytest.raises(RunInterrupted, match="run the same study command again") as stopped:
            study.main(argv)
        watcher.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert stopped.value.exit_code == 130
    stopped_runs = [run for run in root.iterdir() if (run / RunFiles.CHECKPOINT).is_file()
                    and not (run / RunFiles.SUMMARY).is_file()]
    assert stopped_runs  # a run in training stopped at its next iteration's end, with a checkpoint there:
    for run in stopped_runs:  # nothing it logged is lost
        logged = 0  # a run stopped before its first batch checkpoints its initial evaluation, no rows yet
        if (run / RunFiles.METRICS).is_file():
            with open(run / RunFiles.METRICS, newline="") as handle:
                logged = len(list(csv.DictReader(handle)))
        assert read_checkpoint(run / RunFiles.CHECKPOINT)["run_state"]["iteration"] == logged < 20
    assert any((run / RunFiles.METRICS).is_file() for run in stopped_runs) or any(root.glob(f"*/{RunFiles.SUMMARY}"))

    capsys.readouterr()
    study.main(argv)  # the same command continues the grid
    assert "(resume)" in capsys.readouterr().out
    assert results(root) == inprocess_results


CHILD = """
import signal, sys, time
got = []
for signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(signum, lambda s, f: got.append(s))
for _ in range(1200):
    if got:
        sys.exit(128 + got[0])  # a recipe stops at its safe point
    time.sleep(0.05)
"""


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pool", "ray"])
def test_a_failed_cell_stops_the_grid(tmp_path, backend, request):
    if backend == "ray":
        request.getfixturevalue("local_ray")
    cells = [GridCell("fails", "fails", [sys.executable, "-c", "import sys; sys.exit(3)"], [], str(tmp_path)),
             GridCell("trains", "trains", [sys.executable, "-c", CHILD], [], str(tmp_path)),
             GridCell("waits", "waits", [sys.executable, "-c", "open('started', 'w')"], [], str(tmp_path))]
    start = time.monotonic()
    with pytest.raises(ConfigError, match=r"^run 'fails' exited with status 3; run the same study command"):
        run_grid(cells, make_backend(BackendOptions(backend, workers=2), cells), "grid")
    assert time.monotonic() - start < 60  # 'trains' was stopped, not waited for (60 s)
    assert not (tmp_path / "started").exists()  # no cell starts after a failure


@pytest.mark.parametrize("argv, match", [
    (["backend=dask"], "option 'backend' = 'dask'"),
    (["backend=pool", "workers=two"], "option 'workers' = 'two'"),
    (["workers=2"], "backend=inprocess"),
    (["backend=ray", "ray.num_cpus=0"], "option 'ray.num_cpus' = '0'"),
    (["backend=pool", "ray.address=auto"], "is for backend=ray"),
    (["backend=ray", "ray.adress=auto"], "unknown option 'ray.adress'"),
    (["backend=ray", "ray.address=head-node"], "expected local, auto or host:port"),
    (["backend=ray", "ray.address=127.0.0.1:1"], "option 'ray.address' = '127.0.0.1:1': no Ray cluster answers"),
])
def test_backend_errors_before_training(tmp_path, argv, match):
    start = time.monotonic()
    with pytest.raises(ConfigError, match=match):
        study.main(["acc", f"root={tmp_path}", "seeds=0", *argv])
    assert time.monotonic() - start < 30  # an address that does not answer fails fast, not after ray.init's minutes
    assert not any(tmp_path.rglob(RunFiles.CONFIG))


def test_ray_not_installed_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r"Ray is not installed.*torchrl-srpo\[ray\]"):
        study.main(["acc", f"root={tmp_path}", "seeds=0", "backend=ray"])


@pytest.mark.slow
def test_a_cell_larger_than_every_ray_node_is_refused(tmp_path, local_ray):
    with pytest.raises(ConfigError, match=r"a run's task needs 3 CPUs .*\(largest: 2 CPUs\)"):
        study.main(["acc", f"root={tmp_path}", "seeds=0", "methods=ppo", "backend=ray", "ray.num_cpus=3"])
    assert not any(tmp_path.rglob(RunFiles.CONFIG))


def test_cell_process_knows_the_run_file_names():
    assert cell_process.SUMMARY_FILE == RunFiles.SUMMARY
    assert cell_process.CHECKPOINT_FILES == (RunFiles.CHECKPOINT, RunFiles.PREVIOUS_CHECKPOINT)
    assert cell_process.LOCK_FILE == RunFiles.LOCK
    assert cell_process.METRICS_FILE == RunFiles.METRICS


def test_a_retried_cell_waits_for_the_previous_attempt_to_release_the_run(tmp_path):
    import fcntl

    run_dir = tmp_path / "ppo-seed0"
    run_dir.mkdir()
    held = open(run_dir / RunFiles.LOCK, "a+")
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the lost attempt's recipe process holds it
    with pytest.raises(TimeoutError, match="ppo-seed0.*in use"):
        cell_process.wait_for_run_lock(run_dir, timeout=0.3, poll=0.05)
    release = threading.Timer(0.5, lambda: fcntl.flock(held, fcntl.LOCK_UN))
    release.start()
    lines = []
    started = time.monotonic()
    cell = GridCell("ppo-seed0", "ppo-seed0", [sys.executable, "-c", "print('trained')"], [], cwd=str(tmp_path))
    process = cell_process.CellProcess(cell, write_line=lambda line, is_stderr: lines.append(line), lock_timeout=30)
    assert process.wait() == 0 and time.monotonic() - started >= 0.4
    assert lines[0].startswith("waiting for the process still writing") and lines[-1] == "[ppo-seed0] trained"
    held.close()


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
def test_a_killed_ray_worker_stops_its_recipe_process(tmp_path):
    """SIGKILL of the process running a cell's task reaches the recipe as SIGTERM (its safe stop)."""
    recipe = tmp_path / "recipe.py"
    recipe.write_text(
        "import os, signal, sys, time\n"
        "signal.signal(signal.SIGTERM, lambda *a: (open(sys.argv[1], 'w').write('stopped'), sys.exit(143)))\n"
        "open(sys.argv[2], 'w').write(str(os.getpid()))\n"
        "time.sleep(60)\n"
    )
    stopped, pid_file = tmp_path / "stopped", tmp_path / "pid"
    cell = GridCell("c", "c", [sys.executable, str(recipe), str(stopped), str(pid_file)], [], cwd=str(tmp_path))
    worker = subprocess.Popen([sys.executable, "-c", (
        "import pickle, sys; from torchrl_srpo.studies.cell_process import run_cell_task; "
        "run_cell_task(pickle.loads(bytes.fromhex(sys.argv[1])))"), pickle.dumps(cell).hex()])
    deadline = time.monotonic() + 60
    while not pid_file.is_file() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert pid_file.is_file(), "the recipe process did not start"
    worker.kill()
    worker.wait()
    while not (stopped.is_file() and stopped.read_text() == "stopped") and time.monotonic() < deadline:
        time.sleep(0.1)  # the handler creates the file, then writes it
    assert stopped.is_file() and stopped.read_text() == "stopped"


def _children(pid: int, running: str) -> set[int]:
    """The child processes of ``pid`` whose command line holds ``running`` (Linux's ``/proc``)."""
    found = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as handle:
            found |= {int(child) for child in handle.read().split()}
    commands = {}
    for child in found:
        with open(f"/proc/{child}/cmdline", "rb") as handle:
            commands[child] = handle.read().replace(b"\0", b" ").decode()
    return {child for child, command in commands.items() if running in command}


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not reaped by its new parent, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rpartition(")")[2].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("backend", ["inprocess", "pool"])
def test_a_killed_study_stops_its_recipes_and_a_rerun_continues(tmp_path, backend):
    """SIGKILL of recipes/study.py: its recipe process stops (SIGTERM: a checkpoint at its safe point)
    instead of training on orphaned, and the same command, run at once, resumes the run."""
    grid = [a.replace("collector.total_frames=4000", "collector.total_frames=16000") for a in GRID]  # 80 iterations
    argv = [sys.executable, str(ROOT / "recipes" / "study.py"), "acc", f"root={tmp_path}", *grid,
            "methods=ppo", f"backend={backend}", "run.progress=false"]
    run_dir = tmp_path / "acc" / "ppo-seed0"
    first = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (run_dir / RunFiles.CHECKPOINT).is_file() and time.monotonic() < deadline:
        time.sleep(0.05)
    recipes = _children(first.pid, "-m torchrl_srpo.recipes.ppo_srpo")
    assert len(recipes) == 1 and first.poll() is None, "the recipe did not start training"
    first.kill()
    first.wait()
    (recipe,) = recipes
    while _alive(recipe) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(recipe), "the recipe trains on after its study was killed"
    assert not (run_dir / RunFiles.SUMMARY).exists(), "the recipe trained on, orphaned, to the end"
    stopped_at = read_checkpoint(run_dir / RunFiles.CHECKPOINT)["run_state"]["iteration"]
    assert 1 <= stopped_at < 80
    assert not cell_process.run_locked(run_dir)

    rerun = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "ppo-seed0 (resume)" in rerun.stdout and "in use" not in rerun.stderr
    assert json.loads((run_dir / RunFiles.SUMMARY).read_text())["frames"] == 16000


def test_a_local_cell_waits_for_its_run_lock_without_blocking_the_grid(tmp_path):
    """A study started again while the killed one's recipe is still stopping: its cell starts once
    the run is free, and a signal meanwhile stops the grid without starting it."""
    import fcntl

    run_dir = tmp_path / "ppo-seed0"
    run_dir.mkdir()
    held = open(run_dir / RunFiles.LOCK, "a+")
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the stopping recipe still holds it
    assert cell_process.run_locked(run_dir)
    cell = GridCell("ppo-seed0", "ppo-seed0", [sys.executable, "-c", "open('trained', 'w')"], [], cwd=str(tmp_path))
    backend = make_backend(BackendOptions("pool", workers=2), [cell])
    handle = backend.start(cell)
    assert handle.poll() is None and handle.process is None  # returned at once, waiting
    threading.Timer(0.5, lambda: fcntl.flock(held, fcntl.LOCK_UN)).start()
    assert handle.wait(timeout=30) == 0 and (tmp_path / "trained").is_file()
    assert not cell_process.run_locked(run_dir)

    (tmp_path / "trained").unlink()
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    handle = backend.start(cell)
    backend.stop(handle, signal.SIGTERM)
    assert handle.poll() == cell_process.STOPPED_BEFORE_START and not (tmp_path / "trained").exists()
    held.close()


def test_an_invocation_the_backend_refuses_is_not_recorded(tmp_path, monkeypatch):
    """``ray.init`` failing (an address that answers but is no Ray): study.json does not cite the command."""
    class RefusingBackend:
        name, max_running = "ray", None

        def __enter__(self):
            raise ConfigError("option 'ray.address' = '127.0.0.1:8000': ray.init failed: timed out")

        def __exit__(self, *exc_info):
            pass

    monkeypatch.setattr(study, "make_backend", lambda options, cells: RefusingBackend())
    with pytest.raises(ConfigError, match="ray.init failed"):
        study.main(["acc", f"root={tmp_path}", *GRID])
    assert not (tmp_path / "acc" / "study.json").exists()
    recorded = []
    run_grid([], RefusingBackend(), "grid", on_start=lambda: recorded.append(True))  # nothing to train: recorded
    assert recorded == [True]
