"""The published studies (docs/results/study_*): each holds the per-run rows its tables are computed from."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from torchrl_srpo.studies.folder import EVAL_FILE, curve_fault, read_eval, run_folder
from torchrl_srpo.training.run import read_csv_rows

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
STUDIES = sorted(path for pattern in ("study_*", "study_*/replication_*") for path in RESULTS.glob(pattern)
                 if path.is_dir())  # a replication on fresh seeds holds its own seeds' rows


def read(path: Path) -> list[dict]:
    """A published CSV, strictly: ``eval.csv`` by the study folder's reader, a report's table whole."""
    if path.name == EVAL_FILE:
        return read_eval(path)[0]
    _, rows, damaged, _ = read_csv_rows(path)
    assert not damaged, (path, damaged)
    return rows


def test_there_are_published_studies():
    assert {"study_acc", "study_highway", "study_acc_sensitivity", "study_highway_sensitivity"} <= {p.name for p in STUDIES}


@pytest.mark.parametrize("folder", STUDIES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_a_published_study_holds_every_runs_rows(folder):
    assert (folder / "study.json").is_file() and (folder / "report.md").is_file()
    rows = read(folder / "eval.csv")
    runs = {Path(row["run"]).name for row in rows}
    assert runs, folder
    for run in runs:  # the training curve, config and summary of every evaluated run sit beside the rows
        for name in ("metrics.csv", "config.yaml", "summary.json"):
            assert (folder / run / name).is_file(), f"{folder.name}/{run}/{name}"


@pytest.mark.parametrize("folder", STUDIES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_a_published_study_holds_every_runs_whole_curve(folder):
    for run in {Path(row["run"]).name for row in read(folder / EVAL_FILE)}:  # as many rows as iterations
        assert curve_fault(run_folder(folder, run)) is None, f"{folder.name}/{run}"


@pytest.mark.slow
@pytest.mark.parametrize("folder", STUDIES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_a_published_report_is_recomputed_from_its_rows(folder, tmp_path):
    from torchrl_srpo.studies.report import write_study_report

    committed = {path.name: read(path) for path in folder.glob("stats_*.csv") if not path.name.startswith("stats_curve_")}
    curves = {path.name: read(path) for path in folder.glob("stats_curve_*.csv")}
    assert committed, folder
    write_study_report(folder, tmp_path, reps=20)  # the means do not depend on the bootstrap
    for name, rows in curves.items():  # the learning-speed rows: each run's values and what they give
        rebuilt = {(r["metric"], r["method"]): r for r in read(tmp_path / name)}
        for row in rows:
            again = rebuilt[row["metric"], row["method"]]
            for column in ("runs", "seeds", "values", "censored", "horizon", "threshold", "mean", "iqm", "difference"):
                if row[column] in ("", "nan"):
                    assert again[column] == row[column], (name, row["metric"], row["method"], column)
                elif column in ("seeds", "values"):
                    assert [float(v) for v in again[column].split()] == pytest.approx(
                        [float(v) for v in row[column].split()], rel=1e-9), (name, row["metric"], column)
                else:
                    assert math.isclose(float(again[column]), float(row[column]), rel_tol=1e-9, abs_tol=1e-9), \
                        (name, row["metric"], row["method"], column)
    for name, rows in committed.items():
        rebuilt = {(r["cell"], r["method"]): r for r in read(tmp_path / name)}
        for row in rows:
            again = rebuilt[row["cell"], row["method"]]
            assert again["runs"] == row["runs"] and again["reference"] == row["reference"], (name, row["method"])
            if row["mean"] in ("", "nan"):  # a cell without scores (e.g. the paper's only)
                assert again["mean"] == row["mean"], (name, row)
            else:
                assert math.isclose(float(again["mean"]), float(row["mean"]), rel_tol=1e-9, abs_tol=1e-12), (name, row)


def test_the_highway_table_script_reads_the_tables_judge_only(capsys):
    """A study judged on the batched env also holds highway-env's rows of seeds 0 and 1: the docs'
    table is the batched judgement, each run counted once."""
    import importlib.util

    folder = RESULTS / "study_highway_rerun"
    spec = importlib.util.spec_from_file_location("highway_study_table", RESULTS.parents[1] / "scripts" / "highway_study_table.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.main(folder)
    out = capsys.readouterr().out
    assert out.startswith(f"Judged on the batched env ({folder / EVAL_FILE})")
    rows = [row for row in read(folder / EVAL_FILE) if row["method"] == "PPO" and row["condition"] == "nominal"]
    assert {row["judge"] for row in rows} == {"batched", "highway_env"}
    batched = [float(row["return_mean"]) for row in rows if row["judge"] == "batched"]
    assert len(batched) == 10
    line = next(line for line in out.splitlines() if line.startswith("| PPO |"))
    assert line.split(" | ")[1] == "10" and line.split(" | ")[5].startswith(f"{sum(batched) / len(batched):.1f} [")


def test_the_study_comparison_script_compares_one_methods_runs_across_two_folders(capsys):
    """Our PPO on Hopper before and after reward scaling: the sides are the folders' own rows, the
    p-values Holm-adjusted over the printed comparisons, a column one folder lacks left out and named."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare_studies", RESULTS.parents[1] / "scripts" / "compare_studies.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    before, after = RESULTS / "study_mujoco_hopper", RESULTS / "study_mujoco_scaling"
    script.main([str(before), str(after), "reps=200"])
    lines = capsys.readouterr().out.splitlines()
    body = [line.split(" | ") for line in lines if line.startswith("| Hopper-v5 |")]
    assert [cells[1] for cells in body] == ["train_return", "return_mean"]  # sampled_return: not in the older rows
    assert "left out: sampled_return" in lines[-1] and "Holm over the 2 comparisons" in lines[-1]
    for cells in body:
        for folder, cell in ((before, cells[2]), (after, cells[3])):
            values = [float(row[cells[1]]) for row in read(folder / EVAL_FILE) if row["method"] == "PPO"]
            assert cell.startswith(f"{sum(values) / len(values):.0f} ±") and cell.endswith(f"({len(values)})")
        raw_welch, adjusted_welch = cells[6].replace(")", "").split(" (")
        assert float(adjusted_welch) >= float(raw_welch)
        low, high = (float(v) for v in cells[4].split("[")[1].rstrip("]").split(", "))
        assert low <= float(cells[4].split(" [")[0]) <= high
    with pytest.raises(script.ConfigError, match="holds no runs of method 'SAC'"):
        script.main([str(before), str(after), "method=SAC"])


def test_each_tasks_sections_cite_the_study_commands_that_trained_its_runs(tmp_path):
    """The MuJoCo study was trained task by task: a task's tables name its own invocations, the header all."""
    import json

    from torchrl_srpo.studies.report import write_study_report

    folder = RESULTS / "study_mujoco"
    commands = [call["command"] for call in json.loads((folder / "study.json").read_text())["invocations"]]
    write_study_report(folder, tmp_path, reps=20)
    lines = (tmp_path / "report.md").read_text().splitlines()
    header = next(line for line in lines if line.startswith("- Study:"))
    assert all(command in header for command in commands)
    tasks = sorted({row["condition"] for row in read(folder / EVAL_FILE)})
    assert len(tasks) >= 2
    for task in tasks:
        name = task.split("-")[0].lower()
        sections = [i for i, line in enumerate(lines) if line.startswith("## ") and task in line]
        assert sections, task
        for index in sections:
            cited = [command for command in commands if f"`{command}`" in lines[index + 2]]
            assert cited and all(f"methods=ppo-{name}," in command for command in cited), (task, lines[index + 2])
