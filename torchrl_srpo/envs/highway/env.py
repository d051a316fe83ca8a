"""The SRPO paper's ``highway-v0`` task (Section VI-A) as a TorchRL environment.

One call gives the paper's task: continuous acceleration/steering control, the
5x4 absolute Kinematics observation, the six-term reward (each term also written
to the output TensorDict) and, with ``adversarial=True``, the perturbed test
environment (20 vehicles, Gaussian noise on every IDM/MOBIL vehicle's control).
Every choice the paper leaves open is listed in docs/highway.md.

Examples:
    >>> from torchrl.envs import ParallelEnv
    >>> env = make_highway_env(HighwayConfig(vehicles_count=3), seed=0)
    >>> td = env.rollout(3, break_when_any_done=False)
    >>> td["next", "reward_terms", "crash"].shape
    torch.Size([3, 1])
    >>> penv = ParallelEnv(2, HighwayEnvFactory(HighwayConfig(), adversarial=True))
"""
from __future__ import annotations

import signal
import threading
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, ParallelEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.libs.gym import GymWrapper

from torchrl_srpo.envs.action_checks import check_batched_action
from torchrl_srpo.envs.highway.config import (
    HighwayAdversaryConfig,
    HighwayConfig,
    HighwayRewardBounds,
    HighwayRewardConfig,
    highway_env_config,
    highway_reward_bounds,
    task_reward_bounds,
)
from torchrl_srpo.envs.highway.task import (
    REWARD_TERM_NAMES,
    NoisyIDMVehicle,
    SRPOHighwayEnv,
    highway_reward_terms,
)

__all__ = [
    "REWARD_TERM_NAMES",
    "HighwayAdversaryConfig",
    "HighwayConfig",
    "HighwayEnvFactory",
    "HighwayParallelEnv",
    "HighwayRewardBounds",
    "HighwayRewardConfig",
    "HighwayRewardTermsReader",
    "NoisyIDMVehicle",
    "SRPOHighwayEnv",
    "highway_env_config",
    "highway_reward_bounds",
    "highway_reward_terms",
    "make_highway_env",
    "make_highway_parallel_env",
    "task_reward_bounds",
]


class HighwayRewardTermsReader(BaseInfoDictReader):
    """Copies the reward terms from highway-env's ``info`` into the step TensorDict.

    Each term is written as a float32 tensor shaped like the reward, ``[1]``,
    under ``(out_key, term_name)``; their sum equals ``"reward"``.

    Args:
        out_key: where the terms go in the TensorDict. Defaults to ``"reward_terms"``.
        info_key: the info entry holding the ``{term_name: value}`` dict.
            Defaults to ``"rewards"`` (highway-env's multi-objective reward entry).
        term_names: the terms to copy. Defaults to :data:`REWARD_TERM_NAMES`.

    Examples:
        >>> from torchrl.envs.libs.gym import GymWrapper
        >>> env = GymWrapper(SRPOHighwayEnv())
        >>> env = env.set_info_dict_reader(HighwayRewardTermsReader(out_key="terms"))
        >>> env.rand_step(env.reset())["next", "terms", "velocity"].shape
        torch.Size([1])
    """

    def __init__(
        self,
        out_key: NestedKey = "reward_terms",
        info_key: str = "rewards",
        term_names: tuple[str, ...] = REWARD_TERM_NAMES,
    ) -> None:
        self.out_key = unravel_key(out_key)
        self.info_key = info_key
        self.term_names = tuple(term_names)
        out_path = self.out_key if isinstance(self.out_key, tuple) else (self.out_key,)
        self._term_keys = [(*out_path, name) for name in self.term_names]
        terms_spec = Composite(
            {name: Unbounded(shape=(1,), dtype=torch.float32) for name in self.term_names}
        )
        spec = terms_spec
        for key in reversed(out_path):
            spec = Composite({key: spec})
        self._info_spec = spec

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        try:
            terms = info_dict[self.info_key]
        except KeyError as err:
            raise KeyError(
                f"HighwayRewardTermsReader: info has no {self.info_key!r} entry "
                f"(got keys {sorted(info_dict)}); is the env an SRPOHighwayEnv?"
            ) from err
        values = torch.tensor(
            [terms[name] for name in self.term_names], dtype=torch.float32
        ).unsqueeze(-1)
        if tensordict.device is not None:
            values = values.to(tensordict.device)
        for key, value in zip(self._term_keys, values.unbind(0)):
            tensordict.set(key, value)
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


