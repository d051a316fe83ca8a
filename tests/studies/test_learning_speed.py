"""Learning speed from the evaluated learning curves: frames to a threshold, AUC and final return, by hand."""
from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from test_statistics import fake_study, read_stats

from torchrl_srpo.recipes import study_report
from torchrl_srpo.studies import folder as study_folder
from torchrl_srpo.studies.learning_speed import (
    RunCurve,
    condition_speeds,
    frames_to_threshold,
    normalised_auc,
    settling,
    speed_statistics,
)
from torchrl_srpo.studies.report import CURVE_STATS_COLUMNS, write_study_report
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.curves import CURVE_COLUMNS, CURVE_SEED

FRAMES = (0, 100, 200, 300, 400)
CONDITIONS = ("nominal", "env1_low_friction")
# threshold = -100 + 0.95 (0 - (-100)) = -5: PPO reaches it at its last point (400), PPO+SRPO at 200 (even
# seeds) or 100 (odd seeds), SAC never (censored at the budget, 400)
RETURNS = {
    "srpo": lambda seed: (-100.0, -50.0, -2.0, 0.0, 1.0) if seed % 2 == 0 else (-100.0, -4.0, -2.0, 0.0, 1.0),
    "ppo": lambda seed: (-100.0, -60.0, -30.0, -10.0, 0.0),
    "sac": lambda seed: (-100.0, -80.0, -70.0, -60.0, -50.0),
}
LABELS = {"srpo": "PPO+SRPO", "ppo": "PPO", "sac": "SAC"}
SEEDS = (0, 1, 2, 3)
# by hand, trapezoids of 100 frames, divided by 400
AUC = {"PPO+SRPO": ((-7500 - 2600 - 100 + 50) / 400, (-5200 - 300 - 100 + 50) / 400),  # even, odd seeds
       "PPO": ((-8000 - 4500 - 2000 - 500) / 400,) * 2, "SAC": ((-9000 - 7500 - 6500 - 5500) / 400,) * 2}


def write_curve(run: Path, returns, frames=FRAMES, conditions=CONDITIONS) -> None:
    with open(run / "eval_curve.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CURVE_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for iteration, (frame, value) in enumerate(zip(frames, returns)):
            for condition in conditions:
                writer.writerow({"iteration": iteration, "frames": frame, "condition": condition, "episodes": 64,
                                 "eval_seed": CURVE_SEED, "return_mean": value, "return_std": 1.0,
                                 "collision_rate": 0.0})


def curve_study(folder: Path) -> Path:
    """A study folder (eval.csv, metrics.csv, summary.json, study.json) whose runs hold the curves above."""
    fake_study(folder, seeds=SEEDS)
    for key, returns in RETURNS.items():
        for seed in SEEDS:
            run = folder / f"{key}-seed{seed}"
            write_curve(run, returns(seed))
            (run / "summary.json").write_text(json.dumps({
                "method": LABELS[key], "env": "acc", "seed": seed, "frames": FRAMES[-1],
                "iterations": len(study_folder.read_run_metrics(run))}))
    (folder / "study.json").write_text(json.dumps({"invocations": [
        {"command": "python recipes/study.py acc root=x", "machine": "m", "started": "2026-01-01T00:00:00"}]}))
    return folder


def by_method(rows, metric):
    return {row["method"]: row for row in rows if row["metric"] == metric}


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split()]


