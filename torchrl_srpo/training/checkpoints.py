"""Loading a trained policy back from a run directory (``config.yaml`` + ``checkpoint.pt``).

The actor is rebuilt by the builder of the recipe that trained it (the saved config's
``recipe`` field, looked up in :data:`~torchrl_srpo.training.registry.RECIPES`), from the saved
config, and its weights are loaded from the checkpoint's ``state``. Every problem (missing
folder or file, unknown recipe, a damaged checkpoint, one without the actor's weights) raises
:class:`~torchrl_srpo.training.config.ConfigError` naming the file, so a batch evaluation can
check all its run directories before any long work.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from omegaconf import OmegaConf
from torch import nn

from torchrl_srpo.training import builders
from torchrl_srpo.training.config import ConfigError, to_container, without_removed_keys
from torchrl_srpo.training.registry import RECIPES, Recipe, method_label, read_run_config
from torchrl_srpo.training.run import RunFiles, read_checkpoint
from torchrl_srpo.training.state import RunState

__all__ = ["LoadedRun", "config_changes", "load_run", "read_run_config", "trained_config"]


@dataclass
class LoadedRun:
    """A trained policy and what it was trained with.

    Attributes:
        path: the run directory.
        cfg: its resolved config (typed by the recipe's schema).
        actor: the policy, weights loaded, in eval mode, on the CPU.
        method: :func:`~torchrl_srpo.training.registry.method_label` of the config.
        state: the checkpoint's :class:`~torchrl_srpo.training.state.RunState`.
    """

    path: Path
    cfg: Any
    actor: nn.Module
    method: str
    state: RunState

    @property
    def seed(self) -> int:
        return int(self.cfg.seed)

    @property
    def env_name(self) -> str:
        return str(self.cfg.env.name)


def trained_config(checkpoint: Mapping[str, Any], spec: Recipe) -> Any | None:
    """The config a checkpoint was trained with, typed by its recipe's schema (``None``: it holds none).

    A key added to the package since gets its default, as the saved ``config.yaml`` does
    when it is loaded; keys removed since are dropped. This is the config a resume trusts:
    ``config.yaml`` is a copy a user may edit.
    """
    trained = checkpoint.get("config")
    if trained is None:
        return None
    cfg = OmegaConf.merge(OmegaConf.structured(spec.schema), without_removed_keys(OmegaConf.create(trained)))
    OmegaConf.set_struct(cfg, True)
    return cfg


def config_changes(saved: Any, requested: Any) -> dict[str, list]:
    """``{key: [saved value, requested value]}`` for every leaf that differs between two configs
    (``resume`` and ``print_config`` aside).

    Examples:
        >>> from torchrl_srpo.training.config import PPOTrainConfig, load_config
        >>> config_changes(load_config(PPOTrainConfig), load_config(PPOTrainConfig, overrides=["seed=5"]))
        {'seed': [0, 5]}
    """
    old, new = _flatten(to_container(saved)), _flatten(to_container(requested))
    return {key: [old.get(key), new.get(key)] for key in sorted(set(old) | set(new))
            if old.get(key) != new.get(key) and key not in IGNORED_KEYS}


IGNORED_KEYS = ("resume", "print_config")
"""Keys of a config that say how a command was run, not what was trained."""


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in node.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def load_run(run_dir: str | Path) -> LoadedRun:
    """Rebuilds the actor of a run directory and loads its latest checkpoint.

    A damaged ``checkpoint.pt`` is refused (no silent fall-back to an older policy: a resume
    of the run does that, and says so).

    Args:
        run_dir: a folder written by a recipe (``config.yaml`` and ``checkpoint.pt``).

    Returns:
        The :class:`LoadedRun`.

    Raises:
        ConfigError: naming the folder or file at fault (see :func:`read_run_config`; also a
            missing, damaged or unreadable ``checkpoint.pt``, or one without the actor's weights).

    Examples:
        >>> load_run("runs/does-not-exist")
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: run directory 'runs/does-not-exist' does not exist
    """
    path = Path(run_dir)
    saved = read_run_config(path)
    spec = RECIPES[saved.recipe]
    checkpoint_path = path / RunFiles.CHECKPOINT
    if not checkpoint_path.is_file():
        raise ConfigError(
            f"run directory '{path}' has no {RunFiles.CHECKPOINT} (was the run stopped before its first save?)")
    checkpoint = read_checkpoint(checkpoint_path)
    cfg = trained_config(checkpoint, spec)
    if cfg is None:  # a checkpoint written before checkpoints carried their config
        cfg = saved
    else:
        changed = sorted(config_changes(cfg, saved))
        if changed:
            print(f"warning: '{path / RunFiles.CONFIG}' differs from the config its checkpoint was trained with at "
                  f"{changed}; the checkpoint's is used")
    states = checkpoint["state"]
    if spec.actor_state not in states:
        raise ConfigError(
            f"checkpoint '{checkpoint_path}' (recipe '{cfg.recipe}') holds no actor weights: expected "
            f"'{spec.actor_state}' under 'state', found {sorted(states)}"
        )
    env = builders.make_env(cfg.env, seed=0, device="cpu", num_envs=1)
    try:
        actor = spec.build_actor(env, cfg)
    finally:
        env.close()
    try:
        actor.load_state_dict(states[spec.actor_state])
    except RuntimeError as err:
        raise ConfigError(
            f"checkpoint '{checkpoint_path}': the '{spec.actor_state}' weights do not fit the actor built from "
            f"'{path / RunFiles.CONFIG}': {str(err).splitlines()[0]}"
        ) from None
    actor.eval()
    return LoadedRun(path, cfg, actor, method_label(cfg), RunState.from_checkpoint(checkpoint))
