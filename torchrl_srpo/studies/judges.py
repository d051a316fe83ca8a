"""Which simulator judged a highway row, which rows a table uses, and the two judgements side by side.

A highway study scores every policy on the batched env (:class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`,
step-exact with highway-env, all episodes of a condition at once), its ``judge = batched`` rows, and
scores a fixed subset of the runs (the first ``highway_env_seeds`` seeds of every method) on
highway-env itself as well, its ``judge = highway_env`` rows. The tables are computed from the
batched rows (:func:`table_rows`); :func:`judge_comparison` sets the two judgements of the subset
side by side, so a disagreement between the simulators would show in the report. A study
evaluated before the batched judge has highway-env rows only (no ``judge`` column), and its tables
use those.

Examples:
    >>> rows = [{"env": "highway", "run": "a", "condition": "nominal", "judge": "batched"},
    ...         {"env": "highway", "run": "a", "condition": "nominal", "judge": "highway_env"}]
    >>> [row["judge"] for row in table_rows(rows)]
    ['batched']
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from torchrl_srpo.studies.folder import CONDITION, ENV, METHOD, RUN, SEED, judge_of

__all__ = ["BATCHED", "HIGHWAY_ENV", "HIGHWAY_JUDGES", "JudgeComparison", "judge_comparison",
           "comparison_table", "table_judge", "table_rows"]

BATCHED, HIGHWAY_ENV = "batched", "highway_env"
HIGHWAY_JUDGES = (HIGHWAY_ENV, BATCHED)
CONFIDENCE = 0.95


def table_judge(rows: Sequence[Mapping[str, Any]]) -> str:
    """The judge whose highway rows the tables use: the batched env where any row has it, else highway-env."""
    return BATCHED if any(judge_of(row) == BATCHED for row in rows) else HIGHWAY_ENV


def table_rows(rows: Sequence[Mapping[str, Any]]) -> list:
    """``rows`` without the highway rows of the other judge (the rows of other tasks all kept)."""
    judge = table_judge(rows)
    return [row for row in rows if judge_of(row) in (None, judge)]


@dataclass(frozen=True)
class JudgeComparison:
    """One method on one condition, judged by both simulators on the same runs.

    Attributes:
        method, condition: what was judged.
        seeds: the runs' seeds (those highway-env judged too).
        batched, highway_env: the mean over those runs of each judge's mean return.
        difference: ``batched - highway_env``, with ``low``/``high`` its interval: normal, from the
            episodes' spread of both judges (the same runs on both sides, so the seeds cancel),
            simultaneous over the table's rows (Bonferroni): it excludes 0 by chance in at most 5 %
            of the tables where the judges agree.
        batched_crash, highway_env_crash: the mean crash rates.
    """

    method: str
    condition: str
    seeds: tuple[int, ...]
    batched: float
    highway_env: float
    difference: float
    low: float
    high: float
    batched_crash: float
    highway_env_crash: float

    @property
    def agrees(self) -> bool:
        return self.low <= 0.0 <= self.high


def _number(row: Mapping[str, Any], key: str) -> float:
    value = row.get(key)
    return float(value) if value not in (None, "") else math.nan


def judge_comparison(rows: Sequence[Mapping[str, Any]], confidence: float = CONFIDENCE) -> list[JudgeComparison]:
    """Per method and condition, the batched and the highway-env judgement of the runs both judged.

    Returns:
        One :class:`JudgeComparison` per (method, condition) with runs of both judges, in the
        rows' order; empty when no run was judged by both.
    """
    from scipy.stats import norm

    by_key: dict[tuple[str, str, str], Mapping[str, Any]] = {}
    for row in rows:
        judge = judge_of(row)
        if judge is not None:
            by_key[(str(row[RUN]), str(row[CONDITION]), judge)] = row
    groups: dict[tuple[str, str], list[tuple[Mapping, Mapping]]] = {}
    for (run, condition, judge), row in by_key.items():
        other = by_key.get((run, condition, HIGHWAY_ENV))
        if judge == BATCHED and other is not None:
            groups.setdefault((str(row[METHOD]), condition), []).append((row, other))
    if not groups:
        return []
    z = float(norm.ppf(1 - (1 - confidence) / (2 * len(groups))))
    comparisons = []
    for (method, condition), pairs in groups.items():
        pairs.sort(key=lambda pair: int(pair[0][SEED]))
        count = len(pairs)
        batched = sum(_number(b, "return_mean") for b, _ in pairs) / count
        highway_env = sum(_number(h, "return_mean") for _, h in pairs) / count
        variance = sum(_number(row, "return_std") ** 2 / max(_number(row, "episodes"), 1.0)
                       for pair in pairs for row in pair) / count ** 2
        difference, half = batched - highway_env, z * math.sqrt(variance)
        comparisons.append(JudgeComparison(
            method, condition, tuple(int(b[SEED]) for b, _ in pairs), batched, highway_env, difference,
            difference - half, difference + half,
            sum(_number(b, "crash_rate") for b, _ in pairs) / count,
            sum(_number(h, "crash_rate") for _, h in pairs) / count))
    return comparisons


def comparison_table(comparisons: Sequence[JudgeComparison]) -> tuple[str, list[str], list[list[str]]]:
    """``(title, header, body)`` of the side-by-side table (for text or markdown)."""
    title = (f"highway: the two judges on the same runs, episode return (batched env vs highway-env; difference "
             f"with its {CONFIDENCE:.0%} interval, simultaneous over the {len(comparisons)} rows) and crash rate")
    header = ["method", "condition", "seeds", "return batched", "return highway-env", "difference [interval]",
              "crash batched", "crash highway-env"]
    body = [[c.method, c.condition, ",".join(map(str, c.seeds)), f"{c.batched:.3f}", f"{c.highway_env:.3f}",
             f"{c.difference:+.3f} [{c.low:+.3f}, {c.high:+.3f}]" + ("" if c.agrees else " *"),
             f"{c.batched_crash:.3f}", f"{c.highway_env_crash:.3f}"] for c in comparisons]
    return title, header, body


def comparison_section(comparisons: Sequence[JudgeComparison]) -> list[str]:
    """The report's markdown section of the side-by-side table (no lines when no run was judged by both)."""
    if not comparisons:
        return []
    title, header, body = comparison_table(comparisons)
    apart = sum(not c.agrees for c in comparisons)
    lines = ["## The two highway judges side by side", "",
             "The tables above are judged on the batched env (`judge = batched` in `eval.csv`), which is step-exact "
             "with highway-env; highway-env itself judged the runs of the seeds below as well (`judge = highway_env`), "
             "each simulator on its own draw of the same evaluation seed's scenarios. Per method and test env: the "
             "mean over those runs of each judge's mean episode return, their difference with a "
             f"{CONFIDENCE:.0%} normal interval from the episodes' spread (simultaneous over the {len(comparisons)} "
             "rows, Bonferroni; the same runs on both sides, so the seeds cancel), and the crash rates.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    lines += ["", f"{apart} of {len(comparisons)} intervals exclude 0 (marked *)" + (
        ": the judges disagree there beyond the episodes' noise." if apart else ": the judges agree within the "
        "episodes' noise."), ""]
    return lines
