"""Where a study's grid of runs trains: one after another, on a local process pool, or on Ray.

``recipes/study.py`` trains one run per (method, seed), a cell of the study's grid
(:class:`~torchrl_srpo.studies.cell_process.GridCell`). Every backend runs a cell as the
recipe module in its own process (``python -m torchrl_srpo.recipes.<module>``: a source checkout
or an installed package), so its env workers and torch threads end with it, an interrupted cell
resumes from its checkpoint as a run started by hand does, and the run directories are the same
whichever backend trained them:

=============  ==============================================================================
``backend``    the cells
=============  ==============================================================================
``inprocess``  one after another, started by the study's process (the default)
``pool``       ``workers`` at once on this machine (default: its CPU count); output lines
               prefixed ``[<method>-seed<k>]``
``ray``        one Ray task per cell, each reserving the CPUs / GPUs its run's config uses
               (``ray.num_cpus`` / ``ray.num_gpus`` override); on a local Ray started for the
               study (``ray.address=local``, the default, sized for ``workers`` cells when
               given) or on a running cluster (``ray.address=auto`` or ``host:port``)
=============  ==============================================================================

:func:`run_grid` draws one progress bar over the cells. SIGINT / SIGTERM (Ctrl-C) stop the
running cells at their next safe point (the recipe saves a checkpoint at the end of its
iteration; on Ray the task is cancelled and passes SIGTERM on) and start no new ones; a cell
that fails stops the others the same way. Either way the same study command continues the grid.

On a Ray cluster every node runs the cells with the driver's Python and paths: the project, its
environment and the study's ``root`` must lie at the same paths on every node (a shared file
system), as the driver evaluates the runs the nodes wrote.
"""
from __future__ import annotations

import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Mapping, Optional, Sequence

from tqdm import tqdm

from torchrl_srpo.studies.cell_process import STOPPED_BEFORE_START, CellProcess, GridCell
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.run import RunInterrupted

__all__ = ["BACKENDS", "BACKEND_OPTIONS", "BackendOptions", "GridBackend", "LocalBackend", "RayBackend",
           "check_ray_address", "grid_cells", "make_backend", "parse_backend_options", "run_grid", "run_resources"]

BACKENDS = ("inprocess", "pool", "ray")
BACKEND_OPTIONS = {"backend": "inprocess", "workers": "", "ray.address": "local", "ray.num_cpus": "",
                   "ray.num_gpus": ""}
"""The study options of this module and their defaults (``""``: chosen per backend / per run)."""
RAY_EXTRA = "pip install 'torchrl-srpo[ray]' (ray==2.58.0)"
RAY_CONNECT_TIMEOUT_S = 5.0
"""How long ``ray.address`` may take to answer before the study refuses it."""
RELEASE_LOCK_TIMEOUT = 600.0
"""Seconds a local cell waits for its run's lock: the recipe process of a killed study stops at its
next safe point (the end of its iteration) before it releases the run."""

INTERRUPTED_STATUSES = (128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM)
"""Exit statuses of a recipe stopped by SIGINT / SIGTERM (negative: stopped before its handlers were set)."""


@dataclass(frozen=True)
class BackendOptions:
    """The grid's backend options, checked (see the module docstring).

    Attributes:
        backend: one of :data:`BACKENDS`.
        workers: at most this many cells at once (``None``: the backend's default).
        ray_address: ``local``, ``auto`` or ``host:port``.
        ray_num_cpus: CPUs every Ray task reserves (``None``: what its run's config uses).
        ray_num_gpus: GPUs every Ray task reserves (``None``: what its run's config uses).
    """

    backend: str = "inprocess"
    workers: Optional[int] = None
    ray_address: str = "local"
    ray_num_cpus: Optional[float] = None
    ray_num_gpus: Optional[float] = None


