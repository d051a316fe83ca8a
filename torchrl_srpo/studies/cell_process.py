"""One cell of a study's grid as its own process: started, its output relayed, stopped at its safe point.

A study trains one run per (method, seed), a *cell* of its grid, always as the recipe module
in its own process, whichever backend starts it (:mod:`~torchrl_srpo.studies.backends`).
The command is chosen when the cell starts: a run that finished meanwhile is not run again,
and one that saved a checkpoint since it was planned is resumed (a Ray task retried after a
lost worker continues the run instead of refusing its folder).

Every backend's recipe processes end with the study: each gets SIGTERM (its safe stop, a
checkpoint at the end of its iteration) when the process that started it dies, even by
SIGKILL (Linux's parent-death signal), so none trains on, orphaned, holding its run's lock; a
study started again meanwhile waits for that lock instead of finding the run "in use".

This module uses the standard library only: a Ray worker runs :func:`run_cell_task` from a
pickled copy of it, so the worker never imports torch (the recipe's process does).
"""
from __future__ import annotations

import ctypes
import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable, Optional

__all__ = ["CellProcess", "GridCell", "run_action", "run_cell_task", "run_locked", "wait_for_run_lock"]

# The names of RunFiles.SUMMARY, RunFiles.METRICS, its checkpoints and its lock (tests/studies/test_study_backends.py checks they match).
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_FILES = ("checkpoint.pt", "checkpoint.prev.pt")
LOCK_FILE = ".lock"

LineWriter = Callable[[str, bool], None]


def run_action(run_dir: str | Path, total_frames: Optional[int] = None) -> str:
    """What a study does with a run directory now: ``"skip"`` (finished), ``"resume"`` (it has
    a checkpoint) or ``"train"`` (nothing resumable: trained afresh).

    A run is finished when it has a summary that covers ``total_frames`` (any summary when
    ``None``); a finished run asked for more frames is resumed, which extends it, and so is one
    whose summary cannot be read (cut or damaged) or whose ``metrics.csv`` lacks rows the summary
    counts (deleted or cut): its resume restores the curve from the checkpoint, finishes the
    run again and rewrites the summary, as a resume of it on its own does.

    Examples:
        >>> run_action("no/such/run")
        'train'
    """
    run_dir = Path(run_dir)
    summary = run_dir / SUMMARY_FILE
    has_checkpoint = any((run_dir / name).is_file() for name in CHECKPOINT_FILES)
    if summary.is_file() and (total_frames is None or not has_checkpoint or (
            _trained_frames(summary) >= total_frames and _curve_whole(run_dir, summary))):
        return "skip"
    return "resume" if has_checkpoint else "train"


def _curve_whole(run_dir: Path, summary: Path) -> bool:
    """Whether ``metrics.csv`` holds a whole row per iteration the summary counts (a resume of a run
    whose curve was deleted or cut restores it from the checkpoint, and finishes the run again)."""
    try:
        iterations = int(json.loads(summary.read_text()).get("iterations", 0))
        data = Path(run_dir, METRICS_FILE).read_bytes()
    except (OSError, ValueError, TypeError, AttributeError):
        return False
    return data.endswith(b"\n") and data.count(b"\n") - 1 >= iterations