# ---------------------------------------------------------------------------------------- the numbers
def test_frames_to_threshold_auc_and_censoring_are_as_computed_by_hand(tmp_path):
    folder = curve_study(tmp_path / "acc")
    written = write_study_report(folder, reps=50)
    out = folder / "report"
    names = {path.name for path in written}
    for condition in CONDITIONS:
        assert {f"stats_curve_{condition}.csv", f"eval_curve_{condition}.png"} <= names
        assert (out / f"eval_curve_{condition}.png").stat().st_size > 0
    rows = read_stats(out / "stats_curve_nominal.csv")
    assert list(rows[0]) == list(CURVE_STATS_COLUMNS) and len(rows) == 3 * 3  # 3 metrics x 3 methods
    assert {float(r["threshold"]) for r in rows} == {-5.0} and {r["anchor"] for r in rows} == {"PPO"}
    assert {(float(r["untrained_iqm"]), float(r["anchor_final_iqm"])) for r in rows} == {(-100.0, 0.0)}

    reach = by_method(rows, "frames_to_threshold")
    assert floats(reach["PPO+SRPO"]["values"]) == [200, 100, 200, 100] and reach["PPO+SRPO"]["censored"] == "0"
    assert float(reach["PPO+SRPO"]["iqm"]) == 150 and float(reach["PPO+SRPO"]["mean"]) == 150
    assert floats(reach["PPO"]["values"]) == [400] * 4 and reach["PPO"]["censored"] == "0"
    assert floats(reach["SAC"]["values"]) == [400] * 4 and reach["SAC"]["censored"] == "4"  # never reached
    assert {r["horizon"] for r in rows} == {"400.0"} and reach["SAC"]["better"] == "lower"
    # every method against PPO, the anchor: difference = method - PPO
    assert {r["baseline"] for r in rows} == {"PPO", ""} and reach["PPO"]["baseline"] == ""
    assert float(reach["PPO+SRPO"]["difference"]) == 150 - 400 and float(reach["PPO+SRPO"]["p_method_better"]) == 1.0
    assert float(reach["SAC"]["difference"]) == 0 and float(reach["SAC"]["p_method_better"]) == 0.5  # both at 400
    assert reach["SAC"]["method_values"] == reach["SAC"]["values"]
    assert reach["SAC"]["baseline_values"] == reach["PPO"]["values"]
    assert reach["SAC"]["method_censored"] == "4" and reach["SAC"]["baseline_censored"] == "0"

    auc = by_method(rows, "auc")
    for method, (even, odd) in AUC.items():
        assert floats(auc[method]["values"]) == pytest.approx([even, odd, even, odd], abs=1e-12)
    assert float(auc["PPO+SRPO"]["iqm"]) == pytest.approx((AUC["PPO+SRPO"][0] + AUC["PPO+SRPO"][1]) / 2)
    assert float(auc["PPO+SRPO"]["difference"]) == pytest.approx(np.mean(AUC["PPO+SRPO"]) - AUC["PPO"][0])
    assert float(auc["SAC"]["difference"]) == pytest.approx(AUC["SAC"][0] - AUC["PPO"][0])
    final = by_method(rows, "final")
    assert [floats(final[m]["values"]) for m in ("PPO+SRPO", "PPO", "SAC")] == [[1.0] * 4, [0.0] * 4, [-50.0] * 4]

    # the tests join the report's Holm family: 28 table comparisons + 2 conditions x 3 metrics x 2 methods
    assert {r["family"] for r in rows if r["baseline"]} == {"40"}
    assert {r["family"] for r in read_stats(out / "stats_acc_noise.csv") if r["verdict"]} == {"40"}
    report = (out / "report.md").read_text()
    assert "Holm–Bonferroni over all 40 comparisons" in report and "12 of them the learning-speed numbers" in report
    assert "## Learning speed — acc: evaluated learning curves" in report
    assert "`curve_threshold = 0.95` in the definition of study `acc`" in report
    assert "95% of the way from the untrained policy's IQM return" in report and "censored" in report
    assert "| SAC (4) | 400 | 400 [400, 400] | 0 of 4 (4 censored) |" in report
    assert "| PPO+SRPO (4) | 400 | 150 [" in report
    assert "Each method against PPO (difference = method − PPO" in report
    assert "PPO+SRPO vs PPO: PPO+SRPO is better than PPO by 250 (lower is better)" in report
    assert "Threshold: −5.00 = −100 + 0.95 × (0.00 − −100)" in report
    # which seeds are fresh: the ACC study chose PPO+SRPO's lambda on seeds 0-4
    assert "Seeds 0, 1, 2, 3; as in the seed split above, for PPO+SRPO's setting, fresh seeds none" in report
    assert "![eval_curve_nominal](eval_curve_nominal.png)" in report


