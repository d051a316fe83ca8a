"""Run directories: the files of one run, written so that nothing in them is ever falsified.

Layout of a run directory (the names are :class:`RunFiles`, defined here only)::

    config.yaml          the resolved config of the run (a resume changes only what it may)
    metrics.csv          one row per iteration (also forwarded to torchrl's CSV/TensorBoard logger)
    logs/                torchrl logger output
    checkpoint.pt        the latest checkpoint, with a SHA-256 checksum of its payload
    checkpoint.prev.pt   the one before it (a damaged latest checkpoint falls back to it)
    learning_curve.png
    summary.json         final results
    .lock                held by the process writing the run (one writer at a time)

Every file is written to a temp file and renamed, so a crash leaves the previous version; a
write that fails (a full disk, a file-size limit, no permission) leaves the previous version
too, and ends the command in one line naming the file and what to do (:func:`io_error_message`).
"""
from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import io
import json
import multiprocessing
import os
import shutil
import socket
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import torch
from omegaconf import OmegaConf

from torchrl_srpo.training.config import ConfigError

__all__ = ["CheckpointError", "CsvRows", "RunDirectory", "RunFiles", "RunInterrupted", "io_error_message", "read_csv_rows",
           "read_metrics_file", "run_cli"]


class RunFiles:
    """The file names of a run directory (see the module docstring)."""

    CONFIG = "config.yaml"
    METRICS = "metrics.csv"
    LOGS = "logs"
    CHECKPOINT = "checkpoint.pt"
    PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"
    CURVE = "learning_curve.png"
    EVAL_CURVE = "eval_curve.csv"
    SUMMARY = "summary.json"
    LOCK = ".lock"
    # what a run writes: a run that died before its first checkpoint left only (some of) these
    WRITTEN = (CONFIG, METRICS, LOGS, CHECKPOINT, PREVIOUS_CHECKPOINT, CURVE, EVAL_CURVE, SUMMARY)


class CheckpointError(ConfigError):
    """A checkpoint that is missing, truncated or damaged (its message names the file)."""


class RunInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run at a safe point (a checkpoint was saved).

    Attributes:
        exit_code: ``128 + signal number`` (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


_MAGIC = b"torchrl-srpo checkpoint v1 sha256="

# Failures of the file system, not of the program: told in one line (what happened, what to do).
IO_ERRORS = {
    errno.ENOSPC: ("no space left on the device", "free disk space"),
    errno.EDQUOT: ("disk quota exceeded", "free space under the quota"),
    errno.EFBIG: ("file too large for the file-size limit (ulimit -f)", "raise the limit"),
    errno.EACCES: ("permission denied", "make it writable, or write elsewhere"),
    errno.EPERM: ("operation not permitted", "make it writable, or write elsewhere"),
    errno.EROFS: ("read-only file system", "write elsewhere"),
}


def is_io_error(err: BaseException) -> bool:
    """Whether ``err`` is a file-system failure of :data:`IO_ERRORS` (no space, no permission, ...)."""
    return isinstance(err, OSError) and err.errno in IO_ERRORS


def io_error_message(err: OSError, path: str | Path | None = None, then: str = "") -> str:
    """One line for a file-system failure: the path, what happened, what to do.

    Args:
        err: the error (one of :data:`IO_ERRORS`).
        path: the path to name when the error has none (a write to an open file).
        then: what to do once the cause is fixed (e.g. the resume command).

    Examples:
        >>> io_error_message(OSError(errno.ENOSPC, "No space left on device", "runs/a/metrics.csv"))
        "cannot write 'runs/a/metrics.csv': no space left on the device; free disk space"
    """
    what, fix = IO_ERRORS.get(err.errno, (err.strerror or str(err), "fix it"))
    where = err.filename if err.filename is not None else path
    message = f"cannot write '{where}': {what}" if where is not None else f"a write failed: {what}"
    return f"{message}; {fix}" + (f", then {then}" if then else "")


def _named(err: OSError, path: Path) -> OSError:
    """``err`` with ``path`` as its file name where it has none (writes to an open file carry none)."""
    if err.filename is None:
        named = OSError(err.errno, err.strerror, str(path))  # the same subclass (PermissionError, ...)
        named.__cause__ = err
        return named
    return err


def _atomic_write_bytes(path: Path, writer: Callable[[Any], Any]) -> None:
    """Writes ``path`` through a temp file and a rename; an interrupted or failed write leaves no temp file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as handle:
            writer(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise _named(err, path) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class CsvRows(NamedTuple):
    """A CSV file read by :func:`read_csv_rows`."""

    fieldnames: list[str]
    rows: list[dict[str, str]]  # the complete rows
    damaged: list[int]  # the line numbers of the others
    lines: list[int]  # the line number of each complete row


def read_csv_rows(path: str | Path, first: int | None = None) -> CsvRows:
    r"""A CSV file's header, its complete rows and the line numbers of the damaged ones.

    A row is damaged when it has more or fewer fields than the header, or when it is the last
    row and the file does not end with a newline (a write cut mid-line).

    Args:
        path: the file.
        first: read only the header and the first ``first`` lines after it (default: all).

    Raises:
        ConfigError: the file is missing, unreadable or has no header, naming it.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
        >>> _ = path.write_text("iteration,frames\n1,100\n2,20")
        >>> read_csv_rows(path)
        CsvRows(fieldnames=['iteration', 'frames'], rows=[{'iteration': '1', 'frames': '100'}], damaged=[3], lines=[2])
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"'{path}' does not exist")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read '{path}' ({err})") from None
    if first is not None:
        text = "".join(text.splitlines(keepends=True)[:first + 1])
    reader = csv.DictReader(io.StringIO(text, newline=""))
    rows, damaged, lines = [], [], []
    try:
        fieldnames = list(reader.fieldnames or [])
        for row in reader:
            if None in row or any(value is None for value in row.values()):
                damaged.append(reader.line_num)
            else:
                rows.append(row)
                lines.append(reader.line_num)
    except csv.Error as err:
        raise ConfigError(f"cannot read '{path}' as CSV (line {reader.line_num}: {err})") from None
    if not fieldnames:
        raise ConfigError(f"'{path}' is empty (no header line)")
    if rows and not text.endswith("\n") and lines[-1] == reader.line_num:
        rows.pop()  # no final newline: the last row may have lost the end of its last value
        damaged.append(lines.pop())
    return CsvRows(fieldnames, rows, damaged, lines)


def read_metrics_file(path: str | Path, first: int | None = None) -> list[dict[str, str]]:
    r"""The rows of a run's ``metrics.csv``, strictly: one complete row per iteration 1, 2, ...

    Raises:
        ConfigError: the file is missing, a row is cut short or damaged, or the iterations are
            not 1, 2, ... (rows lost or repeated); the message names the file and the line.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
        >>> _ = path.write_text("iteration,frames\n1,100\n3,300\n")
        >>> read_metrics_file(path)
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: '...metrics.csv' line 3: iteration '3' where 2 was due (rows lost or repeated)
    """
    fieldnames, rows, damaged, _ = read_csv_rows(path, first)
    if damaged:
        raise ConfigError(f"'{path}' line {damaged[0]} is cut short or damaged")
    if "iteration" not in fieldnames:
        raise ConfigError(f"'{path}' is not a run's metrics: no 'iteration' column")
    for index, row in enumerate(rows, start=1):
        if row["iteration"] != str(index):
            raise ConfigError(f"'{path}' line {index + 1}: iteration {row['iteration']!r} where {index} was due "
                              "(rows lost or repeated)")
    return rows


def encode_checkpoint(payload: Mapping[str, Any]) -> bytes:
    """``payload`` serialised by ``torch.save``, behind a header holding its SHA-256."""
    buffer = io.BytesIO()
    torch.save(dict(payload), buffer)
    body = buffer.getvalue()
    return _MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n" + body