def _trained_frames(summary: Path) -> float:
    """The frames a run's summary says it trained (``-inf`` where it cannot be read: cut or damaged)."""
    try:
        return int(json.loads(summary.read_text())["frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return float("-inf")


def run_locked(run_dir: str | Path) -> bool:
    """Whether a live process holds the run directory's lock (``RunFiles.LOCK``).

    The lock is an ``flock``: the kernel releases it when its holder dies, however it dies,
    so a lock file left by a killed process is never mistaken for a live one.
    """
    path = Path(run_dir, LOCK_FILE)
    try:
        handle = open(path, "r")
    except OSError:  # no lock file (never opened), or unreadable: nothing to wait for here
        return False
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
        return False


def wait_for_run_lock(run_dir: str | Path, timeout: float = 600.0, poll: float = 1.0,
                      write_line: Optional[LineWriter] = None) -> None:
    """Waits until no process holds the run directory's lock (``RunFiles.LOCK``).

    A retried Ray task can start while the recipe process of the lost attempt is still saving
    its last checkpoint; the retry waits for it instead of failing on a folder "in use".

    Raises:
        TimeoutError: the lock is still held after ``timeout`` seconds, naming the folder.
    """
    path = Path(run_dir, LOCK_FILE)
    if not path.is_file():
        return
    deadline, told = time.monotonic() + timeout, False
    with open(path, "a") as handle:
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"'{run_dir}' is still in use by another process after {timeout:.0f} s") from None
                if not told and write_line is not None:
                    write_line(f"waiting for the process still writing '{run_dir}' to stop", True)
                    told = True
                time.sleep(poll)
            else:
                fcntl.flock(handle, fcntl.LOCK_UN)
                return


def _terminate_with_parent(parent: int) -> Callable[[], None]:
    """Linux: a ``preexec_fn`` by which the child gets SIGTERM (its safe stop) when ``parent`` dies.

    The signal is tied to the thread that forks (the caller's, which outlives its cells). A
    parent that died before the ``prctl`` took effect is caught by the check after it. The
    C function is looked up here, in the parent: the child only calls it (no ``dlopen``
    between fork and exec, where another thread's lock could be held).
    """
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return lambda: None

    def preexec() -> None:  # pragma: no cover - runs in the child between fork and exec
        prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:
            os._exit(128 + signal.SIGTERM)
    return preexec


_PR_SET_PDEATHSIG = 1


"""``(line, is_stderr) -> None``: where a cell's output lines go."""


@dataclass(frozen=True)
class GridCell:
    """One run of a study's grid: the command that trains it and the one that continues it.

    Attributes:
        name: the run directory's name; it prefixes the cell's output lines.
        run_dir: the run directory (relative to ``cwd`` or absolute).
        command: the recipe's command as planned (a fresh run or a resume).
        resume_command: the command that continues the run from its checkpoint.
        cwd: the folder the command runs in.
        num_cpus: the CPUs the run uses (what a Ray task reserves).
        num_gpus: the GPUs the run uses.
        total_frames: the frames the study asks of the run: a finished run with fewer is
            resumed (``None``: any finished run is left alone).

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> cell = GridCell("ppo-seed0", "ppo-seed0", ["train"], ["resume"], cwd=folder)
        >>> cell.current_command()
        ['train']
        >>> os.makedirs(f"{folder}/ppo-seed0"); open(f"{folder}/ppo-seed0/checkpoint.pt", "w").close()
        >>> cell.current_command()
        ['resume']
        >>> open(f"{folder}/ppo-seed0/summary.json", "w").close()
        >>> cell.current_command() is None
        True
    """

    name: str
    run_dir: str
    command: list[str]
    resume_command: list[str]
    cwd: str
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    total_frames: Optional[int] = None

    def current_command(self) -> Optional[list[str]]:
        """What to run now: ``None`` if the run has finished, the resume command once it has a checkpoint."""
        action = run_action(Path(self.cwd, self.run_dir), self.total_frames)
        return None if action == "skip" else self.resume_command if action == "resume" else self.command


class CellProcess:
    """A cell's recipe process, in its own session (a terminal's Ctrl-C reaches only the study).

    The study forwards SIGINT / SIGTERM to it once per signal it receives, so the recipe stops
    at the end of its current iteration with a checkpoint (a second signal stops it at once, as
    for a recipe run by hand).

    Args:
        cell: the cell.
        write_line: where its output lines go, prefixed ``[<name>]``; ``None``: the process
            writes to this process's stdout / stderr directly.
        stop_with_parent: the recipe gets SIGTERM if this process dies (Linux), so a killed
            study or Ray worker does not leave it training on, holding the run's lock.
        lock_timeout: seconds to wait for the run's lock to be free (:func:`wait_for_run_lock`)
            before deciding what to run, so that a retried Ray task does not race the process
            of the attempt it replaces, nor a study started again the recipe process of the
            killed one (stopping at its safe point); 0: the recipe finds the folder in use and
            says so.
        wait_in_poll: wait for the lock in :meth:`poll` / :meth:`wait` instead of here (the
            cell starts once it is free), so that a study's loop stays responsive meanwhile;
            :meth:`stop` before the start gives :data:`STOPPED_BEFORE_START`.

    Examples:
        >>> import tempfile
        >>> cell = GridCell("hello", "hello", [sys.executable, "-c", "print('hi')"], [], cwd=tempfile.mkdtemp())
        >>> process = CellProcess(cell, write_line=lambda line, is_stderr: print(line))
        >>> process.wait()
        [hello] hi
        0
    """

    def __init__(self, cell: GridCell, write_line: Optional[LineWriter] = None, stop_with_parent: bool = False,
                 lock_timeout: float = 0.0, wait_in_poll: bool = False) -> None:
        self.cell = cell
        self.process: Optional[subprocess.Popen] = None
        self._relays: list[threading.Thread] = []
        self._write_line = write_line
        self._stop_with_parent = stop_with_parent
        self._waiting_until: Optional[float] = None  # waiting for the run's lock (wait_in_poll)
        self._status = 0  # of a cell that never started
        run_dir = Path(cell.cwd, cell.run_dir)
        if lock_timeout > 0 and wait_in_poll:
            if run_locked(run_dir):
                self._waiting_until = time.monotonic() + lock_timeout
                (write_line or _print_line)(f"waiting for the process still writing '{run_dir}' to stop", True)
                return
        elif lock_timeout > 0:
            wait_for_run_lock(run_dir, lock_timeout, write_line=write_line or _print_line)
        self._start()

    def _start(self) -> None:
        cell, write_line = self.cell, self._write_line
        command = cell.current_command()
        if command is None:  # finished since it was planned
            return
        pipe = subprocess.PIPE if write_line is not None else None
        env = dict(os.environ, PYTHONUNBUFFERED="1") if write_line is not None else None
        preexec = _terminate_with_parent(os.getpid()) if self._stop_with_parent and sys.platform == "linux" else None
        self.process = subprocess.Popen(command, cwd=cell.cwd, stdout=pipe, stderr=pipe, env=env, text=True,
                                        errors="replace", start_new_session=True, preexec_fn=preexec)
        if write_line is not None:
            for stream, is_stderr in ((self.process.stdout, False), (self.process.stderr, True)):
                relay = threading.Thread(target=_relay_lines, args=(stream, f"[{cell.name}] ", is_stderr, write_line),
                                         daemon=True)
                relay.start()
                self._relays.append(relay)

    def _still_waiting(self) -> bool:
        """While waiting for the run's lock: ``True`` until it is free (then the cell starts) or the time is up."""
        if self._waiting_until is None:
            return False
        run_dir = Path(self.cell.cwd, self.cell.run_dir)
        if not run_locked(run_dir):
            self._waiting_until = None
            self._start()
            return False
        if time.monotonic() > self._waiting_until:
            self._waiting_until = None
            self._status = 1
            (self._write_line or _print_line)(f"'{run_dir}' is still in use by another process: not started", True)
            return False
        return True

    def poll(self) -> Optional[int]:
        """Its exit status, or ``None`` while it runs (0 for a cell that had finished already)."""
        if self._still_waiting():
            return None
        if self.process is None:
            return self._status
        code = self.process.poll()
        if code is not None:
            self._join_relays()
        return code

    def wait(self, timeout: Optional[float] = None) -> Optional[int]:
        """Waits for it to end: its exit status, or ``None`` when ``timeout`` seconds passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._still_waiting():
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(0.1)
        if self.process is None:
            return self._status
        if deadline is not None:
            timeout = max(0.0, deadline - time.monotonic())
        try:
            code = self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        self._join_relays()
        return code

    def stop(self, signum: int = signal.SIGTERM) -> None:
        """Sends ``signum`` to the running recipe (it stops at its next safe point); a cell still
        waiting for its run's lock is not started."""
        if self._waiting_until is not None:
            self._waiting_until = None
            self._status = STOPPED_BEFORE_START
            return
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signum)

    def _join_relays(self) -> None:
        for relay in self._relays:
            relay.join(timeout=5)
        self._relays.clear()


