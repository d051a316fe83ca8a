"""Any registered gymnasium task as a TorchRL env: ``env.name=gym env.gym.id=<id>``.

The task runs through TorchRL's :class:`~torchrl.envs.GymEnv`, ``num_envs`` copies side by side
in a :class:`~torchrl.envs.SerialEnv` (or a :class:`~torchrl.envs.ParallelEnv` of worker
processes with ``parallel=True``), its observation cast to float32 (MuJoCo's are float64). The
task must have a flat ``Box`` observation and a bounded ``Box`` action (the continuous-control
actors of the recipes). Observation normalisation lives in the networks
(:class:`~torchrl_srpo.modules.encoders.RunningObservationNorm`), not here, so the evaluation
envs are the plain task.
"""
from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass
from typing import Iterator, Optional

import torch
from torchrl.envs import Compose, DoubleToFloat, EnvBase, GymEnv, ParallelEnv, SerialEnv, Transform, TransformedEnv

__all__ = ["ClipAction", "GymTaskConfig", "check_gym_task", "close_env", "gym_episode_steps", "make_gym_env", "torch_threads"]


@dataclass
class GymTaskConfig:
    """A gymnasium task.

    Attributes:
        id: the registered gymnasium id (e.g. ``Hopper-v5``, ``InvertedPendulum-v5``, ``Pendulum-v1``;
            MuJoCo tasks need ``pip install 'torchrl-srpo[mujoco]'``).
        max_episode_steps: the episode horizon; ``None``: the id's registered ``TimeLimit``.
        parallel: step the ``env.num_envs`` copies in worker processes (``ParallelEnv``) instead of
            one after another in this process (``SerialEnv``).

    Examples:
        >>> cfg = GymTaskConfig(id="Pendulum-v1")
        >>> gym_episode_steps(cfg)
        200
    """

    id: str = "Pendulum-v1"
    max_episode_steps: Optional[int] = None
    parallel: bool = False


@functools.lru_cache(maxsize=32)
def check_gym_task(gym_id: str) -> int:
    """Checks that ``gym_id`` is a registered gymnasium task the recipes can train; returns its observation size.

    The task is made once (and closed) to read its spaces; the answer is cached.

    Raises:
        ValueError: one line saying what is wrong (unknown id, a missing dependency such as
            ``mujoco``, an observation or action space the recipes' actors cannot handle).

    Examples:
        >>> check_gym_task("Pendulum-v1")
        3
        >>> check_gym_task("NoSuchEnv-v0")
        Traceback (most recent call last):
        ...
        ValueError: is not a registered gymnasium environment (Environment `NoSuchEnv` doesn't exist.)
    """
    import gymnasium as gym

    try:
        gym.spec(gym_id)
    except gym.error.Error as err:
        raise ValueError(f"is not a registered gymnasium environment ({str(err).splitlines()[0]})") from None
    try:
        env = gym.make(gym_id)
    except gym.error.DependencyNotInstalled as err:
        hint = " (pip install 'torchrl-srpo[mujoco]')" if "mujoco" in str(err).lower() else ""
        raise ValueError(f"cannot be made: {str(err).splitlines()[0]}{hint}") from None
    except Exception as err:  # a third-party task failing to build
        raise ValueError(f"cannot be made: {type(err).__name__}: {str(err).splitlines()[0]}") from None
    try:
        obs, act = env.observation_space, env.action_space
        if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
            raise ValueError(f"has observation space {obs}: the recipes' networks read a flat Box observation")
        if not isinstance(act, gym.spaces.Box) or len(act.shape) != 1:
            raise ValueError(f"has action space {act}: the recipes' actors act in a flat Box (continuous control)")
        if not (torch.isfinite(torch.as_tensor(act.low)).all() and torch.isfinite(torch.as_tensor(act.high)).all()):
            raise ValueError(f"has an unbounded action space {act}: the recipes' TanhNormal actors need bounds")
        return int(obs.shape[0])
    finally:
        env.close()


def gym_episode_steps(cfg: GymTaskConfig) -> int:
    """Steps of one full episode: ``max_episode_steps``, else the id's registered ``TimeLimit``.

    Raises:
        ValueError: neither is set (a task with no time limit needs ``max_episode_steps``).
    """
    if cfg.max_episode_steps is not None:
        return int(cfg.max_episode_steps)
    import gymnasium as gym

    steps = gym.spec(cfg.id).max_episode_steps
    if steps is None:
        raise ValueError(f"'{cfg.id}' has no registered time limit: set env.gym.max_episode_steps")
    return int(steps)


class ClipAction(Transform):
    """Clips the action into the bounds of the env's action spec before the env steps with it.

    The action entry of the tensordict keeps the policy's own sample (what its log-probability
    was computed on); only the env sees the clipped one, as gymnasium's ``ClipAction`` wrapper
    does. The bounds are read from the parent env's spec, per dimension. A bounded actor's
    action passes unchanged.

    Args:
        in_keys_inv: the action entry (default ``["action"]``).

    Examples:
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), ClipAction()))
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([5.0])
        >>> env.step(td)["action"]  # the sample is kept; Pendulum stepped with 2.0
        tensor([5.])
    """

    def __init__(self, in_keys_inv: list | None = None) -> None:
        in_keys_inv = ["action"] if in_keys_inv is None else list(in_keys_inv)
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=in_keys_inv, out_keys_inv=list(in_keys_inv))
        self._bounds: tuple[torch.Tensor, torch.Tensor] | None = None

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        if self._bounds is None:
            space = self.parent.full_action_spec[self.in_keys_inv[0]].space
            self._bounds = (space.low.to(action), space.high.to(action))
        return action.clamp(*self._bounds)


def _make_one(gym_id: str, max_episode_steps: int | None, device: str) -> EnvBase:
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    return TransformedEnv(GymEnv(gym_id, device=device, **kwargs), Compose(DoubleToFloat(), ClipAction()))


@contextlib.contextmanager
def torch_threads(threads: int | None = None) -> Iterator[None]:
    """Torch's intra-op thread count set to ``threads`` inside the block (``None``: left as it is),
    and put back as it was on the way out, however the block ends.

    Examples:
        >>> before = torch.get_num_threads()
        >>> with torch_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def close_env(env: EnvBase) -> None:
    """Closes ``env`` and keeps torch's thread count as it was: TorchRL's batched envs
    (``SerialEnv``, ``ParallelEnv``) raise it when they close, which slows whatever this process
    computes next.

    Examples:
        >>> with torch_threads(1):
        ...     close_env(make_gym_env(GymTaskConfig(id="Pendulum-v1"), num_envs=2, seed=0))
        ...     torch.get_num_threads()
        1
    """
    with torch_threads():
        env.close()


def make_gym_env(cfg: GymTaskConfig, *, num_envs: int = 1, seed: int = 0,
                 device: str | torch.device = "cpu") -> EnvBase:
    """``num_envs`` copies of the task (one ``GymEnv`` when ``num_envs == 1``), seeded with ``seed``.

    Examples:
        >>> env = make_gym_env(GymTaskConfig(id="Pendulum-v1"), num_envs=2, seed=0)
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([2, 3, 1])
        >>> env.close()
    """
    make = functools.partial(_make_one, cfg.id, cfg.max_episode_steps, str(device))
    if num_envs == 1:
        env = make()
    elif cfg.parallel:
        env = ParallelEnv(num_envs, make, device=device)
    else:
        env = SerialEnv(num_envs, make, device=device)
    env.set_seed(seed)
    return env
