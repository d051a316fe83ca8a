"""Learning speed from the evaluated learning curves: frames to a threshold, area under the curve, final score.

Every run of a study can keep an evaluated learning curve (``eval_curve.csv``, see
:mod:`torchrl_srpo.training.curves`): its deterministic policy scored before training, every
``eval.curve_interval`` frames and at the end, on one fixed scenario draw per condition shared by
every run of the task. From each run's curve on one condition this module takes three numbers:

- **frames to threshold**: the first evaluated frame count whose return is at or above the
  condition's threshold. The threshold is fixed before the runs by the study's definition
  (:attr:`~torchrl_srpo.studies.definitions.Study.curve_threshold`, ``q``):
  ``U + q (F - U)``, with ``U`` the IQM over the anchor's seeds of the untrained policy's return
  (the curve's first point, frame 0) and ``F`` the IQM of their final return (the last point);
  the anchor is PPO (the reference where the study has no PPO). A run that never reaches it
  within the horizon counts as the horizon: it is *censored* (a lower bound), and the tables say
  how many are. Where the anchor did not improve on its untrained policy (``F <= U``) there is
  no threshold.
- **area under the curve** (AUC): the trapezoid of the return over frames from 0 to the horizon,
  divided by the horizon: the mean evaluated return over training, in return units.
- **final**: the curve's last point (the return of the run's final policy, at its own budget).

The horizon of a method is the budget of its runs (the last evaluated frame count, the smallest
over its runs); a comparison of two methods with different budgets takes the shorter one for both
(the longer run's curve is interpolated linearly at it), so that neither is censored earlier.

Examples:
    >>> import numpy as np
    >>> frames, returns = np.array([0, 100, 200]), np.array([-10.0, -2.0, 0.0])
    >>> frames_to_threshold(frames, returns, threshold=-3.0, horizon=200)
    (100.0, False)
    >>> float(normalised_auc(frames, returns, horizon=200))  # (-6 * 100 - 1 * 100) / 200
    -3.5
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from torchrl_srpo.studies import folder as study_folder
from torchrl_srpo.studies.statistics import DEFAULT_REPS, Comparison, Estimate, compare, iqm_per_column, task_estimates
from torchrl_srpo.training.config import ConfigError

__all__ = [
    "ANCHOR_METHOD",
    "METRICS",
    "ConditionSpeed",
    "RunCurve",
    "SpeedMetric",
    "SETTLING_TOLERANCE",
    "SETTLING_WINDOW",
    "Settling",
    "SpeedStats",
    "condition_speeds",
    "frames_to_threshold",
    "normalised_auc",
    "read_run_curves",
    "settling",
    "speed_comparisons",
    "speed_statistics",
    "speed_threshold",
]

ANCHOR_METHOD = "PPO"  # the method whose untrained and final returns fix the threshold
RETURN = "return_mean"  # the curve's score: the mean episode return of the condition's episodes


@dataclass(frozen=True)
class SpeedMetric:
    """One learning-speed number of a run.

    Attributes:
        name: its column name (``stats_curve_<condition>.csv``'s ``metric``).
        label: how the report names it.
        higher_is_better: its direction.

    Examples:
        >>> [(m.name, m.higher_is_better) for m in METRICS]
        [('frames_to_threshold', False), ('auc', True), ('final', True)]
    """

    name: str
    label: str
    higher_is_better: bool


METRICS = (
    SpeedMetric("frames_to_threshold", "frames to threshold", higher_is_better=False),
    SpeedMetric("auc", "AUC / horizon (mean return)", higher_is_better=True),
    SpeedMetric("final", "final return", higher_is_better=True),
)
THRESHOLD_METRIC, AUC_METRIC, FINAL_METRIC = METRICS


@dataclass(frozen=True)
class RunCurve:
    """One run's evaluated learning curve on one condition.

    Attributes:
        method: the run's method (as ``eval.csv`` labels it).
        seed: its seed.
        run: its run folder's name.
        frames: the evaluated frame counts, from 0.
        returns: the evaluated return at each.

    Examples:
        >>> RunCurve("PPO", 0, "ppo-seed0", np.array([0.0, 100.0]), np.array([-5.0, 1.0])).budget
        100
    """

    method: str
    seed: int
    run: str
    frames: np.ndarray
    returns: np.ndarray

    @property
    def budget(self) -> int:
        """The run's last evaluated frame count (its final policy's)."""
        return int(self.frames[-1])


def frames_to_threshold(frames: np.ndarray, returns: np.ndarray, threshold: float, horizon: float
                        ) -> tuple[float, bool]:
    """The first evaluated frame count (at most ``horizon``) whose return is at or above ``threshold``.

    Returns:
        ``(frames, censored)``: ``(horizon, True)`` when no evaluation within the horizon reaches it.

    Examples:
        >>> frames_to_threshold(np.array([0, 100, 200]), np.array([0.0, 1.0, 2.0]), 1.5, horizon=100)
        (100.0, True)
    """
    frames, returns = np.asarray(frames, dtype=float), np.asarray(returns, dtype=float)
    reached = np.flatnonzero((frames <= horizon) & (returns >= threshold))
    return (float(frames[reached[0]]), False) if reached.size else (float(horizon), True)


def normalised_auc(frames: np.ndarray, returns: np.ndarray, horizon: float) -> float:
    """The trapezoid of ``returns`` over ``frames`` from the first point to ``horizon``, divided by
    that span (the return interpolated linearly at ``horizon`` where it falls between two points).

    Examples:
        >>> normalised_auc(np.array([0, 100, 200]), np.array([0.0, 2.0, 2.0]), horizon=150)  # (100 + 100) / 150
        1.3333333333333333
    """
    frames, returns = np.asarray(frames, dtype=float), np.asarray(returns, dtype=float)
    if not frames[0] < horizon <= frames[-1]:
        raise ValueError(f"normalised_auc: horizon {horizon} outside the curve's frames ({frames[0]}, {frames[-1]}]")
    inside = frames < horizon
    xs = np.append(frames[inside], horizon)
    ys = np.append(returns[inside], np.interp(horizon, frames, returns))
    return float(np.trapezoid(ys, xs) / (horizon - frames[0]))


def speed_threshold(untrained: np.ndarray, final: np.ndarray, fraction: float) -> float | None:
    """``U + fraction (F - U)`` with ``U``, ``F`` the IQMs of ``untrained`` and ``final`` (``None``
    where ``F <= U``: the anchor did not improve, so there is no threshold to reach).

    Examples:
        >>> speed_threshold(np.array([-100.0, -100.0]), np.array([0.0, 0.0]), 0.95)
        -5.0
    """
    u = float(iqm_per_column(np.asarray(untrained, dtype=float)[:, None])[0])
    f = float(iqm_per_column(np.asarray(final, dtype=float)[:, None])[0])
    return u + fraction * (f - u) if f > u else None


def read_run_curves(study_dir: str | Path, runs: Sequence[tuple[str, int, str]]
                    ) -> tuple[dict[str, list[RunCurve]], dict[str, tuple[int, int]]]:
    """Condition -> the curves of ``runs`` (``(method, seed, run folder)``) on it, read strictly
    from the study folder (:func:`~torchrl_srpo.studies.folder.read_eval_curve`), and condition ->
    ``(eval_seed, episodes)`` of its scenario draw.

    Raises:
        ConfigError: a file is damaged (naming it), or two runs' curves of one condition are on
            different scenario draws (another ``eval_seed`` or episode count), so not comparable.
    """
    curves: dict[str, list[RunCurve]] = {}
    draws: dict[str, tuple[tuple[int, int], str]] = {}
    for method, seed, run in runs:
        name = Path(run).name
        rows = study_folder.read_eval_curve(study_folder.run_folder(study_dir, name))
        for condition in dict.fromkeys(row["condition"] for row in rows):
            points = [row for row in rows if row["condition"] == condition]
            for point in points:
                draw = (int(point["eval_seed"]), int(point["episodes"]))
                first, where = draws.setdefault(condition, (draw, name))
                if draw != first:
                    raise ConfigError(
                        f"the evaluated curves of '{where}' and '{name}' on {condition} are on different scenario "
                        f"draws (eval_seed {first[0]}, {first[1]} episodes against eval_seed {draw[0]}, {draw[1]} "
                        f"episodes at frames {point['frames']}): not comparable")
            curves.setdefault(condition, []).append(RunCurve(
                method, int(seed), name, np.array([row["frames"] for row in points], dtype=float),
                np.array([row[RETURN] for row in points], dtype=float)))
    for condition, found in curves.items():
        lacking = sorted({name for _, _, name in runs} - {curve.run for curve in found})
        if lacking:
            raise ConfigError(f"the evaluated curves of run(s) {lacking} have no condition {condition}, which "
                              f"{found[0].run}'s has (runs evaluated on other conditions: not comparable)")
    return curves, {condition: draw for condition, (draw, _) in draws.items()}


@dataclass
class ConditionSpeed:
    """The runs' curves on one condition and its threshold.

    Attributes:
        condition: the condition.
        curves: method -> its runs' curves (by seed).
        fraction: the study's ``curve_threshold``.
        anchor: the method the threshold is taken from (``None``: none of its runs has this curve).
        untrained: the anchor's IQM return before training (``nan`` without an anchor).
        anchor_final: the anchor's IQM final return (``nan`` without an anchor).
        threshold: the threshold (``None``: no anchor, or it did not improve).
        episodes: the episodes of each evaluation.
        eval_seed: the seed of its scenario draw.

    Examples:
        >>> frames = np.array([0.0, 100.0, 200.0])
        >>> curves = {"nominal": [RunCurve("PPO", 0, "ppo-seed0", frames, np.array([-10.0, -5.0, 0.0])),
        ...                       RunCurve("A", 0, "a-seed0", frames, np.array([-10.0, 0.0, 0.0]))]}
        >>> speed, = condition_speeds(curves, ["A", "PPO"], 0.5, reference="A")
        >>> speed.threshold, speed.values("A")[0].tolist()  # frames to -5, AUC, final
        (-5.0, [[100.0, -2.5, 0.0]])
    """

    condition: str
    curves: dict[str, list[RunCurve]]
    fraction: float
    anchor: str | None
    untrained: float
    anchor_final: float
    threshold: float | None
    episodes: int = 0
    eval_seed: int = 0

    @property
    def metrics(self) -> tuple[SpeedMetric, ...]:
        """The metrics this condition has (no frames to threshold without a threshold)."""
        return METRICS if self.threshold is not None else (AUC_METRIC, FINAL_METRIC)

    def horizon(self, *methods: str) -> float:
        """The shortest budget of the runs of ``methods``."""
        return float(min(curve.budget for method in methods for curve in self.curves[method]))

    def values(self, method: str, horizon: float | None = None) -> tuple[np.ndarray, int]:
        """``([runs, metrics], censored runs)`` of ``method``'s runs over ``horizon`` (default its own)."""
        horizon = self.horizon(method) if horizon is None else horizon
        rows, censored = [], 0
        for curve in self.curves[method]:
            row = []
            for metric in self.metrics:
                if metric is THRESHOLD_METRIC:
                    frames, cut = frames_to_threshold(curve.frames, curve.returns, self.threshold, horizon)
                    censored += cut
                    row.append(frames)
                elif metric is AUC_METRIC:
                    row.append(normalised_auc(curve.frames, curve.returns, horizon))
                else:
                    row.append(float(curve.returns[-1]))
            rows.append(row)
        return np.array(rows, dtype=float), censored


