"""The statistics report of a study: which differences between SRPO and each baseline are real.

:func:`write_study_report` reads a study folder as ``recipes/study.py`` writes it
(``<root>/<study>/<method>-seed<k>/metrics.csv`` of every run and ``eval.csv`` from
``recipes/evaluate.py``) and writes, for every table of the paper the study reproduces:

- ``stats_<table>.csv``: per method and condition the runs, mean and IQM with their 95 %
  stratified-bootstrap intervals (and the paper's number where it gives one); per baseline
  ``P(SRPO better)`` with its interval, the difference of means, Welch's and the permutation
  test's p-values, the smallest difference detectable at 80 % power, the runs per method that
  would resolve the observed difference, and a verdict;
- ``interval_<table>.png`` (rliable's interval-estimate plot), ``improvement_<table>.png``
  (P(SRPO better than each baseline), averaged over the table's conditions) and, where the
  conditions share one scale (ACC's normalised score), ``profile_<table>.png`` (performance
  profiles);

plus ``sample_efficiency.png`` (IQM of the training return over seeds against frames, with 95 %
bands: Figs. 3 and 5) and ``report.md``, which puts the tables, the paper's numbers, one plain
sentence per comparison and the figures together, each table with its seeds, machine and command.

A gymnasium study (``recipes/study.py mujoco``) gets one table per task (``stats_gym_<task>.csv``:
the evaluation return and the end-of-training return, CleanRL's published PPO return beside our
PPO's where CleanRL gives one, :data:`CLEANRL_PPO_MUJOCO`), its own training and learning curves,
and opens with the benchmark table of every task beside CleanRL's (:func:`cleanrl_benchmark_lines`);
its methods are compared task by task.

Where the study's runs keep evaluated learning curves (``eval_curve.csv``), the report adds a
learning-speed section (:mod:`torchrl_srpo.studies.learning_speed`): per curve condition
``eval_curve_<condition>.png`` (IQM of the evaluated return over seeds against frames, 95 %
bands) and ``stats_curve_<condition>.csv`` (frames to the study's threshold, the normalised area
under the curve and the final return, per method with intervals over seeds, and the reference
against every other method, in the report's Holm family). A study without any curve has no
such section.

Incomplete inputs are refused, not reported around: a truncated ``eval.csv`` (a row cut short,
no final newline) or a table lacking a score of some method, seed or condition stops the report
with one line naming what is missing (:class:`ConfigError`), unless a partial report is asked
for (``partial=True``), which then names the gaps at its top and in each table. The runs
expected are every method x seed the file mentions for an env, and every run directory of the
study folder with a ``summary.json`` (or the run directories given).

The statistics are those of :mod:`torchrl_srpo.studies.statistics` (rliable and ``scipy.stats``).
Every comparison of one report (each condition or metric of each table, against each method)
is one family: Welch's p-values and the permutation test's are each Holm-adjusted over it
(:func:`~torchrl_srpo.studies.statistics.adjust_comparisons`), the raw p kept beside the
adjusted one, and the permutation test draws enough relabellings that the correction can still
reject (:func:`~torchrl_srpo.studies.statistics.permutation_resamples`). A comparison is
*resolved* when both adjusted p-values are below two-sided 0.05; *Welch only* when Welch's
alone is (it assumes roughly normal scores, which a handful of seeds cannot check); otherwise
*not resolved*. The report also says which of its seeds chose the setting it tests (the
screening seeds its study's definition names, :attr:`~torchrl_srpo.studies.definitions.Study.screening_seeds`)
and which are fresh: only the fresh ones carry a confirmatory claim.
"""
from __future__ import annotations

import csv
import json
import math
import os
import platform
import re
import sys
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from torchrl_srpo.eval.acc import ACC_CONDITIONS, ACC_NOISE_CONDITIONS, ACC_OOD_CONDITIONS
from torchrl_srpo.eval.highway import HIGHWAY_METRIC_TERMS, HIGHWAY_OOD_CONDITIONS
from torchrl_srpo.studies import folder as study_folder
from torchrl_srpo.studies.definitions import CURVE_THRESHOLD
from torchrl_srpo.studies.evaluation import SAMPLED_RETURN, TRAIN_RETURN, TRAIN_RETURN_ITERATIONS, write_csv
from torchrl_srpo.studies.judges import comparison_section, judge_comparison, table_rows
from torchrl_srpo.studies.folder import CONDITION, ENV, EVAL_FILE, METHOD, RUN, SEED, STUDY_FILE, lines_text
from torchrl_srpo.studies.learning_speed import (
    ANCHOR_METHOD,
    SETTLING_TOLERANCE,
    SETTLING_WINDOW,
    THRESHOLD_METRIC,
    SpeedStats,
    condition_speeds,
    read_run_curves,
    speed_comparisons,
    speed_statistics,
)
from torchrl_srpo.studies.statistics import (
    ALPHA,
    CONFIDENCE,
    DEFAULT_REPS,
    MAX_RUNS,
    POWER,
    Comparison,
    Estimate,
    adjust_comparisons,
    aggregate_estimates,
    compare,
    performance_profiles,
    permutation_resamples,
    probability_of_improvement,
    sample_efficiency,
    task_estimates,
)
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.reporting import ADVANTAGE_KEY, SHAPING_KEY, shaping_scale
from torchrl_srpo.training.run import RunFiles

__all__ = [
    "CLEANRL_PPO_MUJOCO",
    "check_publication_folder",
    "cleanrl_benchmark_lines",
    "cleanrl_ppo",
    "gym_section",
    "gym_table",
    "publish_study_rows",
    "EVAL_FILE",
    "REFERENCE_METHOD",
    "REPORT_FILE",
    "STUDY_FILE",
    "TABLES",
    "Cell",
    "TableSpec",
    "describe_machine",
    "record_invocation",
    "write_study_report",
]

STUDY_COMMAND_WORDS = ("recipes/study.py", "torchrl_srpo.recipes.study")  # the study command, in study.json
REPORT_FILE = "report.md"
CURVES_FILE = "sample_efficiency.png"
REFERENCE_METHOD = "PPO+SRPO"  # compared with every other method
FRAMES, EPISODE_RETURN = "frames", "episode_return"  # metrics.csv's training-curve columns
CURVE_ESTIMATOR = "iqm"
PROFILE_POINTS = 101
INTERVAL_ROW_INCHES, INTERVAL_MIN_INCHES = 0.5, 2.5  # interval plots: height per method, least height
INTERVAL_TITLE_INCHES = 0.15  # interval plots: width per character of a panel's title
DIGITS = 3  # significant digits of the numbers in report.md
MIN_RUNS_FOR_IQM = 4  # below, the IQM trims nothing (it is the mean): report.md shows no IQM table


