"""Gymnasium studies: the evaluation's rows, the per-task report beside CleanRL, the mujoco study, a tiny study."""
from __future__ import annotations

import csv
import json
import math
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from recipe_helpers import ROOT

from torchrl_srpo.eval.gym import evaluate_gym
from torchrl_srpo.recipes import ppo, ppo_srpo, study
from torchrl_srpo.studies import evaluation as evaluate
from torchrl_srpo.studies.definitions import MUJOCO_TASKS, STUDIES, Study, gym_methods, plan_runs
from torchrl_srpo.studies.folder import read_eval_curve, read_run_metrics
from torchrl_srpo.studies.report import CLEANRL_PPO_MUJOCO, cleanrl_benchmark_lines, write_study_report
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import ConfigError, to_dataclass
from torchrl_srpo.training.curves import CURVE_COLUMNS

SRPO = "PPO+SRPO (lambda=1 sigma_J)"  # the gym default's label
# a few hundred frames of a gymnasium task: one or two tiny PPO batches
TINY_GYM = ["collector.rollout_steps=200", "ppo.epochs=1", "ppo.minibatch_size=100", "eval.episodes=2",
            "eval.curve_interval=0", "run.progress=false", "run.checkpoint_interval=1"]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def gym_runs(tmp_path_factory) -> dict[str, Path]:
    """PPO on Pendulum-v1 (seed 0) and PPO+SRPO on InvertedPendulum-v5 (seed 1), 400 frames each."""
    root = tmp_path_factory.mktemp("gym_runs")
    ppo.main(["env.name=gym", "env.gym.id=Pendulum-v1", "collector.total_frames=400", *TINY_GYM,
              f"run.root={root}", "run.name=ppo-pendulum", "seed=0"])
    ppo_srpo.main(["env.name=gym", "env.gym.id=InvertedPendulum-v5", "env.gym.max_episode_steps=100",
                   "collector.total_frames=400", *TINY_GYM, f"run.root={root}", "run.name=srpo-ip", "seed=1"])
    return {"pendulum": root / "ppo-pendulum", "ip": root / "srpo-ip"}


def test_gym_rows_score_fresh_episodes_of_each_runs_task_beside_its_training_return(gym_runs, tmp_path):
    out = tmp_path / "eval.csv"
    rows = evaluate.main([str(gym_runs["pendulum"]), str(gym_runs["ip"]), "episodes=3", "progress=false",
                          f"out={out}"])
    by_task = {row["condition"]: row for row in rows}
    assert sorted(by_task) == ["InvertedPendulum-v5", "Pendulum-v1"]  # each run keeps its own task
    assert [(row["method"], row["seed"], row["env"]) for row in rows] == [("PPO", 0, "gym"), (SRPO, 1, "gym")]
    for name, task in (("pendulum", "Pendulum-v1"), ("ip", "InvertedPendulum-v5")):
        row, run = by_task[task], load_run(gym_runs[name])
        # the deterministic policy on `episodes` episodes seeded from seed + the run's seed
        assert row["eval_seed"] == 10_000 + run.seed and row["episodes"] == 3
        expected = evaluate_gym(run.actor, to_dataclass(run.cfg.env.gym), episodes=3, seed=10_000 + run.seed)
        assert row["return_mean"] == pytest.approx(expected["return_mean"])
        assert row["return_std"] == pytest.approx(expected["return_std"])
        # the stochastic policy on the same episodes, its draws seeded by the episodes' seed: reproducible
        sampled = evaluate_gym(run.actor, to_dataclass(run.cfg.env.gym), episodes=3, seed=10_000 + run.seed,
                               deterministic=False)
        assert row["sampled_return"] == pytest.approx(sampled["return_mean"])
        assert row["sampled_return_std"] == pytest.approx(sampled["return_std"])
        # CleanRL's metric: the training episodes of the last iterations, from the run's metrics.csv
        logged = read_run_metrics(gym_runs[name])
        episodes = [int(float(r["episodes"])) for r in logged]
        returns = [float(r["episode_return"]) for r in logged]
        assert row["train_episodes"] == sum(episodes) > 0
        assert row["train_return"] == pytest.approx(sum(e * r for e, r in zip(episodes, returns)) / sum(episodes))
    assert by_task["Pendulum-v1"]["episode_length_mean"] == 200.0
    written = read_csv(out)
    assert [(r["condition"], r["eval_seed"]) for r in written] == [("Pendulum-v1", "10000"),
                                                                  ("InvertedPendulum-v5", "10001")]
    summary = out.with_name("eval_summary.csv").read_text()
    assert "Pendulum-v1: evaluation" in summary and "InvertedPendulum-v5: end of training" in summary
    assert "Pendulum-v1: sampled actions" in summary
    # sampling changes what the untrained pendulum policy earns: the two scores are not one
    assert by_task["Pendulum-v1"]["sampled_return"] != by_task["Pendulum-v1"]["return_mean"]


