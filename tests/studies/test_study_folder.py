"""A study folder's files read one way and strictly; a report never falsifies or reads around them."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from torchrl_srpo.recipes import study_report
from test_statistics import fake_study

from torchrl_srpo.studies import folder as study_folder
from torchrl_srpo.studies.cell_process import run_action
from torchrl_srpo.studies.evaluation import parse_arguments, read_rows, write_csv
from torchrl_srpo.studies.report import write_study_report
from torchrl_srpo.training.config import ConfigError


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _summaries(folder: Path) -> None:
    """Each run's summary.json, counting the iterations its metrics.csv logged."""
    for run in folder.iterdir():
        if (run / "metrics.csv").is_file():
            key, _, seed = run.name.rpartition("-seed")
            iterations = len(study_folder.read_run_metrics(run))
            method = {"srpo": "PPO+SRPO", "ppo": "PPO", "sac": "SAC"}[key]
            (run / "summary.json").write_text(json.dumps({"method": method, "env": "acc", "seed": int(seed),
                                                          "iterations": iterations}))


# ---------------------------------------------------------------------------------------- the reader
def test_one_strict_reader_of_eval_csv_names_the_damaged_line(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1))
    path = folder / "eval.csv"
    rows, damaged = study_folder.read_eval(path)
    assert damaged == [] and len(rows) == 2 * 3 * 7  # seeds x methods x conditions
    lines = path.read_text().splitlines(keepends=True)
    lines[4] = ",".join(lines[4].split(",")[:3]) + "\n"  # a row of three fields
    path.write_text("".join(lines))
    with pytest.raises(ConfigError, match=rf"'{path}' line\(s\) 5 are cut short or damaged"):
        study_folder.read_eval(path)
    with pytest.raises(ConfigError, match=r"line\(s\) 5 are cut short"):
        read_rows(path)  # evaluate.py planner_only=true reads it so too
    assert study_folder.read_eval(path, strict=False)[1] == [5]
    path.write_text(path.read_text()[:-5])  # and the last row cut mid-line
    assert study_folder.read_eval(path, strict=False)[1] == [5, len(lines)]


def test_a_run_folder_is_the_study_folders_never_the_logged_path():
    assert study_folder.run_folder("docs/results/study_acc", "/elsewhere/ppo-seed3") == Path(
        "docs/results/study_acc/ppo-seed3")


