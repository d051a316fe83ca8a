"""One owner for a training run: its config, run directory, state, checkpointed objects and resources.

A recipe opens an :class:`Experiment` from its command line, registers what it builds and
iterates its batches::

    experiment = Experiment.from_command_line(argv, recipe="ppo_srpo")
    with experiment:                                  # closes envs / collectors on every exit
        env = experiment.closing(builders.make_env(...))
        ...
        experiment.track(actor=actor, optimizer=optimizer)   # restored from the checkpoint
        for data in experiment.batches(env, collector):
            ...
            experiment.log(data.numel(), metrics)     # counts, logs, checkpoints when due
        return finish_run(experiment, actor)

The lifecycle never falsifies the run directory:

* a fresh run refuses a folder that holds a run (and clears the leftovers of one that saved no
  checkpoint); a resume checks the requested overrides against the run's config *before*
  writing anything and refuses those that change what was trained (:data:`RESUMABLE_KEYS` may
  change; each change is recorded as a new segment of :attr:`RunState.segments`);
* checkpoints carry a checksum and the last two are kept (see :class:`RunDirectory`);
* SIGINT / SIGTERM stop the run at the end of the current iteration with a last checkpoint and
  one line saying how to resume; every exit, normal or not, closes the env worker processes;
* a write that fails (a full disk, a file-size limit, no permission) leaves the files as they
  were and ends in one line naming the file, the cause and the command that resumes the run.
"""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import torch
from omegaconf import OmegaConf
from tqdm import tqdm

from torchrl_srpo.training.builders.collectors import FrameBudget, make_collector
from torchrl_srpo.training.checkpoints import config_changes, trained_config
from torchrl_srpo.training.config import ConfigError, load_config, to_container
from torchrl_srpo.training.registry import RECIPES, Recipe, get_recipe, read_run_config
from torchrl_srpo.training.run import (
    CheckpointError,
    RunDirectory,
    RunFiles,
    RunInterrupted,
    io_error_message,
    is_io_error,
)
from torchrl_srpo.training.curves import CURVE_FILE, LearningCurve
from torchrl_srpo.training.state import RunState, rng_state, set_rng_state

__all__ = ["RESUMABLE_KEYS", "Experiment", "ResumeRefused", "RunInterrupted", "config_changes", "resume_config"]

RESUMABLE_KEYS = ("collector.total_frames", "run.progress", "run.logger", "run.checkpoint_interval", "run.label",
                  "num_threads", "device", "compile", "eval.")
"""Config keys (or prefixes) a resume may change: they do not alter what was trained so far."""
CURVE_STATE = "eval_curve_csv"  # a checkpoint's copy of eval_curve.csv: every evaluation up to it
METRICS_STATE = "metrics_csv"  # a checkpoint's copy of metrics.csv: every row logged up to it


class ResumeRefused(ConfigError):
    """A resume would change what the run was trained with (the message names the keys and values)."""


def _is_resumable(key: str) -> bool:
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUMABLE_KEYS)


def resume_config(path: str | Path, overrides: Sequence[str] = ()) -> tuple[Recipe, Any, dict[str, list]]:
    """The config a resume of the run in ``path`` with ``overrides`` would train with, checked.

    Only :data:`RESUMABLE_KEYS` may differ from the run's saved config; nothing is written.
    A study calls it for every existing run before any training starts.

    Args:
        path: the run directory.
        overrides: ``key=value`` overrides of the resume.

    Returns:
        ``(recipe, config, changes)``: the run's recipe, the resolved config (its ``resume``
        set to ``path``) and ``{key: [saved, requested]}`` of what the resume changes.

    Raises:
        ResumeRefused: an override changes what the run was trained with (naming the keys
            and both values).
        ConfigError: ``path`` is not a run directory, or an override is bad.
    """
    path = Path(path)
    if not (path / RunFiles.CONFIG).is_file():
        raise ConfigError(f"resume: '{path}' is not a run directory (no {RunFiles.CONFIG})")
    saved = read_run_config(path)
    spec = get_recipe(saved.recipe)
    cfg = load_config(spec.schema, path / RunFiles.CONFIG, [item for item in overrides if not item.startswith("resume=")])
    cfg.resume = str(path)
    changes = config_changes(saved, cfg)
    refused = {key: change for key, change in changes.items() if not _is_resumable(key)}
    if refused:
        listed = ", ".join(f"{key}={new!r} (trained with {old!r})" for key, (old, new) in refused.items())
        raise ResumeRefused(
            f"resume: {listed} would change what '{path}' was trained with; a resume may only change "
            f"{', '.join(k + '*' if k.endswith('.') else k for k in RESUMABLE_KEYS)}; "
            "start a new run (another run.name) to train with other values")
    return spec, cfg, changes


