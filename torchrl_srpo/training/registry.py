"""The recipe registry: every recipe once, read by training, checkpoints, evaluation, studies and reports.

A recipe is a named training setup: its config schema, its YAML defaults
(``torchrl_srpo/training/configs/<name>.yaml``), the module under :mod:`torchrl_srpo.recipes` that
trains it, the base algorithm it is reported as, and how its policy is rebuilt from a run
directory. Adding a recipe touches :data:`RECIPES`, its config dataclass and its YAML file (and a
module, for a new algorithm)::

    python recipes/ppo_srpo.py                # recipe ppo_srpo (= python -m torchrl_srpo.recipes.ppo_srpo)
    python recipes/ppo_srpo.py recipe=ppo     # recipe ppo: same module, torchrl_srpo/training/configs/ppo.yaml
    python recipes/ppo.py                     # the same, as its own command

The registry names modules, not files: a study starts a recipe as ``python -m <module>``, which
an installed package runs as well as a checkout, and nothing below :mod:`torchrl_srpo.recipes`
imports one.

=============  ====================  ===============  =========  =====================================
recipe         config schema         module           algorithm  actor (state name in the checkpoint)
=============  ====================  ===============  =========  =====================================
``ppo_srpo``   ``PPOTrainConfig``    ``ppo_srpo``     PPO        ``make_ppo_actor_critic`` (``actor``)
``ppo``        ``PPOTrainConfig``    ``ppo_srpo``     PPO        ``make_ppo_actor_critic`` (``actor``)
``sac_srpo``   ``SACTrainConfig``    ``sac_srpo``     SAC        ``make_sac_actor_critic`` (``actor``)
``sac``        ``SACTrainConfig``    ``sac_srpo``     SAC        ``make_sac_actor_critic`` (``actor``)
``rarl``       ``RARLTrainConfig``   ``rarl``         RARL       the protagonist (``actor``)
=============  ====================  ===============  =========  =====================================
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from omegaconf import OmegaConf
from torch import nn

from torchrl_srpo.training import builders
from torchrl_srpo.training.config import (
    ConfigError,
    PPOTrainConfig,
    RARLTrainConfig,
    SACTrainConfig,
    SRPOConfig,
    load_config,
)

__all__ = ["CONFIGS_DIR", "RECIPES", "RECIPES_PACKAGE", "Recipe", "get_recipe", "method_label", "read_run_config"]

RECIPES_PACKAGE = "torchrl_srpo.recipes"
"""The package of the recipe modules (``python -m torchrl_srpo.recipes.<module>``)."""

CONFIGS_DIR = Path(__file__).resolve().with_name("configs")
"""The recipes' YAML defaults, shipped inside the package (``torchrl_srpo/training/configs/``)."""


def _ppo_actor(env: Any, cfg: Any) -> nn.Module:
    return builders.make_ppo_actor_critic(env, cfg.ppo, "cpu", encoder=builders.make_encoder(cfg.env, env))[0]


def _sac_actor(env: Any, cfg: Any) -> nn.Module:
    return builders.make_sac_actor_critic(env, cfg.sac, "cpu",
                                          encoder=builders.make_encoder(cfg.env, env, running_statistics=False))[0]


@dataclass(frozen=True)
class Recipe:
    """One recipe (see the module docstring).

    Attributes:
        name: the ``recipe`` value of its configs.
        schema: its config dataclass.
        module: the module under :data:`RECIPES_PACKAGE` that trains it (``"ppo_srpo"``).
        algorithm: the base algorithm, as the paper names it (``method_label`` adds ``+SRPO``).
        build_actor: ``(env, cfg) -> actor``: the policy network, for loading a checkpoint.
        actor_state: the actor's name in a checkpoint's ``state``.
    """

    name: str
    schema: type
    module: str
    algorithm: str
    build_actor: Callable[[Any, Any], nn.Module]
    actor_state: str = "actor"

    @property
    def defaults(self) -> Path:
        """Its YAML defaults, ``torchrl_srpo/training/configs/<name>.yaml``."""
        return CONFIGS_DIR / f"{self.name}.yaml"

    def defaults_files(self, env_name: str) -> list[Path]:
        """Its YAML defaults for task ``env_name``, each overriding the one before: the recipe's
        file, the task's file for its algorithm where there is one
        (``torchrl_srpo/training/configs/<env>/<algorithm>.yaml``, e.g. highway's budget and reward
        convention), then the task's file for the recipe itself where there is one
        (``torchrl_srpo/training/configs/<env>/<recipe>.yaml``, e.g. SRPO's strength on that task)."""
        task_dir = CONFIGS_DIR / str(env_name)
        files = [task_dir / f"{self.algorithm.lower()}.yaml", task_dir / f"{self.name}.yaml"]
        return [self.defaults, *dict.fromkeys(path for path in files if path.is_file())]

    @property
    def module_name(self) -> str:
        """The module's full name, ``torchrl_srpo.recipes.<module>``."""
        return f"{RECIPES_PACKAGE}.{self.module}"

    @property
    def command(self) -> str:
        """The command that runs it, wherever the package is installed: ``python -m <module_name>``."""
        return f"python -m {self.module_name}"

    def argv(self, python: str) -> list[str]:
        """The argument vector that trains it in a process of its own with interpreter ``python``
        (``recipe=<name>`` first, so that a shared module trains this recipe)."""
        return [python, "-m", self.module_name, f"recipe={self.name}"]