# ---------------------------------------------------------------------------------------- reports and curves
def test_a_report_refuses_a_missing_curve_and_never_reads_the_logged_path(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1))
    _summaries(folder)
    elsewhere = tmp_path / "elsewhere" / "srpo-seed0"  # where the row says the run was trained
    elsewhere.mkdir(parents=True)
    shutil.copy(folder / "srpo-seed0" / "metrics.csv", elsewhere / "metrics.csv")
    with open(folder / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        if row["run"].endswith("/srpo-seed0"):
            row["run"] = str(elsewhere)
    with open(folder / "eval.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (folder / "srpo-seed0" / "metrics.csv").unlink()
    with pytest.raises(ConfigError, match=rf"training curve of 1 run\(s\) is missing or damaged: "
                                          rf"'{folder / 'srpo-seed0' / 'metrics.csv'}' does not exist"):
        write_study_report(folder, reps=20)
    assert not (folder / "report").exists()
    # partial=true: the run's curve is a named gap, not read from elsewhere
    write_study_report(folder, reps=20, partial=True)
    report = (folder / "report" / "report.md").read_text()
    assert "the training curve of 1 run(s) is missing or damaged" in report and "srpo-seed0:" in report
    assert "Runs: PPO+SRPO 1, PPO 2, SAC 2." in report


def test_a_report_refuses_a_curve_shorter_than_its_summary(tmp_path):
    folder = fake_study(tmp_path / "acc", seeds=(0, 1))
    _summaries(folder)
    metrics = folder / "ppo-seed1" / "metrics.csv"
    metrics.write_text("".join(metrics.read_text().splitlines(keepends=True)[:4]))  # 3 of its 9 rows
    with pytest.raises(ConfigError, match=r"ppo-seed1/metrics.csv' holds 3 row\(s\) where 'summary.json' counts 9"):
        study_report.main([str(folder), "reps=20"])
    metrics.write_text(metrics.read_text()[:-3])  # cut mid-line
    with pytest.raises(ConfigError, match=r"ppo-seed1/metrics.csv' line 4 is cut short or damaged"):
        write_study_report(folder, reps=20)


# ---------------------------------------------------------------------------------------- publishing
def _study(tmp_path: Path, name: str, started: str) -> Path:
    folder = fake_study(tmp_path / name, seeds=(0, 1))
    _summaries(folder)
    (folder / "study.json").write_text(json.dumps({"invocations": [
        {"command": f"python recipes/study.py acc root={tmp_path}", "machine": "m", "started": started}]}))
    return folder


def test_publishing_refuses_another_studys_folder_before_writing_anything(tmp_path):
    a, b = _study(tmp_path, "a", "2026-01-01T00:00:00"), _study(tmp_path, "b", "2026-02-02T00:00:00")
    published = tmp_path / "published_b"
    study_report.main([str(b), f"out={published}", "reps=20"])  # a new folder: published
    before = _files(published)
    with pytest.raises(ConfigError, match=rf"out = '{published}': holds the publication of another study"):
        study_report.main([str(a), f"out={published}", "reps=20"])
    assert _files(published) == before
    with pytest.raises(ConfigError, match=rf"out = '{b}': holds the publication of another study"):
        study_report.main([str(a), f"out={b}", "reps=20"])  # a study folder itself
    unrelated = tmp_path / "notes"
    unrelated.mkdir()
    (unrelated / "report.md").write_text("mine")
    with pytest.raises(ConfigError, match=r"not empty and holds no study.json"):
        study_report.main([str(a), f"out={unrelated}", "reps=20"])
    assert (unrelated / "report.md").read_text() == "mine" and len(list(unrelated.iterdir())) == 1
    # the same study again (e.g. with more invocations since): its earlier publication is updated
    record = json.loads((b / "study.json").read_text())
    record["invocations"].append({"command": "python recipes/study.py acc seeds=2", "machine": "m", "started": "x"})
    (b / "study.json").write_text(json.dumps(record))
    study_report.main([str(b), f"out={published}", "reps=20"])
    assert len(json.loads((published / "study.json").read_text())["invocations"]) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    study_report.main([str(a), f"out={empty}", "reps=20"])
    assert (empty / "report.md").is_file()


# ---------------------------------------------------------------------------------------- evaluation and studies
def test_evaluate_refuses_a_folder_as_out_before_evaluating(tmp_path):
    with pytest.raises(ConfigError, match=r"option 'out' = .*: is a folder; name the CSV file"):
        parse_arguments(["runs/none", f"out={tmp_path}"])
    with pytest.raises(ConfigError, match=r"is a folder"):
        from torchrl_srpo.studies.evaluation import main

        main(["runs/none", f"out={tmp_path}"])  # refused before the run directories are even loaded


def test_a_failed_write_of_the_rows_leaves_no_partial_file(tmp_path):
    target = tmp_path / "eval.csv"
    target.mkdir()  # the rename onto it fails
    with pytest.raises(OSError):
        write_csv(target, [{"run": "a", "seed": 0}])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.csv"]


def test_a_study_resumes_a_run_whose_summary_is_cut(tmp_path):
    run = tmp_path / "ppo-seed0"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"x")
    (run / "summary.json").write_text('{"method": "PPO", "frames": 4')  # cut
    assert run_action(run, 400) == "resume"  # its resume finishes it again and rewrites the summary
    (run / "summary.json").write_text('{"method": "PPO", "frames": 400, "iterations": 2}')
    (run / "metrics.csv").write_text("iteration,frames\n1,200\n2,400\n")
    assert run_action(run, 400) == "skip"


def test_a_study_resumes_a_finished_run_whose_curve_is_deleted_or_cut(tmp_path):
    run = tmp_path / "ppo-seed0"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"x")
    (run / "summary.json").write_text('{"method": "PPO", "frames": 400, "iterations": 2}')
    assert run_action(run, 400) == "resume"  # no metrics.csv: the resume restores it from the checkpoint
    (run / "metrics.csv").write_text("iteration,frames\n1,200\n2,4")
    assert run_action(run, 400) == "resume"  # cut mid-line
    (run / "metrics.csv").write_text("iteration,frames\n1,200\n")
    assert run_action(run, 400) == "resume"  # a row short