def condition_speeds(curves: Mapping[str, Sequence[RunCurve]], methods: Sequence[str], fraction: float,
                     reference: str, draws: Mapping[str, tuple[int, int]] | None = None) -> list[ConditionSpeed]:
    """Per condition, its runs' curves grouped by method (in ``methods``' order) and its threshold.

    The anchor is :data:`ANCHOR_METHOD` where its runs have the condition's curve, else ``reference``.
    """
    out = []
    for condition, runs in curves.items():
        by_method = {method: sorted((c for c in runs if c.method == method), key=lambda c: c.seed)
                     for method in methods}
        by_method = {method: found for method, found in by_method.items() if found}
        anchor = next((m for m in (ANCHOR_METHOD, reference) if m in by_method), None)
        if anchor is None:
            untrained = final = float("nan")
            threshold = None
        else:
            first = np.array([c.returns[0] for c in by_method[anchor]])
            last = np.array([c.returns[-1] for c in by_method[anchor]])
            untrained = float(iqm_per_column(first[:, None])[0])
            final = float(iqm_per_column(last[:, None])[0])
            threshold = speed_threshold(first, last, fraction)
        eval_seed, episodes = (draws or {}).get(condition, (0, 0))
        out.append(ConditionSpeed(condition, by_method, fraction, anchor, untrained, final, threshold,
                                  episodes, eval_seed))
    return out