@dataclass(frozen=True)
class Cell:
    """One score of a table: a column of ``eval.csv`` on one condition.

    Attributes:
        label: how the report names it.
        condition: the ``condition`` of the ``eval.csv`` rows.
        column: the ``eval.csv`` column holding the per-run score.
        higher_is_better: its direction (violations and crash rates: lower is better).
        paper: the paper's ``(mean, std)`` per method, where the paper gives numbers.
    """

    label: str
    condition: str
    column: str
    higher_is_better: bool = True
    paper: Mapping[str, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class TableSpec:
    """A table (or figure) of the paper that a study reproduces.

    Attributes:
        name: file stem (``stats_<name>.csv``).
        source: where it is in the paper (``"Table II"``).
        title: what it shows.
        env: ``acc`` or ``highway``.
        cells: its scores.
        pooled: the cells share one scale and direction, so a mean / IQM over all of them and a
            performance profile mean something.
        paper_note: what to know about the paper's numbers beside ours.
        published: who published the cells' ``paper`` numbers (``"the paper"``; a gym task's:
            ``"CleanRL"``), as the report names them.
        published_label: the same, as a table row's label says it (``"paper"``, ``"CleanRL"``).
    """

    name: str
    source: str
    title: str
    env: str
    cells: tuple[Cell, ...]
    pooled: bool = False
    paper_note: str = ""
    published: str = "the paper"
    published_label: str = "paper"


# The paper's numbers (Table I: highway-v0, adversarial test env; Table II: CARLA ACC, OOD envs).
_PAPER_METHODS = ("PPO+SRPO", "PPO+traj. shaping", "PPO", "SAC", "RARL")
_PAPER_TABLE_I = {  # metric -> (mean, std) per method, in _PAPER_METHODS order
    "velocity_violation": ((3.32e-2, 0.12e-2), (3.83e-2, 0.14e-2), (5.23e-2, 0.15e-2), (4.74e-2, 0.18e-2),
                           (2.22e-2, 0.10e-2)),
    "time_headway_violation": ((1.41e-1, 0.08e-1), (1.68e-1, 0.11e-1), (1.89e-1, 0.18e-1), (2.23e-1, 0.17e-1),
                               (1.25e-1, 0.12e-1)),
    "impulsivity": ((4.31e-4, 0.19e-4), (5.33e-4, 0.18e-4), (6.19e-4, 0.11e-4), (6.32e-4, 0.14e-4),
                    (4.35e-4, 0.13e-4)),
    "distance_violation": ((0.95, 0.06), (1.15, 0.07), (1.34, 0.15), (1.27, 0.11), (0.59, 0.06)),
}
_PAPER_TABLE_II = {  # condition -> (mean, std) per method
    "env1_low_friction": ((-7.99, 0.20), (-8.52, 0.22), (-8.71, 0.22), (-8.35, 0.19), (-9.02, 0.23)),
    "env2_low_perception": ((-6.89, 0.11), (-7.62, 0.14), (-8.12, 0.17), (-7.85, 0.18), (-9.21, 0.16)),
    "env3_high_friction": ((-5.14, 0.11), (-5.90, 0.12), (-6.21, 0.11), (-6.05, 0.10), (-7.52, 0.13)),
}


def _paper(values: Sequence[tuple[float, float]]) -> dict[str, tuple[float, float]]:
    return dict(zip(_PAPER_METHODS, values))


_ADVERSARIAL, _NOMINAL = "adversarial", "nominal"
TABLES: dict[str, tuple[TableSpec, ...]] = {  # env -> its tables
    "acc": (
        TableSpec("acc_noise", "Fig. 6", "ACC: episode return at lead-noise variances 0/1/2/4", "acc",
                  tuple(Cell(c, c, "return_mean") for c in ACC_NOISE_CONDITIONS),
                  paper_note="Fig. 6 is a bar chart: the paper gives no numbers for it."),
        TableSpec("acc_ood", "Table II", "ACC: episode return in the three OOD environments", "acc",
                  tuple(Cell(c, c, "return_mean", paper=_paper(_PAPER_TABLE_II[c])) for c in ACC_OOD_CONDITIONS),
                  paper_note="The paper's numbers are CARLA returns (its own simulator, episode length and "
                             "reward scale) with ± std over an unstated sample: compare orderings, not values."),
        TableSpec("acc_normalized", "Fig. 6 + Table II", "ACC: normalised score (R - R_random) / (R_oracle - "
                  "R_random), 0 = random policy, 1 = oracle, on every condition", "acc",
                  tuple(Cell(c, c, "normalized") for c in ACC_CONDITIONS), pooled=True,
                  paper_note="Ours only: the paper has no oracle."),
        TableSpec("acc_collisions", "beside Fig. 6 + Table II", "ACC: collision rate (the fraction of evaluation "
                  "episodes that end in a collision; lower is better) on every condition", "acc",
                  tuple(Cell(c, c, "collision_rate", higher_is_better=False) for c in ACC_CONDITIONS), pooled=True,
                  paper_note="The paper gives no collision rates."),
    ),
    "highway": (
        TableSpec("highway_table1", "Table I", "highway: per-step violation metrics on the adversarial test env "
                  "(lower is better)", "highway",
                  tuple(Cell(m, _ADVERSARIAL, f"{m}_mean", higher_is_better=False, paper=_paper(_PAPER_TABLE_I[m]))
                        for m in HIGHWAY_METRIC_TERMS),
                  paper_note="The paper's ± is a standard deviation over an unstated sample."),
        TableSpec("highway_return", "Table I (beside it)", "highway: episode return (higher is better) and crash "
                  "rate (lower is better), nominal and adversarial test env", "highway",
                  (Cell(f"return ({_NOMINAL})", _NOMINAL, "return_mean"),
                   Cell(f"return ({_ADVERSARIAL})", _ADVERSARIAL, "return_mean"),
                   Cell(f"crash_rate ({_NOMINAL})", _NOMINAL, "crash_rate", higher_is_better=False),
                   Cell(f"crash_rate ({_ADVERSARIAL})", _ADVERSARIAL, "crash_rate", higher_is_better=False)),
                  paper_note="The paper gives no numbers for these."),
        TableSpec("highway_ood", "beside Table I, as ACC's Table II", "highway: episode return (higher is better) "
                  "and crash rate (lower is better) on the out-of-distribution test envs", "highway",
                  tuple(Cell(f"return ({c})", c, "return_mean") for c in HIGHWAY_OOD_CONDITIONS)
                  + tuple(Cell(f"crash_rate ({c})", c, "crash_rate", higher_is_better=False)
                          for c in HIGHWAY_OOD_CONDITIONS),
                  paper_note="Ours only: the paper tests highway on its perturbed env alone "
                             "(docs/highway.md names and justifies these)."),
    ),
}
CURVE_SOURCE = {"acc": "Fig. 5", "highway": "Fig. 3", "gym": "Training curve"}

# ---------------------------------------------------------------------------------------- gymnasium tasks
GYM = "gym"
CLEANRL_PPO_MUJOCO = {"HalfCheetah": (1442.64, 46.03), "Walker2d": (2287.95, 571.78), "Hopper": (2382.86, 271.74)}
"""CleanRL's published ``ppo_continuous_action.py`` returns at 1M steps on the MuJoCo v4 tasks, mean ± std
over its seeds (:data:`CLEANRL_SOURCE`), keyed by the task's name without its version."""
CLEANRL_SOURCE = ("CleanRL's ppo_continuous_action.py at 1M steps on the MuJoCo v4 tasks, as published in CleanRL's "
                  "docs/rl-algorithms/ppo.md from openrlbenchmark: the mean episodic training return at the end of "
                  "training, mean ± std over its seeds")


def cleanrl_ppo(task: str) -> tuple[float, float] | None:
    """CleanRL's published PPO return ``(mean, std)`` on the MuJoCo task ``task`` (any version), or ``None``.

    Examples:
        >>> cleanrl_ppo("Hopper-v5"), cleanrl_ppo("Pendulum-v1")
        ((2382.86, 271.74), None)
    """
    return CLEANRL_PPO_MUJOCO.get(task.split("-")[0])


def gym_section(task: str) -> str:
    """The report's env key of a gymnasium task: every task its own tables, curves and files.

    Examples:
        >>> gym_section("Hopper-v5")
        'gym_Hopper-v5'
    """
    return f"{GYM}_" + re.sub(r"[^A-Za-z0-9_.-]", "_", task)


def _env_family(env: str) -> str:
    """``acc``, ``highway`` or ``gym`` (the family of a gym task's env key)."""
    return GYM if env.startswith(f"{GYM}_") else env


def gym_table(task: str, sampled: bool = True) -> TableSpec:
    """The table of one gymnasium task: the evaluation return (the deterministic policy on fresh episodes),
    the sampled-action return (the stochastic policy on the same episodes) and the end-of-training
    return (the training episodes of the last iterations, CleanRL's metric), with CleanRL's published
    PPO return beside the last where it has one (:func:`cleanrl_ppo`). ``sampled=False``: without the
    sampled-action return (a study evaluated before it was scored).

    Examples:
        >>> spec = gym_table("Hopper-v5")
        >>> spec.name, [cell.column for cell in spec.cells], spec.cells[2].paper
        ('gym_Hopper-v5', ['return_mean', 'sampled_return', 'train_return'], {'PPO': (2382.86, 271.74)})
    """
    published = cleanrl_ppo(task)
    note = (f"{CLEANRL_SOURCE}; beside our PPO's end-of-training return (the training episodes of the last "
            f"{TRAIN_RETURN_ITERATIONS} iterations, on the {task} task): compare the two at the same metric, "
            "on tasks one version apart." if published else "")
    return TableSpec(gym_section(task), task, "gym: episode return on fresh evaluation episodes (deterministic "
                     "policy, and with sampled actions) and at the end of training (stochastic policy)",
                     gym_section(task),
                     (Cell("evaluation return", task, "return_mean"),
                      *([Cell("sampled-action return", task, SAMPLED_RETURN)] if sampled else []),
                      Cell("end-of-training return", task, TRAIN_RETURN,
                           paper={"PPO": published} if published else {})),
                     paper_note=note, published="CleanRL", published_label="CleanRL")


def _tables_for(env: str, tasks: Mapping[str, str], sampled: bool = True) -> tuple[TableSpec, ...]:
    """An env key's tables: :data:`TABLES`' for ACC and highway, :func:`gym_table` for a gym task
    (``tasks``: env key -> task id; ``sampled``: whether the rows score sampled actions)."""
    return (gym_table(tasks[env], sampled),) if env in tasks else TABLES[env]


def cleanrl_benchmark_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    r"""The MuJoCo benchmark table of docs/benchmarks.md from a study's ``eval.csv`` rows: per task,
    CleanRL's published PPO return beside each method's end-of-training, sampled-action and evaluation
    return (mean ± std over its runs, CleanRL's form; ``—`` where the rows lack the column), PPO first.
    Rows of other envs are ignored.

    Examples:
        >>> rows = [{"run": f"s/{m}-hopper-seed{k}", "method": m, "seed": k, "env": "gym", "condition": "Hopper-v5",
        ...          "return_mean": 1000.0 + k, "train_return": 900.0} for m in ("PPO", "PPO+SRPO") for k in (0, 1)]
        >>> print("\n".join(cleanrl_benchmark_lines(rows)[2:]))
        | Hopper-v5 | 2382.86 ± 271.74 | 900.00 ± 0.00 (2) | — | 1000.50 ± 0.71 (2) | 900.00 ± 0.00 (2) | — | 1000.50 ± 0.71 (2) |
    """
    gym_rows = [row for row in rows if row[ENV] == GYM]
    methods = list(dict.fromkeys(str(row[METHOD]) for row in gym_rows))
    methods.sort(key=lambda method: method != "PPO")  # PPO, the one CleanRL's number is for, first
    tasks = list(dict.fromkeys(str(row[CONDITION]) for row in gym_rows))

    def cell(task: str, method: str, column: str) -> str:
        values = [float(row[column]) for row in gym_rows if row[CONDITION] == task and row[METHOD] == method
                  and row.get(column) not in (None, "") and math.isfinite(float(row[column]))]
        if not values:
            return "—"
        spread = f" ± {np.std(values, ddof=1):.2f}" if len(values) > 1 else ""
        return f"{np.mean(values):.2f}{spread} ({len(values)})"

    header = ["task", "CleanRL PPO (v4, published)"] + [f"{m}: {what}" for m in methods
                                                         for what in ("end of training", "sampled actions",
                                                                      "evaluation")]
    body = []
    for task in tasks:
        published = cleanrl_ppo(task)
        body.append([task, f"{published[0]:.2f} ± {published[1]:.2f}" if published else "—"]
                    + [cell(task, m, column) for m in methods
                       for column in (TRAIN_RETURN, SAMPLED_RETURN, "return_mean")])
    return _markdown_table(header, body)


def _cleanrl_section(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """report.md's section that puts our gym results beside CleanRL's published PPO returns."""
    return ["## Beside CleanRL's PPO", "",
            f"CleanRL: {CLEANRL_SOURCE}. Ours, per method, mean ± std over runs (their count in brackets): "
            f"*end of training* = the mean return of the training episodes of each run's last "
            f"{TRAIN_RETURN_ITERATIONS} iterations (`train_return` in `{EVAL_FILE}`, from its `metrics.csv`; "
            "the stochastic policy, CleanRL's metric); *sampled actions* = the final stochastic policy's mean "
            "return on the fresh evaluation episodes (`sampled_return`); *evaluation* = the deterministic policy's "
            f"mean return on them (`return_mean`, seeded `eval_seed`). `python scripts/mujoco_benchmark_table.py "
            "<study folder>` prints this table.", "", *cleanrl_benchmark_lines(rows), ""]

# stats_<table>.csv columns
STATS_COLUMNS = (
    "table", "cell", "condition", "metric", "better", "method", "runs", "seeds", "mean", "mean_low", "mean_high",
    "iqm", "iqm_low", "iqm_high", "paper_mean", "paper_std", "reference", "difference", "p_reference_better",
    "p_reference_better_low", "p_reference_better_high", "welch_p", "permutation_p", "welch_p_holm",
    "permutation_p_holm", "family", "mde_80", "runs_for_80", "verdict",
)
ALL_CELLS = "all"  # the row pooling a table's cells


# ---------------------------------------------------------------------------------------- provenance
def describe_machine() -> str:
    """This machine in words: OS, architecture, CPU cores, Python and (if loaded) torch.

    Examples:
        >>> "CPU cores" in describe_machine()
        True
    """
    torch = sys.modules.get("torch")
    parts = [f"{platform.system()} {platform.release()} {platform.machine()}", f"{os.cpu_count()} CPU cores",
             f"Python {platform.python_version()}"]
    if torch is not None:
        parts.append(f"torch {torch.__version__}")
    return ", ".join(parts)


def record_invocation(study_dir: Path, command: str) -> Path:
    """Appends this invocation (command, machine, time) to the study's ``study.json``; returns its path.

    Examples:
        >>> import tempfile
        >>> path = record_invocation(Path(tempfile.mkdtemp()), "python recipes/study.py acc")
        >>> json.loads(path.read_text())["invocations"][0]["command"]
        'python recipes/study.py acc'
    """
    path = Path(study_dir) / STUDY_FILE
    record = json.loads(path.read_text()) if path.is_file() else {"invocations": []}
    record["invocations"].append({"command": command, "machine": describe_machine(),
                                  "started": datetime.now(timezone.utc).isoformat(timespec="seconds")})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2))
    return path


def _study_names(study_dir: Path) -> list[str]:
    """The studies (names in :data:`~torchrl_srpo.studies.definitions.STUDIES`) that the commands
    in ``study_dir``'s ``study.json`` ran, in order."""
    from torchrl_srpo.studies.definitions import STUDIES

    try:
        commands = [str(entry["command"]) for entry in json.loads((study_dir / STUDY_FILE).read_text())["invocations"]]
    except (OSError, ValueError, KeyError, TypeError):
        commands = []
    names = []
    for command in commands:
        words = command.split()
        command_word = next((w for w in STUDY_COMMAND_WORDS if w in words), None)  # a checkout's or a package's
        if command_word is not None:
            name = next((w for w in words[words.index(command_word) + 1:] if "=" not in w), None)
            if name in STUDIES:
                names.append(name)
    return names


def _study_definition(study_dir: Path) -> tuple[str, Any] | None:
    """``(name, Study)`` of the study that made ``study_dir`` (its ``study.json``'s last study command)."""
    from torchrl_srpo.studies.definitions import STUDIES

    names = _study_names(study_dir)
    return (names[-1], STUDIES[names[-1]]) if names else None


