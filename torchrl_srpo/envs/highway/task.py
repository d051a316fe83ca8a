"""Simulator-side pieces of the SRPO highway task (gymnasium level, no TorchRL).

This private module holds what has to live *inside* highway-env: the paper's
six-term reward computed from the simulator state, the Gaussian control noise
of the adversarial test's IDM/MOBIL vehicles, and the ``highway-v0`` subclass
tying both together. The public, TorchRL-facing API is in
:mod:`torchrl_srpo.envs.highway.env`.
"""
from __future__ import annotations

import math
import os

# highway-env imports pygame for its viewer; make sure nothing ever needs a display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from highway_env import utils  # noqa: E402
from highway_env.envs.common.action import ContinuousAction  # noqa: E402
from highway_env.envs.highway_env import HighwayEnv  # noqa: E402
from highway_env.road.road import Road  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from torchrl_srpo.envs.highway.config import (  # noqa: E402
    NOISE_RESAMPLING_MODES,
    NOISY_IDM_VEHICLE_PATH,
    REWARD_TERM_NAMES,
    HighwayConfig,
    HighwayRewardConfig,
    highway_env_config,
    highway_reward_bounds,
)

def forward_speed(vehicle: Vehicle) -> float:
    """Speed of ``vehicle`` projected on the direction of its lane [m/s].

    Examples:
        >>> env = SRPOHighwayEnv()
        >>> round(forward_speed(env.vehicle), 1)
        25.0
    """
    if vehicle.lane is None:
        return float(vehicle.speed * math.cos(vehicle.heading))
    longitudinal, _ = vehicle.lane.local_coordinates(vehicle.position)
    lane_heading = vehicle.lane.heading_at(longitudinal)
    return float(vehicle.speed * math.cos(vehicle.heading - lane_heading))


def gap_to_leader(vehicle: Vehicle, road: Road) -> float:
    """Bumper-to-bumper distance to the vehicle ahead in ``vehicle``'s lane [m].

    The leader is highway-env's ``road.neighbour_vehicles(vehicle)[0]`` (the
    closest vehicle ahead whose centre lies in the ego lane, 1 m margin).
    Overlapping vehicles give 0; no leader gives ``inf``.

    Examples:
        >>> env = SRPOHighwayEnv()
        >>> gap_to_leader(env.vehicle, env.road) >= 0.0
        True
    """
    leader, _ = road.neighbour_vehicles(vehicle, vehicle.lane_index)
    if leader is None:
        return math.inf
    centre_distance = vehicle.lane_distance_to(leader)
    return max(centre_distance - (vehicle.LENGTH + leader.LENGTH) / 2.0, 0.0)


def time_headway(gap: float, speed: float) -> float:
    """Time headway THW = gap / speed [s]; ``inf`` when not closing in (speed <= 0) or no leader.

    Examples:
        >>> time_headway(50.0, 25.0)
        2.0
        >>> time_headway(10.0, 0.0)
        inf
    """
    if speed <= 0.0 or math.isinf(gap):
        return math.inf
    return gap / speed


def highway_reward_terms(
    vehicle: Vehicle,
    road: Road,
    acceleration: float,
    previous_acceleration: float,
    steering: float,
    lane_changed: bool,
    coefficients: HighwayRewardConfig,
) -> dict[str, float]:
    """The six terms of the paper's highway reward for the ego ``vehicle``'s current state.

    Args:
        vehicle: the ego vehicle, in the state reached after the action.
        road: the road holding the ego and the other vehicles.
        acceleration: the commanded ego acceleration a_t of this step [m/s^2].
        previous_acceleration: a_{t-1} [m/s^2] (0 on an episode's first step).
        steering: the commanded ego steering angle delta_t [rad].
        lane_changed: whether the ego's lane index changed during the step.
        coefficients: the reward coefficients.

    Returns:
        A dict keyed by :data:`REWARD_TERM_NAMES`; the reward is their sum.

    Examples:
        >>> env = SRPOHighwayEnv()
        >>> terms = highway_reward_terms(env.vehicle, env.road, 0.0, 0.0, 0.0, False,
        ...                              HighwayRewardConfig())
        >>> terms["crash"]
        2.0
    """
    c = coefficients
    speed = forward_speed(vehicle)
    gap = gap_to_leader(vehicle, road)
    headway = time_headway(gap, speed)
    crashed_or_off_road = bool(vehicle.crashed) or not vehicle.on_road
    return {
        "velocity": -(max(c.min_speed - speed, 0.0) + max(speed - c.max_speed, 0.0)),
        "headway": -(c.desired_time_headway - headway)
        if headway <= c.desired_time_headway
        else 0.0,
        "impulsivity": -abs(acceleration - previous_acceleration),
        "risk": -(c.safe_distance - gap) if gap < c.safe_distance else 0.0,
        "lane": -c.lane_change_cost * float(lane_changed) - c.steering_cost * abs(steering),
        "crash": -c.crash_penalty if crashed_or_off_road else c.survival_bonus,
    }