RECIPES: dict[str, Recipe] = {
    recipe.name: recipe
    for recipe in (
        Recipe("ppo_srpo", PPOTrainConfig, "ppo_srpo", "PPO", _ppo_actor),
        Recipe("ppo", PPOTrainConfig, "ppo_srpo", "PPO", _ppo_actor),
        Recipe("sac_srpo", SACTrainConfig, "sac_srpo", "SAC", _sac_actor),
        Recipe("sac", SACTrainConfig, "sac_srpo", "SAC", _sac_actor),
        Recipe("rarl", RARLTrainConfig, "rarl", "RARL", _ppo_actor),
    )
}
"""Recipe name -> :class:`Recipe`."""


def get_recipe(name: Any, where: str = "recipe") -> Recipe:
    """The registered recipe ``name``.

    Raises:
        ConfigError: an unknown name, naming ``where`` it came from and the known recipes.

    Examples:
        >>> get_recipe("ppo").command
        'python -m torchrl_srpo.recipes.ppo_srpo'
        >>> get_recipe("dqn")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: recipe 'dqn' is unknown; known recipes: ['ppo', 'ppo_srpo', 'rarl', 'sac', 'sac_srpo']
    """
    if name not in RECIPES:
        raise ConfigError(f"{where} {name!r} is unknown; known recipes: {sorted(RECIPES)}")
    return RECIPES[name]


def method_label(cfg: Any) -> str:
    """The method a run's config trains, as the paper names it (e.g. ``"PPO+SRPO"``, ``"PPO"``).

    The trajectory-level shaping ablation (``srpo.credit=uniform``) is labelled
    ``"<base>+traj. shaping"``. A non-default ``lambda``, its units or the rank proxy are named
    in brackets, so that the settings of a sensitivity study stay apart. ``run.label``, when
    set, is the label.

    Examples:
        >>> from torchrl_srpo.training.config import PPOTrainConfig, load_config
        >>> method_label(load_config(PPOTrainConfig, overrides=["srpo.credit=uniform"]))
        'PPO+traj. shaping'
        >>> method_label(load_config(PPOTrainConfig, overrides=["srpo.lam=0.1", "srpo.lam_units=sigma"]))
        'PPO+SRPO (lambda=0.1 sigma_J)'
        >>> method_label(load_config(PPOTrainConfig, overrides=["srpo.lam=10", "srpo.lam_units=sigma",
        ...                                                     "srpo.lam_schedule=linear"]))
        'PPO+SRPO (lambda=10 sigma_J, linear decay)'
        >>> method_label(load_config(PPOTrainConfig, overrides=["run.label=PPO (400k frames)"]))
        'PPO (400k frames)'
    """
    run = cfg.get("run") if hasattr(cfg, "get") else None
    if run is not None and run.get("label"):
        return str(run.label)
    recipe = str(cfg.recipe)
    base = RECIPES[recipe].algorithm if recipe in RECIPES else recipe
    srpo = cfg.get("srpo") if hasattr(cfg, "get") else None
    if srpo is None or not srpo.enabled:
        return base
    label = f"{base}+traj. shaping" if srpo.credit == "uniform" else f"{base}+SRPO"
    default = SRPOConfig()
    settings = []
    if (srpo.lam, srpo.lam_units) != (default.lam, default.lam_units):
        settings.append(f"lambda={srpo.lam:g}" + (" sigma_J" if srpo.lam_units == "sigma" else ""))
    if srpo.get("lam_schedule", default.lam_schedule) != default.lam_schedule:
        settings.append(f"{srpo.lam_schedule} decay")
    if srpo.proxy != default.proxy:
        settings.append(f"proxy={srpo.proxy}")
    return f"{label} ({', '.join(settings)})" if settings else label


def read_run_config(run_dir: str | Path) -> Any:
    """The saved config of a run directory, typed by its recipe's schema.

    Raises:
        ConfigError: no such folder, no ``config.yaml``, no or an unknown ``recipe`` field.
    """
    from torchrl_srpo.training.run import RunFiles

    path = Path(run_dir)
    if not path.is_dir():
        raise ConfigError(f"run directory '{path}' does not exist")
    config_path = path / RunFiles.CONFIG
    if not config_path.is_file():
        raise ConfigError(f"'{path}' is not a run directory: no {RunFiles.CONFIG}")
    try:
        recipe = OmegaConf.load(config_path).get("recipe")
    except Exception as err:  # YAML syntax
        raise ConfigError(f"config file '{config_path}' cannot be parsed: {err}") from None
    spec = get_recipe(recipe, where=f"config file '{config_path}': recipe")
    return load_config(spec.schema, config_path, check_device=False)

