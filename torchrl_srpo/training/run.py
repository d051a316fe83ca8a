"""Run directories: resolved config, metrics CSV, atomic checkpoints, resume, curve and summary.

Layout of a run directory::

    config.yaml        the resolved config
    metrics.csv        one row per iteration (also forwarded to torchrl's CSV/TensorBoard logger)
    logs/              torchrl logger output
    checkpoint.pt      the latest checkpoint (written to a temp file, then renamed)
    learning_curve.png
    summary.json       final results
"""
from __future__ import annotations

import csv
import json
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_srpo.training.config import ConfigError, load_config

__all__ = ["RunDirectory", "run_cli", "start_run", "rng_state", "set_rng_state"]

CHECKPOINT = "checkpoint.pt"


def rng_state() -> dict:
    """Every global RNG state a recipe draws from."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: Mapping) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _atomic_write_bytes(path: Path, writer) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        writer(handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class RunDirectory:
    """One training run's folder (see the module docstring for its layout).

    Args:
        path: the folder.
        logger: ``"csv"``, ``"tensorboard"`` or ``"none"``: a torchrl logger fed the same rows.

    Examples:
        >>> import tempfile
        >>> run = RunDirectory(tempfile.mkdtemp())
        >>> run.log({"iteration": 1, "frames": 100, "return": -3.0})
        >>> run.read_metrics()[0]["return"]
        '-3.0'
    """

    def __init__(self, path: str | Path, logger: str = "none") -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._fieldnames: list[str] | None = None
        self._logger = self._make_logger(logger)

    config_path = property(lambda self: self.path / "config.yaml")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    checkpoint_path = property(lambda self: self.path / CHECKPOINT)
    curve_path = property(lambda self: self.path / "learning_curve.png")
    summary_path = property(lambda self: self.path / "summary.json")

    def _make_logger(self, kind: str):
        if kind == "none":
            return None
        from torchrl.record.loggers import get_logger

        backend = {"csv": "csv", "tensorboard": "tensorboard"}[kind]
        return get_logger(backend, logger_name=str(self.path / "logs"), experiment_name="train")

    # ------------------------------------------------------------------ config
    def save_config(self, cfg: Any) -> None:
        text = OmegaConf.to_yaml(cfg)
        _atomic_write_bytes(self.config_path, lambda handle: handle.write(text.encode()))

    # ------------------------------------------------------------------ metrics
    def read_metrics(self) -> list[dict[str, str]]:
        if not self.metrics_path.is_file():
            return []
        with open(self.metrics_path, newline="") as handle:
            return list(csv.DictReader(handle))

    def log(self, row: Mapping[str, Any]) -> None:
        """Appends one row to ``metrics.csv`` (the columns are fixed by the first row)."""
        row = {key: (float(value) if isinstance(value, torch.Tensor) else value) for key, value in row.items()}
        new_file = not self.metrics_path.is_file() or self.metrics_path.stat().st_size == 0
        if self._fieldnames is None:
            self._fieldnames = list(row) if new_file else self._existing_fieldnames(row)
        with open(self.metrics_path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self._fieldnames, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writer.writerow(row)
        if self._logger is not None:
            step = int(row.get("frames", row.get("iteration", 0)))
            for key, value in row.items():
                if isinstance(value, (int, float)) and key != "frames":
                    self._logger.log_scalar(key, float(value), step=step)

    def _existing_fieldnames(self, row: Mapping[str, Any]) -> list[str]:
        with open(self.metrics_path, newline="") as handle:
            header = next(csv.reader(handle), None)
        return header if header else list(row)

    def truncate_metrics(self, last_iteration: int) -> None:
        """Drops rows logged after ``last_iteration`` (those the resumed run will redo)."""
        rows = self.read_metrics()
        if not rows:
            return
        fieldnames = list(rows[0])
        kept = [row for row in rows if int(row["iteration"]) <= last_iteration]

        def write(handle):
            text = _rows_to_csv(fieldnames, kept)
            handle.write(text.encode())

        _atomic_write_bytes(self.metrics_path, write)

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, state: Mapping[str, Any]) -> None:
        """Writes ``checkpoint.pt`` atomically: a crash mid-write leaves the previous one intact."""
        _atomic_write_bytes(self.checkpoint_path, lambda handle: torch.save(dict(state), handle))

    def load_checkpoint(self) -> dict:
        if not self.checkpoint_path.is_file():
            raise ConfigError(f"resume: no checkpoint file '{self.checkpoint_path}' in the run directory")
        return torch.load(self.checkpoint_path, map_location="cpu", weights_only=False)

    # ------------------------------------------------------------------ outputs
    def plot_curve(self, x: str = "frames", ys: Sequence[str] = ("episode_return",), title: str = "") -> Path | None:
        rows = self.read_metrics()
        if not rows:
            return None
        # A bare Figure (no pyplot): draws off-screen without touching the caller's backend,
        # e.g. a notebook's inline one.
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6, 3.5))
        ax = fig.subplots()
        xs = [float(row[x]) for row in rows]
        for y in ys:
            values = [float(row[y]) if row.get(y) not in (None, "", "nan") else float("nan") for row in rows]
            ax.plot(xs, values, label=y)
        ax.set_xlabel(x)
        ax.set_ylabel("return")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(self.curve_path, dpi=100)
        return self.curve_path

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        text = json.dumps(summary, indent=2, default=float)
        _atomic_write_bytes(self.summary_path, lambda handle: handle.write(text.encode()))


def _rows_to_csv(fieldnames: list[str], rows: list[dict]) -> str:
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def start_run(schema: type, defaults_file: str | Path, argv: Sequence[str]) -> tuple[Any, RunDirectory | None, dict | None]:
    """Parses the command line of a recipe and opens (or resumes) its run directory.

    ``resume=<run dir>`` restores that run's saved config (command-line overrides still apply,
    e.g. a larger ``collector.total_frames``) and returns its latest checkpoint.

    Returns:
        ``(cfg, run, checkpoint)``; ``run`` is ``None`` when ``print_config=true`` (the resolved
        config was printed and nothing else should happen); ``checkpoint`` is ``None`` for a
        fresh run.

    Raises:
        ConfigError: naming the key or file at fault, before anything is created or overwritten.
    """
    cfg = load_config(schema, defaults_file, argv)
    checkpoint = None
    if cfg.resume:
        run_path = Path(cfg.resume)
        saved = run_path / "config.yaml"
        if not saved.is_file():
            raise ConfigError(f"resume: '{run_path}' is not a run directory (no config.yaml)")
        overrides = [item for item in argv if not item.startswith("resume=")]
        cfg = load_config(schema, saved, overrides)
        cfg.resume = str(run_path)
    if cfg.print_config:
        print(OmegaConf.to_yaml(cfg))
        return cfg, None, None
    if cfg.resume:
        run = RunDirectory(cfg.resume, logger=cfg.run.logger)
        checkpoint = run.load_checkpoint()
        run.truncate_metrics(int(checkpoint["progress"]["iteration"]))
    else:
        name = cfg.run.name or f"{cfg.recipe}-{cfg.env.name}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        path = Path(cfg.run.root) / name
        if (path / CHECKPOINT).exists():
            raise ConfigError(
                f"run.name: '{path}' already holds a run; pass resume={path} to continue it, or another run.name"
            )
        run = RunDirectory(path, logger=cfg.run.logger)
    run.save_config(cfg)
    return cfg, run, checkpoint


def run_cli(main: Callable[..., Any], **kwargs: Any) -> None:
    """Runs a recipe's ``main`` as a command: a :class:`ConfigError` prints one line and exits 1."""
    try:
        main(**kwargs)
    except ConfigError as err:
        sys.exit(f"error: {err}")