def steering_for_yaw_rate(yaw_rate: float, speed: float, length: float) -> float:
    """Front-wheel angle giving ``yaw_rate`` in highway-env's kinematic bicycle model.

    highway-env integrates ``heading += v sin(beta) / (L/2) dt`` with the slip
    angle ``beta = atan(tan(delta) / 2)``; this inverts it (as
    ``ControlledVehicle.steering_control`` does), clipping ``sin(beta)`` to [-1, 1].

    Examples:
        >>> delta = steering_for_yaw_rate(0.2, 25.0, 5.0)
        >>> abs(yaw_rate_for_steering(delta, 25.0, 5.0) - 0.2) < 1e-9
        True
    """
    # math, not numpy: this runs for every vehicle at every frame, on Python floats.
    sin_slip = min(max(yaw_rate * (length / 2.0) / utils.not_zero(speed), -1.0), 1.0)
    return math.atan(2.0 * math.tan(math.asin(sin_slip)))


def yaw_rate_for_steering(steering: float, speed: float, length: float) -> float:
    """Yaw rate [rad/s] produced by front-wheel angle ``steering`` at ``speed`` (bicycle model).

    Examples:
        >>> yaw_rate_for_steering(0.0, 25.0, 5.0)
        0.0
    """
    slip = math.atan(0.5 * math.tan(steering))
    return speed * math.sin(slip) / (length / 2.0)


class NoisyIDMVehicle(IDMVehicle):
    """IDM/MOBIL vehicle whose control is perturbed by zero-mean Gaussian noise.

    The acceleration gets ``N(0, acceleration_noise_std^2)`` [m/s^2]. The
    lateral noise is specified as a yaw rate, ``N(0, yaw_rate_noise_std^2)``
    [rad/s] (the paper's sigma_lat is in rad/s, while highway-env steers with a
    wheel angle): it is added to the yaw rate the IDM steering would produce
    and converted back to a wheel angle by the bicycle model, then clipped to
    ``MAX_STEERING_ANGLE``. The acceleration is not re-clipped: the noise models
    unmodelled variability on top of the IDM command.

    Noise is drawn from ``road.np_random`` (seeded by the env's reset), either at
    every simulation frame (``resample_every_frame=True``) or when
    :meth:`resample_control_noise` is called (the env does that once per policy step).
    The standard deviations are instance attributes set by the env, so nominal
    and adversarial envs can share a process.

    Examples:
        >>> env = SRPOHighwayEnv(highway_env_config(HighwayConfig(), adversarial=True))
        >>> npc = env.road.vehicles[1]
        >>> npc.acceleration_noise_std
        2.0
    """

    acceleration_noise_std: float = 0.0
    yaw_rate_noise_std: float = 0.0
    resample_every_frame: bool = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.acceleration_noise = 0.0
        self.yaw_rate_noise = 0.0

    def configure_noise(
        self, acceleration_std: float, yaw_rate_std: float, resample_every_frame: bool
    ) -> None:
        """Set the noise standard deviations and when the noise is redrawn."""
        self.acceleration_noise_std = float(acceleration_std)
        self.yaw_rate_noise_std = float(yaw_rate_std)
        self.resample_every_frame = bool(resample_every_frame)

    def resample_control_noise(self) -> None:
        """Draw a new (acceleration, yaw rate) perturbation."""
        acceleration_noise, yaw_rate_noise = self.road.np_random.normal(
            0.0, (self.acceleration_noise_std, self.yaw_rate_noise_std)
        )
        self.acceleration_noise = float(acceleration_noise)
        self.yaw_rate_noise = float(yaw_rate_noise)

    def act(self, action: dict | str = None) -> None:
        super().act(action)
        if self.crashed:
            return
        if self.resample_every_frame:
            self.resample_control_noise()
        nominal_yaw_rate = yaw_rate_for_steering(
            self.action["steering"], self.speed, self.LENGTH
        )
        steering = steering_for_yaw_rate(
            nominal_yaw_rate + self.yaw_rate_noise, self.speed, self.LENGTH
        )
        max_steering = self.MAX_STEERING_ANGLE
        self.action = {
            "acceleration": float(self.action["acceleration"]) + self.acceleration_noise,
            "steering": min(max(steering, -max_steering), max_steering),
        }


