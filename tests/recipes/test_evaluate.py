"""recipes/evaluate.py and torchrl_srpo.training.checkpoints: loading runs, the ACC / highway tables, errors."""
from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from recipe_helpers import ROOT, TINY_COMMON

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo.studies import evaluation as evaluate
from torchrl_srpo.eval.acc import ACCTestSuite
from torchrl_srpo.modules.encoders import make_observation_encoder
from torchrl_srpo.training import builders
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config, to_dataclass
from torchrl_srpo.training.run import RunDirectory, encode_checkpoint, read_checkpoint

TINY = TINY_COMMON + [
    "ppo.minibatch_size=100",
    "ppo.epochs=1",
    "eval.oracle_episodes=0",
    "collector.total_frames=200",
]
DEFAULT_SRPO = "PPO+SRPO"  # the recipe's ACC default: the paper's lambda, the plain label
FAST = ["episodes=4", "oracle_episodes=2", "oracle_iterations=3", "progress=false"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two PPO+SRPO seeds and one PPO run, trained for one tiny iteration each."""
    root = tmp_path_factory.mktemp("runs")
    ppo_srpo.main(TINY + [f"run.root={root}", "run.name=srpo0", "seed=0"])
    ppo_srpo.main(TINY + [f"run.root={root}", "run.name=srpo1", "seed=1"])
    ppo_srpo.main(TINY + [f"run.root={root}", "run.name=ppo0", "seed=0", "recipe=ppo"])
    return {name: root / name for name in ("srpo0", "srpo1", "ppo0")}


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_load_run_rebuilds_the_trained_actor(runs):
    run = load_run(runs["srpo0"])
    assert run.method == DEFAULT_SRPO and run.seed == 0 and run.env_name == "acc"
    assert run.state.frames == 200
    # The recipe's own final evaluation (same scenarios: seed 10_000 + seed) is reproduced exactly.
    summary = json.loads((runs["srpo0"] / "summary.json").read_text())
    suite = ACCTestSuite(to_dataclass(run.cfg.env.acc), episodes=4, seed=10_000, oracle_episodes=0)
    assert suite.score(run.actor)["nominal"]["return_mean"] == pytest.approx(summary["final_eval"]["return_mean"])
    assert load_run(runs["ppo0"]).method == "PPO"


def test_acc_table_one_column_per_method(runs, tmp_path, capsys):
    out = tmp_path / "eval.csv"
    rows = evaluate.main([str(runs["srpo0"]), str(runs["srpo1"]), str(runs["ppo0"]), *FAST, f"out={out}"])
    assert len(rows) == 3 * 7  # 3 runs x (4 noise levels + 3 OOD envs)
    saved = read_csv(out)
    assert {r["condition"] for r in saved} == {
        "noise_var_0", "noise_var_1", "noise_var_2", "noise_var_4",
        "env1_low_friction", "env2_low_perception", "env3_high_friction",
    }
    assert {"return_mean", "return_std", "oracle_mean", "normalized", "oracle_ratio"} <= set(saved[0])
    # noise_var_0 is the nominal task: its normalised score is defined and matches its definition.
    nominal = next(r for r in rows if r["condition"] == "noise_var_0" and r["run"] == str(runs["ppo0"]))
    random = nominal["oracle_random_mean"]
    expected = (nominal["oracle_policy_mean"] - random) / (nominal["oracle_mean"] - random)
    assert nominal["normalized"] == pytest.approx(expected)
    assert nominal["oracle_ratio"] == pytest.approx(nominal["oracle_mean"] / nominal["oracle_policy_mean"])
    printed = capsys.readouterr().out
    assert f"{DEFAULT_SRPO} (2 runs)" in printed and "fraction of the oracle's return" in printed
    summary = (tmp_path / "eval_summary.csv").read_text()
    assert f"{DEFAULT_SRPO} (2 runs)" in summary and "noise_var_4" in summary
    # Mean over the two seeds, in the table.
    srpo = [r for r in rows if r["method"] == DEFAULT_SRPO and r["condition"] == "noise_var_4"]
    mean = sum(r["return_mean"] for r in srpo) / 2
    assert f"{mean:.2f} ±" in printed


def test_condition_subset_and_no_oracle(runs, tmp_path):
    rows = evaluate.main([str(runs["ppo0"]), "conditions=ood", "oracle_episodes=0", "episodes=2", "progress=false",
                          f"out={tmp_path / 'ood.csv'}"])
    assert [r["condition"] for r in rows] == ["env1_low_friction", "env2_low_perception", "env3_high_friction"]
    assert "normalized" not in rows[0]


def test_without_out_the_rows_go_beside_the_runs(runs, tmp_path, monkeypatch, capsys):
    for name in ("srpo0", "ppo0"):
        shutil.copytree(runs[name], tmp_path / "runs" / name)
    monkeypatch.chdir(tmp_path)
    fast = ["conditions=ood", "oracle_episodes=0", "episodes=2", "progress=false"]
    evaluate.main(["runs/srpo0", *fast])
    assert (tmp_path / "runs" / "srpo0" / "eval.csv").is_file()
    assert (tmp_path / "runs" / "srpo0" / "eval_summary.csv").is_file()
    evaluate.main(["runs/srpo0", "runs/ppo0", *fast])
    assert {row["method"] for row in read_csv(tmp_path / "runs" / "eval.csv")} == {"PPO+SRPO", "PPO"}
    assert not (tmp_path / "eval.csv").exists()  # not in whatever folder the command ran from
    printed = capsys.readouterr().out
    assert "evaluation scenarios: seed 10000 + the run seed, 2 episodes per ACC condition, no oracle\n" in printed
    assert "highway" not in printed.split("evaluation scenarios:")[1].splitlines()[0]


def untrained_highway_run(path: Path, seed: int = 3) -> Path:
    """A highway run directory holding an untrained actor (2 s episodes)."""
    cfg = load_config(PPOTrainConfig, CONFIGS_DIR / "ppo_srpo.yaml",
                      ["env.name=highway", "env.num_envs=1", "env.highway.duration=2", f"seed={seed}"])
    env = builders.make_env(cfg.env, seed=seed, num_envs=1)
    actor, _ = builders.make_ppo_actor_critic(env, cfg.ppo, encoder=make_observation_encoder(cfg.env))
    env.close()
    run = RunDirectory.create(path)
    run.save_config(cfg)
    run.save_checkpoint({"state": {"actor": actor.state_dict()}, "run_state": {"iteration": 0, "frames": 0}})
    run.close()
    return path


def test_highway_run_gets_table_one_metrics(tmp_path, capsys):
    run = untrained_highway_run(tmp_path / "highway-run")
    rows = evaluate.main([str(run), "highway_episodes=1", "progress=false", f"out={tmp_path / 'hw.csv'}"])
    assert [r["condition"] for r in rows] == ["nominal", "adversarial"]
    for metric in ("velocity_violation", "time_headway_violation", "impulsivity", "distance_violation"):
        assert rows[0][f"{metric}_mean"] >= 0
    printed = capsys.readouterr().out
    assert "impulsivity (adversarial)" in printed
    # the header names what a highway evaluation scores, not the ACC settings it does not use
    assert ("evaluation scenarios: seed 10000 + the run seed, 1 highway-env episodes per test env, "
            "4 planner episodes\n") in printed
    assert "ACC" not in printed and "oracle" not in printed
    # the planner reference: the same 4 scenarios per env for the planner, the random policy and the run
    assert "fraction of the planner's" in printed and "normalised score (adversarial)" in printed
    assert "IDM (lane keeping) (nominal)" in printed
    for row in rows:
        planner, random, ours = row["planner_mean"], row["planner_random_mean"], row["planner_policy_mean"]
        assert planner > random  # 2 s episodes: the planner survives them, random driving does not
        assert math.isfinite(row["planner_idm_mean"]) and row["planner_idm_mean"] != random
        assert row["normalized"] == pytest.approx((ours - random) / (planner - random))
    quiet = evaluate.main([str(run), "highway_episodes=1", "planner_episodes=0", "progress=false",
                           f"out={tmp_path / 'hw0.csv'}"])
    assert "planner_mean" not in quiet[0]


def test_an_interrupted_highway_evaluation_continues_from_its_progress_file(tmp_path, monkeypatch):
    runs = [str(untrained_highway_run(tmp_path / f"run{seed}", seed)) for seed in (3, 4)]
    options = ["highway_episodes=1", "planner_episodes=0", "progress=false", f"out={tmp_path / 'hw.csv'}"]
    first = evaluate.main(runs + options)
    progress = tmp_path / "hw_progress.jsonl"
    assert len(progress.read_text().splitlines()) == 4  # 2 runs x (nominal, adversarial)

    import torchrl_srpo.eval.highway as highway_eval

    calls = []
    real = highway_eval.evaluate_highway
    monkeypatch.setattr(highway_eval, "evaluate_highway", lambda *a, **k: calls.append(k) or real(*a, **k))
    assert evaluate.main(runs + options) == first and calls == []  # nothing evaluated twice
    lines = progress.read_text().splitlines()
    progress.write_text("\n".join(lines[:3]) + "\n" + lines[3][: len(lines[3]) // 2])  # a kill cut the last line
    assert evaluate.main(runs + options) == first and len(calls) == 1
    # other settings are other jobs: nothing is taken from the file for them
    evaluate.main(runs + options + ["seed=7"])
    assert len(calls) == 5


def test_planner_only_rescores_the_planner_columns_and_keeps_the_rest(tmp_path, monkeypatch):
    run = str(untrained_highway_run(tmp_path / "run3"))
    out = tmp_path / "hw.csv"
    scored = evaluate.main([run, "highway_episodes=1", "planner_episodes=2", "progress=false", f"out={out}"])
    other = {"run": "elsewhere/ppo-seed9", "method": "PPO", "seed": 9, "env": "highway", "condition": "nominal",
             "return_mean": 1.5}
    with open(out, "a", newline="") as handle:  # a row of another run: kept as it is
        csv.writer(handle).writerow([other.get(key, "") for key in read_csv(out)[0]])
    stale = read_csv(out)
    for row in stale[:2]:
        row.update(planner_mean="-1.0", normalized="0.5")
    evaluate.write_csv(out, stale)

    import torchrl_srpo.eval.highway as highway_eval

    monkeypatch.setattr(highway_eval, "evaluate_highway", lambda *a, **k: pytest.fail("highway-env evaluated again"))
    rows = evaluate.main([run, "planner_only=true", "planner_episodes=2", "progress=false", f"out={out}"])
    assert len(rows) == 3 and rows[2]["run"] == "elsewhere/ppo-seed9" and rows[2]["return_mean"] == 1.5
    for before, after in zip(scored, rows[:2]):
        assert after["planner_mean"] == pytest.approx(before["planner_mean"]) != -1.0
        assert after["normalized"] == pytest.approx(before["normalized"])
        assert after["return_mean"] == pytest.approx(before["return_mean"])  # highway-env's columns untouched
    assert read_csv(out)[2]["run"] == "elsewhere/ppo-seed9"

    with pytest.raises(ConfigError, match="0 nominal rows of run 'run4'"):
        evaluate.main([str(untrained_highway_run(tmp_path / "run4", 4)), "planner_only=true", f"out={out}"])
    with pytest.raises(ConfigError, match="'out' = '.*none.csv': no such file"):
        evaluate.main([run, "planner_only=true", f"out={tmp_path / 'none.csv'}"])


@pytest.mark.slow
def test_highway_workers_give_the_rows_of_one_process(tmp_path):
    runs = [str(untrained_highway_run(tmp_path / f"run{seed}", seed)) for seed in (3, 4)]
    options = ["highway_episodes=2", "planner_episodes=0", "progress=false"]
    serial = evaluate.main(runs + options + [f"out={tmp_path / 'one.csv'}"])
    parallel = evaluate.main(runs + options + ["workers=2", f"out={tmp_path / 'two.csv'}"])
    assert parallel == serial


def test_errors_name_the_file_before_any_work(runs, tmp_path):
    out = tmp_path / "never.csv"
    no_checkpoint = tmp_path / "no-checkpoint"
    no_checkpoint.mkdir()
    shutil.copy(runs["ppo0"] / "config.yaml", no_checkpoint / "config.yaml")
    with pytest.raises(ConfigError, match="no-checkpoint.*has no checkpoint.pt"):
        evaluate.main([str(runs["ppo0"]), str(no_checkpoint), f"out={out}"])
    with pytest.raises(ConfigError, match="does not exist"):
        evaluate.main([str(tmp_path / "nowhere"), f"out={out}"])
    with pytest.raises(ConfigError, match="no config.yaml"):
        evaluate.main([str(tmp_path), f"out={out}"])

    unknown = tmp_path / "unknown-recipe"
    shutil.copytree(runs["ppo0"], unknown)
    text = (unknown / "config.yaml").read_text().replace("recipe: ppo", "recipe: dqn")
    (unknown / "config.yaml").write_text(text)
    with pytest.raises(ConfigError, match="recipe 'dqn' is unknown"):
        evaluate.main([str(unknown), f"out={out}"])

    no_actor = tmp_path / "no-actor"
    shutil.copytree(runs["ppo0"], no_actor)
    checkpoint = read_checkpoint(no_actor / "checkpoint.pt")
    del checkpoint["state"]["actor"]
    (no_actor / "checkpoint.pt").write_bytes(encode_checkpoint(checkpoint))
    with pytest.raises(ConfigError, match="no actor weights"):
        evaluate.main([str(no_actor), f"out={out}"])

    with pytest.raises(ConfigError, match="option 'episode' is unknown"):
        evaluate.main([str(runs["ppo0"]), "episode=3"])
    with pytest.raises(ConfigError, match="option 'episodes'.*integer"):
        evaluate.main([str(runs["ppo0"]), "episodes=many"])
    with pytest.raises(ConfigError, match="no run directory"):
        evaluate.main(["episodes=3"])
    assert not out.exists()


def test_sac_and_rarl_runs_are_rebuilt_by_their_builders(tmp_path):
    from torchrl_srpo.recipes import rarl
    from torchrl_srpo.recipes import sac_srpo

    sac_srpo.main(["env.num_envs=4", "env.acc.horizon=50", "sac.batch_size=64", "sac.utd_ratio=0.05",
                   "sac.warmup_frames=100", "sac.hidden_sizes=[32,32]", "eval.episodes=2", "eval.oracle_episodes=0",
                   "run.progress=false", "collector.total_frames=200", f"run.root={tmp_path}", "run.name=sac"])
    rarl.main(["env.num_envs=4", "env.acc.horizon=50", "ppo.minibatch_size=100", "ppo.epochs=1",
               "ppo.hidden_sizes=[32,32]", "eval.episodes=2", "eval.oracle_episodes=0", "run.progress=false",
               "collector.total_frames=400", f"run.root={tmp_path}", "run.name=rarl"])
    rows = evaluate.main([str(tmp_path / "sac"), str(tmp_path / "rarl"), "conditions=noise", "episodes=2",
                          "oracle_episodes=0", "progress=false", f"out={tmp_path / 'eval.csv'}"])
    assert {r["method"] for r in rows} == {"SAC+SRPO", "RARL"}
    assert len(rows) == 2 * 4


def test_highway_out_of_distribution_conditions_are_evaluated_on_their_own_configs(tmp_path, monkeypatch, capsys):
    from torchrl_srpo.eval.highway import HIGHWAY_CONDITION_SETS, HIGHWAY_CONDITIONS
    import torchrl_srpo.eval.highway as highway_eval

    run = str(untrained_highway_run(tmp_path / "run3"))
    options = ["highway_episodes=1", "planner_episodes=0", "progress=false", f"out={tmp_path / 'hw.csv'}"]
    calls = []
    real = highway_eval.evaluate_highway
    monkeypatch.setattr(highway_eval, "evaluate_highway", lambda *a, **k: calls.append((a, k)) or real(*a, **k))
    rows = evaluate.main([run, *options, "highway_conditions=all"])
    assert [r["condition"] for r in rows] == list(HIGHWAY_CONDITION_SETS["all"])
    for (args, kwargs), name in zip(calls, HIGHWAY_CONDITION_SETS["all"]):
        assert kwargs["adversarial"] == HIGHWAY_CONDITIONS[name].adversarial, name
        for key, value in HIGHWAY_CONDITIONS[name].changes.items():  # the condition's settings reach the env
            holder = args[1].adversary if key.startswith("adversary.") else args[1]
            assert getattr(holder, key.split(".")[-1]) == value, (name, key)
    assert args[1].duration == 2  # on top of the run's own task
    printed = capsys.readouterr().out
    assert "out-of-distribution test envs" in printed and "crash_rate (three_lanes)" in printed
    calls.clear()  # the paper's two envs keep their keys: a "test" evaluation reuses what was saved
    again = evaluate.main([run, *options, "highway_conditions=test"])
    assert calls == [] and [r["condition"] for r in again] == ["nominal", "adversarial"]
    with pytest.raises(ConfigError, match="option 'highway_conditions' = 'most'"):
        evaluate.main([run, *options, "highway_conditions=most"])


@pytest.mark.slow
def test_command_line_error_is_one_line(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "recipes" / "evaluate.py"), str(tmp_path / "missing")],
                            capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert result.returncode != 0
    assert result.stderr.strip().startswith("error: run directory") and "Traceback" not in result.stderr


@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_prints_the_usage_instead_of_reading_a_run_directory(flag, capsys):
    from torchrl_srpo.recipes import evaluate as evaluate_recipe, study, study_report
    from torchrl_srpo.training.run import run_cli

    # torchrl_srpo.recipes.evaluate: its main lives in the library, its usage in the recipe module
    for script, usage in ((evaluate_recipe, evaluate_recipe.__doc__), (study, None), (study_report, None),
                          (ppo_srpo, None)):
        with pytest.raises(SystemExit) as stopped:
            run_cli(script.main, argv=[flag], usage=usage)
        assert stopped.value.code == 0
        assert capsys.readouterr().out.strip() == script.__doc__.strip()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["evaluate", "ppo"])
@pytest.mark.parametrize("form", ["shim", "module"])
def test_help_on_the_command_line(name, form):
    """``python recipes/<name>.py --help`` and ``python -m torchrl_srpo.recipes.<name> --help`` print the
    recipe module's usage (ppo's own, not that of the module it runs)."""
    command = [str(ROOT / "recipes" / f"{name}.py")] if form == "shim" else ["-m", f"torchrl_srpo.recipes.{name}"]
    result = subprocess.run([sys.executable, *command, "--help"], capture_output=True, text=True, timeout=300,
                            cwd=ROOT)
    assert result.returncode == 0 and result.stderr == ""
    doc = (ROOT / "torchrl_srpo" / "recipes" / f"{name}.py").read_text().split('"""')[1]
    assert result.stdout.strip() == doc.strip()


