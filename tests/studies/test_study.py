"""recipes/study.py: every method and seed trained, skipped when done, resumed, then evaluated."""
from __future__ import annotations

import csv
import json

import pytest

from torchrl_srpo.recipes import study
from torchrl_srpo.training.config import ConfigError

TINY = [
    "seeds=0",
    "methods=srpo,ppo",
    "episodes=4",
    "oracle_episodes=2",
    "env.num_envs=4",
    "env.acc.horizon=50",
    "collector.total_frames=400",
    "eval.episodes=4",
    "eval.oracle_episodes=0",
    "report_reps=20",
]


@pytest.mark.slow
def test_tiny_acc_study_trains_skips_and_resumes(tmp_path, capsys):
    argv = ["acc", f"root={tmp_path}", *TINY]
    rows = study.main(argv)
    root = tmp_path / "acc"
    assert {row["method"] for row in rows} == {"PPO+SRPO", "PPO"}  # the recipe's ACC default
    assert len({row["condition"] for row in rows}) == 7  # noise 0/1/2/4 + three OOD settings
    for name in ("eval.csv", "eval_summary.csv", "study.json", "report/report.md",
                 "report/stats_acc_noise.csv", "report/sample_efficiency.png"):
        assert (root / name).is_file(), name
    report = (root / "report" / "report.md").read_text()
    # the reference is the study's srpo method, under its runs' own label
    assert "PPO+SRPO vs PPO" in report and f"python recipes/study.py acc root={tmp_path}" in report
    # one figure per method, the same evaluation episode (nominal task), side by side in episodes/
    assert sorted(p.name for p in (root / "episodes").iterdir()) == [
        "ppo-seed0-acc-noise_var_0-episode0.png", "srpo-seed0-acc-noise_var_0-episode0.png"]
    summary = json.loads((root / "srpo-seed0" / "summary.json").read_text())

    # done runs are skipped; a run without summary resumes from its checkpoint and finishes
    (root / "ppo-seed0" / "summary.json").unlink()
    capsys.readouterr()
    study.main(argv)
    out = capsys.readouterr().out
    assert "srpo-seed0 (skip)" in out and "ppo-seed0 (resume)" in out
    assert json.loads((root / "srpo-seed0" / "summary.json").read_text()) == summary
    assert (root / "ppo-seed0" / "summary.json").is_file()
    assert len(json.loads((root / "study.json").read_text())["invocations"]) == 2  # each command recorded

    # a larger budget reaches every run, the finished ones included
    more = [a.replace("collector.total_frames=400", "collector.total_frames=800") for a in argv]
    capsys.readouterr()
    study.main(more)
    out = capsys.readouterr().out
    assert "srpo-seed0 (resume)" in out and "ppo-seed0 (resume)" in out
    for run in ("srpo-seed0", "ppo-seed0"):
        assert json.loads((root / run / "summary.json").read_text())["frames"] >= 800
    assert list((root / "srpo-seed0").glob("summary_at_iteration_*.json"))  # the earlier end, kept aside
    capsys.readouterr()
    study.main(more)
    assert "srpo-seed0 (skip)" in capsys.readouterr().out

    # an invocation naming fewer methods adds to eval.csv: the earlier run is evaluated with it
    study.main([a.replace("methods=srpo,ppo", "methods=ppo") for a in more])
    assert "1 earlier finished run(s) srpo-seed0" in capsys.readouterr().out
    with open(root / "eval.csv") as handle:
        assert {row["method"] for row in csv.DictReader(handle)} == {"PPO+SRPO", "PPO"}

    # a change to what was trained is refused before anything is written, naming the run and the key
    changed = [a.replace("env.num_envs=4", "env.num_envs=8") for a in more]
    files = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    with pytest.raises(ConfigError, match=r"env.num_envs=8 \(trained with 4\).*srpo-seed0.*another root="):
        study.main(changed)
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()} == files


@pytest.mark.parametrize("argv, match", [
    (["carla"], "one study"),
    (["acc", "methods=srpo,dqn"], "dqn"),
    (["acc", "seeds=a"], "option 'seeds' = 'a': a comma list of integers"),
    (["acc", "budget=3"], "option 'budget' is unknown"),
    (["acc", "srpo.lamda=2"], "srpo.lamda"),
    (["acc", "render_episodes=-1"], "option 'render_episodes' = -1"),
    (["highway", "video_format=avi"], "option 'video_format' = 'avi'"),
    (["acc", "report_reps=0"], "option 'report_reps' = 0"),
    (["acc", "report_reps=x"], "option 'report_reps' = 'x': must be an integer"),
    (["acc", "episodes=1.5"], "option 'episodes' = '1.5': must be an integer"),
    (["highway", "highway_env_seeds=-1"], "option 'highway_env_seeds' = -1"),
    (["highway", "batched_episodes=x"], "option 'batched_episodes' = 'x': must be an integer"),
])
def test_study_errors_before_training(tmp_path, argv, match):
    with pytest.raises(ConfigError, match=match):
        study.main([*argv, f"root={tmp_path}"])
    assert not any(tmp_path.rglob("checkpoint.pt"))