class SRPOHighwayEnv(HighwayEnv):
    """``highway-v0`` with the SRPO paper's reward and optional noisy traffic.

    Its default config is the paper's task
    (``highway_env_config(HighwayConfig())``). Extra highway-env config keys:

    * ``"srpo_reward"``: the fields of :class:`HighwayRewardConfig`.
    * ``"npc_noise"``: ``{"acceleration_std", "yaw_rate_std", "resample"}``;
      used when ``other_vehicles_type`` is :class:`NoisyIDMVehicle`.
    * ``"flatten_observation"``: return the observation as a flat vector.

    The reward is the sum of :func:`highway_reward_terms` evaluated on the state
    after the step; with ``srpo_reward["normalize"]`` that sum mapped into [0, 1] by
    :func:`~torchrl_srpo.envs.highway.config.highway_reward_bounds` over the action ranges
    (0 on a collision or off-road step). The raw terms are in ``info["rewards"]`` (zeros
    after a reset), the step's reward in :attr:`last_reward`. Actions must go through
    highway-env's ``ContinuousAction`` with both axes.

    Examples:
        >>> env = SRPOHighwayEnv({"vehicles_count": 3})
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(2))
        >>> sorted(info["rewards"]) == sorted(REWARD_TERM_NAMES)
        True
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(highway_env_config(HighwayConfig(), adversarial=False))
        return config

    def define_spaces(self) -> None:
        super().define_spaces()
        # exact type: DiscreteAction subclasses ContinuousAction but takes integer actions
        if type(self.action_type) is not ContinuousAction:
            raise ValueError(
                "SRPOHighwayEnv needs config['action']['type'] == 'ContinuousAction', got "
                f"{self.config['action'].get('type')!r}"
            )
        if not (self.action_type.longitudinal and self.action_type.lateral):
            raise ValueError(
                "SRPOHighwayEnv needs both config['action']['longitudinal'] and "
                f"config['action']['lateral'] True, got {self.config['action']}"
            )
        if self.config["flatten_observation"]:
            box = self.observation_space
            self.observation_space = spaces.Box(
                low=box.low.reshape(-1), high=box.high.reshape(-1), dtype=box.dtype
            )

    def _reset(self) -> None:
        self._reward_coefficients = HighwayRewardConfig(**self.config["srpo_reward"])
        self._reward_bounds = None
        if self._reward_coefficients.normalize:
            self._reward_bounds = highway_reward_bounds(
                self._reward_coefficients,
                tuple(self.action_type.acceleration_range),
                tuple(self.action_type.steering_range),
                speed_range=(Vehicle.MIN_SPEED, Vehicle.MAX_SPEED),
            )
        noise = self.config["npc_noise"]
        if noise["resample"] not in NOISE_RESAMPLING_MODES:
            raise ValueError(
                f"config['npc_noise']['resample'] must be one of {NOISE_RESAMPLING_MODES}, "
                f"got {noise['resample']!r}"
            )
        super()._reset()
        self._previous_acceleration = 0.0
        self._command = {"acceleration": 0.0, "steering": 0.0}
        self._lane_id_before_step = self.vehicle.lane_index[2]
        self._reward_terms = dict.fromkeys(REWARD_TERM_NAMES, 0.0)
        self.last_reward = 0.0
        self._noisy_vehicles = [
            v for v in self.road.vehicles if isinstance(v, NoisyIDMVehicle)
        ]
        for vehicle in self._noisy_vehicles:
            vehicle.configure_noise(
                noise["acceleration_std"],
                noise["yaw_rate_std"],
                resample_every_frame=noise["resample"] == "frame",
            )

    def _format_observation(self, observation: np.ndarray) -> np.ndarray:
        if self.config["flatten_observation"]:
            return observation.reshape(-1)
        return observation

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        observation, info = super().reset(seed=seed, options=options)
        return self._format_observation(observation), info

    def step(self, action: np.ndarray):
        wide = np.asarray(action, dtype=np.float64)
        if wide.shape != (2,):
            raise ValueError(f"SRPOHighwayEnv: the action must have shape (2,) (acceleration, steering), "
                             f"got shape {wide.shape}")
        if not np.isfinite(wide).all():
            raise ValueError(f"SRPOHighwayEnv: non-finite action {wide.tolist()} (acceleration, steering)")
        self._lane_id_before_step = self.vehicle.lane_index[2]
        self._command = self.action_type.get_action(wide)
        observation, reward, terminated, truncated, info = super().step(action)
        self._previous_acceleration = float(self._command["acceleration"])
        return self._format_observation(observation), reward, terminated, truncated, info

    def _simulate(self, action=None) -> None:
        for vehicle in self._noisy_vehicles:
            if not vehicle.resample_every_frame:
                vehicle.resample_control_noise()
        super()._simulate(action)

    def _reward(self, action: np.ndarray) -> float:
        self._reward_terms = highway_reward_terms(
            self.vehicle,
            self.road,
            acceleration=float(self._command["acceleration"]),
            previous_acceleration=self._previous_acceleration,
            steering=float(self._command["steering"]),
            lane_changed=self.vehicle.lane_index[2] != self._lane_id_before_step,
            coefficients=self._reward_coefficients,
        )
        reward = float(sum(self._reward_terms.values()))
        if self._reward_bounds is not None:
            crashed_or_off_road = bool(self.vehicle.crashed) or not self.vehicle.on_road
            reward = self._reward_bounds.normalize(reward, crashed_or_off_road)
        self.last_reward = reward
        return reward

    def _rewards(self, action: np.ndarray) -> dict[str, float]:
        return dict(self._reward_terms)