def test_each_run_seed_is_judged_on_its_own_scenario_draw_and_the_oracle_on_the_scored_episodes(runs, tmp_path):
    out = tmp_path / "eval.csv"
    rows = evaluate.main([str(runs["srpo0"]), str(runs["srpo1"]), str(runs["ppo0"]), "conditions=ood", "episodes=3",
                          "oracle_iterations=2", "progress=false", f"out={out}"])
    friction = [r for r in rows if r["condition"] == "env1_low_friction"]
    assert sorted((r["method"], r["seed"], r["eval_seed"]) for r in friction) == [
        ("PPO", 0, 10000), ("PPO+SRPO", 0, 10000), ("PPO+SRPO", 1, 10001)]  # one draw per seed, shared by its methods
    oracle = {r["seed"]: r["oracle_mean"] for r in friction}
    assert oracle[0] != oracle[1]  # each draw has its own oracle
    shared = evaluate.main([str(runs["srpo0"]), str(runs["srpo1"]), "conditions=ood", "episodes=3", "oracle_episodes=0",
                            "acc_scenarios=shared", "progress=false", f"out={tmp_path / 'shared.csv'}"])
    assert {r["eval_seed"] for r in shared} == {10000}
    assert all(r["oracle_episodes"] == 3 for r in rows)  # oracle_episodes (64) is capped at the 3 scored ones
    assert all(r["oracle_policy_mean"] == pytest.approx(r["return_mean"]) for r in rows)  # the same episodes
    written = read_csv(out)
    assert {int(r["eval_seed"]) for r in written} == {10000, 10001}


