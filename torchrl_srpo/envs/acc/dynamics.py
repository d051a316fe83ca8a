"""The ACC model: config, per-sub-env parameters and the pure-torch equations.

This module is the single implementation of the adaptive-cruise-control task. The batched
:class:`~torchrl_srpo.envs.acc.env.ACCEnv`, the gymnasium twin
:class:`~torchrl_srpo.envs.acc.gym_env.ACCGymEnv` and the differentiable oracle
(:mod:`torchrl_srpo.envs.acc.oracle`) all call the functions below, so the three agree by
construction. Every function works on plain tensors with a leading batch dimension ``[N]``,
is differentiable in the action, and has no Python loop over environments.

The physical model is documented in :mod:`torchrl_srpo.envs.acc.env` (and ``docs/acc.md``).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

GRAVITY = 9.81
"""Standard gravity in m/s^2, used by the friction-limited tyre model."""

STATE_SIZE = 4
"""Size of the physical state ``[gap, ego_speed, lead_speed, lead_acceleration]``."""


@dataclass
class ACCConfig:
    """Every parameter of the ACC task, as plain floats/ints/bools (OmegaConf-friendly).

    Defaults reproduce the paper's nominal training condition (Section VI-B): friction
    ``E1 = 0.5``, perception ``E2 = 1.0``, no lead noise, the paper's reward coefficients.
    Per-sub-env variation is given to :class:`~torchrl_srpo.envs.acc.env.ACCEnv` as
    ``overrides`` (one value per sub-env for any float/int field).

    Attributes:
        dt: Integration step in seconds. 0.1 s resolves the lead's 0.5 1/s speed
            controller and braking transients while keeping episodes short.
        horizon: Steps per episode before truncation (200 steps = 20 s simulated), long
            enough to close/open the gap and settle, short enough for PPO to learn in minutes.
        friction: Road friction coefficient ``E1`` (nominal 0.5; OOD 0.2 and 1.0).
        perception: Perception quality ``E2`` (nominal 1.0 = noiseless; OOD 0.2). Must be > 0.
        lead_noise_variance: Variance (m^2/s^4) of the i.i.d. Gaussian noise added to the
            lead's acceleration every step (paper's robustness levels 0, 1, 2, 4).
        lead_gain: ``K_v`` of the lead's speed controller (1/s).
        lead_desired_speed: ``v_des`` of the lead (m/s).
        lead_control_limit: Saturation of the lead's controller output (m/s^2).
        max_drive_acceleration: Powertrain limit at full throttle (m/s^2).
        max_brake_deceleration: Brake-system limit at full brake (m/s^2).
        drive_axle_load_share: Share of the weight on the driven axle; traction is limited to
            ``friction * g * drive_axle_load_share`` (front-wheel drive car: about 0.6).
        brake_load_share: Share of the weight usable for braking (all four wheels: 1.0).
        rolling_resistance: Rolling-resistance coefficient ``c_rr`` (deceleration ``c_rr g``).
        drag_coefficient: Aerodynamic drag ``rho c_d A / (2 m)`` in 1/m (deceleration ``k v^2``).
        gap_noise_std: Gap measurement noise std (m) per unit of perception degradation.
        gap_noise_relative: Extra gap noise std per metre of gap, per unit of degradation.
        lead_speed_noise_std: Lead-speed measurement noise std (m/s) per unit of degradation.
        init_gap_min: Lower bound of the uniform initial gap (m).
        init_gap_max: Upper bound of the uniform initial gap (m).
        init_speed_min: Lower bound of the uniform initial ego speed (m/s).
        init_speed_max: Upper bound of the uniform initial ego speed (m/s).
        init_lead_speed_min: Lower bound of the uniform initial lead speed (m/s).
        init_lead_speed_max: Upper bound of the uniform initial lead speed (m/s).
        safe_distance: ``d_safe`` (m).
        min_speed: ``v_min`` (m/s).
        max_speed: ``v_max`` (m/s).
        efficiency_weight: ``alpha``.
        comfort_weight: ``beta``.
        collision_penalty: Extra penalty subtracted on the colliding step (0 in the paper).
        normalize_observation: If True the observation is ``(measured - center) / scale``
            per component; the raw true state is always written under the state key.
        obs_gap_center: Gap offset of the normalised observation (m).
        obs_gap_scale: Gap scale of the normalised observation (m).
        obs_speed_center: Speed offset (ego and lead) of the normalised observation (m/s).
        obs_speed_scale: Speed scale of the normalised observation (m/s).
        obs_acceleration_scale: Lead-acceleration scale of the normalised observation (m/s^2).

    Examples:
        >>> cfg = ACCConfig(friction=0.2)
        >>> cfg.validate()
        >>> cfg.horizon
        200
    """

    dt: float = 0.1
    horizon: int = 200
    friction: float = 0.5
    perception: float = 1.0
    lead_noise_variance: float = 0.0
    lead_gain: float = 0.5
    lead_desired_speed: float = 5.0
    lead_control_limit: float = 1.0
    max_drive_acceleration: float = 3.0
    max_brake_deceleration: float = 8.0
    drive_axle_load_share: float = 0.6
    brake_load_share: float = 1.0
    rolling_resistance: float = 0.015
    drag_coefficient: float = 3.0e-4
    gap_noise_std: float = 0.25
    gap_noise_relative: float = 0.025
    lead_speed_noise_std: float = 0.25
    init_gap_min: float = 10.0
    init_gap_max: float = 40.0
    init_speed_min: float = 2.0
    init_speed_max: float = 12.0
    init_lead_speed_min: float = 2.0
    init_lead_speed_max: float = 8.0
    safe_distance: float = 10.0
    min_speed: float = 5.0
    max_speed: float = 10.0
    efficiency_weight: float = 0.5
    comfort_weight: float = 0.3
    collision_penalty: float = 0.0
    normalize_observation: bool = True
    obs_gap_center: float = 15.0
    obs_gap_scale: float = 10.0
    obs_speed_center: float = 7.5
    obs_speed_scale: float = 5.0
    obs_acceleration_scale: float = 1.0

    def validate(self) -> None:
        """Raises ``ValueError`` naming the first field whose value is physically invalid
        (every number must be finite: ``inf``/``nan`` are refused in any field)."""
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isfinite(value):
                raise ValueError(f"ACCConfig.{field.name} must be a finite number, got {value!r}")
        for field in _POSITIVE_FIELDS:
            _check_positive(field, getattr(self, field))
        for field in _NON_NEGATIVE_FIELDS:
            _check_non_negative(field, getattr(self, field))
        for low, high in _RANGE_FIELDS:
            if getattr(self, low) > getattr(self, high):
                raise ValueError(
                    f"ACCConfig.{low}={getattr(self, low)} exceeds {high}={getattr(self, high)}"
                )
        if int(self.horizon) != self.horizon:
            raise ValueError(f"ACCConfig.horizon must be an integer, got {self.horizon!r}")

    def replace(self, **changes) -> ACCConfig:
        """Returns a copy with ``changes`` applied; unknown field names raise ``ValueError``."""
        unknown = set(changes) - set(CONFIG_FIELDS)
        if unknown:
            raise ValueError(f"unknown ACCConfig field(s) {sorted(unknown)}; known: {CONFIG_FIELDS}")
        return dataclasses.replace(self, **changes)


CONFIG_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(ACCConfig))
_POSITIVE_FIELDS = (
    "dt",
    "horizon",
    "friction",
    "perception",
    "max_drive_acceleration",
    "max_brake_deceleration",
    "drive_axle_load_share",
    "brake_load_share",
    "obs_gap_scale",
    "obs_speed_scale",
    "obs_acceleration_scale",
)
_NON_NEGATIVE_FIELDS = (
    "lead_noise_variance",
    "lead_gain",
    "lead_control_limit",
    "rolling_resistance",
    "drag_coefficient",
    "gap_noise_std",
    "gap_noise_relative",
    "lead_speed_noise_std",
    "init_gap_min",
    "init_speed_min",
    "init_lead_speed_min",
    "safe_distance",
    "min_speed",
    "efficiency_weight",
    "comfort_weight",
    "collision_penalty",
)
_RANGE_FIELDS = (
    ("init_gap_min", "init_gap_max"),
    ("init_speed_min", "init_speed_max"),
    ("init_lead_speed_min", "init_lead_speed_max"),
    ("min_speed", "max_speed"),
)
# Fields that never vary per sub-env: they change shapes or code paths, not values.
_GLOBAL_FIELDS = ("normalize_observation",)


def _check_positive(name: str, value) -> None:
    tensor = torch.as_tensor(value, dtype=torch.float64)
    if not bool(torch.isfinite(tensor).all()) or bool((tensor <= 0).any()):
        raise ValueError(f"ACC parameter {name!r} must be finite and > 0, got {value!r}")


def _check_non_negative(name: str, value) -> None:
    tensor = torch.as_tensor(value, dtype=torch.float64)
    if not bool(torch.isfinite(tensor).all()) or bool((tensor < 0).any()):
        raise ValueError(f"ACC parameter {name!r} must be finite and >= 0, got {value!r}")


ParameterOverride = float | int | Sequence[float] | torch.Tensor


class ACCParameters(NamedTuple):
    """The config broadcast to one tensor of shape ``[N]`` per parameter (per sub-env).

    Derived quantities the equations need every step (tyre limits, noise stds) are
    precomputed here once, so the hot path does no redundant arithmetic.

    Build it with :meth:`build`, never by hand.

    Examples:
        >>> params = ACCParameters.build(ACCConfig(), 3, overrides={"friction": [0.2, 0.5, 1.0]})
        >>> params.drive_limit
        tensor([1.1772, 2.9430, 3.0000])
    """

    dt: torch.Tensor
    half_dt: torch.Tensor
    horizon: torch.Tensor  # int64
    lead_noise_std: torch.Tensor
    lead_gain: torch.Tensor
    lead_gain_times_desired_speed: torch.Tensor
    lead_control_limit: torch.Tensor
    lead_control_min: torch.Tensor  # -lead_control_limit
    max_drive_acceleration: torch.Tensor
    max_brake_deceleration: torch.Tensor
    drive_limit: torch.Tensor  # min(powertrain, tyre traction), m/s^2, > 0
    brake_limit: torch.Tensor  # min(brake system, tyre grip), m/s^2, > 0
    tyre_drive_limit: torch.Tensor  # tyre traction only (lead vehicle), m/s^2
    tyre_brake_min: torch.Tensor  # -(tyre grip) (lead vehicle), m/s^2
    rolling_deceleration: torch.Tensor
    drag_coefficient: torch.Tensor
    gap_noise_std: torch.Tensor  # already multiplied by the perception degradation
    gap_noise_relative: torch.Tensor
    lead_speed_noise_std: torch.Tensor
    init_low: torch.Tensor  # [N, 3]: gap, ego speed, lead speed
    init_width: torch.Tensor  # [N, 3]
    safe_distance: torch.Tensor
    min_speed: torch.Tensor
    max_speed: torch.Tensor
    efficiency_weight: torch.Tensor
    comfort_weight: torch.Tensor
    collision_penalty: torch.Tensor
    obs_center: torch.Tensor  # [N, 4]
    obs_scale: torch.Tensor  # [N, 4]
    obs_inv_scale: torch.Tensor  # [N, 4]
    obs_bias: torch.Tensor  # [N, 4]: -center / scale
    normalize_observation: bool
    has_lead_noise: bool
    perfect_perception: bool
    has_collision_penalty: bool

    @classmethod
    def build(
        cls,
        config: ACCConfig,
        num_envs: int,
        overrides: Mapping[str, ParameterOverride] | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> ACCParameters:
        """Broadcasts ``config`` to ``num_envs`` sub-envs, applying per-sub-env ``overrides``.

        Args:
            config: The shared configuration.
            num_envs: Number of sub-envs ``N``.
            overrides: Optional mapping from a config field name to a scalar, a sequence of
                ``N`` values or a tensor of shape ``[N]`` (one value per sub-env).
            device: Device of the tensors.
            dtype: Floating dtype of the tensors.

        Raises:
            ValueError: If a field name is unknown, an override has the wrong length, or any
                value is physically invalid (e.g. friction <= 0, dt <= 0).
        """
        if not isinstance(config, ACCConfig):
            raise TypeError(f"config must be an ACCConfig, got {type(config).__name__}")
        config.validate()
        overrides = dict(overrides or {})
        unknown = set(overrides) - set(CONFIG_FIELDS)
        if unknown:
            raise ValueError(f"unknown ACC parameter(s) {sorted(unknown)} in overrides; known: {CONFIG_FIELDS}")
        for name in _GLOBAL_FIELDS:
            if name in overrides:
                raise ValueError(f"ACC parameter {name!r} cannot vary per sub-env; set it in ACCConfig")

        def value(name: str) -> torch.Tensor:
            raw = overrides.get(name, getattr(config, name))
            # Built on the CPU in float64 (overrides may come from any device), moved once below.
            tensor = torch.as_tensor(raw).to(device="cpu", dtype=torch.float64).flatten()
            if tensor.numel() == 1:
                tensor = tensor.expand(num_envs)
            elif tensor.numel() != num_envs:
                raise ValueError(
                    f"override for ACC parameter {name!r} has {tensor.numel()} values, expected 1 or {num_envs}"
                )
            return tensor

        values = {name: value(name) for name in CONFIG_FIELDS if name not in _GLOBAL_FIELDS}
        for name in _POSITIVE_FIELDS:
            _check_positive(name, values[name])
        for name in _NON_NEGATIVE_FIELDS:
            _check_non_negative(name, values[name])
        for low, high in _RANGE_FIELDS:
            if bool((values[low] > values[high]).any()):
                raise ValueError(f"ACC parameter {low!r} exceeds {high!r} in at least one sub-env")
        horizon = values["horizon"]
        if bool((horizon != horizon.round()).any()):
            raise ValueError(f"ACC parameter 'horizon' must be integer-valued, got {horizon.tolist()}")

        def to(tensor: torch.Tensor) -> torch.Tensor:
            return tensor.to(device=device, dtype=dtype).contiguous()

        v = values
        tyre_drive = v["friction"] * GRAVITY * v["drive_axle_load_share"]
        tyre_brake = v["friction"] * GRAVITY * v["brake_load_share"]
        # Perception degradation grows without bound as E2 -> 0 and is zero for E2 >= 1.
        degradation = (1.0 / v["perception"] - 1.0).clamp_min(0.0)
        init_low = torch.stack([v["init_gap_min"], v["init_speed_min"], v["init_lead_speed_min"]], -1)
        init_high = torch.stack([v["init_gap_max"], v["init_speed_max"], v["init_lead_speed_max"]], -1)
        speed_center, speed_scale = v["obs_speed_center"], v["obs_speed_scale"]
        obs_center = torch.stack([v["obs_gap_center"], speed_center, speed_center, torch.zeros_like(speed_center)], -1)
        obs_scale = torch.stack([v["obs_gap_scale"], speed_scale, speed_scale, v["obs_acceleration_scale"]], -1)
        return cls(
            dt=to(v["dt"]),
            half_dt=to(0.5 * v["dt"]),
            horizon=horizon.to(device=device, dtype=torch.int64),
            lead_noise_std=to(v["lead_noise_variance"].sqrt()),
            lead_gain=to(v["lead_gain"]),
            lead_gain_times_desired_speed=to(v["lead_gain"] * v["lead_desired_speed"]),
            lead_control_limit=to(v["lead_control_limit"]),
            lead_control_min=to(-v["lead_control_limit"]),
            max_drive_acceleration=to(v["max_drive_acceleration"]),
            max_brake_deceleration=to(v["max_brake_deceleration"]),
            drive_limit=to(torch.minimum(v["max_drive_acceleration"], tyre_drive)),
            brake_limit=to(torch.minimum(v["max_brake_deceleration"], tyre_brake)),
            tyre_drive_limit=to(tyre_drive),
            tyre_brake_min=to(-tyre_brake),
            rolling_deceleration=to(v["rolling_resistance"] * GRAVITY),
            drag_coefficient=to(v["drag_coefficient"]),
            gap_noise_std=to(degradation * v["gap_noise_std"]),
            gap_noise_relative=to(degradation * v["gap_noise_relative"]),
            lead_speed_noise_std=to(degradation * v["lead_speed_noise_std"]),
            init_low=to(init_low),
            init_width=to(init_high - init_low),
            safe_distance=to(v["safe_distance"]),
            min_speed=to(v["min_speed"]),
            max_speed=to(v["max_speed"]),
            efficiency_weight=to(v["efficiency_weight"]),
            comfort_weight=to(v["comfort_weight"]),
            collision_penalty=to(v["collision_penalty"]),
            obs_center=to(obs_center),
            obs_scale=to(obs_scale),
            obs_inv_scale=to(1.0 / obs_scale),
            obs_bias=to(-obs_center / obs_scale),
            normalize_observation=bool(config.normalize_observation),
            has_lead_noise=bool((v["lead_noise_variance"] > 0).any()),
            perfect_perception=bool((degradation == 0).all()),
            has_collision_penalty=bool((v["collision_penalty"] > 0).any()),
        )

    @property
    def num_envs(self) -> int:
        """Number of sub-envs ``N``."""
        return self.dt.shape[0]

    def index(self, mask: torch.Tensor) -> ACCParameters:
        """Returns the parameters of the sub-envs selected by ``mask`` (bool or index tensor)."""
        return ACCParameters(
            *(field[mask] if isinstance(field, torch.Tensor) else field for field in self)
        )


class ACCStep(NamedTuple):
    """What one call of :func:`step_dynamics` returns (all tensors of shape ``[N]`` unless noted)."""

    next_state: torch.Tensor  # [N, 4]
    ego_acceleration: torch.Tensor
    reward: torch.Tensor
    safety_reward: torch.Tensor
    efficiency_reward: torch.Tensor
    comfort_reward: torch.Tensor
    collision: torch.Tensor  # bool


# The functions below are on the hot path of every env step: they use fused torch ops
# (addcmul, clamp with tensor bounds) and precomputed parameters to keep the op count low,
# since at these tensor sizes the per-op dispatch dominates the arithmetic.


def ego_acceleration(action: torch.Tensor, speed: torch.Tensor, params: ACCParameters) -> torch.Tensor:
    """Maps the normalised pedal ``action`` in [-1, 1] to the ego's physical acceleration.

    Throttle (``a > 0``) scales the drive limit, brake (``a < 0``) the brake limit, where each
    limit is the smaller of the actuator's and the tyres' (``mu g`` times the load share);
    rolling resistance and aerodynamic drag are then subtracted. At standstill the speed
    clamp in :func:`step_dynamics` keeps resistance from pushing the car backwards.
    """
    return pedal_acceleration(action, params.drive_limit, params.brake_limit) - driving_resistance(speed, params)


def pedal_acceleration(action: torch.Tensor, drive_limit: torch.Tensor, brake_limit: torch.Tensor) -> torch.Tensor:
    """The pedal's share of :func:`ego_acceleration`: ``action`` (clipped to [-1, 1]) times its limit.

    It does not depend on the speed, so the oracle evaluates it for all steps of an action
    sequence ``[N, T]`` at once (limits ``[N, 1]``); the values are those of the step-by-step call.
    """
    action = action.clamp(-1.0, 1.0)
    return action * torch.where(action >= 0, drive_limit, brake_limit)


def driving_resistance(speed: torch.Tensor, params: ACCParameters) -> torch.Tensor:
    """Rolling resistance plus aerodynamic drag at ``speed``, as a deceleration (m/s^2)."""
    return torch.addcmul(params.rolling_deceleration, params.drag_coefficient, speed * speed)


def lead_acceleration(
    lead_speed: torch.Tensor,
    noise: torch.Tensor | None,
    params: ACCParameters,
    disturbance: torch.Tensor | None = None,
) -> torch.Tensor:
    """The lead's acceleration: saturated P-controller + ``lead_noise_std * noise`` (+ disturbance).

    The result is limited by the tyre grip of the (shared) road, so a lead on ice cannot
    brake harder than ``mu g`` either. ``noise=None`` means no noise.
    """
    control = torch.addcmul(params.lead_gain_times_desired_speed, params.lead_gain, lead_speed, value=-1.0)
    acceleration = torch.clamp(control, min=params.lead_control_min, max=params.lead_control_limit)
    if noise is not None:
        acceleration = torch.addcmul(acceleration, params.lead_noise_std, noise)
    if disturbance is not None:
        acceleration = acceleration + disturbance
    return torch.clamp(acceleration, min=params.tyre_brake_min, max=params.tyre_drive_limit)


def initial_lead_acceleration(lead_speed: torch.Tensor, params: ACCParameters) -> torch.Tensor:
    """The lead's noiseless controller output, used as the initial ``a_lead``."""
    return lead_acceleration(lead_speed, None, params)


