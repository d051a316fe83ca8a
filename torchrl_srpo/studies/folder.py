"""A study folder's files, read one way and strictly: ``eval.csv`` and every run's ``metrics.csv``,
``eval_curve.csv``, ``config.yaml`` and ``summary.json``.

``recipes/study.py`` writes a study folder as::

    <root>/<study>/eval.csv                  one row per run and test condition (recipes/evaluate.py)
    <root>/<study>/study.json                the study's commands and machines
    <root>/<study>/<method>-seed<k>/         each run directory: metrics.csv, eval_curve.csv, config.yaml,
                                             summary.json, ...

and a published study (``recipes/study_report.py ... out=``) holds the same files without the
checkpoints. The report, ``recipes/evaluate.py planner_only=true``, the table scripts and the
tests all read them here:

- a run's files are read from the study folder only (``<study>/<name of the row's run>/``),
  never from the path an ``eval.csv`` row logs, which may be another folder;
- a damaged row (more or fewer fields than the header, a row cut mid-line, a blank key or seed)
  is named with its file and line: refused by the strict readers, handed back as a line
  number by :func:`read_eval` with ``strict=False`` (a partial report names it);
- a run's training curve is checked against its summary (:func:`curve_fault`): a
  ``metrics.csv`` that is missing, damaged or shorter than the iterations the summary counts
  is a fault, not a shorter curve;
- a run's evaluated learning curve (``eval_curve.csv``, :func:`read_eval_curve`) is checked
  likewise (:func:`eval_curve_fault`): damaged, repeated or out-of-order rows, a first
  evaluation after frame 0, or a last one before the frames its summary counts are faults. A
  study whose runs have no ``eval_curve.csv`` at all (trained without one) has no evaluated
  curves, which is no fault; once one run has its file, every run needs one
  (:func:`eval_curve_faults`).

Examples:
    >>> read_eval("no/such/study/eval.csv")
    Traceback (most recent call last):
    ...
    torchrl_srpo.training.config.ConfigError: 'no/such/study/eval.csv' does not exist
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.curves import CURVE_COLUMNS, CURVE_FILE
from torchrl_srpo.training.run import RunFiles, read_csv_rows, read_metrics_file

__all__ = [
    "CURVE_FILE",
    "EVAL_FILE",
    "EVAL_KEYS",
    "JUDGE",
    "STUDY_FILE",
    "curve_fault",
    "eval_curve_fault",
    "eval_curve_faults",
    "has_eval_curves",
    "judge_of",
    "numbers",
    "read_eval",
    "read_config",
    "read_eval_curve",
    "read_run_metrics",
    "read_study_record",
    "read_summary",
    "run_folder",
]

EVAL_FILE = "eval.csv"  # recipes/evaluate.py's per-run rows, in the study folder
STUDY_FILE = "study.json"  # recipes/study.py's record of how the study was run
EVAL_KEYS = RUN, METHOD, SEED, ENV, CONDITION = ("run", "method", "seed", "env", "condition")  # every eval.csv row's
JUDGE = "judge"  # which simulator scored a highway row: batched or highway_env (no column or blank: highway_env)
TEXT_COLUMNS = frozenset(EVAL_KEYS) - {SEED} | {JUDGE}
MAX_LINES_NAMED = 8


def lines_text(numbers: Sequence[int]) -> str:
    """``"3, 7"`` (at most :data:`MAX_LINES_NAMED` named, then how many more)."""
    shown = ", ".join(map(str, numbers[:MAX_LINES_NAMED]))
    return shown + (f" and {len(numbers) - MAX_LINES_NAMED} more" if len(numbers) > MAX_LINES_NAMED else "")


def _keys_whole(row: Mapping[str, str]) -> bool:
    if any(row[key] == "" for key in EVAL_KEYS):
        return False
    try:
        int(row[SEED])
    except ValueError:
        return False
    return True


def read_eval(path: str | Path, *, strict: bool = True) -> tuple[list[dict[str, str]], list[int]]:
    """The rows of an ``eval.csv`` (values as text), and the line numbers of its damaged rows.

    Args:
        path: the file.
        strict: refuse a file with any damaged row (default); ``False``: hand their line
            numbers back beside the complete rows (a partial report names them).

    Returns:
        ``(rows, damaged)``: the complete rows, and the lines of the others (empty when ``strict``).

    Raises:
        ConfigError: the file is missing, unreadable, lacks a key column (``run``, ``method``,
            ``seed``, ``env``, ``condition``) or holds no complete row; with ``strict``, a damaged
            row: each names the file (and the lines).
    """
    path = Path(path)
    fieldnames, rows, damaged, lines = read_csv_rows(path)
    missing = [key for key in EVAL_KEYS if key not in fieldnames]
    if missing:
        raise ConfigError(f"'{path}' is not an evaluation table: no column(s) {missing}")
    kept = []
    for row, line in zip(rows, lines):
        if _keys_whole(row):
            kept.append(row)
        else:
            damaged.append(line)
    damaged.sort()
    if not (kept or damaged):
        raise ConfigError(f"'{path}' is not an evaluation table: no rows")
    if not kept:
        raise ConfigError(f"'{path}' holds no complete row (line(s) {lines_text(damaged)} are cut short or damaged)")
    if strict and damaged:
        raise ConfigError(f"'{path}' line(s) {lines_text(damaged)} are cut short or damaged (a truncated file?)")
    return kept, damaged


def judge_of(row: Mapping[str, Any]) -> str | None:
    """The judge of an ``eval.csv`` row: its ``judge`` column; a highway row without one is a
    highway-env row (every study before the batched judge); ``None`` for other tasks' rows.

    Examples:
        >>> judge_of({"env": "highway", "judge": "batched"}), judge_of({"env": "highway"}), judge_of({"env": "acc"})
        ('batched', 'highway_env', None)
    """
    if row.get(ENV) != "highway":
        return None
    return str(row.get(JUDGE) or "highway_env")


def numbers(rows: Sequence[Mapping[str, str]]) -> list[dict[str, Any]]:
    """``eval.csv`` rows with their scores as numbers (``int`` where whole) and blank cells dropped.

    Examples:
        >>> numbers([{"run": "a", "seed": "3", "return_mean": "-1.5", "normalized": ""}])
        [{'run': 'a', 'seed': 3, 'return_mean': -1.5}]
    """
    def number(key: str, value: str) -> Any:
        if key in TEXT_COLUMNS:
            return value
        for kind in (int, float):
            try:
                return kind(value)
            except ValueError:
                pass
        return value

    return [{key: number(key, value) for key, value in row.items() if value not in ("", None)} for row in rows]


def run_folder(study_dir: str | Path, run: str | Path) -> Path:
    """Where the files of the run an ``eval.csv`` row names are: ``<study_dir>/<its folder name>``.

    Never the path the row logs: that is where the run was trained, which may be another folder
    (or another machine's).

    Examples:
        >>> run_folder("docs/results/study_acc", "/work/studies/acc/ppo-seed1").as_posix()
        'docs/results/study_acc/ppo-seed1'
    """
    return Path(study_dir) / Path(str(run)).name


def read_config(run_dir: str | Path) -> Any:
    """A run directory's ``config.yaml`` as saved (an OmegaConf node; ``None`` where there is none).

    Raises:
        ConfigError: the file cannot be parsed, naming it.
    """
    from omegaconf import OmegaConf

    path = Path(run_dir) / RunFiles.CONFIG
    if not path.is_file():
        return None
    try:
        return OmegaConf.load(path)
    except Exception as err:  # YAML syntax, a cut file
        raise ConfigError(f"config file '{path}' cannot be parsed: {str(err).splitlines()[0]}") from None


def read_run_metrics(run_dir: str | Path) -> list[dict[str, str]]:
    """A run directory's ``metrics.csv``, strictly (:func:`~torchrl_srpo.training.run.read_metrics_file`)."""
    return read_metrics_file(Path(run_dir) / RunFiles.METRICS)


def read_summary(run_dir: str | Path) -> dict | None:
    """A run directory's ``summary.json`` (``None`` where there is none: the run is not finished).

    Raises:
        ConfigError: the file is cut short or damaged, or lacks the run's ``env``, ``method``
            or ``seed``, naming it.
    """
    path = Path(run_dir) / RunFiles.SUMMARY
    if not path.is_file():
        return None
    try:
        summary = json.loads(path.read_text())
        for key, kind in (("env", str), ("method", str), ("seed", int)):
            kind(summary[key])
        int(summary.get("iterations", 0))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"'{path}' is cut short or damaged ({str(err).splitlines()[0]})") from None
    except (KeyError, TypeError) as err:
        raise ConfigError(f"'{path}' is not a run summary: no {err}") from None
    return summary


