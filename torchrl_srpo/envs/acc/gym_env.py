"""The gymnasium twin of :class:`~torchrl_srpo.envs.acc.env.ACCEnv`: one env, numpy in/out.

Registered as ``"torchrl_srpo/ACC-v0"`` when :mod:`torchrl_srpo.envs` is imported, so SB3 /
CleanRL users train on exactly our task and ``GymEnv("torchrl_srpo/ACC-v0")`` works in
TorchRL. It runs the very same functions of :mod:`torchrl_srpo.envs.acc.dynamics` as the
batched env (at batch size 1), so the two cannot drift apart.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from torchrl_srpo.envs.acc.dynamics import (
    CONFIG_FIELDS,
    STATE_SIZE,
    ACCConfig,
    ACCParameters,
    observe,
    sample_initial_state,
    step_dynamics,
)

__all__ = ["ACC_GYM_ID", "ACCGymEnv"]

ACC_GYM_ID = "torchrl_srpo/ACC-v0"
"""The gymnasium id of :class:`ACCGymEnv`."""


class ACCGymEnv(gym.Env):
    """Single adaptive-cruise-control env behind the gymnasium API.

    Episodes end with ``terminated=True`` on a collision and ``truncated=True`` after
    ``config.horizon`` steps (the env truncates itself; no ``TimeLimit`` is needed). ``info``
    carries the true ``"state"``, the three reward terms and ``"collision"``.

    Args:
        config: Task parameters; defaults to the nominal :class:`ACCConfig`.
        render_mode: Only ``None`` is supported (there is nothing to render).
        **config_changes: Config fields to override, e.g. ``gym.make(ACC_GYM_ID, friction=0.2)``.

    Examples:
        >>> env = ACCGymEnv(friction=0.2)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype
        ((4,), dtype('float32'))
        >>> obs, reward, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
    """

    metadata = {"render_modes": []}

    def __init__(self, config: ACCConfig | None = None, render_mode: str | None = None, **config_changes: Any) -> None:
        if render_mode is not None:
            raise ValueError(f"ACCGymEnv has no render modes, got render_mode={render_mode!r}")
        self.render_mode = None
        for name in config_changes:
            if name not in CONFIG_FIELDS:
                # TypeError in the standard wording: wrappers (e.g. TorchRL's GymEnv) probe
                # optional kwargs such as 'frameskip' and rely on it.
                raise TypeError(
                    f"ACCGymEnv.__init__() got an unexpected keyword argument '{name}' "
                    f"(not an ACCConfig field; known: {CONFIG_FIELDS})"
                )
        self.config = (config if config is not None else ACCConfig()).replace(**config_changes)
        self.params = ACCParameters.build(self.config, 1)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE_SIZE,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._generator = torch.Generator()
        self._generator_seeded = False
        self._state = torch.zeros(1, STATE_SIZE)
        self._step_count = 0
        self._horizon = int(self.params.horizon[0])

    def _perception_noise(self) -> torch.Tensor | None:
        if self.params.perfect_perception:
            return None
        return torch.randn((1, 2), generator=self._generator)

    def _observation(self) -> np.ndarray:
        return observe(self._state, self._perception_noise(), self.params)[0].numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Starts an episode; ``options={"state": [d, v, v_lead, a_lead]}`` sets the initial state."""
        super().reset(seed=seed)
        if seed is not None or not self._generator_seeded:
            # Derive the torch seed from gymnasium's seeded np_random so both streams agree.
            self._generator.manual_seed(int(self.np_random.integers(0, 2**62)))
            self._generator_seeded = True
        options = options or {}
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(f"unknown ACCGymEnv.reset option(s) {sorted(unknown)}; known: ['state']")
        with torch.no_grad():
            if "state" in options:
                state = torch.as_tensor(np.asarray(options["state"], dtype=np.float32)).reshape(1, STATE_SIZE)
                self._state = state.clone()
            else:
                self._state = sample_initial_state(self.params, self._generator)
            self._step_count = 0
            return self._observation(), {"state": self._state[0].numpy().copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Applies the pedal ``action`` (shape ``(1,)``, in [-1, 1]) for one ``dt``."""
        action = np.asarray(action, dtype=np.float32)
        if action.size != 1:
            raise ValueError(f"ACC-v0: the action must have shape (1,) (the pedal), got shape {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"ACC-v0: non-finite action {action.tolist()}: the state would be NaN from here on")
        with torch.no_grad():
            action_tensor = torch.as_tensor(action).reshape(1)
            lead_noise = torch.randn(1, generator=self._generator) if self.params.has_lead_noise else None
            result = step_dynamics(self._state, action_tensor, lead_noise, self.params)
            self._state = result.next_state
            self._step_count += 1
            terminated = bool(result.collision[0])
            truncated = self._step_count >= self._horizon
            info = {
                "state": self._state[0].numpy().copy(),
                "reward_safety": float(result.safety_reward[0]),
                "reward_efficiency": float(result.efficiency_reward[0]),
                "reward_comfort": float(result.comfort_reward[0]),
                "collision": terminated,
            }
            return self._observation(), float(result.reward[0]), terminated, truncated, info
