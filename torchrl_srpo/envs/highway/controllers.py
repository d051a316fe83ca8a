"""Fixed reference controllers for highway-v0: what simple behaviours score under the paper's reward.

Each is a TensorDict policy on the Kinematics observation as our config builds it (absolute
``[x, y, vx, vy]`` rows, ego first, missing vehicles as zero rows; flat or ``[5, 4]``) that
writes ``"action"`` in ``[-1, 1]^2`` (acceleration, steering), batched over any leading
dimensions, for either highway backend. They put the learned policies' returns into context
(``scripts/highway_planner.py`` scores them beside the planner and the random policy).
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from torchrl_srpo.envs.highway.simulator import LANE_WIDTH, VEHICLE_LENGTH
from torchrl_srpo.envs.highway.config import HighwayConfig

__all__ = ["REFERENCE_CONTROLLERS", "idm_policy", "lane_keeping_policy", "road_exit_policy"]


def _ego_and_others(td: TensorDictBase, observation_key: NestedKey) -> tuple[torch.Tensor, torch.Tensor]:
    rows = td[observation_key].double()
    rows = rows.reshape(*rows.shape[:-1], -1, 4) if rows.shape[-1] != 4 else rows
    return rows[..., 0, :], rows[..., 1:, :]


def _lane_keeping_steering(ego: torch.Tensor) -> torch.Tensor:
    lane_y = torch.round(ego[..., 1] / LANE_WIDTH) * LANE_WIDTH
    return -0.02 * (ego[..., 1] - lane_y) - 0.05 * ego[..., 3]


def _write(td: TensorDictBase, acceleration: torch.Tensor, steering: torch.Tensor, config: HighwayConfig,
           action_key: NestedKey) -> TensorDictBase:
    action = torch.stack((acceleration / config.acceleration_limit, steering / config.steering_limit), -1)
    return td.set(action_key, action.clamp(-1, 1).to(torch.float32))


def lane_keeping_policy(
    config: HighwayConfig | None = None, target_speed: float = 27.0, *,
    observation_key: NestedKey = "observation", action_key: NestedKey = "action",
) -> Callable[[TensorDictBase], TensorDictBase]:
    """Steer to the nearest lane centre, accelerate towards ``target_speed``; ignores traffic.

    The alignment tests' controller (:func:`~torchrl_srpo.envs.highway.alignment.lane_keeping_action`
    runs it on one highway-env observation).

    Examples:
        >>> policy = lane_keeping_policy()
        >>> from tensordict import TensorDict
        >>> td = policy(TensorDict({"observation": torch.tensor([[0.0, 5.0, 25.0, 0.0] + [0.0] * 16])}, [1]))
        >>> td["action"]  # speed up by 1 m/s^2 of 6; steer back towards y = 4
        tensor([[ 0.1667, -0.1000]])
    """
    config = HighwayConfig() if config is None else config

    def policy(td: TensorDictBase) -> TensorDictBase:
        ego, _ = _ego_and_others(td, observation_key)
        return _write(td, 0.5 * (target_speed - ego[..., 2]), _lane_keeping_steering(ego), config, action_key)

    return policy


def idm_policy(
    config: HighwayConfig | None = None, target_speed: float = 26.0, time_headway: float = 1.0, *,
    min_gap: float = 10.0, max_acceleration: float = 3.0, comfort_deceleration: float = 5.0,
    observation_key: NestedKey = "observation", action_key: NestedKey = "action",
) -> Callable[[TensorDictBase], TensorDictBase]:
    """Keep the lane; the Intelligent Driver Model's acceleration behind the nearest leader seen.

    The leader is the nearest observed vehicle ahead within half a lane width laterally.
    ``a = a_max (1 - (v / v0)^4 - (s* / s)^2)`` with ``s* = s0 + v T + v dv / (2 sqrt(a_max b))``.

    Examples:
        >>> policy = idm_policy()
        >>> from tensordict import TensorDict
        >>> ego, close_leader = [0.0, 4.0, 25.0, 0.0], [20.0, 4.0, 20.0, 0.0]
        >>> td = policy(TensorDict({"observation": torch.tensor([ego + close_leader + [0.0] * 12])}, [1]))
        >>> bool(td["action"][0, 0] == -1.0)  # 15 m gap closing at 5 m/s: full braking
        True
    """
    config = HighwayConfig() if config is None else config

    def policy(td: TensorDictBase) -> TensorDictBase:
        ego, others = _ego_and_others(td, observation_key)
        present = (others != 0).any(-1)
        dx = others[..., 0] - ego[..., None, 0]
        ahead = present & (dx > 0) & ((others[..., 1] - ego[..., None, 1]).abs() < LANE_WIDTH / 2)
        gaps = torch.where(ahead, dx - VEHICLE_LENGTH, torch.full_like(dx, float("inf")))
        gap, leader = gaps.min(-1)
        speed = ego[..., 2]
        leader_speed = others[..., 2].gather(-1, leader.unsqueeze(-1)).squeeze(-1)
        closing = torch.where(torch.isfinite(gap), speed - leader_speed, torch.zeros_like(speed))
        desired = (min_gap + speed * time_headway
                   + speed * closing / (2 * (max_acceleration * comfort_deceleration) ** 0.5)).clamp(min=0)
        interaction = torch.where(torch.isfinite(gap), (desired / gap.clamp(min=0.1)) ** 2, torch.zeros_like(gap))
        acceleration = max_acceleration * (1 - (speed / target_speed) ** 4 - interaction)
        return _write(td, acceleration, _lane_keeping_steering(ego), config, action_key)

    return policy


def road_exit_policy(
    config: HighwayConfig | None = None, *, observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> Callable[[TensorDictBase], TensorDictBase]:
    """Full steering towards the nearer road edge at constant speed: the episode ends off-road.

    Examples:
        >>> policy = road_exit_policy()
        >>> from tensordict import TensorDict
        >>> td = policy(TensorDict({"observation": torch.tensor([[0.0, 0.0, 25.0, 0.0] + [0.0] * 16])}, [1]))
        >>> td["action"]  # lane 0 (y = 0) is the left edge: steer left (negative y)
        tensor([[ 0., -1.]])
    """
    config = HighwayConfig() if config is None else config
    centre = (config.lanes_count - 1) * LANE_WIDTH / 2

    def policy(td: TensorDictBase) -> TensorDictBase:
        ego, _ = _ego_and_others(td, observation_key)
        steering = torch.where(ego[..., 1] <= centre, -config.steering_limit, config.steering_limit)
        return _write(td, torch.zeros_like(steering), steering, config, action_key)

    return policy


REFERENCE_CONTROLLERS: dict[str, Callable[..., Callable[[TensorDictBase], TensorDictBase]]] = {
    "lane_keeping": lane_keeping_policy,
    "idm": idm_policy,
    "road_exit": road_exit_policy,
}
"""Name -> factory ``(config) -> policy`` of each reference controller."""