def _relay_lines(stream: IO[str], prefix: str, is_stderr: bool, write_line: LineWriter) -> None:
    with stream:
        for line in stream:
            write_line(prefix + line.rstrip("\n"), is_stderr)


def _print_line(line: str, is_stderr: bool) -> None:
    print(line, file=sys.stderr if is_stderr else sys.stdout, flush=True)


RETRY_LOCK_TIMEOUT = 600.0
"""Seconds a Ray task waits for an earlier attempt's recipe process to release the run."""

STOPPED_BEFORE_START = 128 + signal.SIGTERM
"""The status of a Ray task cancelled before its recipe started (as a recipe stopped by SIGTERM)."""


def run_cell_task(cell: GridCell) -> int:
    """The body of a cell's Ray task: runs the recipe's process and returns its exit status.

    Ray's ``ray.cancel`` raises ``KeyboardInterrupt`` here (only between Python bytecodes, hence
    the short waits): the recipe then gets SIGTERM, saves a checkpoint at the end of its
    iteration and exits, and the task returns its status once it has.
    """
    process = None
    try:
        process = CellProcess(cell, write_line=_print_line, stop_with_parent=True, lock_timeout=RETRY_LOCK_TIMEOUT)
        while True:
            code = process.wait(timeout=0.25)
            if code is not None:
                return code
    except KeyboardInterrupt:
        if process is None:
            return STOPPED_BEFORE_START
        process.stop(signal.SIGTERM)
        return process.wait()