def test_a_damaged_training_log_is_refused_before_any_gym_evaluation(gym_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(gym_runs["pendulum"], run)
    text = (run / "metrics.csv").read_text()
    (run / "metrics.csv").write_text(text[: len(text) - 20])  # the last row cut mid-line
    out = tmp_path / "eval.csv"
    out.write_text("kept\n")
    with pytest.raises(ConfigError, match=r"metrics.csv' line 3 is cut short"):
        evaluate.main([str(run), "episodes=2", "progress=false", f"out={out}"])
    assert out.read_text() == "kept\n"


def test_final_training_return_weights_by_episodes_and_skips_iterations_without_any():
    rows = [{"episode_return": str(v), "episodes": str(n)} for v, n in ((5.0, 9), (10.0, 1), (float("nan"), 0),
                                                                       (40.0, 3))]
    assert evaluate.final_training_return(rows, iterations=3) == {"train_return": 32.5, "train_episodes": 4}
    assert evaluate.final_training_return(rows, iterations=100)["train_episodes"] == 13
    none = evaluate.final_training_return([{"episode_return": "nan", "episodes": "0"}])
    assert math.isnan(none["train_return"]) and none["train_episodes"] == 0


def test_a_gym_learning_curve_has_no_collision_rate_and_a_nan_return_is_still_refused(tmp_path):
    path = tmp_path / "eval_curve.csv"
    path.write_text(",".join(CURVE_COLUMNS) + "\n0,0,nominal,2,20000,-1200.5,3.0,nan\n")
    (row,) = read_eval_curve(tmp_path)
    assert row["return_mean"] == -1200.5 and math.isnan(row["collision_rate"])
    path.write_text(",".join(CURVE_COLUMNS) + "\n0,0,nominal,2,20000,nan,3.0,nan\n")
    with pytest.raises(ConfigError, match="line 2: return_mean 'nan' is not a finite number"):
        read_eval_curve(tmp_path)


def synthetic_gym_rows(root: Path, tasks=("Hopper-v5", "Pendulum-v1"), seeds=range(3)) -> list[dict]:
    """eval.csv rows of PPO and PPO+SRPO on ``tasks``, PPO+SRPO 100 higher on every score."""
    rng = random.Random(0)
    rows = []
    for seed in seeds:
        for task in tasks:
            short = task.split("-")[0].lower()
            for name, label, shift in (("ppo", "PPO", 0.0), ("srpo", SRPO, 100.0)):
                rows.append({"run": str(root / f"{name}-{short}-seed{seed}"), "method": label, "seed": seed,
                             "env": "gym", "frames": 4096, "condition": task,
                             "return_mean": 1000 + shift + rng.gauss(0, 30), "return_std": 5.0, "episodes": 8,
                             "eval_seed": 10_000 + seed, "sampled_return": 950 + shift + rng.gauss(0, 30),
                             "train_return": 900 + shift + rng.gauss(0, 30), "train_episodes": 20})
    return rows


def test_report_compares_the_methods_task_by_task_with_cleanrl_beside_ppo(tmp_path):
    rows = synthetic_gym_rows(tmp_path)
    evaluate.write_csv(tmp_path / "eval.csv", rows)
    written = write_study_report(tmp_path, reps=50, reference=SRPO)
    names = {path.name for path in written}
    assert {"stats_gym_Hopper-v5.csv", "stats_gym_Pendulum-v1.csv"} <= names
    report = (tmp_path / "report" / "report.md").read_text()
    # one comparison per task and score, all in one Holm family: 2 tasks x 3 scores
    assert "Holm–Bonferroni over all 6 comparisons" in report
    assert "## Hopper-v5 — gym:" in report and "## Pendulum-v1 — gym:" in report
    assert "| end-of-training return: CleanRL | — | 2383 ± 272 |" in report  # beside PPO only, Hopper only
    assert report.count(": CleanRL |") == 1
    assert "\n".join(cleanrl_benchmark_lines(rows)) in report
    for task in ("Hopper-v5", "Pendulum-v1"):
        stats = read_csv(tmp_path / "report" / f"stats_gym_{task}.csv")
        compared = [r for r in stats if r["reference"] and r["cell"] != "all"]
        assert [(r["method"], r["metric"]) for r in compared] == [("PPO", "return_mean"), ("PPO", "sampled_return"),
                                                                  ("PPO", "train_return")]
        assert all(r["family"] == "6" for r in compared)
        for r in compared:  # the difference is that of this task's runs alone
            ours = [x[r["metric"]] for x in rows if x["condition"] == task and x["method"] == SRPO]
            theirs = [x[r["metric"]] for x in rows if x["condition"] == task and x["method"] == "PPO"]
            assert float(r["difference"]) == pytest.approx(sum(ours) / 3 - sum(theirs) / 3)
        ppo_train = next(r for r in stats if r["method"] == "PPO" and r["metric"] == "train_return")
        assert ppo_train["paper_mean"] == (repr(CLEANRL_PPO_MUJOCO["Hopper"][0]) if task == "Hopper-v5" else "")


def test_report_names_a_missing_gym_score_by_task_method_and_seed(tmp_path):
    rows = synthetic_gym_rows(tmp_path)
    dropped = next(r for r in rows if r["condition"] == "Pendulum-v1" and r["method"] == "PPO" and r["seed"] == 2)
    dropped["train_return"] = ""
    evaluate.write_csv(tmp_path / "eval.csv", rows)
    with pytest.raises(ConfigError, match=r"table gym_Pendulum-v1 \(Pendulum-v1\) lacks PPO seed 2: "
                                          r"end-of-training return \(pass partial=true"):
        write_study_report(tmp_path, reps=20, reference=SRPO)


def test_report_names_a_trained_task_without_any_evaluation_row(tmp_path):
    evaluate.write_csv(tmp_path / "eval.csv", synthetic_gym_rows(tmp_path, tasks=("Hopper-v5",)))
    run = tmp_path / "ppo-walker2d-seed0"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"env": "gym", "method": "PPO", "seed": 0, "iterations": 0,
                                                  "config": {"env": {"gym": {"id": "Walker2d-v5"}}}}))
    with pytest.raises(ConfigError, match=r"table gym_Walker2d-v5 \(Walker2d-v5\) lacks PPO seed 0: no scores"):
        write_study_report(tmp_path, reps=20, reference=SRPO, run_dirs=[run])


