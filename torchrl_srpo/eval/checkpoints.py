"""Loading a trained policy back from a run directory (``config.yaml`` + ``checkpoint.pt``).

The actor is rebuilt by the builder of the recipe that trained it (the saved config's
``recipe`` field), from the saved config, and its weights are loaded from the checkpoint's
``state``. Every problem (missing folder or file, unknown recipe, a checkpoint without the
actor's weights) raises :class:`~torchrl_srpo.training.config.ConfigError` naming the file,
so a batch evaluation can check all its run directories before any long work.

=============  ====================  ===========================================
recipe         config schema         actor (state name in the checkpoint)
=============  ====================  ===========================================
``ppo``        ``PPOTrainConfig``    ``make_ppo_actor_critic`` (``"actor"``)
``ppo_srpo``   ``PPOTrainConfig``    ``make_ppo_actor_critic`` (``"actor"``)
``rarl``       ``RARLTrainConfig``   ``make_ppo_actor_critic``: the protagonist (``"actor"``)
``sac``        ``SACTrainConfig``    ``make_sac_actor_critic`` (``"actor"``)
``sac_srpo``   ``SACTrainConfig``    ``make_sac_actor_critic`` (``"actor"``)
=============  ====================  ===========================================
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from omegaconf import OmegaConf
from torch import nn

from torchrl_srpo.training import builders
from torchrl_srpo.training.config import (
    ConfigError,
    PPOTrainConfig,
    RARLTrainConfig,
    SACTrainConfig,
    load_config,
)
from torchrl_srpo.training.reporting import method_label

__all__ = ["LoadedRun", "RECIPES", "load_run", "method_label"]

CONFIG_FILE = "config.yaml"
CHECKPOINT_FILE = "checkpoint.pt"


def _ppo_actor(env: Any, cfg: Any) -> nn.Module:
    return builders.make_ppo_actor_critic(env, cfg.ppo, "cpu")[0]


def _sac_actor(env: Any, cfg: Any) -> nn.Module:
    make = getattr(builders, "make_sac_actor_critic", None)
    if make is None:
        raise ConfigError(
            f"recipe '{cfg.recipe}': torchrl_srpo.training.builders has no SAC builder "
            "(make_sac_actor_critic), so SAC checkpoints cannot be rebuilt"
        )
    return make(env, cfg.sac, "cpu")[0]


@dataclass(frozen=True)
class RecipeSpec:
    """How to rebuild one recipe's actor: its config schema, builder and checkpoint state names."""

    schema: type
    build_actor: Callable[[Any, Any], nn.Module]
    state_names: tuple[str, ...] = ("actor",)


RECIPES: dict[str, RecipeSpec] = {
    "ppo": RecipeSpec(PPOTrainConfig, _ppo_actor),
    "ppo_srpo": RecipeSpec(PPOTrainConfig, _ppo_actor),
    "rarl": RecipeSpec(RARLTrainConfig, _ppo_actor, ("actor", "protagonist")),
    "sac": RecipeSpec(SACTrainConfig, _sac_actor),
    "sac_srpo": RecipeSpec(SACTrainConfig, _sac_actor),
}
"""Recipe name (the ``recipe`` field of ``config.yaml``) -> how to rebuild its actor."""


@dataclass
class LoadedRun:
    """A trained policy and what it was trained with.

    Attributes:
        path: the run directory.
        cfg: its resolved config (typed by the recipe's schema).
        actor: the policy, weights loaded, in eval mode, on the CPU.
        method: :func:`method_label` of the config.
        progress: the checkpoint's progress counters (``iteration``, ``frames``, ...).
    """

    path: Path
    cfg: Any
    actor: nn.Module
    method: str
    progress: dict

    @property
    def seed(self) -> int:
        return int(self.cfg.seed)

    @property
    def env_name(self) -> str:
        return str(self.cfg.env.name)


def read_run_config(run_dir: str | Path) -> Any:
    """The saved config of a run directory, typed by its recipe's schema.

    Raises:
        ConfigError: no such folder, no ``config.yaml``, no or an unknown ``recipe`` field.
    """
    path = Path(run_dir)
    if not path.is_dir():
        raise ConfigError(f"run directory '{path}' does not exist")
    config_path = path / CONFIG_FILE
    if not config_path.is_file():
        raise ConfigError(f"'{path}' is not a run directory: no {CONFIG_FILE}")
    try:
        recipe = OmegaConf.load(config_path).get("recipe")
    except Exception as err:  # YAML syntax
        raise ConfigError(f"config file '{config_path}' cannot be parsed: {err}") from None
    if recipe not in RECIPES:
        raise ConfigError(
            f"config file '{config_path}': recipe {recipe!r} is unknown; known recipes: {sorted(RECIPES)}"
        )
    return load_config(RECIPES[recipe].schema, config_path)


def load_run(run_dir: str | Path) -> LoadedRun:
    """Rebuilds the actor of a run directory and loads its latest checkpoint.

    Args:
        run_dir: a folder written by a recipe (``config.yaml`` and ``checkpoint.pt``).

    Returns:
        The :class:`LoadedRun`.

    Raises:
        ConfigError: naming the folder or file at fault (see :func:`read_run_config`; also a
            missing or unreadable ``checkpoint.pt``, or one without the actor's weights).

    Examples:
        >>> load_run("runs/does-not-exist")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: run directory 'runs/does-not-exist' does not exist
    """
    path = Path(run_dir)
    cfg = read_run_config(path)
    spec = RECIPES[cfg.recipe]
    checkpoint_path = path / CHECKPOINT_FILE
    if not checkpoint_path.is_file():
        raise ConfigError(f"run directory '{path}' has no {CHECKPOINT_FILE} (was the run stopped before its first save?)")
    try:
        checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ConfigError(f"checkpoint '{checkpoint_path}' cannot be read: {err}") from None
    states = checkpoint.get("state", {}) if isinstance(checkpoint, dict) else {}
    name = next((n for n in spec.state_names if n in states), None)
    if name is None:
        raise ConfigError(
            f"checkpoint '{checkpoint_path}' (recipe '{cfg.recipe}') holds no actor weights: expected one of "
            f"{list(spec.state_names)} under 'state', found {sorted(states)}"
        )
    env = builders.make_env(cfg.env, seed=0, device="cpu", num_envs=1)
    try:
        actor = spec.build_actor(env, cfg)
    finally:
        env.close()
    try:
        actor.load_state_dict(states[name])
    except RuntimeError as err:
        raise ConfigError(
            f"checkpoint '{checkpoint_path}': the '{name}' weights do not fit the actor built from "
            f"'{path / CONFIG_FILE}': {str(err).splitlines()[0]}"
        ) from None
    actor.eval()
    return LoadedRun(path, cfg, actor, method_label(cfg), dict(checkpoint.get("progress", {})))
