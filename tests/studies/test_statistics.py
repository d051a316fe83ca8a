"""Study statistics (rliable + scipy.stats) and the study report written from a study folder."""
from __future__ import annotations

import csv
import shutil
import math

import numpy as np
import pytest
import scipy.stats
from rliable import metrics
from statsmodels.stats.power import TTestIndPower

from torchrl_srpo.recipes import study_report
from torchrl_srpo.studies import statistics as st
from torchrl_srpo.eval.acc import ACC_CONDITIONS
from torchrl_srpo.eval.highway import HIGHWAY_METRIC_TERMS
from torchrl_srpo.studies.report import STATS_COLUMNS, write_study_report
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.run import run_cli

REPS = 200  # few bootstrap replications: fast, still enough for the asserts below


def normal(seed: int, runs: int, tasks: int = 1, loc: float = 0.0, scale: float = 1.0) -> np.ndarray:
    return np.random.default_rng(seed).normal(loc, scale, size=(runs, tasks))


# ---------------------------------------------------------------------------------------- intervals
def test_intervals_contain_the_estimate_and_shrink_with_more_runs():
    few = st.task_estimates({"a": normal(0, 5, 2)}, reps=REPS)["a"]
    many = st.task_estimates({"a": normal(0, 80, 2)}, reps=REPS)["a"]
    for estimates in (few, many):
        for estimate in estimates["mean"] + estimates["iqm"]:
            assert estimate.low <= estimate.point <= estimate.high
    for key in ("mean", "iqm"):
        for small, large in zip(few[key], many[key]):
            assert large.width < 0.6 * small.width  # ~ 1/sqrt(16) = 0.25 expected
    scores = normal(1, 80, 3, loc=2.0)
    pooled = st.aggregate_estimates({"a": scores}, reps=REPS)["a"]
    assert pooled["mean"].point == pytest.approx(scores.mean()) and pooled["mean"].contains(scores.mean())
    assert pooled["iqm"].contains(pooled["iqm"].point) and 0 < pooled["mean"].width < 0.5
    assert abs(pooled["mean"].point - 2.0) < pooled["mean"].width  # the truth is near (+- 2 standard errors)


def test_estimates_are_rliables_mean_and_iqm_per_task():
    scores = normal(2, 9, 3) ** 3  # skewed: the IQM differs from the mean
    estimates = st.task_estimates({"a": scores}, reps=20)["a"]
    for task in range(3):
        column = scores[:, [task]]
        assert estimates["mean"][task].point == pytest.approx(metrics.aggregate_mean(column))
        assert estimates["iqm"][task].point == pytest.approx(metrics.aggregate_iqm(column))
    assert not np.isclose(metrics.aggregate_mean(scores[:, [0]]), metrics.aggregate_iqm(scores[:, [0]]))
    for runs in range(1, 13):  # the vectorised IQM cuts as scipy's trim_mean does, at every run count
        data = normal(runs, runs, 4)
        np.testing.assert_allclose(st.iqm_per_column(data), scipy.stats.trim_mean(data, st.IQM_TRIM, axis=0))


def test_bootstrap_is_seeded_and_leaves_the_global_generator_alone():
    np.random.seed(123)
    expected_next = np.random.rand()
    np.random.seed(123)
    first = st.task_estimates({"a": normal(3, 6)}, reps=REPS, seed=7)["a"]["mean"][0]
    assert np.random.rand() == expected_next  # the caller's stream is untouched
    again = st.task_estimates({"a": normal(3, 6)}, reps=REPS, seed=7)["a"]["mean"][0]
    other = st.task_estimates({"a": normal(3, 6)}, reps=REPS, seed=8)["a"]["mean"][0]
    assert first == again and first != other


# ---------------------------------------------------------------------------------------- improvement
def test_probability_of_improvement_separated_identical_and_direction():
    x, y = normal(4, 10, 2, loc=10.0), normal(5, 10, 2)
    overall, per_task = st.probability_of_improvement(x, y, reps=REPS)
    assert overall.point == 1.0 and overall.low > 0.95 and all(e.point == 1.0 for e in per_task)
    lower_better, _ = st.probability_of_improvement(x, y, higher_is_better=False, reps=REPS)
    assert lower_better.point == 0.0 and lower_better.high < 0.05
    mixed, per_task = st.probability_of_improvement(x, y, higher_is_better=[True, False], reps=REPS)
    assert [e.point for e in per_task] == [1.0, 0.0] and mixed.point == 0.5
    same, _ = st.probability_of_improvement(normal(6, 200), normal(7, 200), reps=REPS)
    assert abs(same.point - 0.5) < 0.1 and same.width < 0.2  # one distribution: about one half
    identical, _ = st.probability_of_improvement(x, x[::-1], reps=REPS)
    assert identical.point == 0.5 and identical.contains(0.5)


def test_vectorised_improvement_equals_rliables_metric_with_ties():
    rng = np.random.default_rng(8)
    for _ in range(20):
        x = rng.integers(0, 4, size=(rng.integers(1, 7), 3)).astype(float)  # small integers: many ties
        y = rng.integers(0, 4, size=(rng.integers(1, 7), 3)).astype(float)
        expected = [metrics.probability_of_improvement(x[:, [t]], y[:, [t]]) for t in range(3)]
        np.testing.assert_allclose(st.improvement_per_task(x, y), expected)