def parse_backend_options(values: Mapping[str, str]) -> BackendOptions:
    """Checks the study's backend options (strings from the command line, keys of :data:`BACKEND_OPTIONS`).

    Raises:
        ConfigError: one line naming the option at fault.

    Examples:
        >>> parse_backend_options({"backend": "ray", "workers": "2", "ray.num_cpus": "1"})
        BackendOptions(backend='ray', workers=2, ray_address='local', ray_num_cpus=1.0, ray_num_gpus=None)
        >>> parse_backend_options({"backend": "dask"})
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: option 'backend' = 'dask': one of ['inprocess', 'pool', 'ray']
        >>> parse_backend_options({"workers": "2"})
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: option 'workers' = '2': runs one cell at a time with backend=inprocess; use backend=pool or backend=ray
    """
    values = {**BACKEND_OPTIONS, **values}
    backend = values["backend"]
    if backend not in BACKENDS:
        raise ConfigError(f"option 'backend' = {backend!r}: one of {list(BACKENDS)}")
    workers = None
    if values["workers"] != "":
        if backend == "inprocess":
            raise ConfigError(f"option 'workers' = {values['workers']!r}: runs one cell at a time with "
                              "backend=inprocess; use backend=pool or backend=ray")
        workers = _positive(values["workers"], "workers", int)
    set_ray = [key for key in BACKEND_OPTIONS if key.startswith("ray.") and values[key] != BACKEND_OPTIONS[key]]
    if set_ray and backend != "ray":
        raise ConfigError(f"option '{set_ray[0]}' = {values[set_ray[0]]!r} is for backend=ray (got backend={backend})")
    address = values["ray.address"].strip()
    if address not in ("local", "auto"):
        _host_and_port(address)
    num_cpus = _positive(values["ray.num_cpus"], "ray.num_cpus", float) if values["ray.num_cpus"] else None
    num_gpus = None
    if values["ray.num_gpus"]:
        num_gpus = _positive(values["ray.num_gpus"], "ray.num_gpus", float, allow_zero=True)
    return BackendOptions(backend, workers, address, num_cpus, num_gpus)


def _positive(text: str, key: str, kind: type, allow_zero: bool = False) -> Any:
    try:
        value = kind(text)
    except ValueError:
        value = None
    if value is None or not math.isfinite(value) or not (value >= 0 if allow_zero else value > 0):
        bound = ">= 0" if allow_zero else "> 0"
        what = "an integer" if kind is int else "a finite number"
        raise ConfigError(f"option '{key}' = {text!r}: expected {what} {bound}")
    return value


def _host_and_port(address: str) -> tuple[str, int]:
    host, colon, port = address.rpartition(":")
    if address.startswith("ray://"):
        raise ConfigError(f"option 'ray.address' = {address!r}: Ray Client addresses are not supported (the "
                          "cells write to the study's folder): run the study on a node of the cluster with "
                          "ray.address=auto or ray.address=<head>:6379")
    if not colon or not host or not port.isdigit():
        raise ConfigError(f"option 'ray.address' = {address!r}: expected local, auto or host:port (e.g. "
                          "10.0.0.1:6379, the head node's GCS port)")
    return host.strip("[]"), int(port)