def _default_reference(study_dir: Path, rows: Sequence[Mapping[str, Any]]) -> str:
    """The reference of the study that made ``study_dir`` (named by the commands in its
    ``study.json``), under the label its runs carry in ``rows``; else :data:`REFERENCE_METHOD`."""
    from torchrl_srpo.studies.definitions import STUDIES

    for name in _study_names(study_dir):
        label = STUDIES[name].reference_label(rows)
        if label is not None:
            return label
    return REFERENCE_METHOD


# ---------------------------------------------------------------------------------------- reading
PARTIAL_HINT = "pass partial=true to write a report of what is there, with the gaps named"
MAX_GAPS_NAMED = study_folder.MAX_LINES_NAMED  # per table, in the one-line error


def _read_eval(study_dir: Path) -> tuple[list[dict[str, str]], list[int]]:
    """``eval.csv``'s complete rows, and the line numbers of the others (a truncated or damaged file)."""
    path = study_dir / EVAL_FILE
    if not study_dir.is_dir():
        raise ConfigError(f"study folder '{study_dir}' does not exist")
    if not path.is_file():
        raise ConfigError(f"study folder '{study_dir}' holds no {EVAL_FILE} (run recipes/study.py, or "
                          f"recipes/evaluate.py with out={path}, first)")
    return study_folder.read_eval(path, strict=False)


_lines = lines_text


def _value(row: Mapping[str, str | None] | None, column: str) -> float:
    try:
        value = row.get(column) if row is not None else None
        return float(value) if value not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _recorded_runs(run_dirs: Sequence[Path]) -> tuple[list[tuple[str, str, int]], list[str], dict[str, str]]:
    """``(env, method, seed)`` of the run directories with a ``summary.json`` (a gymnasium run's env:
    its task's :func:`gym_section`), the faults of the summaries that cannot be read (each naming its
    file), and the gymnasium tasks of the runs (env key -> task id)."""
    runs, faults, tasks = [], [], {}
    for run_dir in run_dirs:
        try:
            summary = study_folder.read_summary(run_dir)
        except ConfigError as err:
            faults.append(str(err))
            continue
        if summary is not None:
            env = str(summary["env"])
            if env == GYM:
                task = ((summary.get("config") or {}).get("env") or {}).get(GYM, {}).get("id")
                task = str(task or str(summary.get("simulator", "")).split(" ")[-1])
                env = gym_section(task)
                tasks[env] = task
            runs.append((env, str(summary["method"]), int(summary["seed"])))
    return runs, faults, tasks


def _curve_faults(study_dir: Path, rows: Sequence[Mapping[str, str]], run_dirs: Sequence[Path]) -> dict[str, str]:
    """Run folder name -> what is wrong with its training curve, for every run of ``eval.csv`` and
    ``run_dirs`` (read in the study folder only: see :func:`~torchrl_srpo.studies.folder.run_folder`).

    A study folder without the files of any run (only ``eval.csv``: an evaluation written
    elsewhere) has no curves, and that is no fault; once one run has its files there, every run
    needs its curve.
    """
    names = dict.fromkeys([Path(row[RUN]).name for row in rows] + [Path(path).name for path in run_dirs])
    if not any((study_folder.run_folder(study_dir, name) / file).is_file() for name in names
               for file in (RunFiles.METRICS, RunFiles.CONFIG, RunFiles.SUMMARY)):
        return {}
    faults = {}
    for name in names:
        fault = study_folder.curve_fault(study_folder.run_folder(study_dir, name))
        if fault is not None:
            faults[name] = fault
    return faults


def _table_gaps(spec: TableSpec, rows: list[dict[str, str]], methods: Sequence[str],
                seeds: Sequence[int]) -> list[str]:
    """What the table lacks: per method and seed expected, the cells without a score (blank or no row)."""
    present: set[tuple[str, int, str]] = set()
    for row in rows:
        if row[ENV] == spec.env:
            for cell in spec.cells:
                if row[CONDITION] == cell.condition and row.get(cell.column) not in (None, ""):
                    present.add((row[METHOD], int(row[SEED]), cell.label))
    gaps = []
    for method in methods:
        for seed in seeds:
            absent = [cell.label for cell in spec.cells if (method, seed, cell.label) not in present]
            if len(absent) == len(spec.cells):
                gaps.append(f"{method} seed {seed}: no scores")
            elif absent:
                gaps.append(f"{method} seed {seed}: {', '.join(absent)}")
    return gaps


@dataclass
class _Table:
    """A table's scores: method -> ``[runs, cells]`` and the seeds of those runs."""

    spec: TableSpec
    scores: dict[str, np.ndarray]
    seeds: dict[str, list[int]]
    dropped: dict[str, list[int]]  # runs left out (a missing or NaN score), per method


def _build_table(spec: TableSpec, rows: list[dict[str, str]], methods: list[str]) -> _Table | None:
    by_run: dict[tuple[str, str], dict[str, str]] = {(r[RUN], r[CONDITION]): r for r in rows if r[ENV] == spec.env}
    if not any(spec.cells[0].column in r for r in by_run.values()):
        return None
    table = _Table(spec, {}, {}, {})
    for method in methods:
        runs = sorted({(int(r[SEED]), r[RUN]) for r in rows if r[METHOD] == method and r[ENV] == spec.env})
        kept, seeds, dropped = [], [], []
        for seed, run in runs:
            values = [_value(by_run.get((run, cell.condition)), cell.column) for cell in spec.cells]
            if all(math.isfinite(v) for v in values):
                kept.append(values)
                seeds.append(seed)
            else:
                dropped.append(seed)
        if kept:
            table.scores[method], table.seeds[method] = np.array(kept), seeds
        if dropped:
            table.dropped[method] = dropped
    return table if table.scores else None


def _run_metrics(study_dir: Path, rows: list[dict[str, str]], env: str, methods: list[str],
                 faulty: Sequence[str] = ()) -> dict[str, list[list[dict[str, str]]]]:
    """Each method's runs' ``metrics.csv`` rows (by seed), from the study folder only (runs in
    ``faulty``, whose curve is damaged, left out)."""
    logs: dict[str, list[list[dict[str, str]]]] = {}
    for method in methods:
        runs = sorted({(int(r[SEED]), r[RUN]) for r in rows if r[METHOD] == method and r[ENV] == env})
        for _, run in runs:
            run_dir = study_folder.run_folder(study_dir, run)
            if Path(run).name not in faulty and (run_dir / RunFiles.METRICS).is_file():
                logs.setdefault(method, []).append(study_folder.read_run_metrics(run_dir))
    return logs


def _srpo_settings(study_dir: Path, rows: list[dict[str, str]], env: str, methods: list[str]) -> dict[str, str]:
    """Each SRPO method's ``lambda`` and its units (``"mixed"`` if they differ), from the config its
    runs were trained with: the one their ``summary.json`` records, else their ``config.yaml``
    (both in the study folder)."""
    from omegaconf import OmegaConf

    settings: dict[str, set[str]] = {}
    for method in methods:
        for run in sorted({r[RUN] for r in rows if r[METHOD] == method and r[ENV] == env}):
            run_dir = study_folder.run_folder(study_dir, run)
            try:
                trained = (study_folder.read_summary(run_dir) or {}).get("config")
            except ConfigError:  # a damaged summary: a gap named elsewhere
                trained = None
            config = OmegaConf.create(trained) if isinstance(trained, dict) else study_folder.read_config(run_dir)
            srpo = config.get("srpo") if config is not None else None
            if srpo is not None and srpo.get("enabled", False):
                units = "σ_J" if srpo.get("lam_units", "reward") == "sigma" else "reward units"
                settings.setdefault(method, set()).add(f"{float(srpo.lam):g} ({units})")
    return {method: values.pop() if len(values) == 1 else "mixed: " + ", ".join(sorted(values))
            for method, values in settings.items()}


def _training_curves(logs: Mapping[str, list[list[dict[str, str]]]]) -> dict[str, list[tuple[list[float], list[float]]]]:
    curves: dict[str, list[tuple[list[float], list[float]]]] = {}
    for method, runs in logs.items():
        for logged in runs:
            if logged and FRAMES in logged[0] and EPISODE_RETURN in logged[0]:
                curves.setdefault(method, []).append(([_value(r, FRAMES) for r in logged],
                                                      [_value(r, EPISODE_RETURN) for r in logged]))
    return curves


SHAPING_NEGLIGIBLE = 0.05  # below this fraction of |A| a run's shaping is "too small to matter"


def _shaping_scale(logs: Mapping[str, list[list[dict[str, str]]]]) -> list[dict[str, Any]]:
    """Per method: mean per-step ``|lambda g w|`` over training against the mean per-step ``|A|``."""
    out = []
    for method, runs in logs.items():
        ratios = []
        for logged in runs:
            if logged and SHAPING_KEY in logged[0] and ADVANTAGE_KEY in logged[0]:
                ratio = shaping_scale(logged)
                ratios.append(float("nan") if ratio is None else ratio)
        if ratios:
            ratios = np.asarray(ratios)
            out.append({"method": method, "runs": len(ratios), "ratio_median": float(np.nanmedian(ratios)),
                        "ratio_min": float(np.nanmin(ratios)), "ratio_max": float(np.nanmax(ratios))})
    return out


def _shaping_section(scale: list[dict[str, Any]]) -> list[str]:
    body = [[r["method"], r.get("lam", "–"), str(r["runs"]), _fmt(r["ratio_median"]),
             f"[{_fmt(r['ratio_min'])}, {_fmt(r['ratio_max'])}]",
             "yes" if r["ratio_max"] < SHAPING_NEGLIGIBLE else "no"] for r in scale]
    return ["## Shaping scale: per-step |λ g w| against the per-step advantage |A|", "",
            f"Per run: the mean over training of `{SHAPING_KEY}` (mean |shaped − env reward| per step) divided by "
            f"the mean of `{ADVANTAGE_KEY}` (mean |A| per step, before PPO's normalisation), from `metrics.csv`. "
            f"'Negligible' = below {SHAPING_NEGLIGIBLE:.0%} of |A| in every run.", "",
            *_markdown_table(["method", "λ", "runs", "median ratio", "[min, max]", "negligible"], body), ""]


# ---------------------------------------------------------------------------------------- statistics
@dataclass
class _TableStats:
    reference: str  # the method compared with every other one
    table: _Table
    per_cell: dict[str, dict[str, list[Estimate]]]  # method -> mean / iqm -> per cell
    pooled: dict[str, dict[str, Estimate]] | None  # method -> mean / iqm over all cells
    comparisons: dict[str, list[Comparison]]  # baseline -> per cell (SRPO against it)
    average_improvement: dict[str, Estimate]  # baseline -> P(SRPO better) averaged over cells


def _comparisons_in(table: _Table, reference_method: str) -> int:
    """How many comparisons ``table`` tests: each cell against each method but the reference (none
    without the reference)."""
    if reference_method not in table.scores:
        return 0
    return len(table.spec.cells) * (len(table.scores) - 1)


def _adjust_family(all_stats: Sequence[_TableStats | SpeedStats]) -> int:
    """Holm-adjusts the comparisons of all the tables and learning-speed conditions together (one
    report, one family), in place; returns the family's size."""
    flat = [(stats, method, index) for stats in all_stats for method, comparisons in stats.comparisons.items()
            for index in range(len(comparisons))]
    adjusted = adjust_comparisons([stats.comparisons[method][index] for stats, method, index in flat])
    for (stats, method, index), comparison in zip(flat, adjusted):
        stats.comparisons[method][index] = comparison
    return len(flat)