def test_score_distribution_equals_rliables():
    from rliable import library

    scores, taus = normal(9, 7, 3), np.linspace(-2, 2, 11)
    np.testing.assert_allclose(st.score_distribution(scores, taus), library.score_distributions(scores, taus))


# ---------------------------------------------------------------------------------------- tests
def test_welch_and_permutation_tests_small_when_separated_large_when_not():
    x, y = normal(10, 8, loc=3.0), normal(11, 8)
    assert st.welch_pvalues(x, y)[0] < 0.001 and st.permutation_pvalues(x, y, reps=REPS)[0] < 0.02
    assert st.welch_pvalues(x, y)[0] == pytest.approx(scipy.stats.ttest_ind(x[:, 0], y[:, 0], equal_var=False).pvalue)
    same_x, same_y = normal(12, 8), normal(13, 8)
    assert st.welch_pvalues(same_x, same_y)[0] > 0.2 and st.permutation_pvalues(same_x, same_y, reps=REPS)[0] > 0.2
    assert math.isnan(st.welch_pvalues(x[:1], y)[0])  # one run: no test


def test_three_seeds_cannot_pass_the_permutation_test():
    x, y = np.array([[10.0], [10.2], [10.1]]), np.array([[0.0], [0.3], [0.1]])
    (three,) = st.compare(x, y, reps=REPS)
    assert three.permutation_p == pytest.approx(0.1) and three.min_permutation_p == pytest.approx(0.1)
    assert three.welch_p < 0.001 and three.verdict() == "welch only"
    (six,) = st.compare(np.vstack([x, x + 0.05]), np.vstack([y, y + 0.05]), reps=REPS)
    assert six.verdict() == "resolved" and six.x_better and six.improvement.point == 1.0
    (none,) = st.compare(normal(14, 6), normal(15, 6), reps=REPS)
    assert none.verdict() == "not resolved"


def test_holm_matches_a_hand_example_and_statsmodels():
    # m = 5, sorted 0.001 0.01 0.02 0.03 0.5: x5, x4, x3, x2, x1 = 0.005 0.04 0.06 0.06 (monotone) 0.5
    assert st.holm([0.03, 0.001, 0.5, 0.02, 0.01]) == pytest.approx([0.06, 0.005, 0.5, 0.06, 0.04])
    assert st.holm([0.6, 0.7]).tolist() == [1.0, 1.0]  # capped at 1
    assert np.isnan(st.holm([float("nan")])).all() and st.holm([]).size == 0
    with pytest.raises(ValueError, match="p-values must lie in"):
        st.holm([1.5])
    multipletests = pytest.importorskip("statsmodels.stats.multitest").multipletests
    rng = np.random.default_rng(3)
    for size in (1, 2, 7, 40):
        p = np.round(rng.uniform(0, 0.2, size) ** 2, 3)  # ties included
        assert st.holm(p) == pytest.approx(multipletests(p, method="holm")[1], abs=1e-15)
        with_gaps = np.concatenate([p, [np.nan, np.nan]])  # NaN: no test, out of the family
        assert st.holm(with_gaps)[:size] == pytest.approx(multipletests(p, method="holm")[1], abs=1e-15)


def test_adjusted_comparisons_keep_the_raw_p_and_judge_on_the_adjusted():
    x, y = normal(20, 10, tasks=6, loc=0.9), normal(21, 10, tasks=6)
    raw = st.compare(x, y, reps=REPS)
    adjusted = st.adjust_comparisons(raw)
    assert [c.welch_p for c in adjusted] == [c.welch_p for c in raw]  # the raw p stays
    assert [c.welch_p_adjusted for c in adjusted] == pytest.approx(st.holm([c.welch_p for c in raw]).tolist())
    assert [c.permutation_p_adjusted for c in adjusted] == pytest.approx(
        st.holm([c.permutation_p for c in raw]).tolist())
    assert all(c.family == 6 and c.welch_p_judged >= c.welch_p for c in adjusted)
    assert all(c.family == 1 and c.welch_p_judged == c.welch_p for c in raw)
    assert adjusted[0].min_permutation_p_judged == pytest.approx(6 * raw[0].min_permutation_p)
    # the correction only ever removes a verdict
    ranks = {"resolved": 2, "welch only": 1, "not resolved": 0}
    assert all(ranks[a.verdict()] <= ranks[r.verdict()] for a, r in zip(adjusted, raw))
    assert st.permutation_resamples(1) == st.DEFAULT_REPS and st.permutation_resamples(200) == 79_999
    assert 2 / (st.permutation_resamples(84) + 1) * 84 <= st.ALPHA / 10


def test_lower_is_better_comparison():
    srpo, baseline = np.array([[0.10], [0.12], [0.11], [0.09]]), np.array([[0.20], [0.22], [0.21], [0.23]])
    (c,) = st.compare(srpo, baseline, higher_is_better=False, reps=REPS)
    assert c.difference == pytest.approx(-0.11) and c.x_better and c.improvement.point == 1.0
    (flipped,) = st.compare(srpo, baseline, higher_is_better=True, reps=REPS)
    assert not flipped.x_better and flipped.improvement.point == 0.0
    assert flipped.welch_p == c.welch_p and flipped.mde == c.mde  # the tests and the power have no direction


