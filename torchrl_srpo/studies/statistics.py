"""Study statistics: interval estimates, probability of improvement, tests and power, on per-run scores.

Scores are arrays ``[runs, tasks]`` per method: one row per training run (seed), one column per
evaluation condition or metric (e.g. ACC's ``noise_var_0/1/2/4``, highway's Table I metrics).
Every estimate follows Agarwal et al., *Deep RL at the Edge of the Statistical Precipice*
(NeurIPS 2021), through their library ``rliable``: point estimates with **stratified-bootstrap**
confidence intervals (runs resampled within each task), the interquartile mean (IQM, the mean of
the middle 50 % of scores) beside the mean, and the probability of improvement
``P(X > Y)`` (Mann-Whitney's U over ``runs_x * runs_y``, averaged over tasks). Per pair of
methods and task, :func:`compare` adds Welch's t-test and an exact/Monte-Carlo permutation test
(``scipy.stats``) and the smallest difference of means detectable at 80 % power with these run
counts and the observed spreads (Welch's t under the alternative is noncentral t).

Multiple comparisons: a report tests many (condition or metric) x (method pair) comparisons at
once, so its verdicts use p-values adjusted by Holm's step-down procedure (Holm 1979,
:func:`holm`), which controls the family-wise error rate at ``alpha`` over all of them, for
any dependence between the tests; :func:`adjust_comparisons` applies it to Welch's and to the
permutation test's p-values separately, over one family, and keeps the raw p beside the adjusted.

Direction: every function that ranks (``probability_of_improvement``, :func:`compare`) takes
``higher_is_better`` (a violation metric or a crash rate is better low); the estimates of
means and IQMs are in the metric's own units and need no direction.

rliable's stratified bootstrap draws from NumPy's *global* generator (its ``random_state``
argument does not reach the resampling), so every bootstrap here runs inside :func:`seeded`,
which seeds it and restores the caller's state afterwards: the same ``seed`` gives the same
intervals.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Iterator, Mapping, Sequence

import numpy as np
import scipy.optimize
import scipy.stats
from rliable import library as rly
from rliable import metrics

__all__ = [
    "ALPHA",
    "CONFIDENCE",
    "DEFAULT_REPS",
    "IQM_TRIM",
    "POWER",
    "Comparison",
    "Curve",
    "Estimate",
    "adjust_comparisons",
    "aggregate_estimates",
    "align_curves",
    "compare",
    "holm",
    "improvement_per_task",
    "iqm_per_column",
    "minimum_detectable_difference",
    "performance_profiles",
    "permutation_pvalues",
    "permutation_resamples",
    "probability_of_improvement",
    "runs_for_power",
    "sample_efficiency",
    "score_distribution",
    "seeded",
    "task_estimates",
    "welch_power",
    "welch_pvalues",
]

DEFAULT_REPS = 2000  # bootstrap replications (and permutation resamples when not exact)
CONFIDENCE = 0.95  # coverage of every interval
ALPHA = 0.05  # two-sided significance level of the tests and of the power statement
POWER = 0.8  # power of the minimum detectable difference
IQM_TRIM = 0.25  # rliable's IQM: scipy.stats.trim_mean(scores, 0.25), as metrics.aggregate_iqm
ESTIMATORS = ("mean", "iqm")
MAX_RUNS = 100_000  # runs_for_power's search bound (beyond it: "more than")
PERMUTATION_BATCH = 10_000  # relabellings scored at once (bounds the permutation test's memory)


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its confidence interval.

    Attributes:
        point: the estimate on the observed runs.
        low: lower bound of the interval.
        high: upper bound of the interval.
    """

    point: float
    low: float
    high: float

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies in the closed interval."""
        return self.low <= value <= self.high

    @property
    def width(self) -> float:
        return self.high - self.low


@dataclass(frozen=True)
class Comparison:
    """Method X against method Y on one task (X is SRPO in the study reports).

    Attributes:
        improvement: ``P(X better than Y)`` with its stratified-bootstrap interval (0.5 = no
            difference; "better" follows the metric's direction).
        difference: ``mean(X) - mean(Y)`` in the metric's units (its sign does not depend on
            the direction).
        welch_p: two-sided p-value of Welch's t-test (NaN with fewer than 2 runs a side, or no
            spread at all).
        permutation_p: two-sided p-value of the permutation test of the difference of means
            (exact when all relabellings fit in the resamples).
        min_permutation_p: the smallest p-value the permutation test can give with these run
            counts (``2 / C(n_x + n_y, n_x)`` when exact, else ``2 / (reps + 1)``): above ``alpha``,
            it can reject nothing.
        mde: the smallest difference of means Welch's test detects with 80 % power at two-sided
            ``alpha``, for these run counts and the observed standard deviations.
        runs_needed: runs per method at which the observed difference would be detected with
            that power (``None``: no difference observed; ``MAX_RUNS + 1``: more than ``MAX_RUNS``).
        runs: ``(n_x, n_y)``.
        higher_is_better: the metric's direction.
        welch_p_adjusted: Welch's p adjusted for the family of comparisons it was judged in
            (:func:`adjust_comparisons`, Holm); ``None``: not adjusted (a family of one), the raw p.
        permutation_p_adjusted: the permutation test's p, adjusted likewise.
        family: how many comparisons the adjustment was over (1: none).
    """

    improvement: Estimate
    difference: float
    welch_p: float
    permutation_p: float
    min_permutation_p: float
    mde: float
    runs_needed: int | None
    runs: tuple[int, int]
    higher_is_better: bool
    welch_p_adjusted: float | None = None
    permutation_p_adjusted: float | None = None
    family: int = 1

    @property
    def x_better(self) -> bool:
        """Whether X's mean is the better one (ties: no)."""
        return self.difference > 0 if self.higher_is_better else self.difference < 0

    @property
    def welch_p_judged(self) -> float:
        """The Welch p the verdict uses: the adjusted one where there is one, else the raw one."""
        return self.welch_p if self.welch_p_adjusted is None else self.welch_p_adjusted

    @property
    def permutation_p_judged(self) -> float:
        """The permutation p the verdict uses: the adjusted one where there is one, else the raw one."""
        return self.permutation_p if self.permutation_p_adjusted is None else self.permutation_p_adjusted

    @property
    def min_permutation_p_judged(self) -> float:
        """The smallest permutation p the verdict can see: the raw floor times the family (Holm
        multiplies the smallest p of ``family`` by ``family``)."""
        return min(1.0, self.min_permutation_p * self.family)

    def verdict(self, alpha: float = ALPHA) -> str:
        """``"resolved"`` (both tests below ``alpha``), ``"welch only"`` (Welch's test alone,
        which rests on normal scores), or ``"not resolved"``, on the adjusted p-values where the
        comparison was adjusted for its family (:func:`adjust_comparisons`), else on the raw ones."""
        welch = self.welch_p_judged < alpha
        if welch and self.permutation_p_judged < alpha:
            return "resolved"
        return "welch only" if welch else "not resolved"