def test_a_comparison_of_different_budgets_takes_the_shorter_horizon():
    frames, short = np.array([0.0, 100, 200, 300, 400]), np.array([0.0, 100, 200, 300])
    curves = {"nominal": [RunCurve("A", s, f"a-seed{s}", frames, np.array([-100.0, -50, -2, 0, 1])) for s in (0, 1)]
              + [RunCurve("PPO", s, f"ppo-seed{s}", frames, np.array([-100.0, -60, -30, -10, 0])) for s in (0, 1)]
              + [RunCurve("B", s, f"b-seed{s}", short, np.array([-100.0, -80, -70, -60])) for s in (0, 1)]}
    speed, = condition_speeds(curves, ["A", "PPO", "B"], 0.95, reference="A")
    stats = speed_statistics(speed, reps=20)
    assert stats.baseline == "PPO"  # every method against the anchor
    horizon, theirs, ppo, their_cut, ppo_cut = stats.compared["B"]
    assert horizon == 300 and their_cut == 2 and ppo_cut == 2  # within 300 frames neither reaches -5 (PPO: at 400)
    assert ppo[:, 1].tolist() == [(-8000 - 4500 - 2000) / 300] * 2  # PPO's AUC over the first 300 frames
    assert stats.values["A"][0][:, 1].tolist() == [(-7500 - 2600 - 100 + 50) / 400] * 2  # over its own 400
    assert ppo[:, 2].tolist() == [0.0, 0.0]  # the final return is each run's own
    assert stats.compared["A"][0] == 400 and "PPO" not in stats.compared
    assert frames_to_threshold(frames, np.array([-100.0, -50, -2, 0, 1]), -5.0, horizon=150) == (150.0, True)
    assert normalised_auc(frames, np.array([0.0, 2, 2, 2, 2]), horizon=250) == pytest.approx((100 + 200 + 100) / 250)


def test_no_threshold_where_the_anchor_did_not_improve():
    frames = np.array([0.0, 100])
    curves = {"nominal": [RunCurve("PPO", 0, "ppo-seed0", frames, np.array([0.0, -1.0])),
                          RunCurve("A", 0, "a-seed0", frames, np.array([0.0, 5.0]))]}
    speed, = condition_speeds(curves, ["A", "PPO"], 0.95, reference="A")
    assert speed.threshold is None and [m.name for m in speed.metrics] == ["auc", "final"]


# ---------------------------------------------------------------------------------------- strict reading
def test_a_damaged_or_missing_curve_is_named_and_a_partial_report_leaves_it_out(tmp_path):
    folder = curve_study(tmp_path / "acc")
    path = folder / "srpo-seed1" / "eval_curve.csv"
    path.write_text(path.read_text()[:-4])  # cut mid-line
    with pytest.raises(ConfigError, match=rf"evaluated learning curve \(eval_curve.csv\) of 1 run\(s\) is missing or "
                                          rf"damaged: '{path}' line\(s\) 11 are cut short or damaged"):
        write_study_report(folder, reps=20)
    assert not (folder / "report").exists()
    (folder / "sac-seed2" / "eval_curve.csv").unlink()
    write_study_report(folder, reps=20, partial=True)
    report = (folder / "report" / "report.md").read_text()
    assert "the evaluated learning curve (eval_curve.csv) of 2 run(s) is missing or damaged" in report
    assert f"- srpo-seed1: '{path}' line(s) 11 are cut short" in report
    assert f"- sac-seed2: '{folder / 'sac-seed2' / 'eval_curve.csv'}' does not exist." in report
    rows = by_method(read_stats(folder / "report" / "stats_curve_nominal.csv"), "frames_to_threshold")
    assert rows["PPO+SRPO"]["seeds"] == "0 2 3" and rows["SAC"]["seeds"] == "0 1 3"