# ---------------------------------------------------------------------------------------- power
@pytest.mark.parametrize("runs", [3, 5, 17, 50])
def test_minimum_detectable_difference_matches_statsmodels_power(runs):
    expected = TTestIndPower().solve_power(effect_size=None, nobs1=runs, ratio=1.0, alpha=0.05, power=0.8)
    assert st.minimum_detectable_difference(runs, runs, 1.0, 1.0) == pytest.approx(expected, rel=1e-5)
    assert st.minimum_detectable_difference(runs, runs, 2.5, 2.5) == pytest.approx(2.5 * expected, rel=1e-5)
    mde = st.minimum_detectable_difference(runs, runs, 1.0, 1.0)
    assert st.welch_power(mde, runs, runs, 1.0, 1.0) == pytest.approx(0.8, abs=1e-9)


def test_power_textbook_values_and_monotone_in_runs():
    assert st.runs_for_power(1.0, 1.0, 1.0) == 17  # Cohen: d = 1, 80 % power, alpha 0.05 -> 17 per group
    assert st.runs_for_power(0.5, 1.0, 1.0) == 64  # d = 0.5 -> 64
    assert st.runs_for_power(0.0, 1.0, 1.0) is None
    assert st.runs_for_power(1e-4, 1.0, 1.0) == st.MAX_RUNS + 1
    mdes = [st.minimum_detectable_difference(n, n, 1.0, 2.0) for n in (2, 3, 5, 10, 40)]
    assert all(a > b for a, b in zip(mdes, mdes[1:]))
    assert math.isnan(st.minimum_detectable_difference(1, 5, 1.0, 1.0))
    assert st.minimum_detectable_difference(4, 4, 0.0, 0.0) == 0.0


def test_welch_power_at_the_mde_matches_simulation_with_unequal_spreads():
    n_x, n_y, sd_x, sd_y = 5, 8, 1.0, 3.0
    mde = st.minimum_detectable_difference(n_x, n_y, sd_x, sd_y)
    rng = np.random.default_rng(16)
    trials = 4000
    x = rng.normal(mde, sd_x, size=(n_x, trials))
    y = rng.normal(0.0, sd_y, size=(n_y, trials))
    rejected = scipy.stats.ttest_ind(x, y, axis=0, equal_var=False).pvalue < 0.05
    assert rejected.mean() == pytest.approx(0.8, abs=0.04)


# ---------------------------------------------------------------------------------------- curves
def test_curves_align_on_the_common_prefix_and_get_bands():
    runs = [([0, 100, 200, 300], [math.nan, 1.0, 2.0, 3.0]), ([0, 101, 199], [0.0, 2.0, 4.0]),
            ([0, 99, 201, 305], [0.0, 3.0, 6.0, 9.0])]
    frames, values = st.align_curves(runs)
    assert frames.tolist() == [100.0, 200.0] and values.tolist() == [[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]]
    curve = st.sample_efficiency({"a": runs}, estimator="mean", reps=REPS)["a"]
    assert curve.point.tolist() == [2.0, 4.0]
    assert (curve.low <= curve.point).all() and (curve.point <= curve.high).all()
    many = [(list(range(0, 1000, 10)), list(np.random.default_rng(k).normal(size=100))) for k in range(8)]
    thinned = st.sample_efficiency({"b": many}, points=20, reps=REPS)["b"]
    assert len(thinned.frames) == 20 and thinned.frames[0] == 0 and thinned.frames[-1] == 990


# ---------------------------------------------------------------------------------------- the report
ACC_METHODS = {"srpo": "PPO+SRPO", "ppo": "PPO", "sac": "SAC"}
HIGHWAY_METHODS = {"srpo": "PPO+SRPO", "ppo": "PPO"}


def write_rows(path, rows):
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="")
        writer.writeheader()
        writer.writerows(rows)


def fake_study(folder, env="acc", seeds=(0, 1, 2, 3), methods=ACC_METHODS, curves=True):
    """A study folder as recipes/study.py leaves it: eval.csv and <method>-seed<k>/metrics.csv.

    SRPO is far better than PPO everywhere (higher returns, lower violations) and like SAC.
    """
    rng = np.random.default_rng(0)
    offsets = {"srpo": 0.0, "ppo": -30.0, "sac": 0.0}
    rows = []
    for seed in seeds:
        for key, method in methods.items():
            run = folder / f"{key}-seed{seed}"
            run.mkdir(parents=True)
            if curves:
                write_rows(run / "metrics.csv", [
                    {"iteration": i, "frames": 1000 * i + seed, "episode_return": -100 + 10 * i + offsets.get(key, 0.0)}
                    for i in range(1, 9 + seed % 2)])
            base = {"run": f"/elsewhere/{run.name}", "method": method, "seed": seed, "env": env, "frames": 8000}
            if env == "acc":
                for condition in ACC_CONDITIONS:
                    value = -20.0 + offsets.get(key, 0.0) + rng.normal()
                    rows.append({**base, "condition": condition, "return_mean": value,
                                 "normalized": 0.9 + value / 1000})
            else:
                for condition in ("nominal", "adversarial"):
                    row = {**base, "condition": condition, "return_mean": 10.0 + offsets.get(key, 0.0) + rng.normal(),
                           "crash_rate": 0.1 - offsets.get(key, 0.0) / 100}
                    for metric in HIGHWAY_METRIC_TERMS:
                        row[f"{metric}_mean"] = 0.05 - offsets.get(key, 0.0) / 1000 + 0.001 * rng.normal()
                    rows.append(row)
    write_rows(folder / "eval.csv", rows)
    return folder


