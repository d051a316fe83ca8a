"""Structured configuration of the SRPO highway task and its translation to highway-env.

Kept free of highway-env imports so that recipes can build OmegaConf structured
configs from these dataclasses cheaply. Public names are re-exported by
:mod:`torchrl_srpo.envs.highway`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

HIGHWAY_BACKENDS: tuple[str, ...] = ("batched", "highway_env")
"""Simulators of the highway task: our batched torch re-implementation, or highway-env itself."""

NOISY_IDM_VEHICLE_PATH = "torchrl_srpo.envs.highway.task.NoisyIDMVehicle"
IDM_VEHICLE_PATH = "highway_env.vehicle.behavior.IDMVehicle"
VEHICLE_SPEED_RANGE: tuple[float, float] = (-40.0, 40.0)
"""highway-env's ``Vehicle.MIN_SPEED``, ``Vehicle.MAX_SPEED`` [m/s]: the range its vehicles' speed is held to."""

REWARD_TERM_NAMES: tuple[str, ...] = (
    "velocity",
    "headway",
    "impulsivity",
    "risk",
    "lane",
    "crash",
)
"""Names of the six reward terms, in the paper's order (R_vel ... R_crash)."""

NOISE_RESAMPLING_MODES: tuple[str, ...] = ("frame", "policy_step")


def _check_finite_fields(config: object) -> None:
    """Refuses ``inf``/``nan`` in any number field of a highway config dataclass, naming it."""
    for name, value in vars(config).items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{type(config).__name__}.{name} must be a finite number, got {value!r}")


@dataclass
class HighwayRewardConfig:
    """Coefficients of the paper's six-term highway reward (Section VI-A); defaults are the paper's.

    Attributes:
        min_speed: v_min [m/s]; slower driving is penalised linearly (R_vel).
        max_speed: v_max [m/s]; faster driving is penalised linearly (R_vel).
        desired_time_headway: T_des [s]; shorter headways are penalised linearly (R_head).
        safe_distance: d_safe [m]; shorter gaps to the leader are penalised linearly (R_risk).
        lane_change_cost: c_lane, paid once per detected lane change (R_lane).
        steering_cost: c_delta, multiplies the |steering angle| in rad (R_lane).
        crash_penalty: r_crash, paid (negated) on collision or off-road (R_crash).
        survival_bonus: r_surv, earned on every other step (R_crash).
        normalize: highway-env's ``normalize_reward`` convention: the reward is the six
            terms' sum mapped affinely into [0, 1] by :func:`highway_reward_bounds`
            (clipped), and 0 on a collision or off-road step, so that every surviving step
            earns at least as much as ending the episode. The reward terms stay the raw
            paper terms (docs/highway.md, "Normalised reward"). Off (default): the reward
            is the raw sum.

    Examples:
        >>> HighwayRewardConfig().safe_distance
        30.0
        >>> HighwayRewardConfig(normalize=True).normalize
        True
    """

    min_speed: float = 25.0
    max_speed: float = 30.0
    desired_time_headway: float = 2.0
    safe_distance: float = 30.0
    lane_change_cost: float = 0.5
    steering_cost: float = 5.0
    crash_penalty: float = 5.0
    survival_bonus: float = 2.0
    normalize: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.normalize, bool):
            raise ValueError(f"HighwayRewardConfig.normalize must be a bool, got {self.normalize!r}")
        _check_finite_fields(self)
        if self.min_speed > self.max_speed:
            raise ValueError(
                f"HighwayRewardConfig.min_speed ({self.min_speed}) must not exceed "
                f"max_speed ({self.max_speed})"
            )
        for name in ("desired_time_headway", "safe_distance"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"HighwayRewardConfig.{name} must be >= 0, got {getattr(self, name)}"
                )


