"""Two highway judges in one study: the tables from the batched rows, highway-env's subset beside them."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
from test_statistics import fake_study, write_rows

from torchrl_srpo.studies import evaluation as evaluate
from torchrl_srpo.studies.folder import judge_of, read_eval
from torchrl_srpo.studies.judges import judge_comparison, table_rows
from torchrl_srpo.studies.report import write_study_report
from torchrl_srpo.training.config import ConfigError

HIGHWAY_METHODS = {"srpo": "PPO+SRPO", "ppo": "PPO"}
OFFSET = 100.0  # the highway-env rows' scores, shifted: a table computed from them would show it


def two_judge_study(folder: Path, seeds=(0, 1, 2, 3), subset=(0, 1)) -> Path:
    """A highway study folder whose eval.csv holds batched rows for every run and highway-env rows for ``subset``."""
    fake_study(folder, env="highway", seeds=seeds, methods=HIGHWAY_METHODS)
    with open(folder / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    judged = []
    for row in rows:
        judged.append({**row, "judge": "batched", "eval_seed": 10_000 + int(row["seed"]), "return_std": 0.5,
                       "episodes": 64})
        if int(row["seed"]) in subset:
            judged.append({**row, "judge": "highway_env", "eval_seed": 10_000 + int(row["seed"]),
                           "return_mean": float(row["return_mean"]) + OFFSET, "return_std": 0.5, "episodes": 20})
    write_rows(folder / "eval.csv", judged)
    return folder


def test_a_row_without_a_judge_is_a_highway_env_row():
    assert judge_of({"env": "highway"}) == "highway_env" == judge_of({"env": "highway", "judge": ""})
    assert judge_of({"env": "highway", "judge": "batched"}) == "batched"
    assert judge_of({"env": "acc"}) is None
    legacy = [{"env": "highway", "run": "a", "condition": "nominal"}, {"env": "acc", "run": "b", "condition": "x"}]
    assert table_rows(legacy) == legacy  # a study judged before the batched env: its tables as before


def test_the_tables_use_the_batched_rows_and_the_report_sets_the_judges_side_by_side(tmp_path):
    folder = two_judge_study(tmp_path / "highway")
    rows = read_eval(folder / "eval.csv")[0]
    comparisons = judge_comparison(rows)
    assert {(c.method, c.condition) for c in comparisons} == {(m, c) for m in HIGHWAY_METHODS.values()
                                                               for c in ("nominal", "adversarial")}
    for c in comparisons:
        assert c.seeds == (0, 1)
        assert c.difference == pytest.approx(-OFFSET)
        # two runs, 64 and 20 episodes of std 0.5 a side, Bonferroni over the 4 rows: z = 2.498
        half = 2.4977 * math.sqrt(2 * (0.25 / 64 + 0.25 / 20)) / 2
        assert (c.high - c.low) / 2 == pytest.approx(half, rel=1e-3)
        assert not c.agrees
    written = write_study_report(folder, reps=200)
    text = written[0].read_text()
    assert "## The two highway judges side by side" in text
    assert "4 of 4 intervals exclude 0" in text
    with open(written[0].parent / "stats_highway_return.csv", newline="") as handle:
        stats = list(csv.DictReader(handle))
    # the tables: the batched rows only (a highway-env score would be ~100 above), every seed of each method
    means = [float(row["mean"]) for row in stats if row.get("mean")]
    assert means and max(means) < OFFSET / 2
    assert {row["runs"] for row in stats if row.get("runs")} == {"4"}


def test_a_legacy_study_has_no_side_by_side_table(tmp_path):
    folder = fake_study(tmp_path / "highway", env="highway", methods=HIGHWAY_METHODS)
    text = write_study_report(folder, reps=200)[0].read_text()
    assert "judges side by side" not in text


def test_evaluate_refuses_an_unknown_judge_before_any_work(tmp_path):
    with pytest.raises(ConfigError, match="option 'highway_judge' = 'carla'"):
        evaluate.parse_arguments([str(tmp_path), "highway_judge=carla"])
    with pytest.raises(ConfigError, match="option 'highway_env_seeds' = -1"):
        evaluate.parse_arguments([str(tmp_path), "highway_env_seeds=-1"])
    with pytest.raises(ConfigError, match="option 'batched_episodes' = 0"):
        evaluate.parse_arguments([str(tmp_path), "batched_episodes=0"])


def test_a_study_passes_its_judging_options_to_the_evaluation(tmp_path, monkeypatch):
    from torchrl_srpo.recipes import study

    seen = []

    def stop(argv):
        seen.append(argv)
        raise SystemExit  # evaluation reached: nothing else to see

    monkeypatch.setattr(study.evaluate, "main", stop)
    monkeypatch.setattr(study, "run_grid", lambda *a, **k: None)  # nothing trained
    with pytest.raises(SystemExit):
        study.main(["highway", "seeds=0", "methods=ppo", "highway_env_seeds=1", "highway_episodes=4",
                    f"root={tmp_path}"])
    options = evaluate.parse_arguments(seen[0])[1]
    assert (options["highway_judge"], options["batched_episodes"]) == ("batched", 64)  # the study's
    assert (options["highway_env_seeds"], options["highway_episodes"]) == (1, 4)  # the command's