def test_the_batched_judge_scores_every_run_and_highway_env_the_subset(tmp_path, capsys):
    runs = [str(untrained_highway_run(tmp_path / f"run{seed}", seed)) for seed in (3, 4)]
    out = tmp_path / "eval.csv"
    rows = evaluate.main([*runs, "highway_judge=batched", "batched_episodes=8", "highway_env_seeds=1",
                          "highway_episodes=1", "planner_episodes=2", "progress=false", f"out={out}"])
    judged = {(Path(r["run"]).name, r["condition"], r["judge"]): r for r in rows}
    assert set(judged) == {(f"run{s}", c, j) for s in (3, 4) for c in ("nominal", "adversarial") for j in ("batched",)} | {
        ("run3", c, "highway_env") for c in ("nominal", "adversarial")}  # the lowest seed of the one method
    for (name, _, judge), row in judged.items():
        assert row["eval_seed"] == 10_000 + int(name[-1])
        assert row["episodes"] == (8 if judge == "batched" else 1)
        assert ("planner_mean" in row) == (judge == "batched")  # beside the rows the tables use
    written = evaluate.read_rows(out)
    assert {r["judge"] for r in written} == {"batched", "highway_env"}
    printed = capsys.readouterr().out
    assert "8 batched-env episodes per test env (highway-env: 1 episodes on the first 1 seeds" in printed
    assert "the two judges on the same runs" in printed
    # a rerun takes every judgement from the progress file: nothing is stepped again
    import torchrl_srpo.eval.highway as highway_eval

    calls = []
    real = highway_eval.evaluate_highway
    try:
        highway_eval.evaluate_highway = lambda *a, **k: calls.append(k) or real(*a, **k)
        again = evaluate.main([*runs, "highway_judge=batched", "batched_episodes=8", "highway_env_seeds=1",
                               "highway_episodes=1", "planner_episodes=0", "progress=false", f"out={out}"])
    finally:
        highway_eval.evaluate_highway = real
    assert not calls
    assert [r["return_mean"] for r in again] == [r["return_mean"] for r in rows]