def speed_comparisons(speed: ConditionSpeed) -> int:
    """How many comparisons the condition tests: each metric of each method against the anchor."""
    if speed.anchor is None:
        return 0
    return len(speed.metrics) * (len(speed.curves) - 1)


@dataclass
class SpeedStats:
    """One condition's learning-speed statistics.

    Attributes:
        speed: the condition.
        baseline: the method every other one is compared with (the condition's anchor, PPO where
            the study has it).
        values: method -> ``([runs, metrics], censored)`` over its own horizon.
        estimates: method -> ``{"mean", "iqm"}`` -> an :class:`Estimate` per metric.
        comparisons: method -> a :class:`Comparison` per metric (the method against the baseline:
            difference = method - baseline; Holm-adjusted with the report's family afterwards).
        compared: method -> ``(horizon, method's values, baseline's values, method's censored,
            baseline's censored)`` the comparison is computed from.
        settling: method -> its :class:`Settling` over the last part of its budget.

    Examples:
        >>> frames = np.array([0.0, 100.0])
        >>> curves = {"nominal": [RunCurve(m, s, f"{m}-seed{s}", frames, np.array([0.0, r + s]))
        ...                       for m, r in (("A", 2.0), ("PPO", 1.0)) for s in (0, 1)]}
        >>> stats = speed_statistics(condition_speeds(curves, ["A", "PPO"], 0.9, "A")[0], reps=20)
        >>> stats.baseline, [round(c.difference, 2) for c in stats.comparisons["A"]]  # frames, AUC, final: A - PPO
        ('PPO', [0.0, 0.5, 1.0])
    """

    speed: ConditionSpeed
    baseline: str | None
    values: dict[str, tuple[np.ndarray, int]]
    estimates: dict[str, dict[str, list[Estimate]]]
    comparisons: dict[str, list[Comparison]] = field(default_factory=dict)
    compared: dict[str, tuple[float, np.ndarray, np.ndarray, int, int]] = field(default_factory=dict)
    settling: dict[str, "Settling"] = field(default_factory=dict)