@pytest.mark.parametrize("damage, message", [
    (lambda text: text.replace("\n", "\n0,0,nominal,64,20000,-1,1,0\n", 1).replace(
        "0,0,nominal,64,20000,-100.0", "1,0,nominal,64,20000,-100.0"), r"line 3: nominal at frames 0 again"),
    (lambda text: text.replace(",nominal,64,20000,-60.0", ",nominal,64,20000,abc"), r"return_mean 'abc' is not a number"),
    (lambda text: "\n".join(line for line in text.splitlines() if not line.startswith("0,0,")) + "\n",
     r"starts at frames 100, not with the untrained policy"),
    (lambda text: "\n".join(text.splitlines()[:-2]) + "\n", r"ends at frames 300 where 'summary.json' counts 400"),
    (lambda text: "\n".join(text.splitlines()[:-1]) + "\n", r"evaluation at frames 400 lacks condition\(s\) \['env1"),
    (lambda text: text.replace("return_mean", "return"), r"is not a learning curve: no column\(s\) \['return_mean'\]"),
])
def test_the_reader_names_what_is_wrong_with_a_curve(tmp_path, damage, message):
    folder = curve_study(tmp_path / "acc")
    path = folder / "ppo-seed0" / "eval_curve.csv"
    path.write_text(damage(path.read_text()))
    assert re.search(message, study_folder.eval_curve_fault(path.parent))
    with pytest.raises(ConfigError, match=message):
        write_study_report(folder, reps=20)


def test_curves_on_different_scenario_draws_are_refused(tmp_path):
    folder = curve_study(tmp_path / "acc")
    path = folder / "sac-seed3" / "eval_curve.csv"
    path.write_text(path.read_text().replace(",64,20000,", ",32,20000,"))
    with pytest.raises(ConfigError, match=r"'sac-seed3' on nominal are on different scenario draws"):
        write_study_report(folder, reps=20)
    assert not (folder / "report").exists()


def test_a_study_without_curves_still_reports_without_the_section(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=SEEDS)
    written = write_study_report(folder, reps=20)
    assert not [path for path in written if path.name.startswith(("stats_curve", "eval_curve"))]
    report = (folder / "report" / "report.md").read_text()
    assert "Learning speed" not in report and "Holm–Bonferroni over all 28 comparisons" in report


# ---------------------------------------------------------------------------------------- publishing
def test_a_published_report_carries_the_curves_and_rebuilds_from_them(tmp_path):
    folder = curve_study(tmp_path / "acc")
    published = tmp_path / "published"
    study_report.main([str(folder), f"out={published}", "reps=20"])
    for key in RETURNS:
        for seed in SEEDS:
            copy = published / f"{key}-seed{seed}" / "eval_curve.csv"
            assert copy.read_bytes() == (folder / f"{key}-seed{seed}" / "eval_curve.csv").read_bytes()
    committed = read_stats(published / "stats_curve_nominal.csv")
    rebuilt = tmp_path / "rebuilt"
    write_study_report(published, rebuilt, reps=20)  # from the publication alone
    again = read_stats(rebuilt / "stats_curve_nominal.csv")
    keys = ("metric", "method", "values", "censored", "threshold", "iqm", "mean", "difference", "verdict")
    assert [[r[k] for k in keys] for r in again] == [[r[k] for k in keys] for r in committed]
    for row in committed:  # the table's numbers are recomputed from the CSV's own values
        values = floats(row["values"])
        assert math.isclose(float(row["mean"]), np.mean(values), abs_tol=1e-9)
        if row["baseline"]:
            expected = np.mean(floats(row["method_values"])) - np.mean(floats(row["baseline_values"]))
            assert math.isclose(float(row["difference"]), expected, abs_tol=1e-9)