def planner_draws(monkeypatch) -> list[tuple[int, bool]]:
    """Records ``(seed, adversarial)`` of every scenario draw the planner scores make."""
    import torchrl_srpo.envs.highway.planner as planner

    draws, real = [], planner.sample_highway_scenarios
    monkeypatch.setattr(planner, "sample_highway_scenarios",
                        lambda config, episodes, *, adversarial, seed: draws.append((seed, adversarial))
                        or real(config, episodes, adversarial=adversarial, seed=seed))
    return draws


def test_the_planner_scores_each_run_on_its_own_draw_solved_once_per_seed(tmp_path, monkeypatch):
    runs = [str(untrained_highway_run(tmp_path / name, seed)) for name, seed in (("a-seed3", 3), ("b-seed3", 3),
                                                                                 ("a-seed4", 4))]
    draws = planner_draws(monkeypatch)
    rows = evaluate.main([*runs, "highway_episodes=1", "planner_episodes=1", "progress=false",
                          f"out={tmp_path / 'hw.csv'}"])
    # one planner solve per (seed, env), the two runs of seed 3 sharing theirs
    assert sorted(draws) == [(10003, False), (10003, True), (10004, False), (10004, True)]
    by = {(Path(r["run"]).name, r["condition"]): r for r in rows}
    assert {name: by[name, "nominal"]["eval_seed"] for name in ("a-seed3", "b-seed3", "a-seed4")} == {
        "a-seed3": 10003, "b-seed3": 10003, "a-seed4": 10004}
    assert not any(evaluate.PLANNER_SEED in row for row in rows)  # the planner's seed is the row's eval_seed
    references = lambda row: (row["planner_mean"], row["planner_random_mean"], row["planner_idm_mean"])  # noqa: E731
    for condition in ("nominal", "adversarial"):
        assert references(by["a-seed3", condition]) == references(by["b-seed3", condition])
        assert references(by["a-seed3", condition]) != references(by["a-seed4", condition])