SETTLING_WINDOW = 0.25
"""The last fraction of a method's budget over which :func:`settling` measures its gain."""
SETTLING_TOLERANCE = 0.05
"""A gain within this fraction of the method's own rise (untrained to final IQM) counts as settled."""


@dataclass(frozen=True)
class Settling:
    """Whether a method's evaluated curve has settled by the end of its budget.

    Attributes:
        start: the frame count the window starts at (``(1 - SETTLING_WINDOW)`` of the budget).
        gain: the mean over seeds of each run's final return minus its return at ``start`` (the
            curve interpolated there), with its stratified-bootstrap interval.
        rise: the method's own rise, its final IQM return minus its untrained IQM return.
        tolerance: ``SETTLING_TOLERANCE`` of ``|rise|``.
        verdict: ``settled`` (the gain's interval lies within ``±tolerance``), ``still rising``
            (its interval is above 0 and it is not settled), ``falling`` (below 0, not settled) or
            ``not resolved``.

    Examples:
        >>> frames = np.array([0.0, 100.0, 200.0, 300.0, 400.0])
        >>> flat = [RunCurve("A", s, f"a-seed{s}", frames, np.array([-100.0, -10, -1, 0, 0]) + s) for s in range(4)]
        >>> settling(flat, reps=20).verdict
        'settled'
        >>> rising = [RunCurve("B", s, f"b-seed{s}", frames, np.array([-100.0, -80, -60, -40, -20 + s])) for s in range(4)]
        >>> settling(rising, reps=20).verdict, settling(rising, reps=20).gain.point  # from -40 at 300 frames
        ('still rising', 21.5)
    """

    start: float
    gain: Estimate
    rise: float
    tolerance: float
    verdict: str