def step_dynamics(
    state: torch.Tensor,
    action: torch.Tensor,
    lead_noise: torch.Tensor | None,
    params: ACCParameters,
    lead_disturbance: torch.Tensor | None = None,
) -> ACCStep:
    """Advances the true state by ``dt`` and computes the paper's reward on the new state.

    Integration is semi-implicit: speeds are updated first (and clamped at 0: brakes stop a
    car, they do not reverse it), then the gap with the trapezoidal rule on the speeds.

    Args:
        state: True state ``[N, 4]`` = ``[gap, ego_speed, lead_speed, lead_acceleration]``.
        action: Pedal action ``[N]`` in [-1, 1]; values outside are clipped (for the
            dynamics and the comfort term alike).
        lead_noise: Standard-normal draws ``[N]`` scaled by the lead-noise std, or ``None``
            for a noiseless lead.
        params: Per-sub-env parameters.
        lead_disturbance: Optional extra lead acceleration ``[N]`` (m/s^2), e.g. an adversary's.

    Returns:
        The next state, the ego's realised acceleration, the reward and its three terms, and
        the collision flag (gap <= 0).

    Examples:
        >>> params = ACCParameters.build(ACCConfig(), 2)
        >>> state = torch.tensor([[20.0, 8.0, 5.0, 0.0], [5.0, 8.0, 5.0, 0.0]])
        >>> out = step_dynamics(state, torch.zeros(2), None, params)
        >>> out.safety_reward
        tensor([ 0.0000, -5.2992])
    """
    gap, speed, lead_speed = state[:, 0], state[:, 1], state[:, 2]
    action = action.clamp(-1.0, 1.0)
    dt = params.dt
    accel = ego_acceleration(action, speed, params)
    lead_accel = lead_acceleration(lead_speed, lead_noise, params, lead_disturbance)
    next_speed = torch.addcmul(speed, accel, dt).clamp_min_(0.0)
    next_lead_speed = torch.addcmul(lead_speed, lead_accel, dt).clamp_min_(0.0)
    closing = (lead_speed + next_lead_speed).sub_(speed + next_speed)
    next_gap = torch.addcmul(gap, closing, params.half_dt)
    next_state = stack_state(next_gap, next_speed, next_lead_speed, lead_accel)
    safety, efficiency, comfort = reward_terms(next_gap, next_speed, action, params)
    reward = torch.addcmul(safety, params.efficiency_weight, efficiency).addcmul_(params.comfort_weight, comfort)
    collision = next_gap <= 0
    if params.has_collision_penalty:
        reward = reward - params.collision_penalty * collision
    return ACCStep(next_state, accel, reward, safety, efficiency, comfort, collision)