def _table_stats(table: _Table, reference_method: str, reps: int, seed: int,
                 permutation_reps: int | None = None) -> _TableStats:
    directions = [cell.higher_is_better for cell in table.spec.cells]
    per_cell = task_estimates(table.scores, reps=reps, seed=seed)
    pooled = aggregate_estimates(table.scores, reps=reps, seed=seed) if table.spec.pooled else None
    comparisons, average = {}, {}
    reference = table.scores.get(reference_method)
    if reference is not None:
        for method, scores in table.scores.items():
            if method == reference_method:
                continue
            comparisons[method] = compare(reference, scores, directions, reps=reps, seed=seed,
                                          permutation_reps=permutation_reps)
            average[method] = probability_of_improvement(reference, scores, directions, reps=reps, seed=seed)[0]
    return _TableStats(reference_method, table, per_cell, pooled, comparisons, average)


def _decimals(value: float, digits: int = DIGITS) -> int:
    """Decimals that show ``value`` with ``digits`` significant digits (at least 0)."""
    if value == 0 or not math.isfinite(value):
        return digits - 1
    return max(0, digits - 1 - math.floor(math.log10(abs(value))))


def _fmt(value: float | None, decimals: int | None = None) -> str:
    """``value`` with :data:`DIGITS` significant digits (or ``decimals``), a true minus sign."""
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{_decimals(value) if decimals is None else decimals}f}".replace("-", "−")


def _fmt_p(value: float) -> str:
    return "n/a" if math.isnan(value) else (f"{value:.2g}" if value >= 0.001 else "< 0.001")


def _p_clause(value: float) -> str:
    """``"= 0.12"``, ``"< 0.001"`` or ``"n/a"`` (after "p")."""
    text = _fmt_p(value)
    return text if text.startswith("<") else ("n/a" if text == "n/a" else f"= {text}")


def _fmt_interval(estimate: Estimate, decimals: int | None = None) -> str:
    """``point [low, high]``, all three with the point's decimals (or ``decimals``)."""
    decimals = _decimals(estimate.point) if decimals is None else decimals
    return f"{_fmt(estimate.point, decimals)} [{_fmt(estimate.low, decimals)}, {_fmt(estimate.high, decimals)}]"


def _fmt_paper(mean: float, std: float) -> str:
    decimals = _decimals(mean)
    return f"{_fmt(mean, decimals)} ± {_fmt(std, decimals)}"


PROBABILITY_DECIMALS = 2


def _comparison_columns(c: Comparison, subject: str = "reference") -> dict[str, Any]:
    """A comparison's columns of a stats CSV: the difference, P(improvement), both tests raw and Holm, power, verdict.

    ``subject`` names the side whose improvement is estimated, in ``p_<subject>_better``.
    """
    better = f"p_{subject}_better"
    return {"difference": _csv_number(c.difference), better: _csv_number(c.improvement.point),
            f"{better}_low": _csv_number(c.improvement.low), f"{better}_high": _csv_number(c.improvement.high),
            "welch_p": _csv_number(c.welch_p), "permutation_p": _csv_number(c.permutation_p),
            "welch_p_holm": _csv_number(c.welch_p_judged), "permutation_p_holm": _csv_number(c.permutation_p_judged),
            "family": c.family, "mde_80": _csv_number(c.mde),
            "runs_for_80": "" if c.runs_needed is None else c.runs_needed, "verdict": c.verdict()}


def _csv_number(value: float | None) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))


def _paper_value(cell: Cell, method: str) -> tuple[float, float] | None:
    """The paper's value for ``method``: its label, or the label without our settings in brackets
    (``"PPO+SRPO (lambda=10 sigma_J)"`` is the paper's SRPO; the paper gives no ``lambda``)."""
    return cell.paper.get(method) or cell.paper.get(re.sub(r" \(.*\)$", "", method))


def _stats_rows(stats: _TableStats) -> list[dict[str, Any]]:
    spec, table = stats.table.spec, stats.table
    rows = []
    for index, cell in enumerate(spec.cells):
        for method, scores in table.scores.items():
            mean, iqm = stats.per_cell[method]["mean"][index], stats.per_cell[method]["iqm"][index]
            paper = _paper_value(cell, method)
            row = {"table": spec.name, "cell": cell.label, "condition": cell.condition, "metric": cell.column,
                   "better": "higher" if cell.higher_is_better else "lower", "method": method, "runs": len(scores),
                   "seeds": " ".join(map(str, table.seeds[method])),
                   "mean": _csv_number(mean.point), "mean_low": _csv_number(mean.low),
                   "mean_high": _csv_number(mean.high), "iqm": _csv_number(iqm.point),
                   "iqm_low": _csv_number(iqm.low), "iqm_high": _csv_number(iqm.high),
                   "paper_mean": _csv_number(paper[0]) if paper else "",
                   "paper_std": _csv_number(paper[1]) if paper else ""}
            if method in stats.comparisons:
                c = stats.comparisons[method][index]
                row.update({"reference": stats.reference, **_comparison_columns(c)})
            rows.append(row)
    for method, scores in table.scores.items():  # the pooled row: P averaged over cells, mean/IQM if one scale
        row = {"table": spec.name, "cell": ALL_CELLS, "method": method, "runs": len(scores),
               "seeds": " ".join(map(str, table.seeds[method]))}
        if stats.pooled is not None:
            for key in ("mean", "iqm"):
                estimate = stats.pooled[method][key]
                row.update({key: _csv_number(estimate.point), f"{key}_low": _csv_number(estimate.low),
                            f"{key}_high": _csv_number(estimate.high)})
        if method in stats.average_improvement:
            estimate = stats.average_improvement[method]
            row.update({"reference": stats.reference, "p_reference_better": _csv_number(estimate.point),
                        "p_reference_better_low": _csv_number(estimate.low),
                        "p_reference_better_high": _csv_number(estimate.high)})
        rows.append(row)
    return rows


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str] = STATS_COLUMNS) -> Path:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns), restval="")
        writer.writeheader()
        writer.writerows(rows)
    return path


# ---------------------------------------------------------------------------------------- figures
def _colors(methods: Sequence[str]) -> dict[str, Any]:
    import seaborn as sns

    return dict(zip(methods, sns.color_palette("colorblind", n_colors=len(methods))))


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def _plot_intervals(stats: _TableStats, colors: dict[str, Any], path: Path) -> Path:
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    spec, methods = stats.table.spec, list(stats.table.scores)
    names = [f"{cell.label} {_arrow(cell)}" for cell in spec.cells]
    points = {m: [e.point for e in stats.per_cell[m]["mean"]] for m in methods}
    intervals = {m: np.array([[e.low for e in stats.per_cell[m]["mean"]],
                              [e.high for e in stats.per_cell[m]["mean"]]]) for m in methods}
    if stats.pooled is not None:
        names += [f"{ALL_CELLS}: mean", f"{ALL_CELLS}: IQM"]
        for m in methods:
            pooled = [stats.pooled[m]["mean"], stats.pooled[m]["iqm"]]
            points[m] = points[m] + [e.point for e in pooled]
            intervals[m] = np.concatenate([intervals[m], [[e.low for e in pooled], [e.high for e in pooled]]], axis=1)
    row_height = max(INTERVAL_ROW_INCHES, INTERVAL_MIN_INCHES / len(methods))
    height = row_height * len(methods)  # rliable places the label and we the title in figure fractions
    # rliable draws this one on a pyplot figure of its own: saved, then closed (nothing is shown)
    fig, _ = plot_utils.plot_interval_estimates({m: np.array(v) for m, v in points.items()}, intervals, names,
                                                algorithms=methods[::-1], colors=colors,
                                                subfigure_width=max(3.2, INTERVAL_TITLE_INCHES * max(map(len, names))),
                                                max_ticks=3, row_height=row_height,
                                                xlabel_y_coordinate=-0.6 / height,
                                                xlabel=f"{spec.source}: mean over runs, 95 % CI")
    fig.suptitle(spec.title, y=1 + 0.55 / height, fontsize="x-large")
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def _plot_improvement(stats: _TableStats, colors: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure
    from rliable import plot_utils

    separator = ";"
    estimates = {f"{stats.reference}{separator}{m}": e for m, e in stats.average_improvement.items()}
    fig = Figure(figsize=(5, 0.6 + 0.5 * len(estimates)))
    ax = fig.subplots()
    plot_utils.plot_probability_of_improvement(
        {k: e.point for k, e in estimates.items()}, {k: np.array([e.low, e.high]) for k, e in estimates.items()},
        pair_separator=separator, ax=ax, colors=[colors[m] for m in stats.average_improvement],
        xlabel=f"P({stats.reference} better), averaged over the conditions",
        left_ylabel="", right_ylabel="")
    ax.axvline(0.5, color="k", linestyle=":", alpha=0.5)
    ax.set_xlim(0.0, 1.0)
    ax.set_title(f"{stats.table.spec.source}: {stats.reference} vs each baseline")
    return _save(fig, path)


def _plot_profiles(stats: _TableStats, colors: dict[str, Any], reps: int, seed: int, path: Path) -> Path:
    from matplotlib.figure import Figure
    from rliable import plot_utils

    scores = stats.table.scores
    pooled = np.concatenate([s.ravel() for s in scores.values()])
    taus = np.linspace(pooled.min(), pooled.max(), PROFILE_POINTS)
    profiles, bands = performance_profiles(scores, taus, reps=reps, seed=seed)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=bands, colors=colors, ax=ax,
                                         xlabel=r"score $\tau$", ylabel=r"fraction of runs x conditions above $\tau$",
                                         labelsize="large", ticklabelsize="medium", legend=True, legendsize="small")
    ax.set_title(f"{stats.table.spec.source}: performance profiles (95 % bands)")
    return _save(fig, path)


def _plot_curves(curves: Mapping[str, Any], colors: dict[str, Any], title: str, path: Path,
                 ylabel: str = f"training episode return ({CURVE_ESTIMATOR.upper()})",
                 threshold: float | None = None) -> Path:
    from matplotlib.figure import Figure
    from rliable import plot_utils

    fig = Figure(figsize=(8, 4.5))
    ax = fig.subplots()
    for method, curve in curves.items():
        ax.plot(curve.frames, curve.point, color=colors[method], linewidth=2, label=method)
        ax.fill_between(curve.frames, curve.low, curve.high, color=colors[method], alpha=0.2)
    if threshold is not None:
        ax.axhline(threshold, color="k", linestyle="--", linewidth=1, alpha=0.6, label="threshold")
    plot_utils._annotate_and_decorate_axis(ax, xlabel="frames", ylabel=ylabel,
                                           labelsize="large", ticklabelsize="medium", legend=True,
                                           legendsize="small")
    ax.set_title(title)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------- report.md
def _difference_words(c: Comparison, reference: str, baseline: str) -> str:
    if c.difference == 0:
        return f"{reference} and {baseline} have the same mean"
    side = "better" if c.x_better else "worse"
    return (f"{reference} is {side} than {baseline} by {_fmt(abs(c.difference))} "
            f"({'higher' if c.higher_is_better else 'lower'} is better)")


def _tests_clause(c: Comparison) -> str:
    """``"Welch p = 0.03, Holm 0.41; permutation p = 0.02, Holm 0.3"`` (raw, then adjusted)."""
    def one(name: str, raw: float, judged: float) -> str:
        adjusted = f", Holm {_fmt_p(judged)}" if c.family > 1 else ""
        return f"{name} p {_p_clause(raw)}{adjusted}"
    return f"{one('Welch', c.welch_p, c.welch_p_judged)}; {one('permutation', c.permutation_p, c.permutation_p_judged)}"