@dataclass(frozen=True)
class HighwayRewardBounds:
    """Bounds of the per-step sum of the paper's six reward terms on a surviving step.

    Attributes:
        lower: the sum's lower bound (every term at its worst, R_crash = +r_surv).
        upper: its upper bound (every penalty 0, R_crash = +r_surv).
        terms: the lower bound of each term, by name (``"crash"``: +r_surv).

    Examples:
        >>> bounds = task_reward_bounds(HighwayConfig())
        >>> bounds.lower, bounds.upper
        (-108.5, 2.0)
        >>> bounds.normalize(2.0, crashed=False), bounds.normalize(-108.5, crashed=False)
        (1.0, 0.0)
        >>> bounds.normalize(1.0, crashed=True)
        0.0
    """

    lower: float
    upper: float
    terms: dict[str, float]

    @property
    def span(self) -> float:
        return self.upper - self.lower

    def normalize(self, raw: float, crashed: bool) -> float:
        """The normalised reward of a step whose terms sum to ``raw``: 0 if ``crashed`` (or
        off-road), else ``(raw - lower) / (upper - lower)`` clipped to [0, 1]."""
        if crashed:
            return 0.0
        return min(max((raw - self.lower) / self.span, 0.0), 1.0)


def highway_reward_bounds(
    reward: HighwayRewardConfig,
    acceleration_range: tuple[float, float],
    steering_range: tuple[float, float],
    speed_range: tuple[float, float] = VEHICLE_SPEED_RANGE,
) -> HighwayRewardBounds:
    """Bounds of the per-step reward sum over the action limits and the vehicles' speed range.

    On a surviving step, with the commanded acceleration in ``[a_lo, a_hi]``, the steering
    angle in ``[delta_lo, delta_hi]`` and the forward speed ``v`` in ``[v_lo, v_hi]``:

    * R_vel  >= -max(v_min - v_lo, v_hi - v_max, 0)
    * R_head >= -T_des                 (THW >= 0)
    * R_imp  >= -(a_hi - a_lo)         (a_t, a_{t-1} in the range; a_{-1} = 0)
    * R_risk >= -d_safe                (gap >= 0)
    * R_lane >= -c_lane - c_delta max(|delta_lo|, |delta_hi|)
    * R_crash = +r_surv

    and the sum is at most ``r_surv`` (every penalty 0). highway-env lets a vehicle's speed
    overshoot ``v_hi`` by up to ``a_hi / simulation_frequency`` for a frame, which the
    normalisation's clipping absorbs.

    Args:
        reward: the reward coefficients (``lane_change_cost``, ``steering_cost`` >= 0).
        acceleration_range: ``(a_lo, a_hi)`` [m/s^2], e.g. ``(-6, 6)``.
        steering_range: ``(delta_lo, delta_hi)`` [rad], e.g. ``(-0.2, 0.2)``.
        speed_range: ``(v_lo, v_hi)`` [m/s]; default highway-env's.

    Examples:
        >>> bounds = highway_reward_bounds(HighwayRewardConfig(), (-6.0, 6.0), (-0.2, 0.2))
        >>> bounds.terms["velocity"], bounds.lower
        (-65.0, -108.5)
    """
    c = reward
    (low_acceleration, high_acceleration), (low_steering, high_steering) = acceleration_range, steering_range
    low_speed, high_speed = speed_range
    for name in ("lane_change_cost", "steering_cost"):
        if getattr(c, name) < 0:
            raise ValueError(f"HighwayRewardConfig.{name} must be >= 0 for reward bounds, got {getattr(c, name)}")
    terms = {
        "velocity": -max(c.min_speed - low_speed, high_speed - c.max_speed, 0.0),
        "headway": -float(c.desired_time_headway),
        "impulsivity": -float(high_acceleration - low_acceleration),
        "risk": -float(c.safe_distance),
        "lane": -float(c.lane_change_cost) - float(c.steering_cost) * max(abs(low_steering), abs(high_steering)),
        "crash": float(c.survival_bonus),
    }
    terms = {name: float(value) + 0.0 for name, value in terms.items()}  # no -0.0
    upper = float(c.survival_bonus)
    lower = sum(terms.values())
    if not upper > lower:
        raise ValueError(
            f"highway_reward_bounds: the reward sum's bounds [{lower}, {upper}] are empty; "
            "HighwayRewardConfig.normalize needs a penalty that can be non-zero"
        )
    return HighwayRewardBounds(lower=lower, upper=upper, terms=terms)