def test_planner_only_draws_from_each_run_seed_and_names_another_seed_in_the_row(tmp_path, monkeypatch):
    run = str(untrained_highway_run(tmp_path / "run3"))
    out = tmp_path / "hw.csv"
    scored = evaluate.main([run, "highway_episodes=1", "planner_episodes=1", "progress=false", f"out={out}"])
    draws = planner_draws(monkeypatch)
    rescored = evaluate.main([run, "planner_only=true", "planner_episodes=1", "progress=false", f"out={out}"])
    assert sorted(draws) == [(10003, False), (10003, True)]
    assert [r["planner_mean"] for r in rescored] == pytest.approx([r["planner_mean"] for r in scored])
    assert evaluate.PLANNER_SEED not in read_csv(out)[0]  # the planner's seed is the rows' eval_seed
    # rows written before each seed had its own draw carry no eval_seed: the planner's seed goes in planner_seed
    legacy = read_csv(out)
    for row in legacy:
        del row["eval_seed"]
    evaluate.write_csv(out, legacy)
    evaluate.main([run, "planner_only=true", "planner_episodes=1", "progress=false", f"out={out}"])
    assert [row[evaluate.PLANNER_SEED] for row in read_csv(out)] == ["10003", "10003"]
    assert [float(r["planner_mean"]) for r in read_csv(out)] == pytest.approx([r["planner_mean"] for r in scored])
    # judged on the planner's seed again: the column goes
    again = read_csv(out)
    for row in again:
        row["eval_seed"] = "10003"
        del row[evaluate.PLANNER_SEED]
    evaluate.write_csv(out, again)
    rows = evaluate.main([run, "planner_only=true", "planner_episodes=1", "progress=false", f"out={out}"])
    assert all(evaluate.PLANNER_SEED not in row for row in rows)