def test_benchmark_table_gives_mean_and_std_over_runs_beside_cleanrl():
    rows = synthetic_gym_rows(Path("s"), tasks=("Walker2d-v5",), seeds=range(2))
    lines = cleanrl_benchmark_lines(rows)
    assert lines[0] == (f"| task | CleanRL PPO (v4, published) | PPO: end of training | PPO: sampled actions | "
                        f"PPO: evaluation | {SRPO}: end of training | {SRPO}: sampled actions | {SRPO}: evaluation |")
    cells = [cell.strip() for cell in lines[2].strip("|").split("|")]
    assert cells[:2] == ["Walker2d-v5", "2287.95 ± 571.78"]
    ppo_train = [r["train_return"] for r in rows if r["method"] == "PPO"]
    mean, std = sum(ppo_train) / 2, abs(ppo_train[0] - ppo_train[1]) / math.sqrt(2)
    assert cells[2] == f"{mean:.2f} ± {std:.2f} (2)"
    ppo_sampled = [r["sampled_return"] for r in rows if r["method"] == "PPO"]
    assert cells[3].startswith(f"{sum(ppo_sampled) / 2:.2f} ± ")


def test_a_study_evaluated_before_sampled_actions_were_scored_reports_without_them(tmp_path):
    rows = synthetic_gym_rows(tmp_path, tasks=("Hopper-v5",))
    for row in rows:
        del row["sampled_return"]
    evaluate.write_csv(tmp_path / "eval.csv", rows)
    write_study_report(tmp_path, reps=20, reference=SRPO)
    stats = read_csv(tmp_path / "report" / "stats_gym_Hopper-v5.csv")
    assert {r["metric"] for r in stats} - {""} == {"return_mean", "train_return"}
    assert "| — |" in cleanrl_benchmark_lines(rows)[2]