def task_reward_bounds(config: HighwayConfig) -> HighwayRewardBounds:
    """:func:`highway_reward_bounds` of a task: its reward, ``[-A, A]``, ``[-delta_max, delta_max]``.

    Examples:
        >>> task_reward_bounds(HighwayConfig()).upper
        2.0
    """
    return highway_reward_bounds(
        config.reward,
        (-float(config.acceleration_limit), float(config.acceleration_limit)),
        (-float(config.steering_limit), float(config.steering_limit)),
    )


@dataclass
class HighwayAdversaryConfig:
    """The paper's perturbed test environment (Section VI-A); defaults are the paper's.

    Attributes:
        vehicles_count: number of other vehicles (20 instead of the nominal 8).
        acceleration_noise_std: sigma_long [m/s^2], Gaussian noise on each
            IDM/MOBIL vehicle's acceleration.
        yaw_rate_noise_std: sigma_lat [rad/s], Gaussian noise on each IDM/MOBIL
            vehicle's yaw rate, converted to a wheel angle by the bicycle model.
        noise_resampling: ``"frame"`` draws new noise at every simulation frame
            (when IDM/MOBIL recompute their control); ``"policy_step"`` draws it
            once per agent step and holds it.

    Examples:
        >>> HighwayAdversaryConfig().vehicles_count
        20
    """

    vehicles_count: int = 20
    acceleration_noise_std: float = 2.0
    yaw_rate_noise_std: float = 0.2
    noise_resampling: str = "frame"

    def __post_init__(self) -> None:
        _check_finite_fields(self)
        if self.noise_resampling not in ("frame", "policy_step"):
            raise ValueError(
                "HighwayAdversaryConfig.noise_resampling must be 'frame' or 'policy_step', "
                f"got {self.noise_resampling!r}"
            )
        for name in ("acceleration_noise_std", "yaw_rate_noise_std"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"HighwayAdversaryConfig.{name} must be >= 0, got {getattr(self, name)}"
                )