def _summary_iteration(run: RunDirectory, state: RunState) -> int:
    """The iteration a run's ``summary.json`` was written at (the checkpoint's where it does not say)."""
    try:
        return int(json.loads(run.summary_path.read_text())["iterations"])
    except (OSError, ValueError, KeyError, TypeError):
        return state.iteration


def _free_path(folder: Path, stem: str, suffix: str = ".json") -> Path:
    """``folder/stem.json``, or ``stem-2.json``, ... where that name is taken (nothing is overwritten)."""
    path, index = folder / f"{stem}{suffix}", 2
    while path.exists():
        path, index = folder / f"{stem}-{index}{suffix}", index + 1
    return path


def _argv_value(argv: Sequence[str], key: str) -> str | None:
    values = [item.split("=", 1)[1] for item in argv if item.startswith(f"{key}=")]
    return values[-1] if values else None


def check_srpo_overrides(spec: Recipe, cfg: Any, argv: Sequence[str]) -> None:
    """Refuses ``srpo.*`` keys on a command line whose run trains without SRPO (they would change nothing).

    Raises:
        ConfigError: naming the keys, the recipe, and what to pass instead.

    Examples:
        >>> from torchrl_srpo.training.registry import get_recipe
        >>> spec = get_recipe("ppo")
        >>> cfg = load_config(spec.schema, spec.defaults, ["srpo.lam=2"])
        >>> check_srpo_overrides(spec, cfg, ["srpo.lam=2"])
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: config key 'srpo.lam' (command line): recipe 'ppo' trains without SRPO (srpo.enabled=false), so it would change nothing; drop it, or train recipe=ppo_srpo
    """
    keys = [item.split("=", 1)[0] for item in argv if item.startswith("srpo.") and not item.startswith("srpo.enabled=")]
    if not keys or cfg.srpo.enabled:
        return
    shaped = [other.name for other in RECIPES.values() if other.module == spec.module and other.name != spec.name
              and load_config(other.schema, other.defaults, check_device=False).srpo.enabled]
    instead = f"train recipe={shaped[0]}" if shaped else "pass srpo.enabled=true"
    named = f"config key '{keys[0]}'" if len(keys) == 1 else f"config keys {keys}"
    raise ConfigError(f"{named} (command line): recipe '{spec.name}' trains without SRPO (srpo.enabled=false), "
                      f"so {'it' if len(keys) == 1 else 'they'} would change nothing; drop {'it' if len(keys) == 1 else 'them'}, "
                      f"or {instead}")


def _check_optimizer_state(optimizer: torch.optim.Optimizer) -> None:
    """Refuses optimizer state whose tensors do not have their parameters' shapes.

    ``Optimizer.load_state_dict`` matches state to parameters by position only; a fused or
    foreach step on a wrongly shaped moment reads out of bounds instead of raising.
    """
    for group in optimizer.param_groups:
        for index, param in enumerate(group["params"]):
            for key, value in optimizer.state.get(param, {}).items():
                if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape != param.shape:
                    raise ValueError(f"optimizer state '{key}' of parameter {index} has shape {list(value.shape)}, "
                                     f"the parameter {list(param.shape)}")


