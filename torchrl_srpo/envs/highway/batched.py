"""The SRPO ``highway-v0`` task with ``B`` scenes stepped at once (fused C++ kernel on CPU, torch elsewhere).

:class:`BatchedHighwayEnv` is a re-implementation of highway-env 1.12.1's ``highway-v0``
(straight road, IDM/MOBIL traffic, kinematic bicycle model, rectangle collisions, the
absolute Kinematics observation) with the paper's continuous control and six-term reward,
holding ``B`` scenes as ``[B, V]`` tensors. It has the task contract of
:func:`torchrl_srpo.envs.highway.env.make_highway_env`: the same :class:`HighwayConfig`, keys,
specs, dtypes and units, the same adversarial test. Started from the same state and
driven by the same actions (and, adversarially, the same noise draws), it follows
highway-env step by step (tests/envs/highway/test_highway_batched.py, docs/highway_batched.md).
The highway studies judge on it too, with highway-env judging a fixed subset of their runs beside it
(``recipes/evaluate.py highway_judge=batched``).

Examples:
    >>> env = BatchedHighwayEnv(HighwayConfig(vehicles_count=4), batch_size=3, seed=0)
    >>> td = env.rollout(2, break_when_any_done=False)
    >>> td["next", "reward_terms", "crash"].shape
    torch.Size([3, 2, 1])
    >>> td["observation"].shape
    torch.Size([3, 2, 20])
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import fields, replace

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_srpo.envs.highway import frame_kernel
from torchrl_srpo.envs.highway import simulator as sim
from torchrl_srpo.envs.highway.config import NOISE_RESAMPLING_MODES, REWARD_TERM_NAMES, HighwayConfig, highway_reward_bounds

__all__ = ["BatchedHighwayEnv", "HighwayScenes", "KERNELS"]

HighwayScenes = sim.HighwayScenes
KERNELS = ("auto", "cpp", "torch")


def _resolve_kernel(kernel: str, device: torch.device) -> str:
    """``"cpp"`` or ``"torch"`` for the requested ``kernel`` on ``device`` (see :class:`BatchedHighwayEnv`)."""
    if kernel not in KERNELS:
        raise ValueError(f"BatchedHighwayEnv: kernel must be one of {KERNELS}, got {kernel!r}")
    if kernel == "torch" or (kernel == "auto" and device.type != "cpu"):
        return "torch"
    if kernel == "cpp":
        frame_kernel.check_device(device)
    try:
        frame_kernel.load_kernel()
    except frame_kernel.KernelUnavailable as error:
        if kernel == "cpp":
            raise RuntimeError(f"BatchedHighwayEnv(kernel='cpp'): the C++ frame kernel is unavailable: {error}") from error
        reason = str(error).splitlines()[0]
        warnings.warn(f"BatchedHighwayEnv: C++ frame kernel unavailable ({reason}); using the torch kernel", stacklevel=4)
        return "torch"
    return "cpp"


def _check_config(config: HighwayConfig) -> None:
    """Refuse what the batched simulator does not model, naming the field."""
    if not isinstance(config, HighwayConfig):
        raise TypeError(f"BatchedHighwayEnv: config must be a HighwayConfig, got {type(config).__name__}")
    for name in ("lanes_count", "vehicles_count", "observed_vehicles", "simulation_frequency", "policy_frequency"):
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"HighwayConfig.{name} must be an integer, got {value!r}")
    if not config.vehicles_density > 0:
        raise ValueError(f"HighwayConfig.vehicles_density must be > 0, got {config.vehicles_density}")
    if not config.ego_spacing > 0:
        raise ValueError(f"HighwayConfig.ego_spacing must be > 0, got {config.ego_spacing}")
    if config.adversary.noise_resampling not in NOISE_RESAMPLING_MODES:
        raise ValueError(
            f"HighwayConfig.adversary.noise_resampling must be one of {NOISE_RESAMPLING_MODES}, "
            f"got {config.adversary.noise_resampling!r}"
        )
    # highway-env switches a vehicle to the next road segment near the 10 km road's end; the
    # straight highway-v0 road has none, and the batched simulator does not model it.
    vehicles = max(config.vehicles_count, config.adversary.vehicles_count)
    spawn_extent = 1.1 * 4 * config.ego_spacing * 37 + vehicles * 1.1 * (12 + 24) / config.vehicles_density
    reach = spawn_extent * math.exp(-5 / 40 * config.lanes_count) + config.duration * sim.MAX_SPEED
    if reach > sim.ROAD_LENGTH - sim.VEHICLE_LENGTH:
        raise ValueError(
            f"HighwayConfig.duration ({config.duration} s) with {vehicles} vehicles at density "
            f"{config.vehicles_density}: vehicles could reach the end of highway-v0's 10 km road "
            f"({reach:.0f} m), which the batched simulator does not model; use a shorter duration"
        )


def _state_version(scenes: HighwayScenes) -> tuple:
    """The scenes object with its tensors and their in-place modification counts (torch's ``_version``)."""
    return (scenes, *((getattr(scenes, f.name), getattr(scenes, f.name)._version) for f in fields(scenes)))


def _same_state(a: tuple | None, b: tuple) -> bool:
    return a is not None and len(a) == len(b) and a[0] is b[0] and all(
        x[0] is y[0] and x[1] == y[1] for x, y in zip(a[1:], b[1:])
    )


class BatchedHighwayEnv(EnvBase):
    """``B`` scenes of the paper's ``highway-v0`` task, stepped by a fused C++ or a torch frame kernel.

    Output keys (as :func:`~torchrl_srpo.envs.highway.env.make_highway_env`, per scene):
    ``"observation"`` (``[20]`` or ``[5, 4]``: ego + 4 nearest vehicles, absolute x, y, vx,
    vy), ``"action"`` (``[2]`` in [-1, 1]: acceleration, steering), ``"reward"`` ``[1]``,
    ``"done"``/``"terminated"``/``"truncated"`` ``[1]`` and the six reward terms under
    ``(reward_terms_key, name)`` (raw; the reward is their sum, or with
    ``config.reward.normalize`` that sum normalised as highway-env's task does it). Done scenes are reset alone through TorchRL's ``"_reset"``
    mask; new scenes are drawn as highway-env's ``_create_vehicles`` draws them, from the
    env's own torch generator.

    The simulator state is :attr:`scenes` (a :class:`HighwayScenes`); :meth:`set_scenes`
    replaces it (e.g. with a copy of a live highway-env scene, see
    :mod:`torchrl_srpo.envs.highway.alignment`).

    Args:
        config: the task settings; ``None`` gives the paper's.
        batch_size: number of scenes ``B``.
        adversarial: the perturbed test environment (``config.adversary``: 20 vehicles,
            Gaussian acceleration and yaw-rate noise on the traffic).
        device: where the scenes live (CUDA works).
        dtype: simulation precision. ``torch.float64`` (default) agrees with highway-env to
            rounding; ``torch.float32`` is faster on GPUs but drifts by centimetres over an
            episode (positions of 1-2 km in float32), see docs/highway_batched.md. Outputs
            are float32 either way, as highway-env's.
        seed: seed of the env's generator.
        reward_terms_key: where the reward terms are written.
        noise_source: ``noise_source(scenes, draws) -> [draws, B, V, 2]`` replaces the
            adversary's Gaussian draws (acceleration [m/s^2], yaw rate [rad/s]) of one step:
            called once per step, ``draws`` is the number of frames (``noise_resampling=
            "frame"``; draw ``f`` is used at frame ``f`` by the non-crashed traffic) or 1
            (``"policy_step"``); for replaying another simulator's draws.
        kernel: the simulator of a step's physics frames. ``"cpp"``: the fused C++ frame
            kernel (CPU only; compiled with the system C++ compiler on first use, cached;
            float64 takes its SIMD path, scenes as vector lanes, where the CPU has AVX2 or
            AVX-512);
            ``"torch"``: the torch reference (any device); ``"auto"`` (default): ``"cpp"`` on
            CPU when it builds and loads (else a one-line warning and ``"torch"``), ``"torch"``
            on other devices. Both give the same results for the same seed (to the last ulps
            of their transcendental functions). The resolved choice is :attr:`kernel`.
        threads: C++ kernel only: step the scenes in this many parallel chunks (default 1;
            the results do not depend on it).

    Examples:
        >>> env = BatchedHighwayEnv(batch_size=2, adversarial=True, seed=1)
        >>> env.scenes.num_vehicles   # ego + the adversarial test's 20 vehicles
        21
        >>> td = env.step(env.reset().set("action", torch.zeros(2, 2)))
        >>> bool((td["next", "reward"] <= 2.0).all())
        True
    """

    def __init__(
        self,
        config: HighwayConfig | None = None,
        batch_size: int = 1,
        *,
        adversarial: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float64,
        seed: int | None = None,
        reward_terms_key: NestedKey = "reward_terms",
        noise_source=None,
        kernel: str = "auto",
        threads: int = 1,
    ) -> None:
        config = HighwayConfig() if config is None else config
        _check_config(config)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"BatchedHighwayEnv: batch_size must be a positive int, got {batch_size!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"BatchedHighwayEnv: dtype must be torch.float32 or torch.float64, got {dtype}")
        device = torch.device("cpu" if device is None else device)
        resolved_kernel = _resolve_kernel(kernel, device)
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.kernel = resolved_kernel
        self.config = config
        self.adversarial = bool(adversarial)
        self.sim_dtype = dtype
        self.vehicles_count = config.adversary.vehicles_count if adversarial else config.vehicles_count
        self.frames = config.simulation_frequency // config.policy_frequency
        self.dt = 1 / config.simulation_frequency
        self.reward_terms_key = unravel_key(reward_terms_key)
        prefix = self.reward_terms_key if isinstance(self.reward_terms_key, tuple) else (self.reward_terms_key,)
        self._term_keys = {name: (*prefix, name) for name in REWARD_TERM_NAMES}
        self.noise_source = noise_source
        self._resample_every_frame = config.adversary.noise_resampling == "frame"
        self.reward_bounds = None
        if config.reward.normalize:
            self.reward_bounds = highway_reward_bounds(
                config.reward,
                (-float(config.acceleration_limit), float(config.acceleration_limit)),
                (-float(config.steering_limit), float(config.steering_limit)),
                speed_range=(sim.MIN_SPEED, sim.MAX_SPEED),
            )
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"BatchedHighwayEnv: threads must be a positive int, got {threads!r}")
        if self.kernel == "cpp":
            self._simulate = functools.partial(frame_kernel.simulate_cpp, threads=threads)
        else:
            self._simulate = sim.simulate
        self._generator = torch.Generator(device=device)
        self._generator.manual_seed(0 if seed is None else int(seed))
        self._make_specs()
        self.scenes = self._spawn(batch_size)
        # the last observation and the state it observed (partial resets recompute only the
        # reset scenes' rows)
        self._last_observation: tuple[tuple | None, torch.Tensor | None] = (None, None)

    # ------------------------------------------------------------------------------ specs
    @property
    def observation_shape(self) -> torch.Size:
        rows = self.config.observed_vehicles
        return torch.Size([rows * 4]) if self.config.flatten_observation else torch.Size([rows, 4])

    def _make_specs(self) -> None:
        batch, device, dtype = self.batch_size, self.device, torch.float32
        terms = Composite(
            {name: Unbounded(shape=(*batch, 1), dtype=dtype, device=device) for name in REWARD_TERM_NAMES},
            shape=batch,
        )
        for key in reversed(self.reward_terms_key[1:] if isinstance(self.reward_terms_key, tuple) else ()):
            terms = Composite({key: terms}, shape=batch)
        root = self.reward_terms_key[0] if isinstance(self.reward_terms_key, tuple) else self.reward_terms_key
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*batch, *self.observation_shape), dtype=dtype, device=device),
            **{root: terms},
            shape=batch,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*batch, 2), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=dtype, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            shape=batch,
        )

    # ------------------------------------------------------------------------- simulation
    def _spawn(self, count: int) -> HighwayScenes:
        c = self.config
        return sim.spawn_scenes(
            count,
            lanes_count=c.lanes_count,
            vehicles_count=self.vehicles_count,
            vehicles_density=c.vehicles_density,
            ego_spacing=c.ego_spacing,
            generator=self._generator,
            dtype=self.sim_dtype,
            device=self.device,
        )

    def _draw_noise(self) -> torch.Tensor:
        """The adversary's noise draws for one step, ``[draws, B, V, 2]`` (see ``noise_source``)."""
        scenes = self.scenes
        draws = sim.noise_draw_count(self.frames, self._resample_every_frame)
        if self.noise_source is not None:
            return self.noise_source(scenes, draws).to(scenes.x.dtype)
        adversary = self.config.adversary
        std = torch.tensor(
            [adversary.acceleration_noise_std, adversary.yaw_rate_noise_std], dtype=scenes.x.dtype, device=self.device
        )
        shape = (draws, *scenes.x.shape, 2)
        return torch.randn(shape, generator=self._generator, device=self.device, dtype=scenes.x.dtype) * std

    def set_scenes(self, scenes: HighwayScenes) -> None:
        """Replace the simulator state (``B`` scenes of this env's vehicle count).

        Raises:
            ValueError: another number of scenes or vehicles, or a NaN / inf in any float field
                (naming the field and the scenes): the simulator would carry it into every
                later observation and reward.
        """
        if scenes.batch_size != self.batch_size[0] or scenes.num_vehicles != 1 + self.vehicles_count:
            raise ValueError(
                f"BatchedHighwayEnv.set_scenes: expected {self.batch_size[0]} scenes of "
                f"{1 + self.vehicles_count} vehicles, got {scenes.batch_size} of {scenes.num_vehicles}"
            )
        for f in fields(scenes):
            value = getattr(scenes, f.name)
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                bad = (~torch.isfinite(value)).reshape(value.shape[0], -1).any(dim=1).nonzero().flatten()
                more = f" ({bad.numel()} of {value.shape[0]})" if bad.numel() > 10 else ""
                raise ValueError(f"BatchedHighwayEnv.set_scenes: non-finite scenes.{f.name} in scene(s) "
                                 f"{bad[:10].tolist()}{more}")
        self.scenes = scenes.to(self.device)

    def _observation(self, scenes: HighwayScenes) -> torch.Tensor:
        c = self.config
        observation = sim.observe(
            scenes,
            observed_vehicles=c.observed_vehicles,
            see_behind=c.observation_see_behind,
            normalize=c.observation_normalize,
            lanes_count=c.lanes_count,
        )
        return observation.reshape(observation.shape[0], *self.observation_shape).to(torch.float32)

    def _output(self, terms: dict[str, torch.Tensor], observation: torch.Tensor) -> TensorDict:
        out = TensorDict({"observation": observation}, batch_size=self.batch_size, device=self.device)
        for name, key in self._term_keys.items():
            out.set(key, terms[name].unsqueeze(-1).to(torch.float32))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        observed_state, observation = self._last_observation
        if reset is None:
            self.scenes = self._spawn(self.batch_size[0])
            observation = self._observation(self.scenes)
        else:
            mask = reset.reshape(self.batch_size)
            count = int(mask.sum())
            if not _same_state(observed_state, _state_version(self.scenes)):
                observation = self._observation(self.scenes)
            if count:  # new scenes (and their observation) for the reset ones only
                fresh = self._spawn(count)
                self.scenes = self.scenes.put(mask, fresh)
                observation = observation.index_put((mask.nonzero(as_tuple=True)[0],), self._observation(fresh))
        self._last_observation = (_state_version(self.scenes), observation)
        zeros = torch.zeros(self.batch_size, dtype=self.sim_dtype, device=self.device)
        out = self._output(dict.fromkeys(REWARD_TERM_NAMES, zeros), observation)
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _commands(self, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """highway-env's ``ContinuousAction.get_action``: clip to [-1, 1], map to the limits.

        The vehicle receives the mapping computed in the action's float32 (as highway-env
        does with the float32 action array); the reward's ``a_t``, ``delta_t`` are mapped in
        float64 (``SRPOHighwayEnv.step`` maps ``np.asarray(action, float64)``).
        """
        c = self.config
        if action is None:
            raise KeyError(f"BatchedHighwayEnv.step: the input tensordict has no 'action' entry (the action to "
                           f"step with, shape {(*self.batch_size, 2)})")
        if action.shape != (*self.batch_size, 2):
            raise ValueError(
                f"BatchedHighwayEnv: 'action' must have shape {[*self.batch_size, 2]}, got {list(action.shape)}"
            )
        finite = torch.isfinite(action).all(-1)
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten().tolist()
            raise ValueError(f"BatchedHighwayEnv: non-finite 'action' in sub-envs {bad[:10]}")

        def lmap(value, limit):
            return -limit + (value - -1) * (limit - -limit) / (1 - -1)

        clipped = action.to(torch.float32).clamp(-1, 1)
        physical = (lmap(clipped[:, 0], c.acceleration_limit), lmap(clipped[:, 1], c.steering_limit))
        wide = clipped.to(torch.float64)
        command = (lmap(wide[:, 0], c.acceleration_limit), lmap(wide[:, 1], c.steering_limit))
        dtype = self.sim_dtype
        return physical[0].to(dtype), physical[1].to(dtype), command[0].to(dtype), command[1].to(dtype)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        acceleration, steering, commanded_acceleration, commanded_steering = self._commands(tensordict.get("action", None))
        lane_before = self.scenes.lane[:, 0]
        scenes = self._simulate(
            self.scenes,
            acceleration,
            steering,
            frames=self.frames,
            dt=self.dt,
            lanes_count=c.lanes_count,
            adversarial=self.adversarial,
            noise_draws=self._draw_noise() if self.adversarial else None,
            resample_every_frame=self._resample_every_frame,
        )
        terms = sim.reward_terms(
            scenes,
            commanded_acceleration,
            scenes.previous_acceleration,
            commanded_steering,
            scenes.lane[:, 0] != lane_before,
            c.reward,
        )
        time = scenes.time + 1 / c.policy_frequency
        self.scenes = replace(scenes, time=time, previous_acceleration=commanded_acceleration)
        terminated = scenes.crashed[:, 0]
        if c.offroad_terminal:
            terminated = terminated | ~sim.on_road(scenes)
        truncated = time >= c.duration
        observation = self._observation(self.scenes)
        self._last_observation = (_state_version(self.scenes), observation)
        out = self._output(terms, observation)
        reward = sum(terms[name] for name in REWARD_TERM_NAMES)
        if self.reward_bounds is not None:
            crashed_or_off_road = scenes.crashed[:, 0] | ~sim.on_road(scenes)
            reward = sim.normalized_reward(reward, crashed_or_off_road, self.reward_bounds.lower,
                                           self.reward_bounds.upper)
        out.update(
            {
                "reward": reward.unsqueeze(-1).to(torch.float32),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
                "done": (terminated | truncated).unsqueeze(-1),
            }
        )
        return out

    def render_scene(self, index: int = 0, caption: str | None = None, **kwargs) -> "np.ndarray":
        """Top-down frame of scene ``index``, drawn by highway-env's own renderer.

        The same drawing as highway-env's (:func:`torchrl_srpo.eval.render.render_highway_scene`),
        so a frame of this env and one of highway-env in the same state can be compared pixel
        by pixel (:func:`torchrl_srpo.envs.highway.alignment.side_by_side`).

        Returns:
            ``uint8`` ``[H, W, 3]``.

        Examples:
            >>> BatchedHighwayEnv(batch_size=2, seed=0).render_scene(1).shape
            (150, 600, 3)
        """
        from torchrl_srpo.envs.highway.drawing import highway_road, render_highway_scene

        s = self.scenes
        if not 0 <= index < s.batch_size:
            raise IndexError(f"BatchedHighwayEnv.render_scene: index {index} out of range for {s.batch_size} scenes")
        rows = torch.stack(
            (s.x[index], s.y[index], s.heading[index], s.speed[index], s.ego_steering[index].expand_as(s.x[index])), -1
        )
        road = highway_road(rows.double(), lanes_count=self.config.lanes_count, crashed=s.crashed[index].tolist())
        return render_highway_scene(road, rows[0, :2].tolist(), caption=caption, **kwargs)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