def _sentence(cell: Cell, reference: str, baseline: str, c: Comparison) -> str:
    verdict = c.verdict()
    tests = _tests_clause(c)
    uncorrected = replace(c, welch_p_adjusted=None, permutation_p_adjusted=None).verdict()
    if uncorrected != verdict:
        tests += f"; uncorrected it would be {uncorrected}"
    if verdict == "resolved":
        judged = f"the difference is resolved ({tests})"
    elif verdict == "welch only":
        floor = c.min_permutation_p_judged
        judged = (f"the difference is resolved only under Welch's normality assumption ({tests}; the permutation "
                  f"test cannot go below p = {_fmt_p(floor)}{' after the correction' if c.family > 1 else ''} "
                  f"with {c.runs[0]} and {c.runs[1]} runs)"
                  if floor >= ALPHA else f"the difference is resolved by Welch's test only ({tests})")
    else:
        judged = f"the difference is not resolved ({tests})"
    if math.isnan(c.mde):
        power = "no power statement with fewer than 2 runs a side"
    else:
        power = f"differences smaller than {_fmt(c.mde)} cannot be detected with these seeds"
        if verdict != "resolved" and c.runs_needed is not None:
            needed = f"more than {MAX_RUNS:,}" if c.runs_needed > MAX_RUNS else f"about {c.runs_needed:,}"
            power += f"; resolving the observed {_fmt(abs(c.difference))} would take {needed} runs per method"
    return f"- **{cell.label}**, {reference} vs {baseline}: {_difference_words(c, reference, baseline)}; {judged}; {power}."


def _arrow(cell: Cell) -> str:
    return "↑" if cell.higher_is_better else "↓"


def _markdown_table(header: list[str], body: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in body]


def _table_section(stats: _TableStats, provenance: str, figures: list[Path]) -> list[str]:
    spec, table, reference = stats.table.spec, stats.table, stats.reference
    methods = list(table.scores)
    lines = [f"## {spec.source} — {spec.title}", "", provenance, ""]
    if table.dropped:
        lines += ["Left out (a missing or NaN score): " + "; ".join(
            f"{m} seed(s) {', '.join(map(str, s))}" for m, s in table.dropped.items()) + ".", ""]
    show_iqm = max(len(s) for s in table.scores.values()) >= MIN_RUNS_FOR_IQM
    row_name = "condition" if spec.env == "acc" else "metric"
    header = [row_name] + [f"{m} ({len(table.scores[m])} runs)" for m in methods]
    for key, what in (("mean", "Mean"), ("iqm", "IQM"))[:2 if show_iqm else 1]:
        paper = key == "mean" and any(c.paper for c in spec.cells)
        lines += [f"{what} over runs [95 % stratified-bootstrap CI]"
                  + (f", {spec.published}'s value (± its std) in the row below" if paper else "") + ":", ""]
        body = []
        for index, cell in enumerate(spec.cells):
            body.append([f"{cell.label} ({_arrow(cell)})"]
                        + [_fmt_interval(stats.per_cell[m][key][index]) for m in methods])
            if paper and cell.paper:
                body.append([f"{cell.label}: {spec.published_label}"]
                            + [_fmt_paper(*_paper_value(cell, m)) if _paper_value(cell, m) else "—" for m in methods])
        if stats.pooled is not None:
            body.append([f"{ALL_CELLS} conditions"] + [_fmt_interval(stats.pooled[m][key]) for m in methods])
        lines += _markdown_table(header, body) + [""]
    if not show_iqm:
        lines += [f"IQM: with fewer than {MIN_RUNS_FOR_IQM} runs a method's IQM trims nothing and equals its "
                  "mean (the CSV has both).", ""]
    if spec.paper_note:
        lines += [f"{spec.published_label[:1].upper()}{spec.published_label[1:]}: {spec.paper_note}", ""]
    if not stats.comparisons:
        return lines + [f"No {reference} runs in this table: no comparisons.", ""] + _figure_lines(figures)
    lines += [f"{reference} against each baseline (difference = {reference} − baseline; "
              f"MDE = the smallest difference Welch's test detects with {POWER:.0%} power at two-sided "
              f"α = {ALPHA}, for these runs and spreads):", ""]
    header = [row_name, "baseline", "difference", f"P({reference} better) [95 % CI]", "Welch p", "Welch p, Holm",
              "permutation p", "permutation p, Holm", "MDE (80 %)", "verdict (Holm)"]
    body = []
    for index, cell in enumerate(spec.cells):
        for baseline, comparisons in stats.comparisons.items():
            c = comparisons[index]
            body.append([cell.label, baseline, _fmt(c.difference), _fmt_interval(c.improvement, PROBABILITY_DECIMALS),
                         _fmt_p(c.welch_p), _fmt_p(c.welch_p_judged), _fmt_p(c.permutation_p),
                         _fmt_p(c.permutation_p_judged), _fmt(c.mde), c.verdict()])
    for baseline, estimate in stats.average_improvement.items():
        body.append([f"{ALL_CELLS} (average)", baseline, "", _fmt_interval(estimate, PROBABILITY_DECIMALS),
                     "", "", "", "", "", ""])
    lines += _markdown_table(header, body) + [""]
    floor = next(iter(stats.comparisons.values()))[0]
    if floor.min_permutation_p >= ALPHA:
        lines += [f"With {floor.runs[0]} and {floor.runs[1]} runs the permutation test cannot give a p-value below "
                  f"{_fmt_p(floor.min_permutation_p)}, so it resolves nothing at α = {ALPHA}: more seeds are needed "
                  "before any difference here counts as resolved without Welch's normality assumption.", ""]
    elif floor.min_permutation_p_judged >= ALPHA:
        lines += [f"With {floor.runs[0]} and {floor.runs[1]} runs the permutation test cannot give a p-value below "
                  f"{_fmt_p(floor.min_permutation_p)}, and Holm's correction over the report's {floor.family} "
                  f"comparisons lifts that to {_fmt_p(floor.min_permutation_p_judged)}, so it resolves nothing at "
                  f"α = {ALPHA}: more seeds are needed before any difference here counts as resolved without "
                  "Welch's normality assumption.", ""]
    lines += [_sentence(cell, reference, baseline, comparisons[index])
              for index, cell in enumerate(spec.cells) for baseline, comparisons in stats.comparisons.items()]
    return lines + [""] + _figure_lines(figures)


def _figure_lines(figures: list[Path]) -> list[str]:
    return [f"![{path.stem}]({path.name})" for path in figures] + [""]


def invocations_of(invocations: list[dict], run_names: Sequence[str]) -> list[dict]:
    """The study invocations that trained some of ``run_names``: those whose ``methods=`` names one
    of their methods, or that name no ``methods=`` (every method of the study); all of them when none does.

    Examples:
        >>> calls = [{"command": "python recipes/study.py mujoco methods=ppo-hopper,srpo-hopper"},
        ...          {"command": "python recipes/study.py mujoco methods=ppo-walker2d seeds=0"}]
        >>> [c["command"][-9:] for c in invocations_of(calls, ["ppo-walker2d-seed0"])]
        ['d seeds=0']
        >>> len(invocations_of(calls + [{"command": "python recipes/study.py mujoco"}], ["ppo-hopper-seed1"]))
        2
    """
    methods = {re.sub(r"-seed\d+$", "", name) for name in run_names}

    def trained_here(invocation: dict) -> bool:
        named = [word.split("=", 1)[1] for word in invocation["command"].split() if word.startswith("methods=")]
        return not named or bool(methods & set(named[-1].split(",")))

    return [invocation for invocation in invocations if trained_here(invocation)] or list(invocations)


def _provenance(study_dir: Path, table: _Table | None, reps: int, seed: int,
                command: str | None, run_names: Sequence[str] = ()) -> tuple[list[str], str]:
    """The report's header lines, and the one-line provenance every table of the runs ``run_names``
    repeats (the study commands that trained them; every run of the study when empty)."""
    record = study_folder.read_study_record(study_dir) or {}
    invocations = record.get("invocations", [])
    if invocations:
        commands = "; ".join(f"`{i['command']}` ({i['started']}, {i['machine']})" for i in invocations)
        own = invocations_of(invocations, run_names) if run_names else invocations[-1:]
        own_commands = list(dict.fromkeys(i["command"] for i in own))  # a study continued by the same command
        study_command = ", ".join(f"`{c}`" for c in own_commands)
        study_machine = ", ".join(dict.fromkeys(i["machine"] for i in own))
        noun = "study commands" if len(own_commands) > 1 else "study command"
    else:
        commands = f"not recorded (no {STUDY_FILE} in the study folder)"
        study_command, study_machine, noun = "not recorded", "not recorded", "study command"
    seeds = sorted({s for seeds in (table.seeds.values() if table else []) for s in seeds})
    header = [
        f"- Study: `{study_dir}`; the study command(s), where each was run: {commands}.",
        f"- This report: {command or 'write_study_report'}, on {describe_machine()}, "
        f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}.",
        f"- Statistics: {CONFIDENCE:.0%} stratified-bootstrap intervals over runs (rliable, {reps} replications, "
        f"seed {seed}); Welch's t-test and the permutation test of the difference of means (scipy.stats, "
        "exact when all relabellings fit in the resamples named below); power from the noncentral t distribution.",
        f"- Verdicts: *resolved* = both tests reject equal means at two-sided α = {ALPHA} on their Holm-adjusted "
        "p-values; *welch only* = Welch's test alone does (it assumes roughly normal scores, which a few seeds "
        "cannot check); otherwise *not resolved*. With fewer than 4 runs the IQM trims nothing and equals the mean.",
    ]
    line = f"_Seeds {', '.join(map(str, seeds)) or 'none'}; {noun} {study_command}; machine: {study_machine}._"
    return header, line


def _correction_lines(family: int, resamples: int, reps: int, speed: int = 0) -> list[str]:
    """The report's statement of its multiple-comparison correction (``speed``: how many of the
    ``family`` are learning-speed comparisons)."""
    if family == 0:
        return ["- Multiple comparisons: none tested (no reference runs), no correction."]
    draws = (f"the permutation test draws {resamples:,} relabellings where it is not exact (more than the "
             f"{reps:,} bootstrap replications, so that Holm's smallest attainable adjusted p stays at α / 10)"
             if resamples > reps else f"the permutation test draws {resamples:,} relabellings where it is not exact")
    what = "every condition or metric of every table, against every method"
    if speed:
        what += (f"; {speed} of them the learning-speed numbers of the evaluated curves: frames to threshold, "
                 "AUC and final return on every curve condition, against every method")
    return [f"- Multiple comparisons: Holm–Bonferroni over all {family} comparisons of this report ({what}), "
            "for Welch's and for the permutation test's p-values separately; the verdicts use the adjusted "
            "p-values, and the raw ones stand beside them (`welch_p`, `permutation_p` and `*_holm` in the "
            f"CSVs); {draws}."]


def _seed_range(seeds: Sequence[int]) -> str:
    return ", ".join(map(str, seeds)) if seeds else "none"


def _screens(definition: Any, methods: Sequence[str]) -> list[tuple[str, list[int]]]:
    """``(what, screening seeds)``: the study's own screen (every method) and each method's setting
    that another study chose, as the study's definition names them."""
    screens = [("every method", sorted(set(definition.screening_seeds)))] if definition.screening_seeds else []
    return screens + [(f"{label}'s setting", sorted(set(chosen))) for label, chosen in definition.chosen_on.items()
                      if label in methods]


def _fresh_line(study: tuple[str, Any] | None, seeds: Sequence[int], methods: Sequence[str]) -> str:
    """One sentence: which of ``seeds`` are fresh (as the report's seed split says)."""
    if study is None:
        return (f"Seeds {_seed_range(seeds)}; the study's definition is not known, so which of them are fresh "
                "cannot be said (see the seed split above).")
    screens = _screens(study[1], methods)
    if not screens:
        return f"Seeds {_seed_range(seeds)}, all fresh (the study's definition names no screening seeds here)."
    parts = [f"for {what}, fresh seeds {_seed_range([s for s in seeds if s not in screening])} (screening: "
             f"{_seed_range([s for s in seeds if s in screening])}, exploratory)"
             if set(seeds) & set(screening) else f"for {what}, all fresh (it was chosen on seeds {_seed_range(screening)})"
             for what, screening in screens]
    return f"Seeds {_seed_range(seeds)}; as in the seed split above, {'; '.join(parts)}."