def check_ray_address(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> str:
    """Checks that a Ray cluster answers at ``address`` within ``timeout_s`` (``ray.init`` would hang).

    ``auto`` is resolved as Ray resolves it (``RAY_ADDRESS``, else the cluster ``ray start``
    started on this machine). Only the TCP connection is tried, not Ray itself.

    Returns:
        the ``host:port`` that answered.

    Raises:
        ConfigError: one line naming the address.

    Examples:
        >>> check_ray_address("127.0.0.1:1", timeout_s=1)
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: option 'ray.address' = '127.0.0.1:1': no Ray cluster answers there within 1 s (Connection refused)
    """
    resolved = address
    if address == "auto":
        from ray._private import services  # how ray.init(address="auto") resolves it

        try:
            resolved = services.canonicalize_bootstrap_address("auto")
        except ConnectionError:
            raise ConfigError("option 'ray.address' = 'auto': no running Ray cluster found on this machine "
                              "(start one with `ray start --head`, or give host:port)") from None
    host, port = _host_and_port(resolved)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as err:
        shown = repr(address) if resolved == address else f"{address!r} ({resolved})"
        reason = err.strerror or ("timed out" if isinstance(err, TimeoutError) else str(err) or type(err).__name__)
        raise ConfigError(f"option 'ray.address' = {shown}: no Ray cluster answers there within "
                          f"{timeout_s:g} s ({reason})") from None
    return resolved


def run_resources(cfg: Any) -> tuple[float, float]:
    """The CPUs and GPUs a run of config ``cfg`` uses: what its cell reserves on Ray.

    CPUs: its torch threads (``num_threads``, 1 when ``null``), or its highway-env worker
    processes if more (``env.highway.backend=highway_env``); GPUs: 1 on a CUDA device.

    Examples:
        >>> from torchrl_srpo.training.config import PPOTrainConfig, load_config
        >>> run_resources(load_config(PPOTrainConfig))
        (1.0, 0.0)
        >>> run_resources(load_config(PPOTrainConfig, overrides=["num_threads=2"]))
        (2.0, 0.0)
    """
    threads = cfg.get("num_threads") or 1
    env = cfg.env
    env_workers = env.num_envs if env.name == "highway" and env.highway.backend == "highway_env" else 1
    gpus = 1.0 if str(cfg.device).startswith("cuda") else 0.0
    return float(max(threads, env_workers)), gpus


class GridBackend:
    """What starts, watches and stops the cells of a grid (a context: open around :func:`run_grid`).

    Attributes:
        name: the backend's name.
        max_running: at most this many cells at once (``None``: no limit here).
    """

    name = "?"
    max_running: Optional[int] = None

    def __enter__(self) -> GridBackend:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        pass

    def start(self, cell: GridCell) -> Hashable:
        """Starts ``cell``; returns its handle."""
        raise NotImplementedError

    def finished(self, handles: Sequence[Hashable], timeout: float) -> list[tuple[Hashable, Optional[int], str]]:
        """The cells among ``handles`` that ended, waiting up to ``timeout`` s for one: ``(handle, status, error)``.

        ``status`` is the recipe's exit status, ``None`` when the backend lost the cell
        (``error`` then says why).
        """
        raise NotImplementedError

    def stop(self, handle: Hashable, signum: int) -> None:
        """Asks the cell to stop at its next safe point."""
        raise NotImplementedError


class LocalBackend(GridBackend):
    """Cells as child processes of this one: ``inprocess`` (one at a time) and ``pool``.

    Args:
        name: ``inprocess`` or ``pool``.
        max_running: at most this many cells at once.
        prefix_output: relay each cell's output lines prefixed ``[<name>]`` (above the
            progress bar); ``False``: the cell writes to the terminal directly.
    """

    def __init__(self, name: str, max_running: int, prefix_output: bool) -> None:
        self.name = name
        self.max_running = max_running
        self._write_line = _write_above_bar if prefix_output else None

    def start(self, cell: GridCell) -> CellProcess:
        # the recipe stops with the study, even a SIGKILLed one; a study started again meanwhile
        # waits (responsively) for the stopping recipe to release the run
        return CellProcess(cell, self._write_line, stop_with_parent=True, lock_timeout=RELEASE_LOCK_TIMEOUT,
                           wait_in_poll=True)

    def finished(self, handles: Sequence[CellProcess], timeout: float) -> list[tuple[Hashable, Optional[int], str]]:
        deadline = time.monotonic() + timeout
        while True:
            ended = [(handle, code, "") for handle in handles if (code := handle.poll()) is not None]
            if ended or time.monotonic() >= deadline:
                return ended
            time.sleep(min(0.1, timeout))

    def stop(self, handle: CellProcess, signum: int) -> None:
        handle.stop(signum)


def _write_above_bar(line: str, is_stderr: bool) -> None:
    tqdm.write(line, file=sys.stderr if is_stderr else sys.stdout)


class RayBackend(GridBackend):
    """One Ray task per cell (see the module docstring).

    A driver that called ``ray.init`` already keeps its Ray (``ray.address`` is only
    checked); otherwise the study connects to ``ray.address`` (a local Ray is started with room
    for ``workers`` cells, or with this machine's CPUs) and disconnects after the grid.

    Args:
        options: the checked options.
        cells: the grid's cells (the largest must fit on one node of the cluster).
    """

    name = "ray"

    def __init__(self, options: BackendOptions, cells: Sequence[GridCell]) -> None:
        self.options = options
        self.max_running = options.workers
        self._largest_cpus = max((cell.num_cpus for cell in cells), default=1.0)
        self._largest_gpus = max((cell.num_gpus for cell in cells), default=0.0)
        self._started_ray = False
        self._cancelled: set = set()
        self._task = None

    def __enter__(self) -> RayBackend:
        import ray
        from ray import cloudpickle

        from torchrl_srpo.studies import cell_process

        if not ray.is_initialized():
            address = self.options.ray_address
            kwargs: dict[str, Any] = {}
            if address == "local" and self.options.workers is not None:
                kwargs["num_cpus"] = self.options.workers * max(self._largest_cpus, 1.0)
            try:
                ray.init(address=address, include_dashboard=False, **kwargs)
            except Exception as err:  # raised by Ray before any cell started
                raise ConfigError(f"option 'ray.address' = {address!r}: ray.init failed: "
                                  f"{_last_line(err)}") from None
            self._started_ray = True
        try:
            self._check_cells_fit(ray)
        except BaseException:
            self.__exit__()
            raise
        cloudpickle.register_pickle_by_value(cell_process)  # the workers need not import torch
        self._task = ray.remote(max_retries=2)(cell_process.run_cell_task)
        return self

    def _check_cells_fit(self, ray: Any) -> None:
        nodes = [node["Resources"] for node in ray.nodes() if node.get("Alive")]
        if not any(node.get("CPU", 0) >= self._largest_cpus and node.get("GPU", 0) >= self._largest_gpus
                   for node in nodes):
            largest = max((node.get("CPU", 0) for node in nodes), default=0)
            raise ConfigError(f"a run's task needs {self._largest_cpus:g} CPUs and {self._largest_gpus:g} GPUs "
                              f"(ray.num_cpus / ray.num_gpus, else its config), more than any node of the Ray "
                              f"has (largest: {largest:g} CPUs): it would wait forever")

    def __exit__(self, *exc_info: Any) -> None:
        if self._started_ray:
            import ray

            ray.shutdown()
            self._started_ray = False

    def start(self, cell: GridCell) -> Any:
        return self._task.options(num_cpus=cell.num_cpus, num_gpus=cell.num_gpus,
                                  name=f"study cell {cell.name}").remote(cell)

    def finished(self, handles: Sequence[Any], timeout: float) -> list[tuple[Hashable, Optional[int], str]]:
        import ray
        from ray.exceptions import RayError, TaskCancelledError

        ready, _ = ray.wait(list(handles), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = ray.wait(list(handles), num_returns=len(handles), timeout=0)
        ended = []
        for ref in ready:
            try:
                ended.append((ref, int(ray.get(ref)), ""))
            except TaskCancelledError:  # cancelled before it started
                ended.append((ref, STOPPED_BEFORE_START, ""))
            except RayError as err:
                ended.append((ref, None, _last_line(err)))
            self._cancelled.discard(ref)
        return ended

    def stop(self, handle: Any, signum: int) -> None:
        import ray

        if handle not in self._cancelled:  # a second cancel would kill the task, not its recipe
            self._cancelled.add(handle)
            ray.cancel(handle)


def _last_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[-1] if lines else type(err).__name__


def require_ray() -> None:
    """Raises ConfigError (naming the extra to install) unless Ray can be imported."""
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"option 'backend' = 'ray': Ray is not installed ({err}); {RAY_EXTRA}") from None


def grid_cells(study: Any, plans: Sequence[Any], options: BackendOptions) -> list[GridCell]:
    """The cells that train or resume the planned runs of a study, their configs checked.

    Every config is loaded here, before any training starts: a bad override or a damaged
    ``config.yaml`` fails at once, naming its key or file. A cell reserves what its config
    uses (:func:`run_resources`) unless ``ray.num_cpus`` / ``ray.num_gpus`` say otherwise.

    Args:
        study: the :class:`~torchrl_srpo.studies.definitions.Study` (its methods name the recipes).
        plans: its :class:`~torchrl_srpo.studies.definitions.RunPlan` s (those to skip are left out).
        options: the backend options.
    """
    from torchrl_srpo.training.config import load_config
    from torchrl_srpo.training.registry import RECIPES
    from torchrl_srpo.studies.definitions import resume_argv

    cells = []
    for plan in plans:
        if plan.action == "skip":
            continue
        recipe = RECIPES[study.methods[plan.method].recipe]
        cfg = load_config(recipe.schema, recipe.defaults, plan.argv) if plan.action == "train" else plan.config
        num_cpus, num_gpus = run_resources(cfg)
        script = recipe.argv(sys.executable)  # python -m torchrl_srpo.recipes.<module>: a checkout or a wheel
        cells.append(GridCell(
            name=plan.run_dir.name,
            run_dir=str(plan.run_dir),
            command=[*script, *plan.argv],  # a fresh run clears an earlier attempt's leftovers
            resume_command=[*script, *resume_argv(plan.run_dir, plan.overrides)],
            cwd=os.getcwd(),
            num_cpus=options.ray_num_cpus if options.ray_num_cpus is not None else num_cpus,
            num_gpus=options.ray_num_gpus if options.ray_num_gpus is not None else num_gpus,
            total_frames=cfg.collector.total_frames,
        ))
    return cells


def make_backend(options: BackendOptions, cells: Sequence[GridCell]) -> GridBackend:
    """The backend ``options`` name, checked before any training starts.

    ``backend=ray`` needs Ray importable, and a ``ray.address`` other than ``local`` must
    answer within :data:`RAY_CONNECT_TIMEOUT_S` (see :func:`check_ray_address`).

    Raises:
        ConfigError: one line naming the option at fault.

    Examples:
        >>> make_backend(BackendOptions("pool", workers=2), cells=[]).max_running
        2
    """
    if options.backend == "inprocess":
        return LocalBackend("inprocess", 1, prefix_output=False)
    if options.backend == "pool":
        return LocalBackend("pool", options.workers or os.cpu_count() or 1, prefix_output=True)
    require_ray()
    if options.ray_address != "local":
        check_ray_address(options.ray_address, RAY_CONNECT_TIMEOUT_S)
    return RayBackend(options, cells)


def run_grid(cells: Sequence[GridCell], backend: GridBackend, description: str, finished: int = 0,
             on_start: Optional[Callable[[], Any]] = None) -> None:
    """Trains every cell on ``backend`` under one progress bar; returns once every cell has finished.

    SIGINT / SIGTERM received meanwhile are passed on to the running cells, once per signal
    (the first stops them at their next safe point); no new cell starts after one, nor after a
    cell failed (the running ones are stopped at their safe point).

    Args:
        cells: the cells to train, in the order to start them.
        backend: the backend (entered here).
        description: the progress bar's label.
        finished: cells of the grid finished before (the bar starts there).
        on_start: called once the backend has started (e.g. connected to Ray), before the
            first cell; not called when the backend refuses to start.

    Raises:
        ConfigError: a cell failed (naming its run directory and its status).
        RunInterrupted: a signal stopped the grid (exit status 128 + signal number).
    """
    if not cells:  # every run of the grid has finished: no backend to start
        if on_start is not None:
            on_start()
        return
    received: list[int] = []
    previous = _catch_signals(received)
    try:
        with backend:
            if on_start is not None:
                on_start()
            with tqdm(total=finished + len(cells), initial=finished, desc=description, unit="run",
                      dynamic_ncols=True) as bar:
                failures = _train_cells(cells, backend, bar, received)
    finally:
        _restore_signals(previous)
    if failures:
        raise ConfigError("; ".join(failures) + "; run the same study command again to continue")
    if received:
        name = signal.Signals(received[0]).name
        raise RunInterrupted(f"{name}: the study stopped; the runs it was training saved a checkpoint: run the same "
                             "study command again to continue", 128 + received[0])


def _train_cells(cells: Sequence[GridCell], backend: GridBackend, bar: tqdm, received: list[int]) -> list[str]:
    """:func:`run_grid`'s loop, inside the backend's context; returns the failures, one line each."""
    pending, running = list(cells), {}
    failures: list[str] = []
    forwarded, stopping = 0, False
    try:
        while pending or running:
            if (received or failures) and not stopping:
                stopping = True
                pending.clear()
                if failures and not received:
                    for handle in running:
                        backend.stop(handle, signal.SIGTERM)
            while forwarded < len(received):  # each signal passed on once
                for handle in running:
                    backend.stop(handle, received[forwarded])
                forwarded += 1
            while pending and (backend.max_running is None or len(running) < backend.max_running):
                cell = pending.pop(0)
                running[backend.start(cell)] = cell
            bar.set_postfix(running=len(running))
            for handle, status, error in backend.finished(list(running), timeout=0.25):
                cell = running.pop(handle)
                if status == 0:
                    bar.set_postfix(running=len(running), refresh=False)
                    bar.update(1)
                elif not (stopping and status in INTERRUPTED_STATUSES):
                    reason = f"exited with status {status}" if status is not None else f"was lost: {error}"
                    failures.append(f"run '{cell.run_dir}' {reason}")
    except BaseException:  # an error of the study itself: its cells stop at their safe point too
        _stop_and_wait(backend, running)
        raise
    return failures


def _stop_and_wait(backend: GridBackend, running: dict, timeout: float = 120.0) -> None:
    """After an unexpected error in the study: stops the running cells and waits for them (bounded)."""
    try:
        for handle in running:
            backend.stop(handle, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while running and time.monotonic() < deadline:
            for handle, _, _ in backend.finished(list(running), timeout=0.5):
                running.pop(handle)
    except Exception:  # the backend itself is gone: nothing left to wait for
        pass


def _catch_signals(received: list[int]) -> dict:
    def record(signum: int, frame: Any) -> None:
        received.append(signum)

    previous = {}
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, record)
    except ValueError:  # not the main thread: no signal handling
        pass
    return previous


def _restore_signals(previous: dict) -> None:
    for signum, handler in previous.items():
        signal.signal(signum, handler)