def settling(curves: Sequence[RunCurve], reps: int = DEFAULT_REPS, seed: int = 0) -> Settling:
    """The gain of ``curves`` (one method's runs) over the last :data:`SETTLING_WINDOW` of their
    common budget, and whether it is within :data:`SETTLING_TOLERANCE` of their own rise."""
    horizon = float(min(curve.budget for curve in curves))
    start = (1.0 - SETTLING_WINDOW) * horizon
    gains = np.array([[np.interp(horizon, c.frames, c.returns) - np.interp(start, c.frames, c.returns)]
                      for c in curves])
    gain = task_estimates({"gain": gains}, reps=reps, seed=seed)["gain"]["mean"][0]
    first = np.array([c.returns[0] for c in curves])[:, None]
    last = np.array([np.interp(horizon, c.frames, c.returns) for c in curves])[:, None]
    rise = float(iqm_per_column(last)[0] - iqm_per_column(first)[0])
    tolerance = SETTLING_TOLERANCE * abs(rise)
    if -tolerance <= gain.low and gain.high <= tolerance:
        verdict = "settled"
    elif gain.low > 0:
        verdict = "still rising"
    elif gain.high < 0:
        verdict = "falling"
    else:
        verdict = "not resolved"
    return Settling(start, gain, rise, tolerance, verdict)


def speed_statistics(speed: ConditionSpeed, reps: int = DEFAULT_REPS, seed: int = 0,
                     permutation_reps: int | None = None) -> SpeedStats:
    """IQM and mean of each metric over each method's seeds (stratified bootstrap), every method
    against the condition's anchor (probability of improvement, Welch, permutation test), and
    whether each method's curve has settled by the end of its budget."""
    values = {method: speed.values(method) for method in speed.curves}
    estimates = task_estimates({m: v for m, (v, _) in values.items()}, reps=reps, seed=seed)
    stats = SpeedStats(speed, speed.anchor, values, estimates,
                       settling={method: settling(curves, reps=reps, seed=seed)
                                 for method, curves in speed.curves.items()})
    baseline = speed.anchor
    if baseline is None:
        return stats
    directions = [metric.higher_is_better for metric in speed.metrics]
    for method in speed.curves:
        if method == baseline:
            continue
        horizon = speed.horizon(baseline, method)
        theirs, their_cut = speed.values(baseline, horizon)
        ours, our_cut = speed.values(method, horizon)
        stats.compared[method] = (horizon, ours, theirs, our_cut, their_cut)
        stats.comparisons[method] = compare(ours, theirs, directions, reps=reps, seed=seed,
                                            permutation_reps=permutation_reps)
    return stats