@dataclass(frozen=True)
class Curve:
    """A sample-efficiency curve: an estimate over seeds at each frame, with its band.

    Attributes:
        frames: the frames ``[points]``.
        point: the estimate at each frame.
        low: lower bound of the band.
        high: upper bound of the band.
    """

    frames: np.ndarray
    point: np.ndarray
    low: np.ndarray
    high: np.ndarray


# ---------------------------------------------------------------------------------------- helpers
@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seeds NumPy's global generator (the one rliable's bootstrap draws from), then restores it.

    Examples:
        >>> with seeded(0):
        ...     a = np.random.rand()
        >>> with seeded(0):
        ...     b = np.random.rand()
        >>> a == b
        True
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _as_scores(scores: np.ndarray | Sequence) -> np.ndarray:
    array = np.asarray(scores, dtype=float)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"scores must be [runs, tasks] with at least one of each, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("scores must be finite (leave out runs with a missing value)")
    return array


def iqm_per_column(scores: np.ndarray) -> np.ndarray:
    """rliable's IQM (``metrics.aggregate_iqm``, i.e. ``scipy.stats.trim_mean(., 0.25)``) of every column.

    The same cut as scipy's (``int(0.25 n)`` scores off each end) without its per-call overhead,
    which dominates thousands of bootstrap replications (the tests check that both agree).

    Examples:
        >>> iqm_per_column(np.array([[1.0], [2.0], [3.0], [100.0]])).tolist()
        [2.5]
    """
    runs = scores.shape[0]
    cut = int(IQM_TRIM * runs)
    return np.sort(scores, axis=0)[cut:runs - cut].mean(axis=0)