def test_publishing_refuses_a_damaged_curve_before_copying(tmp_path):
    folder = curve_study(tmp_path / "acc")
    (folder / "ppo-seed2" / "eval_curve.csv").unlink()
    published = tmp_path / "published"
    with pytest.raises(ConfigError, match=r"run 'ppo-seed2' of .*eval.csv: '.*ppo-seed2/eval_curve.csv' does not exist"):
        study_report.main([str(folder), f"out={published}", "reps=20"])
    assert not published.exists() or not any(published.iterdir())


def test_against_ppo_as_the_reference_with_the_seed_split(tmp_path):
    folder = curve_study(tmp_path / "acc")
    (folder / "study.json").write_text(json.dumps({"invocations": [  # a screen: its seeds 0-4 chose the settings
        {"command": "python recipes/study.py acc_sensitivity root=x", "machine": "m", "started": "2026"}]}))
    write_study_report(folder, reps=20)
    report = (folder / "report" / "report.md").read_text()
    assert "for every method, fresh seeds none (screening: 0, 1, 2, 3, exploratory)" in report
    reach = by_method(read_stats(folder / "report" / "stats_curve_nominal.csv"), "frames_to_threshold")
    assert reach["PPO+SRPO"]["baseline"] == "PPO" and float(reach["PPO+SRPO"]["difference"]) == 150 - 400
    assert reach["PPO"]["baseline"] == "" and "`curve_threshold = 0.95` in the definition of study `acc_sensitivity`" in report


def test_runs_evaluated_on_other_conditions_are_refused(tmp_path):
    folder = curve_study(tmp_path / "acc")
    write_curve(folder / "ppo-seed1", RETURNS["ppo"](1), conditions=("nominal",))
    with pytest.raises(ConfigError, match=r"run\(s\) \['ppo-seed1'\] have no condition env1_low_friction"):
        write_study_report(folder, reps=20)


# ---------------------------------------------------------------------------------------- settling
def test_settling_reads_the_last_quarter_of_each_methods_budget(tmp_path):
    folder = curve_study(tmp_path / "acc")
    write_study_report(folder, reps=50)
    rows = by_method(read_stats(folder / "report" / "stats_curve_nominal.csv"), "final")
    # the window is 300-400 frames: SRPO gains 1 of its 101 rise (tolerance 5.05), PPO 10 of 100 (tolerance 5)
    # on every seed, SAC 10 of 50 (tolerance 2.5)
    assert {m: float(r["settling_start"]) for m, r in rows.items()} == {m: 300.0 for m in rows}
    assert float(rows["PPO+SRPO"]["settling_gain"]) == 1.0 and float(rows["PPO+SRPO"]["settling_rise"]) == 101.0
    assert rows["PPO+SRPO"]["settling"] == "settled"
    assert float(rows["PPO"]["settling_gain"]) == 10.0 and rows["PPO"]["settling"] == "still rising"
    assert float(rows["SAC"]["settling_tolerance"]) == pytest.approx(2.5) and rows["SAC"]["settling"] == "still rising"
    report = (folder / "report" / "report.md").read_text()
    assert "| PPO+SRPO | 400 | 300–400 | 1.00 [1.00, 1.00] | 101 | ±5.05 | settled |" in report
    assert "*settled* where the interval lies within ±5% of the method's own rise" in report


def test_a_falling_curve_and_an_unresolved_one():
    frames = np.array([0.0, 100.0, 200.0, 300.0, 400.0])
    falling = [RunCurve("A", s, f"a-seed{s}", frames, np.array([-100.0, 0, 0, 0, -20 - s])) for s in range(4)]
    assert settling(falling, reps=50).verdict == "falling"
    noisy = [RunCurve("A", s, f"a-seed{s}", frames, np.array([-100.0, 0, 0, 0, (-1) ** s * 30.0])) for s in range(4)]
    assert settling(noisy, reps=50).verdict == "not resolved"