def make_highway_env(
    config: HighwayConfig | None = None,
    adversarial: bool = False,
    device: torch.device | str | None = None,
    seed: int | None = None,
    reward_terms_key: NestedKey = "reward_terms",
) -> EnvBase:
    """Build the paper's ``highway-v0`` task as a TorchRL env.

    Output keys: ``"observation"`` (float32, ``[20]`` when
    ``config.flatten_observation`` else ``[5, 4]``: rows ego + 4 nearest
    vehicles, columns absolute x, y, vx, vy, zero rows as padding), ``"action"``
    (``[2]`` in [-1, 1]: acceleration, steering, scaled to the physical limits),
    ``"reward"`` ``[1]`` (the terms' sum; with ``config.reward.normalize`` that sum mapped
    into [0, 1], 0 on a crash or off-road), ``"done"``/``"terminated"``/``"truncated"`` and
    the six raw reward terms under ``(reward_terms_key, name)`` for ``name`` in
    :data:`REWARD_TERM_NAMES`.

    Args:
        config: the task settings; ``None`` gives the paper's.
        adversarial: build the perturbed test environment instead of the
            nominal one (``config.adversary``).
        device: device of the output tensors.
        seed: seeds the simulator if given.
        reward_terms_key: where the reward terms are written.

    Examples:
        >>> env = make_highway_env(seed=0)
        >>> env.observation_spec["observation"].shape
        torch.Size([20])
        >>> adversarial_env = make_highway_env(adversarial=True, seed=0)
    """
    config = HighwayConfig() if config is None else config
    if not isinstance(config, HighwayConfig):
        raise TypeError(
            f"make_highway_env: config must be a HighwayConfig or None, got {type(config).__name__}"
        )
    gym_env = SRPOHighwayEnv(config=highway_env_config(config, adversarial=adversarial))
    env = GymWrapper(gym_env, device=device)
    env.set_info_dict_reader(HighwayRewardTermsReader(out_key=reward_terms_key))
    if seed is not None:
        env.set_seed(seed)
    return env


@dataclass
class HighwayEnvFactory:
    """Picklable callable building :func:`make_highway_env` envs (for ``ParallelEnv`` / collectors).

    Attributes:
        config: the task settings.
        adversarial: build the perturbed test environment.
        device: device of the output tensors.
        reward_terms_key: where the reward terms are written.

    Examples:
        >>> from torchrl.envs import ParallelEnv
        >>> env = ParallelEnv(2, HighwayEnvFactory(HighwayConfig(vehicles_count=4)))
    """

    config: HighwayConfig = field(default_factory=HighwayConfig)
    adversarial: bool = False
    device: str | None = None
    reward_terms_key: NestedKey = "reward_terms"

    def __call__(self) -> EnvBase:
        return make_highway_env(
            self.config,
            adversarial=self.adversarial,
            device=self.device,
            reward_terms_key=self.reward_terms_key,
        )


class HighwayParallelEnv(ParallelEnv):
    """A ``ParallelEnv`` of highway workers that checks the actions before sending them out.

    A wrong shape or a NaN / inf action raises a ``ValueError`` in the main process naming the
    sub-envs (one ``isfinite().all()`` reduction per step), instead of killing a worker. The
    workers ignore SIGINT: Ctrl-C (sent to the whole process group) reaches the main process
    only, which stops at its next safe point and closes them.
    """

    def _start_workers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return super()._start_workers()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited by the spawned workers
        try:
            super()._start_workers()
        finally:
            signal.signal(signal.SIGINT, previous)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.action_keys:
            check_batched_action(tensordict.get(key, None), tuple(self.full_action_spec[key].shape), "highway", key)
        return super()._step(tensordict)


def make_highway_parallel_env(
    num_workers: int,
    config: HighwayConfig | None = None,
    adversarial: bool = False,
    device: torch.device | str | None = None,
    seed: int | None = None,
    reward_terms_key: NestedKey = "reward_terms",
    **parallel_env_kwargs: Any,
) -> ParallelEnv:
    """``num_workers`` highway envs, one per process, in a :class:`~torchrl.envs.ParallelEnv`.

    Args:
        num_workers: number of worker processes.
        config: the task settings; ``None`` gives the paper's.
        adversarial: build the perturbed test environment.
        device: device of the output tensors.
        seed: seeds worker ``i`` with a seed derived from ``seed`` (TorchRL's ``set_seed``).
        reward_terms_key: where the reward terms are written.
        **parallel_env_kwargs: forwarded to :class:`~torchrl.envs.ParallelEnv`.
            ``use_buffers`` defaults to ``False`` here: with shared buffers
            the parent process spin-polls the workers, taking a whole core
            from CPU-bound simulators (measured 0.6x instead of 1.2-1.3x
            with 2 workers on 2 cores, see docs/highway.md), while pipes cost
            little for highway's small TensorDicts.

    Examples:
        >>> env = make_highway_parallel_env(2, seed=0)
        >>> env.batch_size
        torch.Size([2])
    """
    if num_workers < 1:
        raise ValueError(f"make_highway_parallel_env: num_workers must be >= 1, got {num_workers}")
    factory = HighwayEnvFactory(
        config=HighwayConfig() if config is None else config,
        adversarial=adversarial,
        device=None if device is None else str(device),
        reward_terms_key=reward_terms_key,
    )
    parallel_env_kwargs.setdefault("use_buffers", False)
    env = HighwayParallelEnv(num_workers, factory, **parallel_env_kwargs)
    if seed is not None:
        env.set_seed(seed)
    return env
