"""The recipe registry is the one table of recipes; recipes do not import each other; eval does not import training."""
from __future__ import annotations

import ast
import subprocess
import sys

import pytest
from omegaconf import OmegaConf
from recipe_helpers import ROOT

from torchrl_srpo.training.config import load_config
from torchrl_srpo.training.registry import RECIPES, RECIPES_DIR, method_label
from torchrl_srpo.studies.definitions import METHODS


def imported_modules(path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_every_recipe_has_its_script_defaults_and_label(name):
    recipe = RECIPES[name]
    assert recipe.script_path.is_file() and recipe.defaults.is_file()
    assert OmegaConf.load(recipe.defaults).recipe == name  # the YAML names its recipe
    cfg = load_config(recipe.schema, recipe.defaults)
    assert method_label(cfg).startswith(recipe.algorithm)


def test_study_methods_use_registered_recipes():
    assert {spec.recipe for spec in METHODS.values()} <= set(RECIPES)


def test_recipes_do_not_import_each_other():
    """No recipe imports another: the study trains each recipe as its own process and scores the runs
    with the library behind ``recipes/evaluate.py`` (:mod:`torchrl_srpo.studies.evaluation`)."""
    scripts = {path.stem for path in RECIPES_DIR.glob("*.py")}
    imports = {path.stem: imported_modules(path) & scripts for path in RECIPES_DIR.glob("*.py")}
    assert imports == {name: set() for name in scripts}


@pytest.mark.slow
def test_eval_does_not_import_training():
    for path in (ROOT / "torchrl_srpo" / "eval").glob("*.py"):
        assert not any(m.startswith("torchrl_srpo.training") for m in imported_modules(path)), path.name
    code = "import sys, torchrl_srpo.eval; print(any(m.startswith('torchrl_srpo.training') for m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.strip() == "False", result.stderr


@pytest.mark.slow
def test_baseline_commands_run_their_recipe():
    result = subprocess.run([sys.executable, str(RECIPES_DIR / "ppo.py"), "print_config=true", "seed=4"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "recipe: ppo\n" in result.stdout and "seed: 4" in result.stdout and "enabled: false" in result.stdout


@pytest.mark.parametrize("recipe, expected", [
    ("ppo_srpo", {"collector.total_frames": 150_000, "ppo.init_log_std": -1.5, "srpo.lam": 10.0,
                  "srpo.lam_units": "sigma"}),  # SRPO's strength on highway: its own file
    ("ppo", {"collector.total_frames": 150_000, "ppo.init_log_std": -1.5, "srpo.enabled": False,
             "srpo.lam": 1.0}),  # not the ppo_srpo recipe's highway file
    ("sac", {"collector.total_frames": 60_000}),
    ("rarl", {"collector.total_frames": 150_000, "ppo.minibatch_size": 256, "rarl.disturbance_scale": 0.2}),
])
def test_highway_runs_take_the_tasks_defaults_and_the_command_line_wins(recipe, expected, capsys):
    from omegaconf import OmegaConf

    from torchrl_srpo.training.experiment import Experiment

    def printed(*argv):
        capsys.readouterr()
        assert Experiment.from_command_line([f"recipe={recipe}", *argv, "print_config=true"], recipe=recipe) is None
        return OmegaConf.create(capsys.readouterr().out)

    highway = printed("env.name=highway")
    assert highway.env.highway.reward.normalize is True and highway.env.num_envs == 64
    for key, value in expected.items():
        assert OmegaConf.select(highway, key) == value, key
    acc = printed()
    assert acc.env.name == "acc" and acc.collector.total_frames != expected["collector.total_frames"]
    assert (acc.srpo.lam, acc.srpo.lam_units) == (1.0, "reward")  # ACC's: the paper's lambda
    assert printed("env.name=highway", "collector.total_frames=5000").collector.total_frames == 5000
