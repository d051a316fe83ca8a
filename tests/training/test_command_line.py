"""What a newcomer's command line gets told: a list key given a number, a rounded-up budget,
``srpo.*`` keys on a recipe that trains without SRPO, and how many highway episodes are evaluated."""
from __future__ import annotations

import pytest
from recipe_helpers import TINY_COMMON

from torchrl_srpo.recipes import ppo, ppo_srpo, rarl, sac
from torchrl_srpo.studies.definitions import STUDIES, methods_without_srpo, plan_runs
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, SACTrainConfig, load_config
from torchrl_srpo.training.experiment import Experiment


@pytest.mark.parametrize("schema, key, value, expected", [
    (PPOTrainConfig, "ppo.hidden_sizes", "64", "ppo.hidden_sizes=[64,64]"),
    (SACTrainConfig, "sac.hidden_sizes", "256", "sac.hidden_sizes=[256,256]"),
])
def test_a_number_for_a_list_key_says_what_to_write(schema, key, value, expected):
    with pytest.raises(ConfigError) as raised:
        load_config(schema, overrides=[f"{key}={value}"])
    message = str(raised.value)
    assert message == f"config key '{key}' (command line): {value} is not a list; write a list, e.g. {expected} (no spaces)"
    assert "AnyNode" not in message and "\n" not in message
    assert list(load_config(schema, overrides=[expected]).get(key.split(".")[0]).hidden_sizes) == [int(value)] * 2


def test_a_budget_rounded_up_is_stated_once_at_the_start(tmp_path, capsys):
    # 4 envs x 50 steps = 200 frames a batch: 300 frames round up to 2 batches
    ppo_srpo.main([*TINY_COMMON, "collector.total_frames=300", "eval.oracle_episodes=0", f"run.root={tmp_path}",
                   "run.name=rounded"])
    out = capsys.readouterr().out.splitlines()
    notes = [line for line in out if "rounds up" in line]
    assert notes == ["collector.total_frames=300 rounds up to 400 frames: 2 batches of 4 envs x 50 steps"]
    assert out.index(notes[0]) == 0  # before anything else the run prints
    ppo_srpo.main([*TINY_COMMON, "collector.total_frames=400", "eval.oracle_episodes=0", f"run.root={tmp_path}",
                   "run.name=exact"])
    assert "rounds up" not in capsys.readouterr().out  # a budget of whole batches: nothing to say


@pytest.mark.parametrize("main, argv, match", [
    (ppo.main, ["srpo.lam=2"], r"^config key 'srpo.lam' \(command line\): recipe 'ppo' trains without SRPO "
                               r"\(srpo.enabled=false\), so it would change nothing; drop it, or train recipe=ppo_srpo$"),
    (sac.main, ["srpo.probe_episodes=4"], r"recipe 'sac' trains without SRPO .*or train recipe=sac_srpo$"),
    (rarl.main, ["srpo.lam=2", "srpo.proxy=advantage"],
     r"^config keys \['srpo.lam', 'srpo.proxy'\] \(command line\): recipe 'rarl' trains without SRPO .*"
     r"drop them, or pass srpo.enabled=true$"),
    (ppo_srpo.main, ["srpo.enabled=false", "srpo.lam=2"], r"recipe 'ppo_srpo' trains without SRPO .*srpo.enabled=true$"),
])
def test_srpo_keys_on_a_run_without_srpo_are_refused_before_its_run_directory(tmp_path, main, argv, match):
    with pytest.raises(ConfigError, match=match):
        main([*argv, f"run.root={tmp_path}", "run.name=refused"])
    assert not (tmp_path / "refused").exists()


def test_srpo_keys_are_taken_where_srpo_is_on(capsys):
    for recipe, argv in (("ppo", ["recipe=ppo", "srpo.enabled=true", "srpo.lam=2"]),
                         ("rarl", ["srpo.enabled=true", "srpo.lam=2"])):
        assert Experiment.from_command_line([*argv, "print_config=true"], recipe=recipe) is None
        assert "lam: 2.0" in capsys.readouterr().out


def test_a_study_gives_srpo_keys_to_its_srpo_methods_only(tmp_path):
    study = STUDIES["acc"]
    assert methods_without_srpo(study, list(study.methods)) == ["ppo", "sac", "rarl"]
    plans = plan_runs(study, tmp_path, [0], list(study.methods), ["srpo.lam=2", "seed=1"])
    given = {plan.method: [a for a in plan.overrides if a.startswith("srpo.lam")] for plan in plans}
    assert given == {"srpo": ["srpo.lam=2"], "traj_shaping": ["srpo.lam=2"], "ppo": [], "sac": [], "rarl": [],
                     # its own setting first, the command line's after it (and so over it)
                     "srpo_annealed": ["srpo.lam=10", "srpo.lam_units=sigma", "srpo.lam_schedule=linear", "srpo.lam=2"]}
    assert all("seed=1" in plan.overrides for plan in plans)  # the other keys go to every method


def test_highway_eval_episodes_are_episodes(monkeypatch):
    from torchrl_srpo.eval import highway
    from torchrl_srpo.training import reporting

    asked = []
    monkeypatch.setattr(highway, "evaluate_highway",
                        lambda actor, cfg, episodes, adversarial, seed: asked.append((adversarial, episodes)) or {})
    cfg = load_config(PPOTrainConfig, overrides=["env.name=highway", "eval.episodes=3"], check_device=False)
    reporting.evaluate_policy(None, cfg)
    assert asked == [(False, 3), (True, 3)]  # not 3 // 16


def test_the_highway_defaults_evaluate_a_few_episodes(capsys):
    for recipe in ("ppo_srpo", "sac_srpo", "rarl"):
        assert Experiment.from_command_line(["env.name=highway", "print_config=true"], recipe=recipe) is None
        cfg = capsys.readouterr().out
        assert "eval:\n  episodes: 4\n" in cfg, recipe