def test_drawn_acc_episodes_are_the_run_seeds_own_scenarios(runs, tmp_path, monkeypatch):
    import torchrl_srpo.envs.acc.oracle as oracle

    seeds, real = [], oracle.sample_scenarios
    monkeypatch.setattr(oracle, "sample_scenarios", lambda config, episodes, seed: seeds.append(seed)
                        or real(config, episodes, seed=seed))
    loaded = [load_run(runs[name]) for name in ("srpo0", "srpo1", "ppo0")]
    for draw, expected in (("per_seed", [10000, 10001]), ("shared", [10000])):
        seeds.clear()
        _, options = evaluate.parse_arguments(["x", "conditions=ood", "episodes=2", "render_episodes=1",
                                               "oracle_iterations=2", "progress=false", f"acc_scenarios={draw}"])
        drawn = evaluate.render_runs(loaded, options, out_dir=tmp_path / draw, conditions=["env1_low_friction"])
        assert len(drawn) == 3
        assert sorted(seeds) == expected  # the scenarios each run was scored on; one draw per seed, shared by PPO


@pytest.mark.parametrize("value", ["0", "-2"])
def test_num_threads_below_one_is_refused_in_one_line(value):
    with pytest.raises(ConfigError, match=f"^option 'num_threads' = {value}: must be >= 1$"):
        evaluate.parse_arguments(["runs/a", f"num_threads={value}"])