def test_mujoco_study_plans_ppo_and_srpo_on_each_task_at_1m_frames(tmp_path):
    mujoco = STUDIES["mujoco"]
    assert list(mujoco.methods) == [f"{m}-{t.split('-')[0].lower()}" for t in MUJOCO_TASKS for m in ("ppo", "srpo")]
    plans = plan_runs(mujoco, tmp_path, [0], list(mujoco.methods))
    assert len(plans) == 6 and all(plan.action == "train" for plan in plans)
    for plan in plans:
        task = next(t for t in MUJOCO_TASKS if plan.method.endswith(t.split("-")[0].lower()))
        assert {"env.name=gym", f"env.gym.id={task}", "collector.total_frames=1000000"} <= set(plan.argv)
    rows = [{"run": f"r/{p.method}-seed0", "method": "PPO" if p.method.startswith("ppo") else SRPO} for p in plans]
    assert mujoco.reference_label(rows) == SRPO  # PPO+SRPO against PPO, on each task
    assert "episodes=64" in mujoco.evaluation


def test_a_bad_gym_id_fails_the_study_in_one_line_before_a_run_directory(tmp_path):
    command = [sys.executable, str(ROOT / "recipes" / "study.py"), "mujoco", "env.gym.id=NoSuchEnv-v0",
               f"root={tmp_path / 'studies'}"]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert result.returncode == 1 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "env.gym.id" in lines[0] and "NoSuchEnv-v0" in lines[0], lines
    assert not (tmp_path / "studies").exists()


@pytest.mark.slow
def test_tiny_gym_study_trains_evaluates_and_reports_each_task(tmp_path, monkeypatch):
    tiny = Study("two gymnasium tasks, PPO and PPO+SRPO", env="gym",
                 methods=gym_methods(("Pendulum-v1", "InvertedPendulum-v5")), seeds=(0, 1), reference="srpo-pendulum")
    monkeypatch.setitem(STUDIES, "gym_tiny", tiny)
    rows = study.main(["gym_tiny", f"root={tmp_path}", "episodes=4", "report_reps=20", "collector.total_frames=800",
                       "collector.rollout_steps=200", "ppo.epochs=2", "ppo.minibatch_size=100", "eval.episodes=2",
                       "eval.curve_interval=400", "eval.curve_episodes=2", "env.gym.max_episode_steps=100"])
    root = tmp_path / "gym_tiny"
    assert len(rows) == 8
    for row in rows:
        method = Path(row["run"]).name.rpartition("-seed")[0]
        task = next(o.split("=", 1)[1] for o in tiny.methods[method].overrides if o.startswith("env.gym.id="))
        assert row["condition"] == task and row["eval_seed"] == 10_000 + row["seed"] and row["episodes"] == 4
        assert math.isfinite(row["train_return"]) and row["frames"] == 800
    assert {row["method"] for row in rows} == {"PPO", SRPO}
    report = (root / "report" / "report.md").read_text()
    assert "## Pendulum-v1 — gym:" in report and "## InvertedPendulum-v5 — gym:" in report
    assert "\n".join(cleanrl_benchmark_lines(rows)) in report
    assert f"{SRPO} vs PPO" in report
    for task in ("Pendulum-v1", "InvertedPendulum-v5"):
        stats = read_csv(root / "report" / f"stats_gym_{task}.csv")
        assert {r["seeds"] for r in stats if r["cell"] != "all"} == {"0 1"}
        assert (root / "report" / f"gym_{task}_sample_efficiency.png").is_file()
        assert (root / "report" / f"stats_curve_gym_{task}_nominal.csv").is_file()  # learning speed, per task
    # the training curves are each task's own runs
    assert "Runs: PPO+SRPO (lambda=1 sigma_J) 2, PPO 2." in report
    printed = subprocess.run([sys.executable, str(ROOT / "scripts" / "mujoco_benchmark_table.py"), str(root)],
                             capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert printed.returncode == 0 and printed.stdout.strip() == "\n".join(cleanrl_benchmark_lines(rows))
