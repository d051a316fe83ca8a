"""The typed state of a training run: counters, clock, initial evaluation, RNG states, segments."""
from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["RunState", "rng_state", "set_rng_state"]


def rng_state() -> dict:
    """Every global RNG state a recipe draws from (torch, CUDA, numpy, Python)."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: Mapping) -> None:
    """Restores the RNG states captured by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


@dataclass
class RunState:
    """Where a run stands: what is checkpointed besides the models (BenchMARL's ``Experiment`` state).

    Attributes:
        iteration: training iterations (collected batches) done.
        frames: env steps trained on.
        elapsed_s: training wall time of every segment so far (a resumed run adds to it).
        initial_eval: evaluation of the untrained policy (``None`` until it is run).
        rng: the global RNG states at the last checkpoint (``None`` for a fresh run).
        curve_s: wall time of the learning curve's evaluations (not counted in ``elapsed_s``).
        segments: one entry per start and resume of the run: the iteration and frame count it
            started from and the config values it changed (``{"key": [old, new]}``).

    Examples:
        >>> state = RunState()
        >>> state.start_segment({})
        >>> state.advance(frames=200)
        >>> restored = RunState.from_state_dict(state.state_dict())
        >>> restored.iteration, restored.frames, restored.segments[0]["iteration"]
        (1, 200, 0)
    """

    iteration: int = 0
    frames: int = 0
    elapsed_s: float = 0.0
    initial_eval: dict | None = None
    rng: dict | None = None
    segments: list[dict] = field(default_factory=list)
    curve_s: float = 0.0
    _clock_start: float = field(default=0.0, repr=False, compare=False)
    _elapsed_at_start: float = field(default=0.0, repr=False, compare=False)

    def start_segment(self, changes: Mapping[str, Any]) -> None:
        """Records a start (or resume) of the run and restarts its clock from ``elapsed_s``."""
        self.segments.append({"iteration": self.iteration, "frames": self.frames, "changes": dict(changes),
                              "started_at": time.strftime("%Y-%m-%dT%H:%M:%S")})
        self._elapsed_at_start = self.elapsed_s
        self._clock_start = time.perf_counter()

    def tick(self) -> float:
        """Updates and returns ``elapsed_s``: the saved time plus this segment's."""
        self.elapsed_s = self._elapsed_at_start + time.perf_counter() - self._clock_start
        return self.elapsed_s

    def exclude(self, seconds: float) -> None:
        """Takes ``seconds`` spent outside training (the learning curve's evaluations) off the clock."""
        self._clock_start += seconds
        self.curve_s += seconds
        self.tick()

    def advance(self, frames: int) -> None:
        """Counts one iteration of ``frames`` frames."""
        self.iteration += 1
        self.frames += int(frames)
        self.tick()

    def state_dict(self) -> dict:
        """The state as plain data, with the current RNG states."""
        self.tick()
        return {"iteration": self.iteration, "frames": self.frames, "elapsed_s": self.elapsed_s,
                "initial_eval": self.initial_eval, "rng": rng_state(), "segments": list(self.segments),
                "curve_s": self.curve_s}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> RunState:
        """The state saved by :meth:`state_dict` (or a pre-``RunState`` checkpoint's ``progress``)."""
        return cls(iteration=int(state["iteration"]), frames=int(state["frames"]),
                   elapsed_s=float(state.get("elapsed_s", 0.0)), initial_eval=state.get("initial_eval"),
                   rng=state.get("rng"), segments=list(state.get("segments", [])),
                   curve_s=float(state.get("curve_s", 0.0)))

    @classmethod
    def from_checkpoint(cls, checkpoint: Mapping[str, Any]) -> RunState:
        """The state of a checkpoint (also one written before ``RunState``: ``progress`` + ``rng``)."""
        if "run_state" in checkpoint:
            return cls.from_state_dict(checkpoint["run_state"])
        return cls.from_state_dict({**checkpoint.get("progress", {}), "rng": checkpoint.get("rng")})

    def restore_rng(self) -> None:
        """Applies the saved RNG states once (no-op for a fresh run)."""
        if self.rng is not None:
            set_rng_state(self.rng)
            self.rng = None