def read_checkpoint(path: str | Path, *, upgrade: bool = True) -> dict:
    """Loads a checkpoint written by :meth:`RunDirectory.save_checkpoint`, checking its checksum.

    One written by an earlier version of the package is handed back in today's format
    (:func:`~torchrl_srpo.training.checkpoint_format.upgrade_checkpoint`; ``upgrade=False``: as stored).

    Raises:
        CheckpointError: one line naming the file: missing, truncated, or its bytes do not
            match the checksum.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "checkpoint.pt"
        >>> _ = path.write_bytes(encode_checkpoint({"state": {}, "x": 1}))
        >>> read_checkpoint(path)["x"]
        1
        >>> _ = path.write_bytes(path.read_bytes()[:-10])
        >>> read_checkpoint(path)
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.run.CheckpointError: checkpoint '...checkpoint.pt' is damaged: its bytes do not match its checksum (truncated or corrupted)
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint '{path}' does not exist")
    data = path.read_bytes()
    if data.startswith(_MAGIC):
        header, _, body = data.partition(b"\n")
        if hashlib.sha256(body).hexdigest().encode() != header[len(_MAGIC):]:
            raise CheckpointError(
                f"checkpoint '{path}' is damaged: its bytes do not match its checksum (truncated or corrupted)")
    else:  # written before checkpoints carried a checksum: loaded as is
        body = data
    try:
        checkpoint = torch.load(io.BytesIO(body), map_location="cpu", weights_only=False)
    except Exception as err:
        raise CheckpointError(f"checkpoint '{path}' cannot be read: {str(err).splitlines()[0]}") from None
    if not isinstance(checkpoint, dict) or "state" not in checkpoint:
        raise CheckpointError(f"checkpoint '{path}' holds no training state")
    if upgrade:
        from torchrl_srpo.training.checkpoint_format import upgrade_checkpoint

        upgrade_checkpoint(checkpoint)
    return checkpoint


class RunDirectory:
    """The files of one training run (see the module docstring for its layout).

    Open it with :meth:`create` (a fresh run) or :meth:`open` (a resume); both take the
    directory's lock, so two processes never write the same run. :meth:`close` releases it.

    Args:
        path: the folder (it must exist).
        logger: ``"csv"``, ``"tensorboard"`` or ``"none"``: a torchrl logger fed the same rows.

    Examples:
        >>> import tempfile
        >>> run = RunDirectory.create(tempfile.mkdtemp() + "/run")
        >>> run.log({"iteration": 1, "frames": 100, "return": -3.0})
        >>> run.read_metrics()[0]["return"]
        '-3.0'
        >>> run.close()
    """

    def __init__(self, path: str | Path, logger: str = "none") -> None:
        self.path = Path(path)
        self._logger_kind = logger
        self._logger = None
        self._fieldnames: list[str] | None = None
        self._metrics_text = ""  # what metrics.csv holds: every row logged (a checkpoint saves it)
        self._lock = None

    config_path = property(lambda self: self.path / RunFiles.CONFIG)
    metrics_path = property(lambda self: self.path / RunFiles.METRICS)
    checkpoint_path = property(lambda self: self.path / RunFiles.CHECKPOINT)
    previous_checkpoint_path = property(lambda self: self.path / RunFiles.PREVIOUS_CHECKPOINT)
    curve_path = property(lambda self: self.path / RunFiles.CURVE)
    summary_path = property(lambda self: self.path / RunFiles.SUMMARY)

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | Path, logger: str = "none") -> RunDirectory:
        """Opens ``path`` for a fresh run.

        A folder holding a checkpoint or a summary is refused (resume it, or pick another
        name); the leftovers of a run that died before its first checkpoint (nothing to resume
        from) are removed, so the new run's files never mix with the old ones.

        Raises:
            ConfigError: ``path`` holds a run, is locked by another process, or cannot be
                created (an unwritable ``run.root``: one line naming it).
        """
        run = cls(path, logger)
        if any((run.path / name).exists() for name in (RunFiles.CHECKPOINT, RunFiles.PREVIOUS_CHECKPOINT,
                                                        RunFiles.SUMMARY)):
            raise ConfigError(f"run.name: '{run.path}' already holds a run; pass resume={run.path} to continue it, "
                              "or another run.name")
        try:
            run.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            if not is_io_error(err):
                raise
            raise ConfigError(f"run.root: {io_error_message(err)} (pass another run.root=)") from None
        run._acquire_lock()
        leftovers = [name for name in RunFiles.WRITTEN if (run.path / name).exists()]
        if leftovers:
            print(f"{run.path}: removing {', '.join(leftovers)} of an earlier attempt that saved no checkpoint")
            for name in leftovers:
                target = run.path / name
                shutil.rmtree(target) if target.is_dir() else target.unlink()
        run._remove_temp_files()
        return run

    @classmethod
    def open(cls, path: str | Path, logger: str = "none") -> RunDirectory:
        """Opens an existing run directory to resume it (its lock taken, orphan temp files removed).

        Raises:
            ConfigError: not a run directory, read-only, or locked by another process.
        """
        run = cls(path, logger)
        if not run.config_path.is_file():
            raise ConfigError(f"resume: '{run.path}' is not a run directory (no {RunFiles.CONFIG})")
        if not os.access(run.path, os.W_OK) or not os.access(run.config_path, os.W_OK):
            raise ConfigError(f"resume: run directory '{run.path}' is read-only (a resume rewrites its files); "
                              f"make it writable, or resume a writable copy (cp -r {run.path} <copy>, then resume=<copy>)")
        run._acquire_lock()
        run._remove_temp_files()
        return run

    def _acquire_lock(self) -> None:
        try:
            handle = open(self.path / RunFiles.LOCK, "a+")
        except OSError as err:
            if not is_io_error(err):
                raise
            raise ConfigError(f"run directory '{self.path}' cannot be locked: {io_error_message(err)}") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip()  # written by the holder once it had the lock
            handle.close()
            raise ConfigError(f"run directory '{self.path}' is in use by another process"
                              f"{f' ({holder})' if holder else ''}") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        handle.flush()
        self._lock = handle

    def _remove_temp_files(self) -> None:
        for tmp in self.path.glob(".*.tmp"):  # a write killed mid-way (SIGKILL) leaves its temp file
            tmp.unlink(missing_ok=True)

    def close(self) -> None:
        """Releases the lock (and closes the logger). Safe to call twice."""
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    # ------------------------------------------------------------------ config
    def write_text(self, name: str, text: str) -> Path:
        """Writes the run file ``name`` whole and atomically (e.g. ``eval_curve.csv``)."""
        path = self.path / name
        _atomic_write_bytes(path, lambda handle: handle.write(text.encode()))
        return path

    def save_config(self, cfg: Any) -> None:
        text = OmegaConf.to_yaml(cfg)
        _atomic_write_bytes(self.config_path, lambda handle: handle.write(text.encode()))

    # ------------------------------------------------------------------ metrics
    def read_metrics(self) -> list[dict[str, str]]:
        """The rows of ``metrics.csv`` (none before the first), read strictly (:func:`read_metrics_file`)."""
        if not self.metrics_path.is_file():
            return []
        return read_metrics_file(self.metrics_path)

    @property
    def metrics_text(self) -> str:
        """The text of ``metrics.csv`` as this run wrote it: header and every row so far (a checkpoint keeps it)."""
        return self._metrics_text

    def log(self, row: Mapping[str, Any]) -> None:
        """Appends one row to ``metrics.csv`` (the columns are fixed by the first row).

        A ``metrics.csv`` deleted while the run trains is written again whole, from the rows kept.
        """
        row = {key: (float(value) if isinstance(value, torch.Tensor) else value) for key, value in row.items()}
        if self._fieldnames is None:
            self._fieldnames = list(row)
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self._fieldnames, extrasaction="ignore")
        if not self._metrics_text:
            writer.writeheader()
        writer.writerow(row)
        line = buffer.getvalue()
        text = self._metrics_text + line
        size = self.metrics_path.stat().st_size if self.metrics_path.is_file() else -1
        if size != len(self._metrics_text.encode()):  # deleted or changed meanwhile: the rows kept, whole
            if self._metrics_text:
                print(f"{self.metrics_path} was deleted or changed while the run trained: written again from "
                      "the rows the run logged")
            _atomic_write_bytes(self.metrics_path, lambda handle: handle.write(text.encode()))
        else:
            try:
                with open(self.metrics_path, "a", newline="") as handle:
                    handle.write(line)
            except OSError as err:  # e.g. a full disk: no half row is left behind
                try:
                    os.truncate(self.metrics_path, size)
                except OSError:
                    pass
                raise _named(err, self.metrics_path) from None
        self._metrics_text = text
        logger = self._get_logger()
        if logger is not None:
            step = int(row.get("frames", row.get("iteration", 0)))
            for key, value in row.items():
                if isinstance(value, (int, float)) and key != "frames":
                    logger.log_scalar(key, float(value), step=step)

    def _get_logger(self):
        if self._logger is None and self._logger_kind != "none":
            from torchrl.record.loggers import get_logger

            self._logger = get_logger(self._logger_kind, logger_name=str(self.path / RunFiles.LOGS),
                                      experiment_name="train")
        return self._logger

    def _metrics_fault(self, iterations: int) -> str | None:
        """What is wrong with ``metrics.csv`` for a run at ``iterations`` (``None``: its first rows are whole)."""
        if not self.metrics_path.is_file():
            return "is missing"
        try:
            rows = read_metrics_file(self.metrics_path, first=iterations)  # rows after them are redone
        except ConfigError as err:
            return str(err).split(f"'{self.metrics_path}' ", 1)[-1]
        if len(rows) < iterations:
            return f"holds {len(rows)} row(s) where the checkpoint has {iterations} iterations (cut or edited)"
        return None

    def restore_metrics(self, saved_text: str | None, iterations: int, checkpoint: str | Path) -> None:
        """Makes ``metrics.csv`` hold exactly the rows of the first ``iterations`` iterations (on resume).

        A checkpoint carries the rows logged up to it (``saved_text``): a ``metrics.csv`` that is
        missing, cut, damaged or edited is written again from it, with one printed line saying
        so; rows logged after the checkpoint (the iterations the resumed run redoes) are dropped.
        A checkpoint written before checkpoints carried the rows (``saved_text`` is ``None``)
        keeps the file's first ``iterations`` rows, and refuses a file that lacks them.

        Raises:
            CheckpointError: ``saved_text`` is ``None`` and ``metrics.csv`` is missing, damaged
                or shorter than ``iterations`` rows (one line naming the file).
        """
        fault = self._metrics_fault(iterations)
        if saved_text is None:
            if fault is not None:
                raise CheckpointError(
                    f"resume: '{self.metrics_path}' {fault}, and the checkpoint '{checkpoint}' was written before "
                    "checkpoints carried the training curve, so it cannot restore it: restore the file, or start "
                    "a new run")
            rows = read_metrics_file(self.metrics_path, first=iterations)
            fieldnames = list(rows[0]) if rows else []
            saved_text = _rows_to_csv(fieldnames, rows[:iterations]) if fieldnames else ""
        else:
            current = _read_exact(self.metrics_path) if self.metrics_path.is_file() else None
            if current is not None and "".join(current.splitlines(keepends=True)[:iterations + 1]) == saved_text:
                fault = None  # its first rows are the checkpoint's (a row cut after them is redone)
            elif fault is None:
                fault = "differs from the rows its checkpoint saved (edited)"
            if fault is not None:
                print(f"{self.metrics_path} {fault}: restored its {iterations} row(s) from the checkpoint "
                      f"'{checkpoint}'")
        if not self.metrics_path.is_file() or _read_exact(self.metrics_path) != saved_text:
            _atomic_write_bytes(self.metrics_path, lambda handle: handle.write(saved_text.encode()))
        self._metrics_text = saved_text
        header = next(csv.reader(io.StringIO(saved_text)), None)
        self._fieldnames = list(header) if header else None

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, payload: Mapping[str, Any]) -> None:
        """Writes ``checkpoint.pt`` (checksummed) and keeps the one before as ``checkpoint.prev.pt``.

        The new file is complete on disk before either rename, so a crash at any point leaves
        at least one intact checkpoint: at most one checkpoint interval is lost.
        """
        data = encode_checkpoint(payload)
        tmp = self.path / f".{RunFiles.CHECKPOINT}.tmp"
        _atomic_write_bytes(tmp, lambda handle: handle.write(data))  # a complete temp file
        if self.checkpoint_path.is_file():
            os.replace(self.checkpoint_path, self.previous_checkpoint_path)
        os.replace(tmp, self.checkpoint_path)

    def load_checkpoint(self) -> dict:
        """The latest intact checkpoint: ``checkpoint.pt``, else (damaged or missing) ``checkpoint.prev.pt``.

        A damaged latest checkpoint is refused with one printed line naming it, renamed to
        ``checkpoint.pt.damaged`` (kept for inspection) and the previous one is loaded.

        Raises:
            CheckpointError: no intact checkpoint (the message names each file and its fault).
        """
        errors = []
        for path in (self.checkpoint_path, self.previous_checkpoint_path):
            if not path.is_file():
                if path == self.checkpoint_path and self.previous_checkpoint_path.is_file():
                    errors.append(f"checkpoint '{path}' is missing")
                continue
            try:
                checkpoint = read_checkpoint(path)
            except CheckpointError as err:
                errors.append(str(err))
                continue
            if errors:
                iteration = checkpoint.get("run_state", checkpoint.get("progress", {})).get("iteration", "?")
                print(f"warning: {errors[0]}; resuming from the previous checkpoint '{path}' (iteration {iteration})")
                if self.checkpoint_path.is_file():
                    os.replace(self.checkpoint_path, self.path / f"{RunFiles.CHECKPOINT}.damaged")
                os.replace(path, self.checkpoint_path)
            return checkpoint
        if errors:
            raise CheckpointError("; ".join(errors))
        raise CheckpointError(f"resume: no checkpoint '{self.checkpoint_path}' in the run directory "
                              "(the run stopped before its first save: start it again without resume=)")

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
        tmp = self.path / f".{RunFiles.CURVE}.tmp.png"
        try:
            fig.savefig(tmp, dpi=100)
            os.replace(tmp, self.curve_path)
        except OSError as err:
            raise _named(err, self.curve_path) from None
        finally:
            tmp.unlink(missing_ok=True)
        return self.curve_path

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        text = json.dumps(summary, indent=2, default=float)
        _atomic_write_bytes(self.summary_path, lambda handle: handle.write(text.encode()))


def _read_exact(path: Path) -> str:
    """A text file as written (line endings kept: ``metrics.csv``'s are ``\\r\\n``)."""
    with open(path, newline="") as handle:
        return handle.read()


def _rows_to_csv(fieldnames: list[str], rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def run_cli(main: Callable[..., Any], *, usage: str | None = None, **kwargs: Any) -> None:
    """Runs a recipe's ``main`` as a command, with one line (no traceback) for expected failures.

    A :class:`ConfigError` (a bad config, a damaged checkpoint) exits 1 with ``error: ...``, and
    so does a file-system failure (:data:`IO_ERRORS`: no space, a file-size limit, no
    permission, a read-only file system), naming the path; a
    :class:`RunInterrupted` (SIGINT / SIGTERM at a safe point) prints how to resume and exits
    ``128 + signal``; a bare Ctrl-C exits 130. Any other error keeps its traceback. Worker
    processes still alive after ``main`` (it should have closed them) are terminated, so the
    command never hangs on exit. ``-h`` / ``--help`` on the command line prints the script's
    docstring (its usage; ``usage``: the script's own, where ``main`` lives in a library) and
    exits 0, before anything else.
    """
    argv = kwargs.get("argv", sys.argv[1:])
    if argv is not None and any(word in ("-h", "--help") for word in argv):
        if usage is None:
            usage = getattr(sys.modules.get(getattr(main, "__module__", ""), None), "__doc__", None)
        print((usage or f"{main.__module__}: no usage documented").strip())
        sys.exit(0)
    code: int | str = 0
    try:
        main(**kwargs)
    except ConfigError as err:
        code = f"error: {err}"
    except OSError as err:
        if not is_io_error(err):
            raise
        code = f"error: {io_error_message(err)}"
    except RunInterrupted as err:
        code = err.exit_code
        print(str(err), file=sys.stderr)
    except KeyboardInterrupt:
        code = 130
        print("interrupted", file=sys.stderr)
    finally:
        for child in multiprocessing.active_children():
            child.terminate()
            child.join(timeout=5)
    sys.exit(code)