def curve_fault(run_dir: str | Path) -> str | None:
    """What is wrong with a finished run's training curve, in words (``None``: it is whole).

    The curve is ``metrics.csv``; it is whole when it reads strictly and has at least the
    iterations its ``summary.json`` counts (a run without a summary: when it reads).

    Examples:
        >>> curve_fault("no/such/run")
        "'no/such/run/metrics.csv' does not exist"
    """
    try:
        rows = read_run_metrics(run_dir)
        summary = read_summary(run_dir)
    except ConfigError as err:
        return str(err)
    if summary is not None and len(rows) < int(summary.get("iterations", 0)):
        return (f"'{Path(run_dir) / RunFiles.METRICS}' holds {len(rows)} row(s) where '{RunFiles.SUMMARY}' counts "
                f"{summary['iterations']} iterations (cut)")
    return None


CURVE_TEXT_COLUMNS = frozenset({"condition"})
CURVE_WHOLE_COLUMNS = frozenset({"iteration", "frames", "episodes", "eval_seed"})
CURVE_UNSCORED_COLUMNS = frozenset({"collision_rate"})  # NaN where the task has none (a gymnasium task)


def read_eval_curve(run_dir: str | Path) -> list[dict[str, Any]]:
    """A run directory's ``eval_curve.csv``, strictly, its values typed (``condition`` text, counts ``int``).

    Raises:
        ConfigError: the file is missing or unreadable, lacks a column of
            :data:`~torchrl_srpo.training.curves.CURVE_COLUMNS`, holds no row, has a row cut
            short or damaged, a value that is not a (finite) number (a ``collision_rate`` may be NaN:
            a gymnasium task has no collisions), an evaluation repeated or out
            of order, or a first evaluation after frame 0 (the untrained policy is the curve's
            first point): the message names the file (and the line).

    Examples:
        >>> read_eval_curve("no/such/run")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: 'no/such/run/eval_curve.csv' does not exist
    """
    path = Path(run_dir) / CURVE_FILE
    fieldnames, rows, damaged, lines = read_csv_rows(path)
    missing = [key for key in CURVE_COLUMNS if key not in fieldnames]
    if missing:
        raise ConfigError(f"'{path}' is not a learning curve: no column(s) {missing}")
    if damaged:
        raise ConfigError(f"'{path}' line(s) {lines_text(damaged)} are cut short or damaged (a truncated file?)")
    if not rows:
        raise ConfigError(f"'{path}' holds no evaluation")
    typed, seen = [], set()
    for row, line in zip(rows, lines):
        entry: dict[str, Any] = {}
        for key in CURVE_COLUMNS:
            value = row[key]
            if key in CURVE_TEXT_COLUMNS:
                if value == "":
                    raise ConfigError(f"'{path}' line {line}: no {key}")
                entry[key] = value
                continue
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"'{path}' line {line}: {key} {value!r} is not a number") from None
            if key in CURVE_UNSCORED_COLUMNS and math.isnan(number):
                entry[key] = number
                continue
            if not math.isfinite(number) or (key in CURVE_WHOLE_COLUMNS and number != int(number)):
                raise ConfigError(f"'{path}' line {line}: {key} {value!r} is not a "
                                  f"{'whole ' if key in CURVE_WHOLE_COLUMNS else 'finite '}number")
            entry[key] = int(number) if key in CURVE_WHOLE_COLUMNS else number
        if typed and entry["frames"] < typed[-1]["frames"]:
            raise ConfigError(f"'{path}' line {line}: frames {entry['frames']} after {typed[-1]['frames']} "
                              "(rows out of order)")
        if (entry["frames"], entry["condition"]) in seen:
            raise ConfigError(f"'{path}' line {line}: {entry['condition']} at frames {entry['frames']} again "
                              "(rows repeated)")
        seen.add((entry["frames"], entry["condition"]))
        typed.append(entry)
    if typed[0]["frames"] != 0:
        raise ConfigError(f"'{path}' starts at frames {typed[0]['frames']}, not with the untrained policy (frames 0)")
    return typed