def _seed_split_lines(study: tuple[str, Any] | None, seeds: Sequence[int], methods: Sequence[str]) -> list[str]:
    """Which of the report's seeds chose the settings it tests (exploratory) and which are fresh."""
    rule = "confirmatory claims rest only on seeds that did not choose the setting they test"
    if study is None:
        return [f"- Seed split: {rule}; this study's definition is not known (no `{STUDY_FILE}` naming one), so "
                "the report cannot say which of its seeds were screening seeds."]
    name, definition = study
    screens = _screens(definition, methods)
    if not screens:
        return [f"- Seed split: {rule}; the definition of study `{name}` names no screening seeds for the methods "
                f"here, so all of this report's seeds ({_seed_range(seeds)}) are fresh."]
    lines = [f"- Seed split: {rule} (screening seeds as the definition of study `{name}` names them):"]
    for what, screening in screens:
        used = [s for s in seeds if s in screening]
        fresh = [s for s in seeds if s not in screening]
        if not used:
            lines.append(f"  - {what}: chosen on seeds {_seed_range(screening)}, none of them in this report; "
                         f"its seeds here ({_seed_range(seeds)}) are fresh and its verdicts confirmatory.")
        else:
            lines.append(f"  - {what}: chosen on seeds {_seed_range(screening)}; verdicts over seeds {_seed_range(used)} "
                         f"are exploratory. Fresh seeds: {_seed_range(fresh)}"
                         + (f" (`seeds={','.join(map(str, fresh))}` reports them alone)." if fresh else "."))
    return lines


# ---------------------------------------------------------------------------------------- learning speed
SPEED_CURVES_FILE = "eval_curve_{}.png"  # per condition: the evaluated learning curves
SPEED_STATS_FILE = "stats_curve_{}.csv"  # per condition: the learning-speed numbers
SPEED_CURVE_POINTS = 10_000  # every evaluated point is estimated (curves have a few dozen)
CURVE_STATS_COLUMNS = (
    "env", "condition", "metric", "better", "method", "runs", "seeds", "values", "censored", "horizon",
    "eval_seed", "episodes", "threshold_fraction", "anchor", "untrained_iqm", "anchor_final_iqm", "threshold",
    "mean", "mean_low", "mean_high", "iqm", "iqm_low", "iqm_high", "baseline", "comparison_horizon",
    "method_values", "baseline_values", "method_censored", "baseline_censored", "difference",
    "p_method_better", "p_method_better_low", "p_method_better_high", "welch_p", "permutation_p",
    "welch_p_holm", "permutation_p_holm", "family", "mde_80", "runs_for_80", "verdict",
    "settling_start", "settling_gain", "settling_gain_low", "settling_gain_high", "settling_rise",
    "settling_tolerance", "settling",
)
"""The columns of ``stats_curve_<condition>.csv``: one row per metric and method; ``values`` are the
runs' numbers over the method's own horizon (in the order of ``seeds``); ``method_values`` and
``baseline_values`` those the method's comparison with the baseline (PPO where the study has it) is
computed from (over ``comparison_horizon``), ``difference`` = method - baseline and
``p_method_better`` the probability of improvement; the ``settling_*`` columns (on every row of the
method) whether its curve has settled by the end of its budget
(:class:`~torchrl_srpo.studies.learning_speed.Settling`)."""


def _values_text(values: np.ndarray) -> str:
    return " ".join(_csv_number(v) for v in values)


def _speed_rows(env: str, stats: SpeedStats) -> list[dict[str, Any]]:
    speed = stats.speed
    rows = []
    for index, metric in enumerate(speed.metrics):
        for method, (values, censored) in stats.values.items():
            mean, iqm = stats.estimates[method]["mean"][index], stats.estimates[method]["iqm"][index]
            row = {"env": env, "condition": speed.condition, "metric": metric.name,
                   "better": "higher" if metric.higher_is_better else "lower", "method": method,
                   "runs": len(values), "seeds": " ".join(str(c.seed) for c in speed.curves[method]),
                   "values": _values_text(values[:, index]),
                   "censored": censored if metric is THRESHOLD_METRIC else "",
                   "horizon": _csv_number(speed.horizon(method)), "eval_seed": speed.eval_seed,
                   "episodes": speed.episodes, "threshold_fraction": _csv_number(speed.fraction),
                   "anchor": speed.anchor or "", "untrained_iqm": _csv_number(speed.untrained),
                   "anchor_final_iqm": _csv_number(speed.anchor_final), "threshold": _csv_number(speed.threshold),
                   "mean": _csv_number(mean.point), "mean_low": _csv_number(mean.low),
                   "mean_high": _csv_number(mean.high), "iqm": _csv_number(iqm.point),
                   "iqm_low": _csv_number(iqm.low), "iqm_high": _csv_number(iqm.high)}
            if method in stats.comparisons:
                c = stats.comparisons[method][index]
                horizon, ours, theirs, our_cut, their_cut = stats.compared[method]
                columns = _comparison_columns(c, subject="method")
                row.update({"baseline": stats.baseline, "comparison_horizon": _csv_number(horizon),
                            "method_values": _values_text(ours[:, index]),
                            "baseline_values": _values_text(theirs[:, index]),
                            "method_censored": our_cut if metric is THRESHOLD_METRIC else "",
                            "baseline_censored": their_cut if metric is THRESHOLD_METRIC else "", **columns})
            settled = stats.settling[method]
            row.update({"settling_start": _csv_number(settled.start), "settling_gain": _csv_number(settled.gain.point),
                        "settling_gain_low": _csv_number(settled.gain.low),
                        "settling_gain_high": _csv_number(settled.gain.high),
                        "settling_rise": _csv_number(settled.rise), "settling_tolerance": _csv_number(settled.tolerance),
                        "settling": settled.verdict})
            rows.append(row)
    return rows


def _frames(value: float) -> str:
    """A frame count: ``150000``."""
    return f"{value:.0f}"


def _speed_rule_lines(fraction: float, rule_source: str, reference: str) -> list[str]:
    """How the learning-speed section is computed (its statement of the threshold rule)."""
    return [
        "Every run's deterministic policy is evaluated before training, every `eval.curve_interval` frames and "
        "at the end, on one fixed scenario draw per condition shared by every run of the task "
        f"(`{study_folder.CURVE_FILE}`). The figures show the {CURVE_ESTIMATOR.upper()} over seeds of the "
        f"evaluated return at each evaluated frame count with its {CONFIDENCE:.0%} stratified-bootstrap band "
        "(rliable's sample-efficiency curves), one per condition. From each run's curve, three numbers; per method "
        f"their IQM over seeds [{CONFIDENCE:.0%} stratified-bootstrap CI], and every method against {ANCHOR_METHOD} "
        f"({reference} where the study has no {ANCHOR_METHOD}): the probability of improvement and Welch's and the "
        "permutation test, in the report's Holm family:",
        "",
        f"- **frames to threshold** (↓): the first evaluated frame count whose return is at or above the "
        f"condition's threshold, fixed before the runs ({rule_source}): {fraction:.0%} of the way from the "
        f"untrained policy's IQM return (frame 0, over {ANCHOR_METHOD}'s seeds) to {ANCHOR_METHOD}'s final IQM "
        f"return on that condition ({reference}'s where the study has no {ANCHOR_METHOD}). A run that never "
        "reaches it within the horizon counts as the horizon: it is *censored* (its true frames are more), and "
        "the tables say how many are; where the anchor did not improve on its untrained policy there is no "
        "threshold.",
        "- **AUC** (↑): the trapezoid of the evaluated return over frames from 0 to the horizon, divided by the "
        "horizon: the mean evaluated return over training, in return units.",
        "- **final** (↑): the curve's last point, the return of the run's final policy at its own budget.",
        "",
        "Horizon: a method's budget (the last evaluated frame count of its runs); a comparison of two methods with "
        "different budgets takes the shorter one for both (the longer curve interpolated linearly at it), so that "
        "neither is censored earlier than the other.",
        "",
        f"**Settled by its budget?** Per method, the gain of each run's evaluated return over the last "
        f"{SETTLING_WINDOW:.0%} of the method's budget (its final return minus its return at "
        f"{1 - SETTLING_WINDOW:.0%} of the budget, interpolated), the mean over seeds with its {CONFIDENCE:.0%} "
        f"stratified-bootstrap interval: *settled* where the interval lies within ±{SETTLING_TOLERANCE:.0%} of "
        "the method's own rise (its final IQM return minus its untrained one), *still rising* where it is above 0 "
        "and not settled, *falling* where it is below 0 and not settled, else *not resolved*. The window and the "
        "tolerance were fixed before the rule was first applied to any study.",
        "",
    ]


def _speed_section(stats: SpeedStats, figure: Path, reference: str) -> list[str]:
    speed = stats.speed
    lines = [f"### {speed.condition}", ""]
    draw = f"Scenario draw: eval_seed {speed.eval_seed}, {speed.episodes} episodes per evaluation. "
    if speed.threshold is not None:
        lines += [draw + f"Threshold: {_fmt(speed.threshold)} = {_fmt(speed.untrained)} + {speed.fraction:g} × "
                  f"({_fmt(speed.anchor_final)} − {_fmt(speed.untrained)}) ({speed.anchor}'s untrained and final "
                  "IQM return).", ""]
    elif speed.anchor is not None:
        lines += [draw + f"No threshold: {speed.anchor}'s final IQM return ({_fmt(speed.anchor_final)}) is not above "
                  f"its untrained one ({_fmt(speed.untrained)}), so no frames to threshold here.", ""]
    else:
        lines += [draw + f"No threshold: neither {ANCHOR_METHOD} nor {reference} has curves here.", ""]
    header = ["method (runs)", "budget (frames)"]
    for metric in speed.metrics:
        header.append(f"{metric.label} ({'↑' if metric.higher_is_better else '↓'}), IQM [95 % CI]")
        if metric is THRESHOLD_METRIC:
            header.append("reached")
    body = []
    for method, (values, censored) in stats.values.items():
        row = [f"{method} ({len(values)})", _frames(speed.horizon(method))]
        for index, metric in enumerate(speed.metrics):
            estimate = stats.estimates[method]["iqm"][index]
            row.append(_fmt_interval(estimate, 0) if metric is THRESHOLD_METRIC else _fmt_interval(estimate))
            if metric is THRESHOLD_METRIC:
                row.append(f"{len(values) - censored} of {len(values)}"
                           + (f" ({censored} censored)" if censored else ""))
        body.append(row)
    lines += _markdown_table(header, body) + [""]
    settled_header = ["method", "budget (frames)", "window (frames)", "gain over the window, mean [95 % CI]",
                      "own rise (IQM)", "tolerance", "verdict"]
    settled_body = [[method, _frames(speed.horizon(method)), f"{_frames(s.start)}–{_frames(speed.horizon(method))}",
                     _fmt_interval(s.gain), _fmt(s.rise), f"±{_fmt(s.tolerance)}", s.verdict]
                    for method, s in stats.settling.items()]
    lines += ["Settled by its budget? (the evaluated return's gain over the last quarter of each method's budget):", "",
              *_markdown_table(settled_header, settled_body), ""]
    baseline = stats.baseline
    if not stats.comparisons:
        return lines + [f"No {ANCHOR_METHOD} or {reference} curves here: no comparisons.", "",
                        f"![{figure.stem}]({figure.name})", ""]
    lines += [f"Each method against {baseline} (difference = method − {baseline}, of the means; over the "
              "comparison's horizon):", ""]
    header = ["metric", "method", "horizon", f"censored (method / {baseline})", "difference",
              "P(method better) [95 % CI]", "Welch p", "Welch p, Holm", "permutation p", "permutation p, Holm",
              "verdict (Holm)"]
    body, sentences = [], []
    for index, metric in enumerate(speed.metrics):
        for method, comparisons in stats.comparisons.items():
            c = comparisons[index]
            horizon, ours, theirs, our_cut, their_cut = stats.compared[method]
            cut = (f"{our_cut} of {len(ours)} / {their_cut} of {len(theirs)}" if metric is THRESHOLD_METRIC else "")
            body.append([metric.label, method, _frames(horizon), cut, _fmt(c.difference),
                         _fmt_interval(c.improvement, PROBABILITY_DECIMALS), _fmt_p(c.welch_p),
                         _fmt_p(c.welch_p_judged), _fmt_p(c.permutation_p), _fmt_p(c.permutation_p_judged),
                         c.verdict()])
            cell = Cell(f"{speed.condition}: {metric.label}", speed.condition, metric.name, metric.higher_is_better)
            sentences.append(_sentence(cell, method, baseline, c))
    return lines + _markdown_table(header, body) + [""] + sentences + ["", f"![{figure.stem}]({figure.name})", ""]