class Experiment:
    """A training run (BenchMARL's ``Experiment``): see the module docstring.

    Build it with :meth:`from_command_line`. Use it as a context manager: leaving the block,
    normally or by an error, closes every resource registered with :meth:`closing` (env worker
    processes included) and releases the run directory.

    Args:
        recipe: the registered recipe it trains.
        cfg: the resolved config.
        run: the opened run directory.
        checkpoint: the checkpoint to resume from (``None``: a fresh run).
        changes: the config changes of this segment (``{key: [old, new]}``).

    Attributes:
        cfg: the config.
        run: the :class:`RunDirectory`.
        state: the :class:`RunState` (iteration, frames, clock, initial evaluation, RNG).
    """

    def __init__(self, recipe: Recipe, cfg: Any, run: RunDirectory, checkpoint: Mapping | None = None,
                 changes: Mapping[str, list] | None = None) -> None:
        self.recipe, self.cfg, self.run = recipe, cfg, run
        self._checkpoint = checkpoint
        self.state = RunState() if checkpoint is None else RunState.from_checkpoint(checkpoint)
        self.state.start_segment(changes or {})
        self._tracked: dict[str, Any] = {}
        self._resources: list[Any] = []
        self._saved_iteration = self.state.iteration if checkpoint is not None else -1
        self._stop_signal: int | None = None
        self._in_loop = False
        self._previous_handlers: dict[int, Any] = {}
        self.bar: tqdm | None = None
        self.budget: FrameBudget | None = None
        saved_curve = checkpoint.get(CURVE_STATE) if checkpoint is not None else None
        # the curve is part of the run's state: a resumed run goes on from its checkpoint's rows
        self.curve = LearningCurve(cfg, LearningCurve.parse(saved_curve) if saved_curve else None)

    # ------------------------------------------------------------------ opening
    @classmethod
    def from_command_line(cls, argv: Sequence[str], recipe: str) -> Experiment | None:
        """Parses a recipe's command line and opens (or resumes) its run directory.

        ``recipe=<name>`` picks another recipe trained by the same module (e.g. ``recipe=ppo``
        for :mod:`torchrl_srpo.recipes.ppo_srpo`: its YAML defaults). ``resume=<run dir>`` continues that
        run from its last intact checkpoint: the saved config is used, overrides of
        :data:`RESUMABLE_KEYS` apply (e.g. a larger ``collector.total_frames``) and any other
        change is refused before anything is written.

        Args:
            argv: ``key=value`` overrides.
            recipe: the recipe module's own recipe (its default).

        Returns:
            The experiment, or ``None`` when ``print_config=true`` (the resolved config was
            printed and nothing was created).

        Raises:
            ConfigError: naming the key or file at fault, before anything is created or
                overwritten.
        """
        argv = list(argv)
        own = get_recipe(recipe)
        spec = get_recipe(_argv_value(argv, "recipe") or recipe, where="config key 'recipe' =")
        if spec.module != own.module:
            raise ConfigError(f"config key 'recipe' = {spec.name!r}: trained by {spec.command}, "
                              f"not {own.command}")
        resume = _argv_value(argv, "resume")
        if resume:
            return cls._resume(Path(resume), [item for item in argv if not item.startswith("resume=")], own)
        # the task's own defaults (e.g. highway's) apply once the command line has named the task
        env_name = load_config(spec.schema, spec.defaults, argv, check_device=False).env.name
        cfg = load_config(spec.schema, spec.defaults_files(env_name), argv)
        check_srpo_overrides(spec, cfg, argv)
        if cfg.print_config:
            print(OmegaConf.to_yaml(cfg))
            return None
        name = cfg.run.name or f"{cfg.recipe}-{cfg.env.name}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        run = RunDirectory.create(Path(cfg.run.root) / name, logger=cfg.run.logger)
        try:
            run.save_config(cfg)
        except BaseException:
            run.close()
            raise
        return cls(spec, cfg, run)

    @classmethod
    def _resume(cls, path: Path, overrides: list[str], own: Recipe) -> Experiment | None:
        spec, cfg, changes = resume_config(path, overrides)
        if spec.module != own.module:
            raise ConfigError(f"resume: '{path}' is a '{spec.name}' run: resume it with "
                              f"{spec.command} resume={path}")
        if cfg.print_config:
            print(OmegaConf.to_yaml(cfg))
            return None
        run = RunDirectory.open(path, logger=cfg.run.logger)
        try:
            checkpoint = run.load_checkpoint()
            trained_cfg = trained_config(checkpoint, spec)
            if trained_cfg is not None:
                mismatch = {k: v for k, v in config_changes(trained_cfg, cfg).items() if not _is_resumable(k)}
                if mismatch:
                    raise ConfigError(f"resume: '{run.config_path}' does not match the config its checkpoint "
                                      f"was trained with at {sorted(mismatch)}; restore it")
            state = RunState.from_checkpoint(checkpoint)
            # the budget is whole batches: a run killed after its last checkpoint (e.g. 151,040 frames
            # of 150,000) but before its summary is finished, not asked to shrink
            budget = FrameBudget.plan(cfg.collector, cfg.env, cfg.env.num_envs)
            if budget.iterations * budget.frames_per_batch < state.frames:
                raise ConfigError(f"resume: collector.total_frames={cfg.collector.total_frames} is below the "
                                  f"{state.frames} frames '{path}' has already trained")
            # the curve is part of the run's state: restored from the checkpoint where the file lost rows
            run.restore_metrics(checkpoint.get(METRICS_STATE), state.iteration, run.checkpoint_path)
            if run.summary_path.is_file() and cfg.collector.total_frames > state.frames:
                # it describes an earlier end of the run, not the training that follows: kept aside,
                # named by its own iteration (after a fallback to the previous checkpoint, a later one)
                run.summary_path.rename(_free_path(run.path, f"summary_at_iteration_{_summary_iteration(run, state)}"))
            run.save_config(cfg)
        except BaseException:
            run.close()
            raise
        return cls(spec, cfg, run, checkpoint, changes)

    # ------------------------------------------------------------------ resources and state
    def closing(self, resource: Any) -> Any:
        """Registers ``resource`` (an env, a collector) to be shut down when the experiment exits."""
        if resource is not None:
            self._resources.append(resource)
        return resource

    def collector(self, env: Any, policy: Any, *, probes: Any = None) -> Any:
        """The run's collector of what is left of its frame budget (``None`` when nothing is left).

        The one place where ``collector.total_frames`` becomes iterations: :attr:`budget` (a
        :class:`~torchrl_srpo.training.builders.FrameBudget`) holds them, a resumed run collects
        the iterations after its checkpoint's, and ``probes`` (on-policy SRPO probes) take their
        frames out of the budget. The collector is shut down when the experiment exits.
        """
        num_envs = env.batch_size.numel()
        self.budget = FrameBudget.plan(self.cfg.collector, self.cfg.env, num_envs, probes)
        asked, planned = int(self.cfg.collector.total_frames), self.budget.planned_frames(probes)
        if planned != asked:  # stated once, as the run starts: what it collects is not what was asked
            batches = f"{self.budget.iterations:,} batch{'es' if self.budget.iterations != 1 else ''}"
            print(f"collector.total_frames={asked:,} rounds up to {planned:,} frames: {batches} of {max(1, num_envs)} "
                  f"envs x {self.budget.frames_per_batch // max(1, num_envs)} steps"
                  + (" and the on-policy probes" if probes is not None else ""))
        return self.closing(make_collector(env, policy, self.cfg.collector, self.cfg.env, self.cfg.device,
                                           iterations_done=self.state.iteration, budget=self.budget))

    def track(self, **objects: Any) -> None:
        """Registers the objects to checkpoint (``None`` is skipped); a resumed run loads their state.

        Raises:
            CheckpointError: the checkpoint lacks one of them or its state does not fit, naming both.
        """
        self._tracked.update({name: obj for name, obj in objects.items() if obj is not None})
        if self._checkpoint is None:
            return
        states = self._checkpoint["state"]
        for name, obj in objects.items():
            if obj is None:
                continue
            if name not in states:
                raise CheckpointError(f"checkpoint '{self.run.checkpoint_path}' has no state '{name}' "
                                      f"(it holds {sorted(states)})")
            try:
                obj.load_state_dict(states[name])
                if isinstance(obj, torch.optim.Optimizer):
                    _check_optimizer_state(obj)
            except (RuntimeError, KeyError, ValueError) as err:
                raise CheckpointError(f"checkpoint '{self.run.checkpoint_path}': state '{name}' does not fit: "
                                      f"{str(err).splitlines()[0]}") from None

    def save(self) -> None:
        """Checkpoints the tracked objects, the run state and the config (checksummed, atomically)."""
        self.run.save_checkpoint({
            "recipe": self.cfg.recipe,
            "config": to_container(self.cfg),
            "run_state": self.state.state_dict(),
            "state": {name: obj.state_dict() for name, obj in self._tracked.items()},
            CURVE_STATE: self.curve.text() if self.curve.rows else None,
            METRICS_STATE: self.run.metrics_text,
        })
        self._saved_iteration = self.state.iteration

    # ------------------------------------------------------------------ the loop
    def batches(self, env: Any, collector: Any) -> Iterator[Any]:
        """The collector's batches, resumable and interruptible.

        Before each batch the env is re-seeded with ``seed + iteration`` (the collector resets
        every env at each batch) and the RNG states of a resumed run are restored right before
        the first one, so a resumed run collects exactly what the uninterrupted run would have.
        After each batch (once :meth:`log` counted it) a pending SIGINT / SIGTERM stops the run.

        Args:
            env: the collector's env.
            collector: a collector, or ``None`` when a resumed run has no frames left.
        """
        cfg, state = self.cfg, self.state
        if collector is None:
            print(f"{cfg.recipe}: collector.total_frames={cfg.collector.total_frames} already trained "
                  f"({state.frames} frames); finishing the run")
        total = state.frames + (collector.total_frames if collector is not None else 0)
        self.bar = tqdm(total=total, initial=state.frames, unit="frames", disable=not cfg.run.progress,
                        dynamic_ncols=True)
        self._in_loop = True
        try:
            self._stop_if_asked()
            state.restore_rng()
            self._write_curve()  # a resumed run's file holds its checkpoint's rows, no later ones
            self._evaluate_curve_if_due()  # the policy before training
            env.set_seed(cfg.seed + state.iteration)
            for data in collector if collector is not None else ():
                yield data
                self._stop_if_asked()
                env.set_seed(cfg.seed + state.iteration)
            if state.iteration != self._saved_iteration:
                self.save()
        finally:
            self._in_loop = False
            self.bar.close()

    def log(self, frames: int, row: Mapping[str, Any], **postfix: Any) -> None:
        """Counts a batch of ``frames`` frames, logs ``row`` and checkpoints every ``run.checkpoint_interval``."""
        state = self.state
        state.advance(frames)
        self.run.log({"iteration": state.iteration, "frames": state.frames, **row})
        last = self.budget is not None and state.iteration >= self.budget.iterations
        if self.curve.due(state.frames) or (last and self.curve.enabled and self.curve.last_frames != state.frames):
            self._evaluate_curve()  # at each interval, and the final policy wherever the last one ended
        if self.bar is not None:
            self.bar.update(int(frames))
            self.bar.set_postfix(ret=f"{row.get('episode_return', float('nan')):.1f}", **postfix)
        if state.iteration % self.cfg.run.checkpoint_interval == 0:
            self.save()

    def _evaluate_curve_if_due(self) -> None:
        if self.curve.due(self.state.frames):
            self._evaluate_curve()

    def _evaluate_curve(self) -> None:
        """Scores the tracked actor for the learning curve, off the training clock and its RNG streams."""
        actor = self._tracked.get("actor")
        if actor is None or not self.curve.enabled:
            return
        start, rng = time.perf_counter(), rng_state()
        try:
            self.curve.record(actor, self.state.iteration, self.state.frames)
        finally:
            set_rng_state(rng)  # training draws the same numbers with or without a curve
            self.state.exclude(time.perf_counter() - start)
        self._write_curve()

    def _write_curve(self) -> None:
        if self.curve.rows:
            self.run.write_text(CURVE_FILE, self.curve.text())

    @property
    def resume_command(self) -> str:
        """The command that continues this run (printed when a signal stops it)."""
        return f"{self.recipe.command} resume={self.run.path}"

    # ------------------------------------------------------------------ signals and exit
    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._in_loop and self._stop_signal is None:
            self._stop_signal = signum  # stop at the end of this iteration
            return
        self._stop_signal = signum
        self._raise_interrupted()

    def _stop_if_asked(self) -> None:
        if self._stop_signal is None:
            return
        if self.state.iteration != self._saved_iteration and self._tracked:
            self.save()
        self._raise_interrupted()

    def _raise_interrupted(self) -> None:
        name = signal.Signals(self._stop_signal).name
        if self._saved_iteration < 0:
            message = "no checkpoint was saved yet: run the same command again to start over"
        else:
            message = f"last checkpoint at iteration {self._saved_iteration}; resume with: {self.resume_command}"
        raise RunInterrupted(f"{name}: stopped at iteration {self.state.iteration}; {message}", 128 + self._stop_signal)

    def __enter__(self) -> Experiment:
        try:
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[signum] = signal.signal(signum, self._on_signal)
        except ValueError:  # not the main thread: no signal handling
            self._previous_handlers.clear()
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, traceback: Any) -> None:
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()
        self.close()
        if exc is not None and is_io_error(exc):  # a full disk, no permission: one line, with the way back
            if self._saved_iteration >= 0:
                then = f"resume from the checkpoint of iteration {self._saved_iteration}: {self.resume_command}"
            else:
                then = "run the same command again (no checkpoint was saved)"
            raise ConfigError(io_error_message(exc, self.run.path, then)) from exc

    def close(self) -> None:
        """Shuts down every registered resource (latest first) and releases the run directory."""
        while self._resources:
            resource = self._resources.pop()
            try:
                # Class-level lookups only: an attribute lookup on a closed ParallelEnv starts
                # its workers again (torchrl's lazy start).
                if callable(getattr(type(resource), "shutdown", None)):
                    resource.shutdown()  # a collector: also closes its env
                elif not resource.is_closed:
                    resource.close()
            except Exception as err:  # keep closing the others
                print(f"warning: closing {type(resource).__name__} failed: {err}")
        self.run.close()