@dataclass
class HighwayConfig:
    """Every setting of the SRPO ``highway-v0`` task; defaults reproduce the paper.

    Settings the paper does not give keep ``highway-v0``'s defaults, except
    ``offroad_terminal`` and the observation options documented in docs/highway.md.

    Attributes:
        lanes_count: number of lanes (highway-v0 default).
        vehicles_count: other vehicles during training (paper: 8).
        vehicles_density: highway-env's spawn density (highway-v0 default).
        duration: episode length [s] before truncation (highway-v0 default).
        simulation_frequency: physics frequency [Hz] (highway-v0 default).
        policy_frequency: agent decisions per second [Hz] (highway-v0 default).
        ego_spacing: highway-env's ego spawn spacing (highway-v0 default).
        acceleration_limit: actions in [-1, 1] map to [-limit, limit] m/s^2 (paper: 6).
        steering_limit: actions in [-1, 1] map to [-limit, limit] rad (paper: 0.2).
        observed_vehicles: rows of the Kinematics observation, ego included (paper: 5).
        observation_see_behind: the nearest vehicles may be behind the ego.
        observation_normalize: highway-env's feature normalisation (off: the
            paper's observation is absolute; highway-env's ranges would clip
            absolute x to +-200 m).
        flatten_observation: emit the 5x4 observation as a flat 20-vector (for MLPs).
        offroad_terminal: end the episode when the ego leaves the road.
        reward: the reward coefficients.
        adversary: the perturbed test environment.
        backend: the simulator the recipes *train* on: ``"batched"``
            (:class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`, ``env.num_envs``
            scenes in one process) or ``"highway_env"`` (highway-env itself, one
            ``ParallelEnv`` worker per env). Evaluation always runs on highway-env.

    Examples:
        >>> config = HighwayConfig(vehicles_count=4)
        >>> config.reward.min_speed, config.adversary.vehicles_count
        (25.0, 20)
    """

    lanes_count: int = 4
    vehicles_count: int = 8
    vehicles_density: float = 1.0
    duration: int = 40
    simulation_frequency: int = 15
    policy_frequency: int = 1
    ego_spacing: float = 2.0
    acceleration_limit: float = 6.0
    steering_limit: float = 0.2
    observed_vehicles: int = 5
    observation_see_behind: bool = True
    observation_normalize: bool = False
    flatten_observation: bool = True
    offroad_terminal: bool = True
    reward: HighwayRewardConfig = field(default_factory=HighwayRewardConfig)
    adversary: HighwayAdversaryConfig = field(default_factory=HighwayAdversaryConfig)
    backend: str = "batched"

    def __post_init__(self) -> None:
        _check_finite_fields(self)
        if self.backend not in HIGHWAY_BACKENDS:
            raise ValueError(f"HighwayConfig.backend must be one of {HIGHWAY_BACKENDS}, got {self.backend!r}")
        for name in ("lanes_count", "vehicles_count", "duration", "simulation_frequency", "policy_frequency",
                     "observed_vehicles"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"HighwayConfig.{name} must be an integer, got {value!r}")
        for name in ("vehicles_density", "ego_spacing", "acceleration_limit", "steering_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"HighwayConfig.{name} must be a finite number, got {value!r}")
        positive = (
            "lanes_count",
            "vehicles_density",  # highway-env divides by it
            "ego_spacing",
            "duration",
            "simulation_frequency",
            "policy_frequency",
            "acceleration_limit",
            "steering_limit",
            "observed_vehicles",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"HighwayConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.vehicles_count < 0:
            raise ValueError(f"HighwayConfig.vehicles_count must be >= 0, got {self.vehicles_count}")
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(
                f"HighwayConfig.simulation_frequency ({self.simulation_frequency}) must be a "
                f"multiple of policy_frequency ({self.policy_frequency})"
            )
        # OmegaConf / dict round-trips may hand us plain mappings for the nested configs.
        if isinstance(self.reward, dict):
            self.reward = HighwayRewardConfig(**self.reward)
        if isinstance(self.adversary, dict):
            self.adversary = HighwayAdversaryConfig(**self.adversary)
        if self.reward.normalize:
            task_reward_bounds(self)  # refuses coefficients the bounds do not hold for


KINEMATIC_FEATURES = ["x", "y", "vx", "vy"]


def highway_env_config(config: HighwayConfig, adversarial: bool = False) -> dict:
    """Full highway-env config dict of the task (whole sub-dicts: ``configure`` replaces them).

    Args:
        config: the task settings.
        adversarial: build the perturbed test environment (noisy IDM/MOBIL
            traffic, ``config.adversary.vehicles_count`` vehicles).

    Examples:
        >>> highway_env_config(HighwayConfig())["action"]["acceleration_range"]
        [-6.0, 6.0]
        >>> highway_env_config(HighwayConfig(), adversarial=True)["vehicles_count"]
        20
    """
    adversary = config.adversary
    return {
        "observation": {
            "type": "Kinematics",
            "vehicles_count": config.observed_vehicles,
            "features": list(KINEMATIC_FEATURES),
            "absolute": True,
            "normalize": config.observation_normalize,
            "clip": False,
            "see_behind": config.observation_see_behind,
            "order": "sorted",
        },
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": [-float(config.acceleration_limit), float(config.acceleration_limit)],
            "steering_range": [-float(config.steering_limit), float(config.steering_limit)],
            "longitudinal": True,
            "lateral": True,
            "dynamical": False,
            "clip": True,
        },
        "lanes_count": config.lanes_count,
        "vehicles_count": adversary.vehicles_count if adversarial else config.vehicles_count,
        "vehicles_density": config.vehicles_density,
        "duration": config.duration,
        "simulation_frequency": config.simulation_frequency,
        "policy_frequency": config.policy_frequency,
        "ego_spacing": config.ego_spacing,
        "offroad_terminal": config.offroad_terminal,
        "other_vehicles_type": NOISY_IDM_VEHICLE_PATH if adversarial else IDM_VEHICLE_PATH,
        "srpo_reward": asdict(config.reward),
        "npc_noise": {
            "acceleration_std": adversary.acceleration_noise_std if adversarial else 0.0,
            "yaw_rate_std": adversary.yaw_rate_noise_std if adversarial else 0.0,
            "resample": adversary.noise_resampling,
        },
        "flatten_observation": config.flatten_observation,
    }