def _plot_speed(stats: SpeedStats, colors: dict[str, Any], reps: int, seed: int, path: Path) -> Path:
    speed = stats.speed
    runs = {method: [(c.frames, c.returns) for c in curves] for method, curves in speed.curves.items()}
    curves = sample_efficiency(runs, estimator=CURVE_ESTIMATOR, points=SPEED_CURVE_POINTS, reps=reps, seed=seed)
    return _plot_curves(curves, colors, f"{speed.condition}: evaluated return, {CURVE_ESTIMATOR.upper()} over seeds, "
                        "95 % bootstrap band", path, ylabel=f"evaluated return ({CURVE_ESTIMATOR.upper()})",
                        threshold=speed.threshold)


def write_study_report(study_dir: str | Path, out_dir: str | Path | None = None, *, reps: int = DEFAULT_REPS,
                       seed: int = 0, command: str | None = None, reference: str | None = None,
                       seeds: Sequence[int] | None = None, partial: bool = False,
                       run_dirs: Sequence[str | Path] | None = None) -> list[Path]:
    """Writes the statistics report of a study folder; returns the files written.

    Args:
        study_dir: ``<root>/<study>`` as ``recipes/study.py`` writes it (``eval.csv``, run
            directories with ``metrics.csv``, optionally ``study.json``).
        out_dir: where the report goes (default ``<study_dir>/report``).
        reps: bootstrap replications (and permutation resamples when not exact).
        seed: seed of the bootstrap and the permutations.
        command: how this report was asked for, written into it.
        reference: the method compared with every other one (its ``eval.csv`` label, e.g.
            ``"PPO"``); default: the reference of the study named in ``study.json`` (a
            sensitivity study's PPO, the ACC or highway study's SRPO under its runs' label), else
            :data:`REFERENCE_METHOD` where the study has it (else no comparisons).
        seeds: report only the runs of these seeds (e.g. a replication on fresh seeds);
            default: every run in ``eval.csv``.
        partial: write the report even where ``eval.csv`` is incomplete (rows cut short, or
            scores missing for some method, seed or condition), naming the gaps in it;
            default: refuse an incomplete input.
        run_dirs: the run directories the report must cover (their ``summary.json`` gives
            method, env and seed); default: every ``<study_dir>/*/summary.json``.

    Returns:
        The paths of ``report.md``, the ``stats_<table>.csv`` files and the PNGs.

    Raises:
        ConfigError: the folder does not exist, holds no (readable) ``eval.csv``, has no
            method ``reference``, no run of one of ``seeds``, or (without ``partial``) is
            incomplete: the message names the table and the method, seed and condition missing.

    Examples:
        >>> write_study_report("no/such/study")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: study folder 'no/such/study' does not exist
    """
    study_dir = Path(study_dir)
    rows, malformed = _read_eval(study_dir)
    if run_dirs is None:
        run_dirs = sorted(path.parent for path in study_dir.glob(f"*/{RunFiles.SUMMARY}"))
    run_dirs = [Path(path) for path in run_dirs]
    recorded, _, recorded_tasks = _recorded_runs(run_dirs)
    if seeds is not None:
        wanted, present = set(seeds), {int(r[SEED]) for r in rows}
        missing = sorted(wanted - present)
        if missing:
            raise ConfigError(f"seeds = {list(seeds)}: no runs of seed(s) {missing} in {study_dir / EVAL_FILE} "
                              f"(it has {sorted(present)})")
        rows = [r for r in rows if int(r[SEED]) in wanted]
        recorded = [run for run in recorded if run[2] in wanted]
        run_dirs = [path for path in run_dirs if path.name in {Path(r[RUN]).name for r in rows}]
    judges = judge_comparison(rows)  # highway: the batched judge's rows make the tables, highway-env's subset beside
    rows = table_rows(rows)
    gym_rows = [row for row in rows if row[ENV] == GYM]
    # every gymnasium task is an env of its own here: its tables, curves and comparisons stay apart
    rows = [{**row, ENV: gym_section(row[CONDITION])} if row[ENV] == GYM else row for row in rows]
    # a run's curve is part of its results: one missing, damaged or shorter than its summary says is a gap
    curve_faults = _curve_faults(study_dir, rows, run_dirs)
    # the evaluated learning curves likewise: none in the whole study is no gap, one missing once others exist is
    run_names = [Path(row[RUN]).name for row in rows] + [path.name for path in run_dirs]
    has_speed = study_folder.has_eval_curves(study_dir, run_names)
    speed_faults = study_folder.eval_curve_faults(study_dir, run_names)
    if reps < 1:
        raise ConfigError(f"reps = {reps}: must be >= 1")
    # env key -> task id: every task evaluated or trained (a task with runs but no rows is a gap, named)
    tasks = {**recorded_tasks, **{gym_section(str(row[CONDITION])): str(row[CONDITION]) for row in gym_rows}}
    sampled = any(SAMPLED_RETURN in row for row in gym_rows)
    envs = [env for env in [*TABLES, *tasks]
            if any(r[ENV] == env for r in rows) or any(run[0] == env for run in recorded)]
    gaps: dict[str, list[str]] = {}  # table name -> what it lacks
    for env in envs:
        expected_methods = list(dict.fromkeys([r[METHOD] for r in rows if r[ENV] == env]
                                              + [run[1] for run in recorded if run[0] == env]))
        expected_seeds = sorted({int(r[SEED]) for r in rows if r[ENV] == env} | {run[2] for run in recorded
                                                                                if run[0] == env})
        fields = set(rows[0])
        for spec in _tables_for(env, tasks, sampled):
            evaluated = env in tasks or any(r[ENV] == env and r[CONDITION] in {c.condition for c in spec.cells}
                                            for r in rows)
            # a table eval.csv has columns (an oracle-less ACC study: no normalised one) and rows for (a highway
            # study evaluated on the paper's two test envs only: no OOD table)
            if spec.cells[0].column in fields and evaluated:
                table_gaps = _table_gaps(spec, rows, expected_methods, expected_seeds)
                if table_gaps:
                    gaps[spec.name] = table_gaps
    if curve_faults and not partial and not (gaps or malformed):
        shown = " | ".join(list(curve_faults.values())[:MAX_GAPS_NAMED])
        more = f" | and {len(curve_faults) - MAX_GAPS_NAMED} more" if len(curve_faults) > MAX_GAPS_NAMED else ""
        raise ConfigError(f"study folder '{study_dir}': the training curve of {len(curve_faults)} run(s) is missing "
                          f"or damaged: {shown}{more} ({PARTIAL_HINT})")
    if speed_faults and not partial and not (gaps or malformed):
        shown = " | ".join(list(speed_faults.values())[:MAX_GAPS_NAMED])
        more = f" | and {len(speed_faults) - MAX_GAPS_NAMED} more" if len(speed_faults) > MAX_GAPS_NAMED else ""
        raise ConfigError(f"study folder '{study_dir}': the evaluated learning curve ({study_folder.CURVE_FILE}) of "
                          f"{len(speed_faults)} run(s) is missing or damaged: {shown}{more} ({PARTIAL_HINT})")
    if (gaps or malformed) and not partial:
        parts = [f"line(s) {_lines(malformed)} cut short or damaged (a truncated file?)"] if malformed else []
        specs = {spec.name: spec for env in envs for spec in _tables_for(env, tasks, sampled)}
        for name, table_gaps in gaps.items():
            shown = "; ".join(table_gaps[:MAX_GAPS_NAMED])
            more = f"; and {len(table_gaps) - MAX_GAPS_NAMED} more" if len(table_gaps) > MAX_GAPS_NAMED else ""
            parts.append(f"table {name} ({specs[name].source}) lacks {shown}{more}")
        if curve_faults:
            parts.append(f"and the training curve of {len(curve_faults)} run(s) is missing or damaged")
        if speed_faults:
            parts.append(f"and the evaluated learning curve of {len(speed_faults)} run(s) is missing or damaged")
        raise ConfigError(f"{study_dir / EVAL_FILE} is incomplete: {' | '.join(parts)} ({PARTIAL_HINT})")
    speed_runs: dict[str, list[tuple[str, int, str]]] = {}  # env -> (method, seed, run folder) with a whole curve
    for row in rows:
        name = Path(row[RUN]).name
        if has_speed and name not in speed_faults:
            speed_runs.setdefault(row[ENV], [])
            if (row[METHOD], int(row[SEED]), name) not in speed_runs[row[ENV]]:
                speed_runs[row[ENV]].append((row[METHOD], int(row[SEED]), name))
    run_speed_curves = {env: read_run_curves(study_dir, runs) for env, runs in speed_runs.items()}  # before writing
    out = Path(out_dir) if out_dir is not None else study_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    methods = list(dict.fromkeys(r[METHOD] for r in rows))
    if reference is not None and reference not in methods:
        raise ConfigError(f"reference = {reference!r}: no such method in {study_dir / EVAL_FILE}; it has {methods}")
    reference = _default_reference(study_dir, rows) if reference is None else reference
    if reference in methods:  # the reference first
        methods.insert(0, methods.pop(methods.index(reference)))
    colors = _colors(methods)
    envs = [env for env in envs if any(r[ENV] == env for r in rows)]
    written, sections = [], []
    first_table = None
    omitted = []
    tables_of: dict[str, list[_Table]] = {}
    for env in envs:
        tables_of[env] = []
        for spec in _tables_for(env, tasks, sampled):
            table = _build_table(spec, rows, methods)
            if table is not None:
                tables_of[env].append(table)
            elif spec.name in gaps:
                omitted.append(spec)
    definition = _study_definition(study_dir)
    fraction = definition[1].curve_threshold if definition is not None else CURVE_THRESHOLD
    rule_source = (f"`curve_threshold = {fraction:g}` in the definition of study `{definition[0]}`"
                   if definition is not None else
                   f"the default `curve_threshold = {fraction:g}`: this study's definition is not known")
    speeds_of = {env: condition_speeds(curves, methods, fraction, reference, draws)
                 for env, (curves, draws) in run_speed_curves.items() if env in envs}
    # one family: every comparison of the report, Holm-adjusted together before any verdict is written
    speed_family = sum(speed_comparisons(speed) for speeds in speeds_of.values() for speed in speeds)
    family = sum(_comparisons_in(table, reference) for tables in tables_of.values() for table in tables) + speed_family
    resamples = permutation_resamples(max(family, 1), reps)
    stats_of = {table.spec.name: _table_stats(table, reference, reps, seed, permutation_reps=resamples)
                for tables in tables_of.values() for table in tables}
    speed_stats_of = {env: [speed_statistics(speed, reps, seed, permutation_reps=resamples)
                            for speed in speeds] for env, speeds in speeds_of.items()}
    _adjust_family([*stats_of.values(), *(stats for all_stats in speed_stats_of.values() for stats in all_stats)])
    for env in envs:
        tables = tables_of[env]
        first_table = first_table or (tables[0] if tables else None)
        _, provenance = _provenance(study_dir, tables[0] if tables else None, reps, seed, command,
                                    run_names=[Path(row[RUN]).name for row in rows if row[ENV] == env])
        logs = _run_metrics(study_dir, rows, env, methods, faulty=curve_faults)
        run_curves = _training_curves(logs)
        scale = _shaping_scale(logs)
        lams = _srpo_settings(study_dir, rows, env, methods)
        for entry in scale:
            entry["lam"] = lams.get(entry["method"], "–")
        curves = sample_efficiency(run_curves, estimator=CURVE_ESTIMATOR, reps=reps, seed=seed) if run_curves else {}
        sections += [f"## {CURVE_SOURCE[_env_family(env)]} — {env}: training episode return", "", provenance, ""]
        if curves:
            name = CURVES_FILE if len(envs) == 1 else f"{env}_{CURVES_FILE}"
            path = _plot_curves(curves, colors, f"{CURVE_SOURCE[_env_family(env)]}: training episode return, "
                                f"{CURVE_ESTIMATOR.upper()} over seeds, 95 % bootstrap band", out / name)
            written.append(path)
            counts = ", ".join(f"{m} {len(c)}" for m, c in run_curves.items())
            sections += [f"{CURVE_ESTIMATOR.upper()} over seeds of the training episode return at each logged frame "
                         f"(runs aligned on their common prefix of iterations), {CONFIDENCE:.0%} stratified-bootstrap "
                         f"band. Runs: {counts}.", "", f"![training curves]({path.name})", ""]
        else:
            sections += [f"No training curves: no run directory with {RunFiles.METRICS} next to {EVAL_FILE}.", ""]
        if speed_stats_of.get(env):
            prefix = "" if len(envs) == 1 else f"{env}_"
            sections += [f"## Learning speed — {env}: evaluated learning curves", "", provenance, "",
                         *_speed_rule_lines(fraction, rule_source, reference),
                         _fresh_line(definition, sorted({c.seed for speed in speeds_of[env]
                                                         for curves in speed.curves.values() for c in curves}),
                                     methods), ""]
            for stats in speed_stats_of[env]:
                condition = re.sub(r"[^A-Za-z0-9_.-]", "_", stats.speed.condition)
                written.append(_write_csv(out / SPEED_STATS_FILE.format(prefix + condition), _speed_rows(env, stats),
                                          columns=CURVE_STATS_COLUMNS))
                figure = _plot_speed(stats, colors, reps, seed, out / (prefix + SPEED_CURVES_FILE.format(condition)))
                written.append(figure)
                sections += _speed_section(stats, figure, reference)
        for table in tables:
            stats = stats_of[table.spec.name]
            name = table.spec.name
            written.append(_write_csv(out / f"stats_{name}.csv", _stats_rows(stats)))
            figures = [_plot_intervals(stats, colors, out / f"interval_{name}.png")]
            if stats.average_improvement:
                figures.append(_plot_improvement(stats, colors, out / f"improvement_{name}.png"))
            if table.spec.pooled:
                figures.append(_plot_profiles(stats, colors, reps, seed, out / f"profile_{name}.png"))
            written += figures
            section = _table_section(stats, provenance, figures)
            if table.spec.name in gaps:  # partial: what this table lacks, under its provenance line
                section[4:4] = [f"**Incomplete** (partial report): lacks {'; '.join(gaps[table.spec.name])}.", ""]
            sections += section
        if env == "highway":
            sections += comparison_section(judges)
        if scale:
            name = "shaping_scale.csv" if len(envs) == 1 else f"{env}_shaping_scale.csv"
            written.append(_write_csv(out / name, scale, columns=list(scale[0])))
            sections += _shaping_section(scale)
    if gym_rows:  # the overview of every task first: ours beside CleanRL's published PPO
        sections = _cleanrl_section(gym_rows) + sections
    header, _ = _provenance(study_dir, first_table, reps, seed, command)
    if curve_faults:
        header += [f"- **Partial report**: the training curve of {len(curve_faults)} run(s) is missing or damaged: "
                   "left out of the training curves and the shaping scale."]
        header += [f"  - {name}: {fault}." for name, fault in curve_faults.items()]
        print(f"warning: partial report: the training curve of {len(curve_faults)} run(s) is missing or damaged; "
              f"named in {out / REPORT_FILE}", file=sys.stderr)
    if speed_faults:
        header += [f"- **Partial report**: the evaluated learning curve ({study_folder.CURVE_FILE}) of "
                   f"{len(speed_faults)} run(s) is missing or damaged: left out of the learning-speed section."]
        header += [f"  - {name}: {fault}." for name, fault in speed_faults.items()]
        print(f"warning: partial report: the evaluated learning curve of {len(speed_faults)} run(s) is missing or "
              f"damaged; named in {out / REPORT_FILE}", file=sys.stderr)
    header += _correction_lines(family, resamples, reps, speed_family)
    header += _seed_split_lines(definition, sorted({int(r[SEED]) for r in rows}), methods)
    if gaps or malformed:
        header += [f"- **Partial report**: `{EVAL_FILE}` is incomplete; the statistics use the scores that are there."]
        if malformed:
            header += [f"  - line(s) {_lines(malformed)} of `{EVAL_FILE}` are cut short or damaged: left out."]
        header += [f"  - {spec.source} ({spec.name}): omitted, no run has all its scores." for spec in omitted]
        header += [f"  - {name}: lacks {'; '.join(table_gaps)}." for name, table_gaps in gaps.items()]
        print(f"warning: partial report: {study_dir / EVAL_FILE} is incomplete "
              f"({len(malformed)} damaged line(s); {len(gaps)} table(s) with gaps); named in {out / REPORT_FILE}",
              file=sys.stderr)
    title = f"# Statistics of the study in `{study_dir.name}`: {reference} against each other method"
    report = out / REPORT_FILE
    report.write_text("\n".join([title, "", *header, "", *sections]).rstrip() + "\n")
    return [report, *written]