def test_num_threads_is_applied_while_evaluating_and_put_back(runs, tmp_path, monkeypatch):
    import torch

    seen, real = [], evaluate.load_run
    monkeypatch.setattr(evaluate, "load_run", lambda path: seen.append(torch.get_num_threads()) or real(path))
    options = [str(runs["ppo0"]), "conditions=noise", "episodes=1", "oracle_episodes=0", "progress=false",
               f"out={tmp_path / 'eval.csv'}"]
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        evaluate.main(options)  # default: one thread
        assert seen == [1] and torch.get_num_threads() == 2
        evaluate.main(options + ["num_threads=3"])
        assert seen == [1, 3] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_num_threads_is_each_highway_worker_process_count(tmp_path, monkeypatch):
    import concurrent.futures

    import torch

    seen = []

    class InProcessPool:  # stands for the worker processes: runs the initializer as each of them would
        def __init__(self, workers, mp_context=None, initializer=None, initargs=()):
            initializer(*initargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, *args):
            seen.append(torch.get_num_threads())
            future = concurrent.futures.Future()
            future.set_result(fn(*args))
            return future

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", InProcessPool)
    runs = [str(untrained_highway_run(tmp_path / f"run{seed}", seed)) for seed in (3, 4)]
    rows = evaluate.main(runs + ["highway_episodes=1", "planner_episodes=0", "progress=false", "workers=2",
                                 "num_threads=2", f"out={tmp_path / 'hw.csv'}"])
    assert seen == [2] * 4 and len(rows) == 4  # one job per (run, env) on highway-env
