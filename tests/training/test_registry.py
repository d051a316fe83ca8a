"""The recipe registry is the one table of recipes; recipes do not import each other; eval does not import training."""
from __future__ import annotations

import ast
import importlib
import importlib.util
import subprocess
import sys

import pytest
from omegaconf import OmegaConf
from recipe_helpers import ROOT

RECIPES_DIR = ROOT / "torchrl_srpo" / "recipes"

from torchrl_srpo.training.config import load_config
from torchrl_srpo.training.registry import RECIPES, method_label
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
def test_every_recipe_has_its_module_defaults_and_label(name):
    recipe = RECIPES[name]
    assert importlib.util.find_spec(recipe.module_name) is not None and recipe.defaults.is_file()
    assert callable(importlib.import_module(recipe.module_name).main)
    assert OmegaConf.load(recipe.defaults).recipe == name  # the YAML names its recipe
    cfg = load_config(recipe.schema, recipe.defaults)
    assert method_label(cfg).startswith(recipe.algorithm)


def test_study_methods_use_registered_recipes():
    assert {spec.recipe for spec in METHODS.values()} <= set(RECIPES)


def test_recipes_do_not_import_each_other():
    """No recipe module imports another, but for a baseline command that runs the module the registry
    names for it (``ppo`` -> ``ppo_srpo``): the study trains each recipe as its own process and scores
    the runs with the library behind ``recipes/evaluate.py`` (:mod:`torchrl_srpo.studies.evaluation`)."""
    modules = {path.stem for path in RECIPES_DIR.glob("*.py") if path.stem != "__init__"}
    assert modules >= {recipe.module for recipe in RECIPES.values()}

    def recipes_imported(path):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(alias.name.rpartition(".")[2] for alias in node.names
                             if alias.name.startswith("torchrl_srpo.recipes."))
            elif isinstance(node, ast.ImportFrom) and node.module == "torchrl_srpo.recipes":
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl_srpo.recipes."):
                names.add(node.module.rpartition(".")[2])
        return names & modules

    imports = {name: recipes_imported(RECIPES_DIR / f"{name}.py") for name in modules}
    allowed = {name: {RECIPES[name].module} - {name} if name in RECIPES else set() for name in modules}
    assert imports == allowed


@pytest.mark.slow
def test_eval_does_not_import_training():
    for path in (ROOT / "torchrl_srpo" / "eval").glob("*.py"):
        assert not any(m.startswith("torchrl_srpo.training") for m in imported_modules(path)), path.name
    code = "import sys, torchrl_srpo.eval; print(any(m.startswith('torchrl_srpo.training') for m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.strip() == "False", result.stderr


@pytest.mark.slow
@pytest.mark.parametrize("form", ["shim", "module"])
def test_baseline_commands_run_their_recipe(form):
    command = [str(ROOT / "recipes" / "ppo.py")] if form == "shim" else ["-m", "torchrl_srpo.recipes.ppo"]
    result = subprocess.run([sys.executable, *command, "print_config=true", "seed=4"], cwd=ROOT,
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