PUBLISHED_STUDY_FILES = (EVAL_FILE, "eval_summary.csv", "study.json")
"""What of a study folder a published report carries: the per-run rows, the summary, the commands."""
PUBLISHED_RUN_FILES = (RunFiles.METRICS, RunFiles.EVAL_CURVE, RunFiles.CONFIG, RunFiles.SUMMARY)
"""What of each run directory it carries: the training curve, the evaluated learning curve (where the
study's runs have one), the config, the run's summary."""


def check_publication_folder(study_dir: str | Path, out_dir: str | Path) -> None:
    """Refuses to publish the study in ``study_dir`` into ``out_dir`` unless that folder is new,
    empty, ``study_dir`` itself, or already holds this same study's publication: its
    ``study.json`` starts with the same invocation as the study's (a study adds to its record,
    so a later publication of it extends the earlier one). Nothing else is ever overwritten.

    Raises:
        ConfigError: one line naming ``out_dir`` and why.

    Examples:
        >>> import tempfile
        >>> check_publication_folder("studies/acc", tempfile.mkdtemp())  # an empty folder
        >>> check_publication_folder("studies/acc", "README.md")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: out = 'README.md': is a file, not a folder to publish the study into
    """
    study_dir, out_dir = Path(study_dir), Path(out_dir)
    if not out_dir.exists() or (study_dir.exists() and out_dir.resolve() == study_dir.resolve()):
        return
    if not out_dir.is_dir():
        raise ConfigError(f"out = '{out_dir}': is a file, not a folder to publish the study into")
    if not any(out_dir.iterdir()):
        return
    hint = "publish into a new or empty folder, or into this study's earlier publication"
    published = study_folder.read_study_record(out_dir)
    if published is None:
        raise ConfigError(f"out = '{out_dir}': not empty and holds no {STUDY_FILE}, so no publication of "
                          f"'{study_dir}' (nothing written; {hint})")
    own = study_folder.read_study_record(study_dir)
    first = lambda record: (record or {}).get("invocations", [None])[:1]  # noqa: E731
    if own is None or not first(own) or first(own) != first(published):
        raise ConfigError(f"out = '{out_dir}': holds the publication of another study (its {STUDY_FILE} does not "
                          f"start with the invocation of '{study_dir / STUDY_FILE}'; nothing written; {hint})")


def publish_study_rows(study_dir: str | Path, out_dir: str | Path, seeds: Sequence[int] | None = None) -> list[Path]:
    """Copies into ``out_dir`` the rows a study's report is computed from; returns the files written.

    ``eval.csv`` (one row per run and condition), ``eval_summary.csv``, ``study.json`` and, for
    every run ``eval.csv`` names, its ``metrics.csv``, ``eval_curve.csv`` (where the study's runs
    have evaluated learning curves), ``config.yaml`` and ``summary.json`` (as ``<out_dir>/<run>/``):
    small text files, so that a committed report is rebuilt from what is committed beside it (``python recipes/study_report.py <out_dir> out=<out_dir>``). Checkpoints
    stay behind. With ``seeds`` (a report of some seeds, e.g. a replication), only those seeds'
    rows and runs: ``eval.csv`` holds just their rows, and ``eval_summary.csv``, a table over
    every seed, stays behind.

    Raises:
        ConfigError: the study folder has no ``eval.csv``, a run it names has no ``metrics.csv``
            (or a damaged one), a damaged or missing ``eval_curve.csv`` where the study's runs have
            them, or it has no run of one of ``seeds``; nothing is copied then.

    Examples:
        >>> publish_study_rows("studies/none", "docs/results/none")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: study folder 'studies/none' holds no eval.csv to publish
    """
    import shutil

    study_dir, out_dir = Path(study_dir), Path(out_dir)
    if not (study_dir / EVAL_FILE).is_file():
        raise ConfigError(f"study folder '{study_dir}' holds no {EVAL_FILE} to publish")
    rows = study_folder.read_eval(study_dir / EVAL_FILE)[0]
    if seeds is not None:
        missing = sorted(set(seeds) - {int(row[SEED]) for row in rows})
        if missing:
            raise ConfigError(f"seeds = {list(seeds)}: no runs of seed(s) {missing} in {study_dir / EVAL_FILE}")
        rows = [row for row in rows if int(row[SEED]) in set(seeds)]
    runs = list(dict.fromkeys(Path(row[RUN]).name for row in rows))
    sources = []
    for run in runs:
        run_dir = study_folder.run_folder(study_dir, run)
        if not (run_dir / RunFiles.METRICS).is_file():
            raise ConfigError(f"run '{run}' of {study_dir / EVAL_FILE} has no {run_dir / RunFiles.METRICS}")
        fault = study_folder.curve_fault(run_dir)
        if fault is not None:
            raise ConfigError(f"run '{run}' of {study_dir / EVAL_FILE}: {fault}")
        sources += [(run_dir / name, out_dir / run / name) for name in PUBLISHED_RUN_FILES if (run_dir / name).is_file()]
    speed_faults = study_folder.eval_curve_faults(study_dir, runs)
    if speed_faults:
        run, fault = next(iter(speed_faults.items()))
        raise ConfigError(f"run '{run}' of {study_dir / EVAL_FILE}: {fault}")
    copied_whole = [name for name in PUBLISHED_STUDY_FILES if seeds is None or name == STUDY_FILE]
    sources = [(study_dir / name, out_dir / name) for name in copied_whole if (study_dir / name).is_file()] + sources
    written = []
    for source, target in sources:  # everything was checked before the first copy
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        written.append(target)
    if seeds is not None:  # only these seeds' rows
        write_csv(out_dir / EVAL_FILE, rows)
        written.append(out_dir / EVAL_FILE)
    return written