def read_stats(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_acc_report_writes_tables_figures_and_sentences(tmp_path):
    seeds = tuple(range(7))  # 7 a side: the permutation test survives Holm over the report's 28 comparisons
    folder = fake_study(tmp_path / "acc", seeds=seeds)
    written = write_study_report(folder, reps=50, command="the test")
    out = folder / "report"
    names = {p.name for p in written}
    for table in ("acc_noise", "acc_ood", "acc_normalized"):
        assert {f"stats_{table}.csv", f"interval_{table}.png", f"improvement_{table}.png"} <= names
    assert {"report.md", "sample_efficiency.png", "profile_acc_normalized.png"} <= names
    assert all((out / name).stat().st_size > 0 for name in names)

    rows = read_stats(out / "stats_acc_noise.csv")
    assert list(rows[0]) == list(STATS_COLUMNS)
    assert len(rows) == 4 * 3 + 3  # 4 conditions x 3 methods, and the pooled row per method
    vs_ppo = [r for r in rows if r["method"] == "PPO" and r["cell"] == "noise_var_0"][0]
    assert vs_ppo["reference"] == "PPO+SRPO" and float(vs_ppo["p_reference_better"]) == 1.0
    assert vs_ppo["verdict"] == "resolved" and float(vs_ppo["difference"]) == pytest.approx(30, abs=3)
    vs_sac = [r for r in rows if r["method"] == "SAC" and r["cell"] == "noise_var_0"][0]
    assert vs_sac["verdict"] == "not resolved" and float(vs_sac["mde_80"]) > 0
    srpo = [r for r in rows if r["method"] == "PPO+SRPO" and r["cell"] == "noise_var_0"][0]
    assert srpo["runs"] == "7" and srpo["seeds"] == "0 1 2 3 4 5 6" and srpo["verdict"] == ""
    assert vs_ppo["family"] == "28" and float(vs_ppo["welch_p"]) <= float(vs_ppo["welch_p_holm"]) < 0.05
    assert float(srpo["mean_low"]) <= float(srpo["mean"]) <= float(srpo["mean_high"])
    ood = read_stats(out / "stats_acc_ood.csv")
    assert [r["paper_mean"] for r in ood if r["cell"] == "env1_low_friction"] == ["-7.99", "-8.71", "-8.35"]

    report = (out / "report.md").read_text()
    for text in ("Table II", "Fig. 6", "Fig. 5", "the test", "PPO+SRPO vs PPO", "PPO+SRPO vs SAC",
                 "the difference is resolved", "the difference is not resolved",
                 "cannot be detected with these seeds", "−7.99 ± 0.20", "_Seeds 0, 1, 2, 3, 4, 5, 6;",
                 "Holm–Bonferroni over all 28 comparisons of this report", "- Seed split:",
                 "![training curves](sample_efficiency.png)"):
        assert text in report, text
    noise_section = report.split("## Fig. 6 — ")[1].split("\n## ")[0]
    assert noise_section.count("- **noise_var_0**, PPO+SRPO vs") == 2  # one sentence per baseline


def test_highway_report_ranks_violations_lower_is_better(tmp_path):
    folder = fake_study(tmp_path / "highway", env="highway", seeds=(0, 1, 2), methods=HIGHWAY_METHODS,
                        curves=False)
    write_study_report(folder, tmp_path / "out", reps=50)
    rows = read_stats(tmp_path / "out" / "stats_highway_table1.csv")
    vs_ppo = [r for r in rows if r["method"] == "PPO" and r["cell"] == "velocity_violation"][0]
    assert vs_ppo["better"] == "lower" and float(vs_ppo["difference"]) < 0  # SRPO's violations are lower ...
    assert float(vs_ppo["p_reference_better"]) == 1.0  # ... so it is better
    assert vs_ppo["paper_mean"] == "0.0523" and vs_ppo["condition"] == "adversarial"
    crash = read_stats(tmp_path / "out" / "stats_highway_return.csv")
    assert {r["cell"] for r in crash} >= {"return (nominal)", "crash_rate (adversarial)"}
    report = (tmp_path / "out" / "report.md").read_text()
    assert "Table I" in report and "0.0332 ± 0.0012" in report and "No training curves" in report
    assert "the permutation test cannot give a p-value below 0.1" in report  # 3 seeds a side


def test_report_with_one_seed_states_no_power(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0,))
    write_study_report(folder, reps=20)
    assert "no power statement with fewer than 2 runs a side" in (folder / "report" / "report.md").read_text()