def eval_curve_fault(run_dir: str | Path) -> str | None:
    """What is wrong with a finished run's evaluated learning curve, in words (``None``: it is whole).

    The curve is ``eval_curve.csv``; it is whole when it reads strictly (:func:`read_eval_curve`),
    every evaluation scores the same conditions, and its last evaluation is at the frames its
    ``summary.json`` counts (the final policy is always evaluated; a run without a summary:
    when it reads).

    Examples:
        >>> eval_curve_fault("no/such/run")
        "'no/such/run/eval_curve.csv' does not exist"
    """
    path = Path(run_dir) / CURVE_FILE
    try:
        rows = read_eval_curve(run_dir)
        summary = read_summary(run_dir)
    except ConfigError as err:
        return str(err)
    conditions: dict[int, set[str]] = {}
    for row in rows:
        conditions.setdefault(row["frames"], set()).add(row["condition"])
    every = set().union(*conditions.values())
    short = [(frames, sorted(every - names)) for frames, names in conditions.items() if names != every]
    if short:
        frames, absent = short[0]
        return f"'{path}': the evaluation at frames {frames} lacks condition(s) {absent}"
    if summary is not None and "frames" in summary and rows[-1]["frames"] != int(summary["frames"]):
        return (f"'{path}' ends at frames {rows[-1]['frames']} where '{RunFiles.SUMMARY}' counts "
                f"{int(summary['frames'])} frames (cut)")
    return None


