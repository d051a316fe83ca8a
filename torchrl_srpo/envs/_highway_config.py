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

NOISY_IDM_VEHICLE_PATH = "torchrl_srpo.envs._highway_sim.NoisyIDMVehicle"
IDM_VEHICLE_PATH = "highway_env.vehicle.behavior.IDMVehicle"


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

    Examples:
        >>> HighwayRewardConfig().safe_distance
        30.0
    """

    min_speed: float = 25.0
    max_speed: float = 30.0
    desired_time_headway: float = 2.0
    safe_distance: float = 30.0
    lane_change_cost: float = 0.5
    steering_cost: float = 5.0
    crash_penalty: float = 5.0
    survival_bonus: float = 2.0

    def __post_init__(self) -> None:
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
            (:class:`~torchrl_srpo.envs.highway_batched.BatchedHighwayEnv`, ``env.num_envs``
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