def test_bad_input_is_one_line_naming_it(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no eval.csv"):
        write_study_report(tmp_path / "empty")
    with pytest.raises(ConfigError, match="does not exist"):
        study_report.main([str(tmp_path / "missing")])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "eval.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match=r"no column\(s\) \['run'"):
        study_report.main([str(tmp_path / "bad")])
    for argv, match in ([[str(tmp_path), "bins=3"], "option 'bins' is unknown"],
                        [[str(tmp_path), "reps=0"], "option 'reps' = 0"],
                        [[str(tmp_path), "reps=many"], "option 'reps' = 'many'"],
                        [[], "name one study folder"]):
        with pytest.raises(ConfigError, match=match):
            study_report.main(argv)
    with pytest.raises(SystemExit) as stopped:
        run_cli(study_report.main, argv=[str(tmp_path / "empty")])
    assert str(stopped.value.code).startswith("error: study folder") and "\n" not in str(stopped.value.code)


def test_cli_regenerates_the_report(tmp_path, capsys):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    written = study_report.main([str(folder), f"out={tmp_path / 'out'}", "reps=20"])
    assert written[0] == tmp_path / "out" / "report.md"
    assert "study report:" in capsys.readouterr().out
    assert "python recipes/study_report.py" in written[0].read_text()
    written = study_report.main([str(folder), f"out={tmp_path / 'vs_ppo'}", "reps=20", "reference=PPO"])
    assert "PPO vs PPO+SRPO" in written[0].read_text()  # e.g. a sensitivity study: every setting against PPO
    with pytest.raises(ConfigError, match="reference = 'DQN': no such method"):
        study_report.main([str(folder), "reference=DQN"])


def test_report_of_a_subset_of_seeds(tmp_path):
    """seeds=: a replication on fresh seeds is reported from the same study folder."""
    folder = fake_study(tmp_path / "acc", seeds=(0, 1, 2, 3))
    study_report.main([str(folder), f"out={tmp_path / 'fresh'}", "reps=20", "seeds=2,3"])
    rows = read_stats(tmp_path / "fresh" / "stats_acc_noise.csv")
    assert {r["seeds"] for r in rows} == {"2 3"} and {r["runs"] for r in rows} == {"2"}
    assert "_Seeds 2, 3;" in (tmp_path / "fresh" / "report.md").read_text()
    with pytest.raises(ConfigError, match=r"no runs of seed\(s\) \[7\]"):
        study_report.main([str(folder), "seeds=2,7"])
    with pytest.raises(ConfigError, match="option 'seeds' = 'x'"):
        study_report.main([str(folder), "seeds=x"])


def test_shaping_scale_compares_the_shaping_with_the_advantage(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1))
    for seed, shaping in ((0, 0.01), (1, 0.03)):  # SRPO's |lambda g w| against |A| = 1: 1 % and 3 %
        write_rows(folder / f"srpo-seed{seed}" / "metrics.csv", [
            {"iteration": i, "frames": 1000 * i, "episode_return": -50.0, "srpo_shaping_abs": shaping,
             "advantage_abs": 1.0} for i in range(1, 5)])
        (folder / f"srpo-seed{seed}" / "config.yaml").write_text(
            "srpo:\n  enabled: true\n  lam: 10.0\n  lam_units: sigma\n")
    write_study_report(folder, reps=20)
    rows = read_stats(folder / "report" / "shaping_scale.csv")
    assert [r["method"] for r in rows] == ["PPO+SRPO"]  # PPO and SAC log no shaping
    assert float(rows[0]["ratio_median"]) == pytest.approx(0.02) and float(rows[0]["ratio_max"]) == pytest.approx(0.03)
    section = (folder / "report" / "report.md").read_text().split("## Shaping scale")[1]
    assert "| PPO+SRPO | 10 (σ_J) | 2 | 0.0200 | [0.0100, 0.0300] | yes |" in section  # the setting from config.yaml
    assert rows[0]["lam"] == "10 (σ_J)"


# ---------------------------------------------------------------------------------------- incomplete inputs
def _error_line(argv) -> str:
    with pytest.raises(SystemExit) as stopped:
        run_cli(study_report.main, argv=argv)
    message = str(stopped.value.code)
    assert message.startswith("error: ") and "\n" not in message  # exit status 1, one line
    return message


def test_a_truncated_eval_csv_is_refused_naming_the_line_and_what_is_missing(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    text = (folder / "eval.csv").read_text()
    lines = text.splitlines(keepends=True)
    (folder / "eval.csv").write_text("".join(lines[:12]) + lines[12][:20])  # cut inside line 13
    message = _error_line([str(folder), "reps=20"])
    assert "line(s) 13 cut short" in message and "partial=true" in message
    # rows by seed, then method, then the 7 conditions: line 13 is PPO seed 0's first OOD condition
    assert "table acc_ood (Table II) lacks PPO seed 0: no scores |" in message
    assert ("table acc_normalized (Fig. 6 + Table II) lacks PPO seed 0: env1_low_friction, env2_low_perception, "
            "env3_high_friction (") in message
    assert "acc_noise" not in message  # seed 0's noise conditions are all there
    for key, method in {"srpo": "PPO+SRPO", "ppo": "PPO"}.items():  # the runs' own records name seed 1 too
        for seed in (0, 1):
            (folder / f"{key}-seed{seed}" / "summary.json").write_text(
                f'{{"method": "{method}", "env": "acc", "seed": {seed}}}')
    message = _error_line([str(folder), "reps=20"])
    assert "table acc_noise (Fig. 6) lacks PPO+SRPO seed 1: no scores; PPO seed 1: no scores |" in message
    assert not (folder / "report").exists()

    (folder / "eval.csv").write_text(text.rstrip("\n")[:-3])  # the last value cut, the row still whole
    assert f"line(s) {len(lines)} cut short" in _error_line([str(folder), "reps=20"])


def test_a_missing_condition_method_or_recorded_run_is_named(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    with open(folder / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    kept = [r for r in rows if not (r["method"] == "PPO" and r["seed"] == "1" and r["condition"] == "noise_var_2")]
    write_rows(folder / "eval.csv", kept)
    message = _error_line([str(folder), "reps=20"])
    assert "table acc_noise (Fig. 6) lacks PPO seed 1: noise_var_2 |" in message
    assert "table acc_normalized (Fig. 6 + Table II) lacks PPO seed 1: noise_var_2 (" in message
    assert "acc_ood" not in message  # complete

    write_rows(folder / "eval.csv", rows)
    (folder / "ppo-seed2").mkdir()  # a run of the study that eval.csv does not cover
    (folder / "ppo-seed2" / "summary.json").write_text('{"method": "PPO", "env": "acc", "seed": 2}')
    message = _error_line([str(folder), "reps=20"])
    assert "lacks PPO+SRPO seed 2: no scores; PPO seed 2: no scores" in message  # the grid is methods x seeds
    study_report.main([str(folder), "reps=20", "seeds=0,1"])  # the seeds asked for are complete


def test_partial_report_names_the_gaps_and_uses_what_is_there(tmp_path, capsys):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    with open(folder / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    write_rows(folder / "eval.csv", [r for r in rows if not (r["method"] == "PPO" and r["seed"] == "1")])
    written = study_report.main([str(folder), "reps=20", "partial=true"])
    assert "warning: partial report" in capsys.readouterr().err
    report = written[0].read_text()
    assert "**Partial report**" in report and "acc_ood: lacks PPO seed 1: no scores." in report
    assert report.count("**Incomplete** (partial report): lacks PPO seed 1: no scores.") == 3  # every table
    stats = read_stats(folder / "report" / "stats_acc_ood.csv")
    assert {(r["method"], r["seeds"]) for r in stats} == {("PPO+SRPO", "0 1"), ("PPO", "0")}


def test_a_published_report_carries_its_rows_and_rebuilds_from_them(tmp_path):
    folder = fake_study(tmp_path / "studies" / "acc", seeds=(0, 1, 2), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    (folder / "srpo-seed0" / "checkpoint.pt").write_bytes(b"not published")
    (folder / "study.json").write_text("{}")
    published = tmp_path / "docs" / "study_acc"
    study_report.main([str(folder), f"out={published}", "reps=20"])
    assert (published / "eval.csv").read_bytes() == (folder / "eval.csv").read_bytes()
    assert (published / "srpo-seed2" / "metrics.csv").is_file() and (published / "study.json").is_file()
    assert not (published / "srpo-seed0" / "checkpoint.pt").exists()
    first = read_stats(published / "stats_acc_normalized.csv")
    shutil.rmtree(tmp_path / "studies")  # the rows beside the report are all it needs
    study_report.main([str(published), f"out={published}", "reps=20"])
    assert read_stats(published / "stats_acc_normalized.csv") == first


def test_a_report_of_some_seeds_publishes_only_their_rows_and_rebuilds_from_them(tmp_path):
    folder = fake_study(tmp_path / "studies" / "acc", seeds=(0, 1, 2, 3), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    published = tmp_path / "docs" / "replication"
    study_report.main([str(folder), f"out={published}", "reps=20", "seeds=2,3"])
    assert sorted(p.name for p in published.glob("*-seed*")) == ["ppo-seed2", "ppo-seed3", "srpo-seed2", "srpo-seed3"]
    assert {row["seed"] for row in read_stats(published / "eval.csv")} == {"2", "3"}
    assert not (published / "eval_summary.csv").exists()  # a table over every seed: not these rows'
    first = read_stats(published / "stats_acc_normalized.csv")
    assert {r["seeds"] for r in first} == {"2 3"}
    shutil.rmtree(tmp_path / "studies")
    study_report.main([str(published), f"out={published}", "reps=20"])  # no seeds= needed: it holds only theirs
    assert read_stats(published / "stats_acc_normalized.csv") == first
    with pytest.raises(ConfigError, match=r"no runs of seed\(s\) \[7\]"):
        study_report.main([str(published), f"out={tmp_path / 'other'}", "seeds=2,7"])


def test_publishing_refuses_a_run_without_its_training_curve(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1), methods={"srpo": "PPO+SRPO", "ppo": "PPO"})
    (folder / "ppo-seed1" / "metrics.csv").unlink()
    with pytest.raises(ConfigError, match="run 'ppo-seed1' of .* has no .*metrics.csv"):
        study_report.main([str(folder), f"out={tmp_path / 'out'}", "reps=20"])
    assert not (tmp_path / "out").exists()  # nothing copied before the check


def test_an_srpo_setting_in_brackets_is_set_beside_the_papers_srpo(tmp_path):
    methods = {"srpo": "PPO+SRPO (lambda=10 sigma_J)", "ppo": "PPO"}
    folder = fake_study(tmp_path / "highway", env="highway", seeds=(0, 1, 2), methods=methods, curves=False)
    write_study_report(folder, tmp_path / "out", reps=20, reference="PPO+SRPO (lambda=10 sigma_J)")
    rows = read_stats(tmp_path / "out" / "stats_highway_table1.csv")
    ours = [r for r in rows if r["method"] == "PPO+SRPO (lambda=10 sigma_J)" and r["cell"] == "velocity_violation"][0]
    assert ours["paper_mean"] == "0.0332"  # the paper's SRPO (it gives no lambda)


def test_the_default_reference_is_the_study_commands_own(tmp_path):
    from torchrl_srpo.studies.report import record_invocation

    methods = {"srpo": "PPO+SRPO (lambda=10 sigma_J)", "ppo": "PPO"}
    folder = fake_study(tmp_path / "acc", seeds=(0, 1, 2), methods=methods, curves=False)
    write_study_report(folder, tmp_path / "none", reps=20)  # no study.json: the paper's SRPO, absent here
    assert "No PPO+SRPO runs in this table: no comparisons" in (tmp_path / "none" / "report.md").read_text()
    record_invocation(folder, "python recipes/study.py acc backend=pool workers=2 root=studies")
    write_study_report(folder, tmp_path / "acc_report", reps=20)  # the ACC study's srpo, under its label
    assert {r["reference"] for r in read_stats(tmp_path / "acc_report" / "stats_acc_noise.csv")
            if r.get("reference")} == {"PPO+SRPO (lambda=10 sigma_J)"}
    sensitivity = fake_study(tmp_path / "sens" / "acc_sensitivity", seeds=(0, 1, 2), curves=False,
                             methods={"srpo-lam10sigma": "PPO+SRPO (lambda=10 sigma_J)", "ppo": "PPO"})
    record_invocation(sensitivity, "python recipes/study.py acc_sensitivity seeds=0,1,2")
    write_study_report(sensitivity, tmp_path / "sens_report", reps=20)  # a sensitivity study's: PPO
    assert {r["reference"] for r in read_stats(tmp_path / "sens_report" / "stats_acc_noise.csv")
            if r.get("reference")} == {"PPO"}


def test_a_study_continued_by_the_same_command_cites_it_once(tmp_path):
    from torchrl_srpo.studies.report import record_invocation

    folder = fake_study(tmp_path / "acc", seeds=(0, 1), curves=False)
    command = "python recipes/study.py acc backend=pool workers=2 root=studies"
    record_invocation(folder, command)
    record_invocation(folder, command)  # interrupted, then continued
    write_study_report(folder, tmp_path / "out", reps=20)
    lines = (tmp_path / "out" / "report.md").read_text().splitlines()
    header = next(line for line in lines if line.startswith("- Study:"))
    assert header.count(f"`{command}`") == 2  # the header keeps every invocation, with its start time
    cited = [line for line in lines if line.startswith("_Seeds")]
    assert cited and all(f"; study command `{command}`; machine:" in line for line in cited)


def test_acc_collision_rates_get_their_table_lower_is_better(tmp_path):
    folder = fake_study(tmp_path / "acc", curves=False)
    rows = read_stats(folder / "eval.csv")
    for row in rows:  # PPO collides on every condition, the others never
        row["collision_rate"] = "0.25" if row["method"] == "PPO" else "0.0"
    write_rows(folder / "eval.csv", rows)
    write_study_report(folder, tmp_path / "out", reps=50)
    stats = read_stats(tmp_path / "out" / "stats_acc_collisions.csv")
    assert {r["better"] for r in stats if r["cell"] != "all"} == {"lower"} and len({r["cell"] for r in stats}) == 7 + 1  # + pooled
    ppo = [r for r in stats if r["method"] == "PPO" and r["cell"] == "noise_var_4"][0]
    assert float(ppo["mean"]) == 0.25 and float(ppo["p_reference_better"]) == 1.0  # SRPO collides less: better
    assert "ACC: collision rate" in (tmp_path / "out" / "report.md").read_text()
    bare = fake_study(tmp_path / "bare" / "acc", curves=False)  # evaluated without collision rates: no table
    write_study_report(bare, tmp_path / "bare_out", reps=20)
    assert not (tmp_path / "bare_out" / "stats_acc_collisions.csv").exists()


def test_a_p_resolved_uncorrected_is_not_after_holm(tmp_path):
    """One condition's difference passes both tests at 0.05 on its own, not among the report's 14 comparisons."""
    folder = tmp_path / "acc"
    folder.mkdir()
    rows = []
    for seed in range(10):
        for method, shift in (("PPO+SRPO", 4.0), ("PPO", 0.0)):
            for condition in ACC_CONDITIONS:
                value = float(seed) + (shift if condition == "noise_var_0" else 0.0)
                rows.append({"run": f"/elsewhere/{method}-seed{seed}", "method": method, "seed": seed, "env": "acc",
                             "condition": condition, "return_mean": value, "normalized": 0.5 + value / 100})
    write_rows(folder / "eval.csv", rows)
    write_study_report(folder, reps=200)
    row = next(r for r in read_stats(folder / "report" / "stats_acc_noise.csv")
               if r["cell"] == "noise_var_0" and r["method"] == "PPO")
    assert float(row["welch_p"]) < 0.01 and float(row["permutation_p"]) < 0.02  # resolved uncorrected ...
    assert row["family"] == "14" and float(row["welch_p_holm"]) > 0.05  # ... not over 4 + 3 + 7 comparisons
    assert row["verdict"] == "not resolved"
    assert float(row["welch_p_holm"]) == pytest.approx(min(1.0, 14 * float(row["welch_p"])))  # the smallest p: x m
    report = (folder / "report" / "report.md").read_text()
    assert "Holm–Bonferroni over all 14 comparisons of this report" in report
    assert "not resolved (Welch p" in report and "uncorrected it would be resolved" in report


def test_the_seed_split_names_screening_and_fresh_seeds(tmp_path):
    from torchrl_srpo.studies.definitions import STUDIES
    from torchrl_srpo.studies.report import _fresh_line, _seed_split_lines

    grid = ("highway_sensitivity", STUDIES["highway_sensitivity"])
    both = "\n".join(_seed_split_lines(grid, list(range(10)), ["PPO"]))
    assert "verdicts over seeds 0, 1, 2, 3, 4 are exploratory" in both and "`seeds=5,6,7,8,9`" in both
    fresh = "\n".join(_seed_split_lines(grid, [5, 6, 7, 8, 9], ["PPO"]))
    assert "none of them in this report" in fresh and "confirmatory" in fresh
    study = ("highway", STUDIES["highway"])  # a setting chosen on all of its seeds: nothing fresh
    chosen = "\n".join(_seed_split_lines(study, [0, 1, 2], ["PPO", "PPO+SRPO (lambda=10 sigma_J)"]))
    assert "PPO+SRPO (lambda=10 sigma_J)'s setting: chosen on seeds 0, 1, 2, 3, 4, 5, 6, 7, 8, 9" in chosen
    assert "Fresh seeds: none." in chosen
    assert "are fresh" in _seed_split_lines(study, [0, 1], ["PPO", "PPO+SRPO"])[0]  # the paper's lambda: no screen
    acc = "\n".join(_seed_split_lines(("acc", STUDIES["acc"]), list(range(10)), ["PPO", "PPO+SRPO"]))
    assert "PPO+SRPO's setting: chosen on seeds 0, 1, 2, 3, 4; verdicts over seeds 0, 1, 2, 3, 4" in acc  # the 300k grid's
    assert "(screening: 0, 1, 2, 3, 4, exploratory)" in _fresh_line(("acc", STUDIES["acc"]), list(range(10)), ["PPO+SRPO"])
    replication = _fresh_line(("acc", STUDIES["acc"]), [5, 6, 7, 8, 9], ["PPO", "PPO+SRPO"])
    assert "PPO+SRPO's setting, all fresh (it was chosen on seeds 0, 1, 2, 3, 4)" in replication
    assert "screening: none" not in replication
    folder = fake_study(tmp_path / "acc", seeds=(0, 1))  # no study.json: the split cannot be named
    write_study_report(folder, reps=20)
    assert "this study's definition is not known" in (folder / "report" / "report.md").read_text()


def test_highway_report_has_an_ood_table_only_where_the_ood_envs_were_evaluated(tmp_path):
    from torchrl_srpo.eval.highway import HIGHWAY_OOD_CONDITIONS

    paper_only = fake_study(tmp_path / "two", env="highway", seeds=(0, 1, 2), methods=HIGHWAY_METHODS, curves=False)
    names = {p.name for p in write_study_report(paper_only, reps=20)}
    assert "stats_highway_table1.csv" in names and "stats_highway_ood.csv" not in names  # nothing to report, no gap
    folder = fake_study(tmp_path / "all", env="highway", seeds=(0, 1, 2), methods=HIGHWAY_METHODS, curves=False)
    with open(folder / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    nominal = [r for r in rows if r["condition"] == "nominal"]
    rows += [{**r, "condition": c, "return_mean": float(r["return_mean"]) - 1} for c in HIGHWAY_OOD_CONDITIONS
             for r in nominal]
    write_rows(folder / "eval.csv", rows)
    write_study_report(folder, reps=20)
    ood = read_stats(folder / "report" / "stats_highway_ood.csv")
    assert {r["condition"] for r in ood if r["cell"] != "all"} == set(HIGHWAY_OOD_CONDITIONS)
    family = {r["family"] for r in ood if r["method"] == "PPO" and r["cell"] != "all"}
    assert family == {str(4 + 4 + 8)}  # one family with Table I's 4 and the return table's 4
    assert "out-of-distribution test envs" in (folder / "report" / "report.md").read_text()
    write_rows(folder / "eval.csv", [r for r in rows if not (r["condition"] == "dense" and r["seed"] == "1")])
    with pytest.raises(ConfigError, match=r"table highway_ood .* lacks .*seed 1: return \(dense\)"):
        write_study_report(folder, reps=20)