def has_eval_curves(study_dir: str | Path, runs: Sequence[str | Path]) -> bool:
    """Whether any of ``runs`` (names or paths of run folders) has an ``eval_curve.csv`` in the study folder."""
    return any((run_folder(study_dir, Path(str(run)).name) / CURVE_FILE).is_file() for run in runs)


def eval_curve_faults(study_dir: str | Path, runs: Sequence[str | Path]) -> dict[str, str]:
    """Run folder name -> what is wrong with its evaluated learning curve, for each of ``runs``
    (names or paths of run folders, read in the study folder only: :func:`run_folder`).

    A study none of whose runs has an ``eval_curve.csv`` (its runs were trained without one,
    e.g. before the evaluated curves existed, or with ``eval.curve_interval=0``) has no
    evaluated curves, and that is no fault: ``{}``. Once one run has its file, every run needs one.

    Examples:
        >>> eval_curve_faults("no/such/study", ["ppo-seed0"])
        {}
    """
    names = list(dict.fromkeys(Path(str(run)).name for run in runs))
    if not has_eval_curves(study_dir, names):
        return {}
    faults = {}
    for name in names:
        fault = eval_curve_fault(run_folder(study_dir, name))
        if fault is not None:
            faults[name] = fault
    return faults


def read_study_record(study_dir: str | Path) -> dict | None:
    """A study folder's ``study.json`` (``None`` where there is none).

    Raises:
        ConfigError: it cannot be read as a study record, naming it.
    """
    path = Path(study_dir) / STUDY_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not isinstance(record.setdefault("invocations", []), list):
            raise TypeError("not an object with a list of invocations")
    except (OSError, UnicodeDecodeError, ValueError, TypeError) as err:
        raise ConfigError(f"'{path}' is not a study record ({str(err).splitlines()[0] or type(err).__name__})") from None
    return record