def _task_means_and_iqms(scores: np.ndarray) -> np.ndarray:
    """``[mean of task 0, ..., IQM of task 0, ...]``: rliable's mean and IQM on each column at once."""
    return np.concatenate([scores.mean(axis=0), iqm_per_column(scores)])


def improvement_per_task(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``P(X > Y)`` per task, ties counting half: rliable's ``metrics.probability_of_improvement``
    (Mann-Whitney U / (n_x n_y)) on every column at once.

    rliable's metric calls ``scipy.stats.mannwhitneyu`` once per task (about a millisecond each);
    inside a bootstrap of thousands of replications that dominates, so the replications use this
    equal, vectorised count (the tests check that both agree).

    Examples:
        >>> improvement_per_task(np.array([[1.0, 0.0], [3.0, 0.0]]), np.array([[2.0, 0.0]])).tolist()
        [0.5, 0.5]
    """
    greater = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return greater + 0.5 * ties


def _improvement_and_average(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    each = improvement_per_task(x, y)
    return np.concatenate([[each.mean()], each])


def _estimates(points: np.ndarray, intervals: np.ndarray) -> list[Estimate]:
    return [Estimate(float(p), float(lo), float(hi)) for p, lo, hi in zip(points, intervals[0], intervals[1])]


# ---------------------------------------------------------------------------------------- intervals
def aggregate_estimates(
    scores: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0, confidence: float = CONFIDENCE
) -> dict[str, dict[str, Estimate]]:
    """Mean and IQM over all runs and tasks of each method, with stratified-bootstrap intervals.

    Pools the tasks: meaningful where they share a scale and a direction (e.g. normalised scores).

    Args:
        scores: method -> ``[runs, tasks]``.
        reps: bootstrap replications.
        seed: seed of the bootstrap.
        confidence: coverage of the intervals.

    Returns:
        method -> ``{"mean": Estimate, "iqm": Estimate}``.

    Examples:
        >>> est = aggregate_estimates({"a": np.arange(12.0).reshape(6, 2)}, reps=100)
        >>> est["a"]["mean"].point, est["a"]["iqm"].point
        (5.5, 5.5)
    """
    data = {name: _as_scores(value) for name, value in scores.items()}
    aggregate = lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])  # noqa: E731
    with seeded(seed):
        points, intervals = rly.get_interval_estimates(data, aggregate, reps=reps, confidence_interval_size=confidence)
    return {name: dict(zip(ESTIMATORS, _estimates(points[name], intervals[name]))) for name in data}


def task_estimates(
    scores: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0, confidence: float = CONFIDENCE
) -> dict[str, dict[str, list[Estimate]]]:
    """Mean and IQM of every task of each method over its runs, with stratified-bootstrap intervals.

    Args:
        scores: method -> ``[runs, tasks]``.
        reps: bootstrap replications.
        seed: seed of the bootstrap.
        confidence: coverage of the intervals.

    Returns:
        method -> ``{"mean": [Estimate per task], "iqm": [Estimate per task]}``. With fewer than
        4 runs the IQM trims nothing and equals the mean.

    Examples:
        >>> est = task_estimates({"a": [[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]]}, reps=100)
        >>> [e.point for e in est["a"]["mean"]]
        [2.0, 20.0]
        >>> est["a"]["mean"][1].contains(20.0)
        True
    """
    data = {name: _as_scores(value) for name, value in scores.items()}
    with seeded(seed):
        points, intervals = rly.get_interval_estimates(data, _task_means_and_iqms, reps=reps,
                                                       confidence_interval_size=confidence)
    out = {}
    for name, array in data.items():
        estimates = _estimates(points[name], intervals[name])
        tasks = array.shape[1]
        out[name] = {"mean": estimates[:tasks], "iqm": estimates[tasks:]}
    return out


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, higher_is_better: bool | Sequence[bool] = True, reps: int = DEFAULT_REPS,
    seed: int = 0, confidence: float = CONFIDENCE,
) -> tuple[Estimate, list[Estimate]]:
    """``P(X better than Y)``: averaged over tasks, and per task, with stratified-bootstrap intervals.

    rliable's ``metrics.probability_of_improvement`` (U statistic / (n_x n_y), ties count half)
    on scores oriented so that higher is better; X's and Y's runs are resampled independently
    (rliable's ``StratifiedIndependentBootstrap``, through ``get_interval_estimates``), each
    replication scored by :func:`improvement_per_task`.

    Args:
        x: ``[runs_x, tasks]`` scores of X.
        y: ``[runs_y, tasks]`` scores of Y (same tasks).
        higher_is_better: the direction, one for all tasks or one per task.
        reps: bootstrap replications.
        seed: seed of the bootstrap.
        confidence: coverage of the intervals.

    Returns:
        ``(average over tasks, [per task])``.

    Examples:
        >>> overall, _ = probability_of_improvement([[1.0], [2.0]], [[3.0], [4.0]], higher_is_better=False, reps=100)
        >>> overall.point
        1.0
    """
    x, y = _as_scores(x), _as_scores(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y must have the same tasks, got {x.shape[1]} and {y.shape[1]}")
    signs = np.where(np.broadcast_to(np.asarray(higher_is_better, dtype=bool), (x.shape[1],)), 1.0, -1.0)
    x, y = x * signs, y * signs
    with seeded(seed):
        _, intervals = rly.get_interval_estimates({"pair": [x, y]}, _improvement_and_average, reps=reps,
                                                  confidence_interval_size=confidence)
    each = [metrics.probability_of_improvement(x[:, [t]], y[:, [t]]) for t in range(x.shape[1])]
    points = [metrics.probability_of_improvement(x, y), *each]  # rliable's own metric on the observed runs
    estimates = _estimates(np.array(points), intervals["pair"])
    return estimates[0], estimates[1:]


def performance_profiles(
    scores: Mapping[str, np.ndarray], taus: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0,
    confidence: float = CONFIDENCE,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's score distributions: the fraction of runs x tasks scoring above each ``tau``, with bands.

    Args:
        scores: method -> ``[runs, tasks]`` (one scale, higher is better).
        taus: thresholds.
        reps: bootstrap replications.
        seed: seed of the bootstrap.
        confidence: coverage of the bands.

    Returns:
        ``(profiles, bands)``: method -> ``[len(taus)]`` and method -> ``[2, len(taus)]``.

    Examples:
        >>> profiles, _ = performance_profiles({"a": [[0.2], [0.6]]}, np.array([0.0, 0.5, 1.0]), reps=50)
        >>> profiles["a"].tolist()
        [1.0, 0.5, 0.0]
    """
    data = {name: _as_scores(value) for name, value in scores.items()}
    with seeded(seed):
        return rly.create_performance_profile(data, taus, custom_profile_func=score_distribution, reps=reps,
                                              confidence_interval_size=confidence)


def score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The fraction of all runs x tasks scoring above each ``tau``: rliable's ``score_distributions``,
    vectorised over the thresholds (rliable's calls one function per threshold).

    Examples:
        >>> score_distribution(np.array([[0.2, 0.9], [0.6, 0.1]]), np.array([0.0, 0.5])).tolist()
        [1.0, 0.5]
    """
    return (np.asarray(scores).reshape(-1, 1) > np.asarray(taus).reshape(1, -1)).mean(axis=0)


# ---------------------------------------------------------------------------------------- tests and power
def welch_pvalues(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Two-sided Welch t-test p-value per task (NaN where a side has < 2 runs or neither has spread).

    Examples:
        >>> bool(welch_pvalues([[0.0], [0.1], [0.2]], [[5.0], [5.1], [5.3]])[0] < 0.001)
        True
    """
    x, y = _as_scores(x), _as_scores(y)
    out = np.full(x.shape[1], np.nan)
    if min(len(x), len(y)) < 2:
        return out
    spread = (np.ptp(x, axis=0) > 0) | (np.ptp(y, axis=0) > 0)  # exact: a std of equal floats may be 1e-17
    if spread.any():
        out[spread] = scipy.stats.ttest_ind(x[:, spread], y[:, spread], axis=0, equal_var=False).pvalue
    return out


def _difference_of_means(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    return np.mean(a, axis=axis) - np.mean(b, axis=axis)


def permutation_pvalues(x: np.ndarray, y: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0) -> np.ndarray:
    """Two-sided permutation-test p-value of the difference of means, per task.

    ``scipy.stats.permutation_test`` with independent samples: exact (every relabelling) when
    there are at most ``reps`` of them, else ``reps`` random ones. NaN where a side has < 2 runs.

    Examples:
        >>> float(permutation_pvalues([[0.0], [0.1], [0.2]], [[5.0], [5.1], [5.3]])[0])  # 2 of 20 relabellings
        0.1
    """
    x, y = _as_scores(x), _as_scores(y)
    if min(len(x), len(y)) < 2:
        return np.full(x.shape[1], np.nan)
    result = scipy.stats.permutation_test((x, y), _difference_of_means, permutation_type="independent",
                                          vectorized=True, n_resamples=reps, alternative="two-sided", axis=0,
                                          batch=PERMUTATION_BATCH, rng=np.random.default_rng(seed))
    return np.atleast_1d(result.pvalue)


def _welch_se_df(n_x: int, n_y: int, sd_x: float, sd_y: float) -> tuple[float, float]:
    vx, vy = sd_x**2 / n_x, sd_y**2 / n_y
    se = math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / (n_x - 1) + vy**2 / (n_y - 1)) if se > 0 else float("inf")
    return se, df


def welch_power(difference: float, n_x: int, n_y: int, sd_x: float, sd_y: float, alpha: float = ALPHA) -> float:
    """Power of the two-sided Welch t-test to detect a true difference of means ``difference``.

    Under the alternative the Welch statistic is noncentral t with the Welch-Satterthwaite
    degrees of freedom and noncentrality ``difference / se``, ``se = sqrt(sd_x²/n_x + sd_y²/n_y)``;
    with equal sizes and spreads this is the textbook power of the two-sample t-test.

    Examples:
        >>> round(welch_power(1.0, 17, 17, 1.0, 1.0), 3)  # d = 1, 17 per group: the textbook 80 %
        0.807
    """
    se, df = _welch_se_df(n_x, n_y, sd_x, sd_y)
    critical = scipy.stats.t.ppf(1 - alpha / 2, df)
    noncentrality = abs(difference) / se
    power = scipy.stats.nct.sf(critical, df, noncentrality) + scipy.stats.nct.cdf(-critical, df, noncentrality)
    if not np.isfinite(power):  # scipy's nct fails far in the tail (huge noncentrality): power is 1 there
        power = scipy.stats.norm.sf(critical - noncentrality) + scipy.stats.norm.cdf(-critical - noncentrality)
    return float(power)


def minimum_detectable_difference(n_x: int, n_y: int, sd_x: float, sd_y: float, power: float = POWER,
                                  alpha: float = ALPHA) -> float:
    """The smallest difference of means the two-sided Welch t-test detects with ``power``.

    Args:
        n_x: runs of X.
        n_y: runs of Y.
        sd_x: standard deviation of X's scores (over runs).
        sd_y: standard deviation of Y's scores.
        power: the power.
        alpha: two-sided significance level.

    Returns:
        The difference, in the scores' units: NaN with fewer than 2 runs a side, 0 with no spread.

    Examples:
        >>> round(minimum_detectable_difference(17, 17, 1.0, 1.0), 2)  # about one standard deviation
        0.99
        >>> round(minimum_detectable_difference(3, 3, 1.0, 1.0), 2)  # three seeds: 3 standard deviations
        3.07
    """
    if min(n_x, n_y) < 2:
        return float("nan")
    se, _ = _welch_se_df(n_x, n_y, sd_x, sd_y)
    if se == 0:
        return 0.0
    gap = lambda delta: welch_power(delta, n_x, n_y, sd_x, sd_y, alpha) - power  # noqa: E731
    high = se
    while gap(high) < 0:  # power grows with the difference: bracket, then solve
        high *= 2
    return float(scipy.optimize.brentq(gap, 0.0, high, xtol=1e-10 * se))


def runs_for_power(difference: float, sd_x: float, sd_y: float, power: float = POWER, alpha: float = ALPHA,
                   max_runs: int = MAX_RUNS) -> int | None:
    """Runs per method at which the Welch t-test detects ``difference`` with ``power``.

    Returns:
        The smallest such count (at least 2), ``None`` for a zero difference, ``max_runs + 1``
        when even ``max_runs`` is not enough.

    Examples:
        >>> runs_for_power(1.0, 1.0, 1.0)  # the textbook 17 per group for d = 1
        17
        >>> runs_for_power(0.5, 1.0, 1.0)
        64
    """
    if difference == 0:
        return None
    if sd_x == 0 and sd_y == 0:
        return 2
    enough = lambda n: welch_power(difference, n, n, sd_x, sd_y, alpha) >= power  # noqa: E731
    low, high = 2, 2
    while not enough(high):  # power grows with n: double until enough, then bisect
        if high >= max_runs:
            return max_runs + 1
        low, high = high + 1, min(2 * high, max_runs)
    while low < high:
        middle = (low + high) // 2
        low, high = (low, middle) if enough(middle) else (middle + 1, high)
    return low


def compare(
    x: np.ndarray, y: np.ndarray, higher_is_better: bool | Sequence[bool] = True, reps: int = DEFAULT_REPS,
    seed: int = 0, alpha: float = ALPHA, power: float = POWER, confidence: float = CONFIDENCE,
    permutation_reps: int | None = None,
) -> list[Comparison]:
    """X against Y on every task: P(improvement), Welch and permutation tests, power.

    The p-values are each comparison's own: a set of comparisons judged together goes through
    :func:`adjust_comparisons` before its verdicts count.

    Args:
        x: ``[runs_x, tasks]`` scores of X.
        y: ``[runs_y, tasks]`` scores of Y.
        higher_is_better: the direction, one for all tasks or one per task.
        reps: bootstrap replications (and permutation resamples unless ``permutation_reps``).
        seed: seed of both.
        alpha: two-sided significance level.
        power: the power of the detectable difference.
        confidence: coverage of the P(improvement) interval.
        permutation_reps: permutation resamples (default ``reps``; see :func:`permutation_resamples`).

    Returns:
        One :class:`Comparison` per task.

    Examples:
        >>> far = compare([[0.0], [0.1], [0.2], [0.1]], [[5.0], [5.1], [5.3], [5.2]], reps=200)[0]
        >>> far.improvement.point, far.x_better, far.verdict()
        (0.0, False, 'resolved')
    """
    x, y = _as_scores(x), _as_scores(y)
    directions = np.broadcast_to(np.asarray(higher_is_better, dtype=bool), (x.shape[1],))
    _, improvements = probability_of_improvement(x, y, directions, reps=reps, seed=seed, confidence=confidence)
    welch = welch_pvalues(x, y)
    resamples = reps if permutation_reps is None else permutation_reps
    permutation = permutation_pvalues(x, y, reps=resamples, seed=seed)
    n_x, n_y = len(x), len(y)
    relabellings = math.comb(n_x + n_y, n_x)
    min_permutation = 2 / relabellings if relabellings <= resamples else 2 / (resamples + 1)  # scipy's two-sided p
    ddof = 1 if min(n_x, n_y) > 1 else 0
    sd_x, sd_y = (np.where(np.ptp(a, axis=0) > 0, a.std(axis=0, ddof=ddof), 0.0) for a in (x, y))
    out = []
    for task in range(x.shape[1]):
        difference = float(x[:, task].mean() - y[:, task].mean())
        out.append(Comparison(
            improvement=improvements[task],
            difference=difference,
            welch_p=float(welch[task]),
            permutation_p=float(permutation[task]),
            min_permutation_p=min(1.0, min_permutation),
            mde=minimum_detectable_difference(n_x, n_y, sd_x[task], sd_y[task], power, alpha),
            runs_needed=runs_for_power(difference, sd_x[task], sd_y[task], power, alpha) if ddof else None,
            runs=(n_x, n_y),
            higher_is_better=bool(directions[task]),
        ))
    return out


# ---------------------------------------------------------------------------------------- multiple comparisons
def holm(pvalues: np.ndarray | Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values (Holm 1979): family-wise error control at any level.

    With the ``m`` p-values sorted, ``p_(1) <= ... <= p_(m)``, the adjusted ``p_(i)`` is
    ``max_{j <= i} min(1, (m - j + 1) p_(j))``; rejecting where the adjusted p is below
    ``alpha`` is Holm's procedure at ``alpha``. NaN entries (no test: e.g. no spread on
    either side) stay NaN and are not counted in ``m``. Equal to statsmodels'
    ``multipletests(method="holm")[1]`` on the finite entries (the tests check it).

    Examples:
        >>> holm([0.01, 0.04, 0.03, 0.005]).tolist()  # m = 4: 0.005*4, 0.01*3, max(0.03*2, .), max(0.04, .)
        [0.03, 0.06, 0.06, 0.02]
        >>> holm([0.2, float("nan")]).tolist()
        [0.2, nan]
    """
    p = np.asarray(pvalues, dtype=float).reshape(-1)
    out = np.full(p.shape, np.nan)
    tested = np.flatnonzero(np.isfinite(p))
    if tested.size == 0:
        return out
    if (p[tested] < 0).any() or (p[tested] > 1).any():
        raise ValueError(f"holm: p-values must lie in [0, 1], got {p[tested].tolist()}")
    order = tested[np.argsort(p[tested], kind="stable")]
    m = order.size
    stepped = (m - np.arange(m)) * p[order]
    out[order] = np.minimum(1.0, np.maximum.accumulate(stepped))
    return out


def adjust_comparisons(comparisons: Sequence[Comparison]) -> list[Comparison]:
    """The comparisons with their p-values Holm-adjusted over all of them (one family).

    Welch's p-values are adjusted among themselves and the permutation test's among
    themselves (the verdict asks both to reject), each over the comparisons that have one;
    the raw p-values are kept beside the adjusted ones, and ``family`` records the size.

    Examples:
        >>> x, y = [[0.0, 0.0], [0.1, 0.2], [0.2, 0.1]], [[0.28, 0.3], [0.38, 0.4], [0.3, 0.33]]
        >>> raw = compare(x, y, reps=100)
        >>> [round(c.welch_p, 3) for c in raw], [c.verdict() for c in raw]
        ([0.043, 0.033], ['welch only', 'welch only'])
        >>> adjusted = adjust_comparisons(raw)
        >>> [round(c.welch_p_adjusted, 3) for c in adjusted], [c.verdict() for c in adjusted]
        ([0.067, 0.067], ['not resolved', 'not resolved'])
    """
    welch = holm([c.welch_p for c in comparisons])
    permutation = holm([c.permutation_p for c in comparisons])
    family = len(comparisons)
    return [replace(c, welch_p_adjusted=float(w), permutation_p_adjusted=float(q), family=family)
            for c, w, q in zip(comparisons, welch, permutation)]


def permutation_resamples(family: int, reps: int = DEFAULT_REPS, alpha: float = ALPHA) -> int:
    """Random relabellings a permutation test needs so that Holm over ``family`` tests can still reject.

    A Monte-Carlo permutation p is at least ``2 / (resamples + 1)`` (two-sided), and Holm
    multiplies the smallest of ``family`` p-values by ``family``: with too few resamples no
    comparison could be resolved at all. This is the least count (at least ``reps``) that puts
    that corrected floor at ``alpha / 10`` or below.

    Examples:
        >>> permutation_resamples(1)
        2000
        >>> permutation_resamples(84)  # 84 comparisons: 2 / 33600 * 84 = 0.005
        33599
    """
    if family < 1:
        raise ValueError(f"permutation_resamples: family must be >= 1, got {family}")
    return max(int(reps), math.ceil(round(20 * family / alpha, 9)) - 1)


# ---------------------------------------------------------------------------------------- curves
def align_curves(curves: Sequence[tuple[Sequence[float], Sequence[float]]]) -> tuple[np.ndarray, np.ndarray]:
    """Training curves of several runs on one frame axis: their common prefix of logged points.

    Runs log one row per iteration, at frames that may differ slightly between runs; the i-th
    points are taken together (at the first run's frames), up to the shortest run. Points where
    any run has no value (NaN: no episode finished yet) are dropped.

    Args:
        curves: ``[(frames, values)]`` per run.

    Returns:
        ``(frames [points], values [runs, points])``.

    Examples:
        >>> frames, values = align_curves([([10, 20, 30], [float("nan"), 1.0, 2.0]), ([11, 21], [0.0, 3.0])])
        >>> frames.tolist(), values.tolist()
        ([20.0], [[1.0], [3.0]])
    """
    if not curves:
        raise ValueError("align_curves: no curve")
    length = min(len(frames) for frames, _ in curves)
    frames = np.asarray(curves[0][0][:length], dtype=float)
    values = np.array([np.asarray(v[:length], dtype=float) for _, v in curves]).reshape(len(curves), length)
    keep = np.isfinite(values).all(axis=0)
    return frames[keep], values[:, keep]


def sample_efficiency(
    curves: Mapping[str, Sequence[tuple[Sequence[float], Sequence[float]]]], estimator: str = "iqm",
    points: int = 40, reps: int = DEFAULT_REPS, seed: int = 0, confidence: float = CONFIDENCE,
) -> dict[str, Curve]:
    """IQM (or mean) of the training return over seeds at each logged frame, with bootstrap bands.

    Args:
        curves: method -> ``[(frames, returns)]`` per run (e.g. ``metrics.csv``'s ``frames`` and
            ``episode_return``); aligned by :func:`align_curves`.
        estimator: ``"iqm"`` or ``"mean"``.
        points: at most this many evenly spaced points per curve are estimated.
        reps: bootstrap replications.
        seed: seed of the bootstrap.
        confidence: coverage of the bands.

    Returns:
        method -> :class:`Curve` (methods with no aligned point are left out).

    Examples:
        >>> runs = [([0, 10, 20], [0.0, 1.0, 2.0]), ([0, 10, 20], [0.0, 2.0, 4.0])]
        >>> curve = sample_efficiency({"a": runs}, estimator="mean", reps=50)["a"]
        >>> curve.frames.tolist(), curve.point.tolist()
        ([0.0, 10.0, 20.0], [0.0, 1.5, 3.0])
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    aligned, data = {}, {}
    for name, runs in curves.items():
        frames, values = align_curves(runs)
        if values.shape[1] == 0:
            continue
        index = np.unique(np.linspace(0, values.shape[1] - 1, min(points, values.shape[1])).round().astype(int))
        aligned[name] = frames[index]
        data[name] = values[:, None, index]  # [runs, 1 task, frames]: resampled over runs at every frame

    def at_every_frame(scores: np.ndarray) -> np.ndarray:  # rliable's mean / IQM over runs, per frame
        flat = scores.reshape(-1, scores.shape[-1])
        return flat.mean(axis=0) if estimator == "mean" else iqm_per_column(flat)

    with seeded(seed):
        estimates, intervals = rly.get_interval_estimates(data, at_every_frame, reps=reps,
                                                          confidence_interval_size=confidence)
    return {name: Curve(aligned[name], estimates[name], intervals[name][0], intervals[name][1]) for name in data}