def test_sensitivity_study_plans_distinct_settings_with_distinct_labels(tmp_path):
    from torchrl_srpo.training.config import load_config
    from torchrl_srpo.training.registry import RECIPES, method_label
    from torchrl_srpo.studies.definitions import STUDIES, plan_runs

    grid = STUDIES["acc_sensitivity"]
    plans = plan_runs(grid, tmp_path, [0, 1], list(grid.methods))
    assert len(plans) == 2 * len(grid.methods) == 20 and [p.seed for p in plans[:10]] == [0] * 10
    acc_srpo = next(p for p in plan_runs(STUDIES["acc"], tmp_path / "acc", [0], ["srpo"]))
    acc_budget = load_config(RECIPES["ppo_srpo"].schema, RECIPES["ppo_srpo"].defaults, acc_srpo.argv).collector.total_frames
    labels = set()
    for plan in plans[:10]:
        recipe = RECIPES[grid.methods[plan.method].recipe]
        cfg = load_config(recipe.schema, recipe.defaults, plan.argv)
        assert cfg.collector.total_frames == acc_budget == 300_000  # the ACC study's budget
        labels.add(method_label(cfg))
    assert len(labels) == 10 and "PPO+SRPO (lambda=10 sigma_J)" in labels and "PPO+SRPO (proxy=advantage)" in labels
    assert "PPO+SRPO (lambda=10 sigma_J, linear decay)" in labels
    with pytest.raises(ConfigError, match="study 'acc' has"):
        study.parse_arguments(["acc", "methods=srpo-advantage"])


def test_the_root_hint_is_given_only_for_a_change_to_what_a_run_was_trained_with(tmp_path):
    from omegaconf import OmegaConf

    from torchrl_srpo.training.config import load_config
    from torchrl_srpo.training.registry import RECIPES
    from torchrl_srpo.studies.definitions import STUDIES, plan_runs

    acc = STUDIES["acc"]
    run = tmp_path / "ppo-seed0"  # an existing run of the study, with a checkpoint: it is resumed
    run.mkdir()
    recipe = RECIPES[acc.methods["ppo"].recipe]
    overrides = [*acc.methods["ppo"].overrides, *acc.overrides]
    OmegaConf.save(load_config(recipe.schema, recipe.defaults, ["env.name=acc", "seed=0", *overrides]),
                   run / "config.yaml")
    (run / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(ConfigError) as bad_value:
        plan_runs(acc, tmp_path, [0], ["ppo"], ["ppo.lr=-1"])
    assert str(bad_value.value) == "config key 'ppo.lr' = -1.0: must be > 0"  # no hint: another root would not help
    with pytest.raises(ConfigError, match=r"ppo.lr=0.1 \(trained with 0.0003\).*pass another root= to train them"):
        plan_runs(acc, tmp_path, [0], ["ppo"], ["ppo.lr=0.1"])


def test_the_reference_is_a_method_of_the_study_and_its_label_is_read_from_the_rows():
    from torchrl_srpo.studies.definitions import METHODS, STUDIES, Study

    rows = [{"run": "studies/acc/ppo-seed0", "method": "PPO"},
            {"run": "studies/acc/srpo-seed0", "method": "PPO+SRPO (lambda=10 sigma_J)"},
            {"run": "studies/acc/srpo-lam10sigma-seed0", "method": "other"}]
    assert STUDIES["acc"].reference_label(rows) == "PPO+SRPO (lambda=10 sigma_J)"
    assert STUDIES["acc_sensitivity"].reference_label(rows) == "PPO"
    assert STUDIES["acc"].reference_label(rows[:1]) is None  # not evaluated: the report's default
    with pytest.raises(ValueError, match="Study.reference = 'dqn': not one of its methods"):
        Study("x", env="acc", methods=dict(METHODS), reference="dqn")


def test_finished_runs_are_the_studys_folders_with_a_summary_in_plan_order(tmp_path):
    from torchrl_srpo.studies.definitions import STUDIES, finished_runs

    for name in ("ppo-seed1", "srpo-seed1", "srpo-seed0", "ppo-seed0", "dqn-seed0", "ppo-seedx", "sac-seed2"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text("{}")
    (tmp_path / "rarl-seed0").mkdir()  # interrupted: no summary
    assert [p.name for p in finished_runs(STUDIES["acc"], tmp_path)] == [
        "srpo-seed0", "ppo-seed0", "srpo-seed1", "ppo-seed1", "sac-seed2"]