def reward_terms(
    gap: torch.Tensor, speed: torch.Tensor, action: torch.Tensor, params: ACCParameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's ``(R_safety, R_eff, R_comfort)`` on the post-step gap/speed and the action.

    ``R_safety = min(d - d_safe, 0)`` and ``R_eff = -|v - clip(v, v_min, v_max)|`` are the
    paper's indicator forms written without indicators.
    """
    safety = (gap - params.safe_distance).clamp_max_(0.0)
    efficiency = (torch.clamp(speed, min=params.min_speed, max=params.max_speed) - speed).abs_().neg_()
    comfort = action.abs().neg_()
    return safety, efficiency, comfort


def measure(state: torch.Tensor, noise: torch.Tensor | None, params: ACCParameters) -> torch.Tensor:
    """What the agent's sensors report: the state with perception noise on gap and lead speed.

    Args:
        state: True state ``[N, 4]``.
        noise: Standard-normal draws ``[N, 2]`` (gap, lead speed); ignored (may be ``None``)
            when every sub-env has perfect perception.
        params: Per-sub-env parameters (noise stds are zero at perception >= 1).

    Returns:
        The measured state ``[N, 4]``; the measured gap is clamped at 0 (a range sensor
        never reports a negative distance).
    """
    if params.perfect_perception:
        return state
    if noise is None:
        raise ValueError("measure() needs perception noise draws when perception < 1 in some sub-env")
    gap, speed, lead_speed, lead_accel = state.unbind(-1)
    gap_std = torch.addcmul(params.gap_noise_std, params.gap_noise_relative, gap.abs())
    measured_gap = torch.addcmul(gap, gap_std, noise[:, 0]).clamp_min_(0.0)
    measured_lead_speed = torch.addcmul(lead_speed, params.lead_speed_noise_std, noise[:, 1])
    return stack_state(measured_gap, speed, measured_lead_speed, lead_accel)


def observe(state: torch.Tensor, noise: torch.Tensor | None, params: ACCParameters) -> torch.Tensor:
    """The agent's observation: :func:`measure` then, if configured, per-component normalisation."""
    measured = measure(state, noise, params)
    if params.normalize_observation:
        return torch.addcmul(params.obs_bias, measured, params.obs_inv_scale)
    return measured


def stack_state(gap: torch.Tensor, speed: torch.Tensor, lead_speed: torch.Tensor, lead_accel: torch.Tensor) -> torch.Tensor:
    """Packs four ``[N]`` components into a contiguous state ``[N, 4]``.

    Row-major on purpose: a component-major layout makes the per-step column reads cheaper
    but every downstream ``torch.stack`` of the trajectory (``env.rollout``, collectors)
    about 3x slower, which costs more.
    """
    return torch.stack([gap, speed, lead_speed, lead_accel], -1)


def initial_state_from_uniform(uniform: torch.Tensor, params: ACCParameters) -> torch.Tensor:
    """Maps uniform draws ``[N, 3]`` in [0, 1) to initial states ``[N, 4]`` in the configured ranges.

    The lead starts with its noiseless controller acceleration.
    """
    gap_speed_lead = torch.addcmul(params.init_low, uniform, params.init_width)
    gap, speed, lead_speed = gap_speed_lead.unbind(-1)
    return stack_state(gap, speed, lead_speed, initial_lead_acceleration(lead_speed, params))


def sample_initial_state(
    params: ACCParameters, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draws ``[N, 4]`` initial states uniformly from the configured ranges."""
    uniform = torch.rand(
        params.init_low.shape, generator=generator, device=params.init_low.device, dtype=params.init_low.dtype
    )
    return initial_state_from_uniform(uniform, params)
