"""highway-env 1.12.1's ``highway-v0`` dynamics for ``B`` scenes at once, in torch.

Every function works on a :class:`HighwayScenes` (``[B, V]`` tensors, vehicle 0 the ego,
``1..V-1`` the IDM/MOBIL traffic in highway-env's ``road.vehicles`` order) and mirrors one
piece of highway-env, named in its docstring, operation for operation so that float64 runs
agree with highway-env to rounding. No Python loop runs over scenes or vehicles; the only
data-dependent loop is the fixed-point solve of the lane-change abort rule (see
:func:`_lane_change_policy`), which ends after one pass in almost every frame.

The public, TorchRL-facing env is :class:`torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`.
Differences from highway-env that cannot be removed are listed in docs/highway_batched.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch

# --- highway-env 1.12.1 constants (vehicle/kinematics.py, controller.py, behavior.py, road/lane.py)
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 2.0
VEHICLE_DIAGONAL = math.sqrt(VEHICLE_LENGTH**2 + VEHICLE_WIDTH**2)
MAX_SPEED = 40.0
MIN_SPEED = -40.0
LANE_WIDTH = 4.0
LANE_VEHICLE_LENGTH = 5.0  # AbstractLane.VEHICLE_LENGTH: the on-lane longitudinal margin
ROAD_LENGTH = 10000.0
SPEED_LIMIT = 30.0
PERCEPTION_DISTANCE = 5.0 * MAX_SPEED
EGO_SPEED = 25.0  # HighwayEnv._create_vehicles
# ControlledVehicle
TAU_HEADING = 0.2
TAU_LATERAL = 0.6
KP_HEADING = 1 / TAU_HEADING
KP_LATERAL = 1 / TAU_LATERAL
MAX_STEERING_ANGLE = math.pi / 3
# IDMVehicle
ACC_MAX = 6.0
COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
DISTANCE_WANTED = 5.0 + VEHICLE_LENGTH
TIME_WANTED = 1.5
DELTA_DEFAULT = 4.0
DELTA_RANGE = (3.5, 4.5)
POLITENESS = 0.0
LANE_CHANGE_MIN_ACC_GAIN = 0.2
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
LANE_CHANGE_DELAY = 1.0
NOT_ZERO_EPS = 1e-2
_TWO_SQRT_AB = 2 * math.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN)


@dataclass
class HighwayScenes:
    """The simulator state of ``B`` highway-v0 scenes with ``V`` vehicles each.

    Vehicle 0 of every scene is the ego (a plain kinematic ``Vehicle`` driven by the agent);
    vehicles ``1..V-1`` are ``IDMVehicle`` traffic. All per-vehicle fields are ``[B, V]``.

    Attributes:
        x, y: centre position [m].
        heading: [rad].
        speed: [m/s].
        lane: index of the closest lane (highway-env's ``lane_index[2]``).
        target_lane: the lane the IDM lateral controller steers to (ego: its lane).
        target_speed: IDM's desired speed [m/s] (ego: 0, as highway-env reads a plain
            ``Vehicle``'s missing ``target_speed``).
        delta: IDM acceleration exponent of each vehicle (``randomize_behavior``).
        timer: MOBIL's lane-change timer [s], float64 whatever the scene dtype, so that
            the frame at which it passes ``LANE_CHANGE_DELAY`` is highway-env's.
        crashed: collided (brakes to a stop, steering 0).
        impact: ``[B, V, 2]`` position correction of a predicted collision, applied (and
            the vehicle marked crashed) at the next frame; valid where ``has_impact``.
        has_impact: whether ``impact`` is pending.
        noise: ``[B, V, 2]`` current (acceleration, yaw-rate) perturbation of each vehicle
            (adversarial traffic only).
        ego_acceleration, ego_steering: ``[B]`` the ego's low-level command, held (and
            clipped in place, as highway-env's action dict is) over a step's frames.
        time: ``[B]`` simulated time [s], float64, accumulated by ``1 / policy_frequency``.
        previous_acceleration: ``[B]`` a_{t-1} of the reward (commanded, m/s^2).
    """

    x: torch.Tensor
    y: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    lane: torch.Tensor
    target_lane: torch.Tensor
    target_speed: torch.Tensor
    delta: torch.Tensor
    timer: torch.Tensor
    crashed: torch.Tensor
    impact: torch.Tensor
    has_impact: torch.Tensor
    noise: torch.Tensor
    ego_acceleration: torch.Tensor
    ego_steering: torch.Tensor
    time: torch.Tensor
    previous_acceleration: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    @property
    def num_vehicles(self) -> int:
        return self.x.shape[1]

    def clone(self) -> HighwayScenes:
        return HighwayScenes(**{f.name: getattr(self, f.name).clone() for f in fields(self)})

    def to(self, device: torch.device | str) -> HighwayScenes:
        return HighwayScenes(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def put(self, mask: torch.Tensor, other: HighwayScenes) -> HighwayScenes:
        """These scenes with the ones where ``mask`` (``[B]`` bool) is set replaced, in order,
        by the ``mask.sum()`` scenes of ``other``."""
        (rows,) = mask.nonzero(as_tuple=True)
        return HighwayScenes(
            **{f.name: getattr(self, f.name).index_put((rows,), getattr(other, f.name)) for f in fields(self)}
        )


def not_zero(x: torch.Tensor, eps: float = NOT_ZERO_EPS) -> torch.Tensor:
    """``highway_env.utils.not_zero``: ``x`` pushed away from 0 to at least ``eps`` in magnitude."""
    return torch.where(x.abs() > eps, x, (x >= 0).to(x.dtype) * (2 * eps) - eps)


def wrap_to_pi(x: torch.Tensor) -> torch.Tensor:
    """``highway_env.utils.wrap_to_pi`` (Python's ``%``: ``torch.remainder``)."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def lane_centre(lane: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return lane.to(dtype) * LANE_WIDTH


def closest_lane(x: torch.Tensor, y: torch.Tensor, heading: torch.Tensor, lanes_count: int) -> torch.Tensor:
    """``RoadNetwork.get_closest_lane_index`` on the straight road: argmin of
    ``StraightLane.distance_with_heading`` over the lanes, first lane on ties."""
    centres = torch.arange(lanes_count, device=x.device, dtype=x.dtype) * LANE_WIDTH
    lateral = y.unsqueeze(-1) - centres
    longitudinal = x.unsqueeze(-1)
    angle = wrap_to_pi(heading).abs().unsqueeze(-1)
    distance = (
        lateral.abs()
        + (longitudinal - ROAD_LENGTH).clamp(min=0)
        + (0 - longitudinal).clamp(min=0)
        + 1.0 * angle
    )
    return distance.argmin(-1)


def on_lane(lateral: torch.Tensor, longitudinal: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """``AbstractLane.on_lane`` for a straight lane, from local coordinates."""
    return (
        (lateral.abs() <= LANE_WIDTH / 2 + margin)
        & (-LANE_VEHICLE_LENGTH <= longitudinal)
        & (longitudinal < ROAD_LENGTH + LANE_VEHICLE_LENGTH)
    )


def on_road(scenes: HighwayScenes, index: int = 0) -> torch.Tensor:
    """``vehicle.on_road``: the vehicle's centre lies on its closest lane."""
    x, y = scenes.x[:, index], scenes.y[:, index]
    lateral = y - lane_centre(scenes.lane[:, index], y.dtype)
    return on_lane(lateral, x)


def neighbours(scenes: HighwayScenes, lanes_count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``Road.neighbour_vehicles`` of every vehicle, in every lane.

    A vehicle belongs to a lane when its centre is within the lane's half width + 1 m
    (vehicles between lanes belong to both). The front vehicle is the closest one at the
    same or a larger x (the last one in vehicle order on ties), the rear one the closest
    at a strictly smaller x (the first one on ties). Each lane's members are sorted by x
    once (ties by descending index), then every vehicle is located among them by binary
    search, so the cost grows as ``V log V`` per lane rather than ``V^2``.

    Returns:
        ``(front, rear)``: ``[B, V, L]`` long vehicle indices, ``-1`` where there is none.
    """
    x, y = scenes.x, scenes.y
    batch, num_vehicles = x.shape
    centres = torch.arange(lanes_count, device=x.device, dtype=x.dtype) * LANE_WIDTH
    in_lane = on_lane(y.unsqueeze(1) - centres.view(1, -1, 1), x.unsqueeze(1), margin=1.0)  # [B, L, V]
    key = torch.where(in_lane, x.unsqueeze(1), math.inf).flip(-1)  # descending index order for ties
    sorted_x, order = torch.sort(key, dim=-1, stable=True)
    members = (num_vehicles - 1) - order  # vehicle index at each sorted position
    count = in_lane.sum(-1, keepdim=True)
    query = x.unsqueeze(1).expand(batch, lanes_count, num_vehicles).contiguous()
    position = torch.searchsorted(sorted_x, query, side="left")  # first member with x >= x_k
    index = torch.arange(num_vehicles, device=x.device)
    first = members.gather(-1, position.clamp(max=num_vehicles - 1))
    front_position = position + ((first == index) & (position < count)).long()
    front = members.gather(-1, front_position.clamp(max=num_vehicles - 1))
    front = torch.where(front_position < count, front, -1)
    rear = members.gather(-1, (position - 1).clamp(min=0))
    rear = torch.where(position >= 1, rear, -1)
    return front.transpose(1, 2), rear.transpose(1, 2)


@dataclass
class _Kinematics:
    """Flat ``[B * V]`` per-vehicle quantities that the IDM reads, computed once per frame."""

    x: torch.Tensor
    speed: torch.Tensor
    heading: torch.Tensor
    delta: torch.Tensor
    target_speed: torch.Tensor
    num_vehicles: int

    @classmethod
    def of(cls, scenes: HighwayScenes) -> _Kinematics:
        return cls(
            x=scenes.x.reshape(-1),
            speed=scenes.speed.reshape(-1),
            heading=scenes.heading.reshape(-1),
            delta=scenes.delta.reshape(-1),
            target_speed=scenes.target_speed.clamp(0, SPEED_LIMIT).reshape(-1),
            num_vehicles=scenes.num_vehicles,
        )


def _idm(
    delta: torch.Tensor,
    ego_speed: torch.Tensor,
    ego_heading: torch.Tensor,
    target_speed: torch.Tensor,
    front_speed: torch.Tensor,
    front_heading: torch.Tensor,
    gap: torch.Tensor,
    has_front: torch.Tensor,
) -> torch.Tensor:
    """The IDM acceleration from gathered quantities (``target_speed`` already clipped to the limit)."""
    ratio = ego_speed.clamp(min=0) / not_zero(target_speed).abs()
    acceleration = COMFORT_ACC_MAX * (1 - torch.pow(ratio, delta))
    desired = desired_gap(ego_speed, ego_heading, front_speed, front_heading)
    interaction = COMFORT_ACC_MAX * torch.pow(desired / not_zero(gap), 2)
    return torch.where(has_front, acceleration - interaction, acceleration)


def idm_acceleration(
    kin: _Kinematics, scene: torch.Tensor, evaluator: torch.Tensor, ego: torch.Tensor, front: torch.Tensor
) -> torch.Tensor:
    """``IDMVehicle.acceleration`` called on ``evaluator`` for ``(ego, front)`` in ``scene``.

    As in highway-env the exponent is the *evaluating* vehicle's ``DELTA``; ``ego == -1``
    (no vehicle) gives 0 and ``front == -1`` drops the interaction term. All arguments are
    long tensors of one shape.
    """
    base = scene * kin.num_vehicles
    e = base + ego.clamp(min=0)
    f = base + front.clamp(min=0)
    acceleration = _idm(
        kin.delta[base + evaluator], kin.speed[e], kin.heading[e], kin.target_speed[e],
        kin.speed[f], kin.heading[f], kin.x[f] - kin.x[e], front >= 0,
    )
    return torch.where(ego >= 0, acceleration, 0.0)


def _idm_dense(scenes: HighwayScenes, me: torch.Tensor, front: torch.Tensor) -> torch.Tensor:
    """``IDMVehicle.acceleration`` of every vehicle for itself (``[B, V]`` ``me``) behind
    ``front`` (``[B, Q]``, Q a multiple of V: several fronts per vehicle; -1: none)."""
    repeats = front.shape[1] // me.shape[1]
    f = front.clamp(min=0)
    return _idm(
        scenes.delta.repeat(1, repeats),
        scenes.speed.repeat(1, repeats),
        scenes.heading.repeat(1, repeats),
        scenes.target_speed.clamp(0, SPEED_LIMIT).repeat(1, repeats),
        scenes.speed.gather(1, f),
        scenes.heading.gather(1, f),
        scenes.x.gather(1, f) - scenes.x.repeat(1, repeats),
        front >= 0,
    )


def desired_gap(
    ego_speed: torch.Tensor, ego_heading: torch.Tensor, front_speed: torch.Tensor, front_heading: torch.Tensor
) -> torch.Tensor:
    """``IDMVehicle.desired_gap`` (projected velocity difference)."""
    ego_cos, ego_sin = torch.cos(ego_heading), torch.sin(ego_heading)
    dv = (ego_speed * ego_cos - front_speed * torch.cos(front_heading)) * ego_cos + (
        ego_speed * ego_sin - front_speed * torch.sin(front_heading)
    ) * ego_sin
    return DISTANCE_WANTED + ego_speed * TIME_WANTED + ego_speed * dv / _TWO_SQRT_AB


def _lane_neighbour(table: torch.Tensor, scene: torch.Tensor, vehicle: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """``table[scene, vehicle, lane]`` for the ``[B, V, L]`` neighbour tables; ``-1`` off the road."""
    lanes_count = table.shape[-1]
    valid = (lane >= 0) & (lane < lanes_count)
    picked = table[scene, vehicle, lane.clamp(0, lanes_count - 1)]
    return torch.where(valid, picked, -1)


def _mobil(
    kin: _Kinematics,
    scene: torch.Tensor,
    me: torch.Tensor,
    own_lane: torch.Tensor,
    lane: torch.Tensor,
    front: torch.Tensor,
    rear: torch.Tensor,
) -> torch.Tensor:
    """``IDMVehicle.mobil`` of vehicles ``me`` (in ``scene``) for the candidate ``lane``; route-free."""
    new_preceding = _lane_neighbour(front, scene, me, lane)
    new_following = _lane_neighbour(rear, scene, me, lane)
    old_preceding = _lane_neighbour(front, scene, me, own_lane)
    old_following = _lane_neighbour(rear, scene, me, own_lane)
    six = lambda *tensors: torch.cat(tensors)  # noqa: E731 - the six IDM calls at once
    accelerations = idm_acceleration(
        kin,
        six(scene, scene, scene, scene, scene, scene),
        six(me, me, me, me, me, me),
        six(new_following, new_following, me, me, old_following, old_following),
        six(new_preceding, me, new_preceding, old_preceding, me, old_preceding),
    )
    (new_following_a, new_following_pred_a, self_pred_a, self_a, old_following_a,
     old_following_pred_a) = accelerations.chunk(6)
    jerk = self_pred_a - self_a + POLITENESS * (
        new_following_pred_a - new_following_a + old_following_pred_a - old_following_a
    )
    unsafe = new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED
    return ~unsafe & ~(jerk < LANE_CHANGE_MIN_ACC_GAIN)


def _lane_change_policy(
    scenes: HighwayScenes,
    kin: _Kinematics,
    acting: torch.Tensor,
    front: torch.Tensor,
    rear: torch.Tensor,
    lanes_count: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``IDMVehicle.change_lane_policy`` of every acting vehicle, in highway-env's act order.

    Vehicles in a lane change run the abort rule: give up if another IDM vehicle, not yet
    in the target lane but heading there, is ahead closer than the desired gap. Vehicles
    not changing lane run MOBIL on the left then the right lane (the right one wins when
    both pass) once their timer exceeds ``LANE_CHANGE_DELAY`` (timer reset either way).

    highway-env updates the vehicles one after another, so vehicle ``k``'s abort rule sees
    the targets chosen this frame by vehicles ``< k`` and last frame's of vehicles ``> k``.
    MOBIL's choices depend on positions only and are computed at once (for the few vehicles
    whose timer fired); the abort rule is a triangular system in the targets, solved by
    fixed-point iteration (exact after at most ``V`` passes, almost always after one).

    Returns:
        ``(target_lane, timer)`` after the policy.
    """
    dtype = scenes.x.dtype
    changing = scenes.lane != scenes.target_lane
    decide = acting & ~changing & (scenes.timer > LANE_CHANGE_DELAY)
    timer = torch.where(decide, 0.0, scenes.timer)
    target = scenes.target_lane
    decide = decide & (scenes.speed.abs() >= 1)
    scene, me = decide.nonzero(as_tuple=True)
    if scene.numel():
        own_lane = scenes.lane[scene, me]
        x, y = scenes.x[scene, me], scenes.y[scene, me]
        chosen = scenes.target_lane[scene, me]
        for side in (-1, 1):
            candidate = own_lane + side
            lateral = y - lane_centre(candidate, dtype)
            ok = (
                (candidate >= 0)
                & (candidate < lanes_count)
                & (lateral.abs() <= 2 * LANE_WIDTH)
                & (0 <= x)
                & (x < ROAD_LENGTH + LANE_VEHICLE_LENGTH)
            )
            ok = ok & _mobil(kin, scene, me, own_lane, candidate, front, rear)
            chosen = torch.where(ok, candidate, chosen)
        target = target.index_put((scene, me), chosen)

    aborting = acting & changing
    scene, me = aborting.nonzero(as_tuple=True)
    if scene.numel() == 0:
        return target, timer
    # aborting vehicle k = me[p] (rows p) looks at every vehicle j (columns) of its scene
    num_vehicles = scenes.num_vehicles
    index = torch.arange(num_vehicles, device=target.device)
    own_target = scenes.target_lane[scene, me].unsqueeze(-1)
    x = scenes.x[scene]
    d = x - x.gather(1, me.unsqueeze(-1))
    speed, heading = scenes.speed[scene], scenes.heading[scene]
    d_star = desired_gap(
        speed.gather(1, me.unsqueeze(-1)), heading.gather(1, me.unsqueeze(-1)), speed, heading
    )
    static = (
        (index > 0)
        & (index != me.unsqueeze(-1))
        & (scenes.lane[scene] != own_target)
        & (0 < d)
        & (d < d_star)
    )
    earlier = index < me.unsqueeze(-1)
    previous = scenes.target_lane[scene]
    keep, give_up = own_target.squeeze(-1), scenes.lane[scene, me]
    current = target
    for _ in range(num_vehicles):
        seen = torch.where(earlier, current[scene], previous)
        abort = (static & (seen == own_target)).any(-1)
        updated = target.index_put((scene, me), torch.where(abort, give_up, keep))
        if torch.equal(updated, current):
            break
        current = updated
    return current, timer


def steering_control(scenes: HighwayScenes, target_lane: torch.Tensor) -> torch.Tensor:
    """``ControlledVehicle.steering_control`` towards the centre of ``target_lane`` (clipped)."""
    speed = not_zero(scenes.speed)
    lateral = scenes.y - lane_centre(target_lane, scenes.y.dtype)
    lateral_speed_command = -KP_LATERAL * lateral
    heading_command = torch.asin((lateral_speed_command / speed).clamp(-1, 1))
    heading_ref = 0.0 + heading_command.clamp(-math.pi / 4, math.pi / 4)
    heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - scenes.heading)
    slip_angle = torch.asin((VEHICLE_LENGTH / 2 / speed * heading_rate_command).clamp(-1, 1))
    steering = torch.atan(2 * torch.tan(slip_angle))
    return steering.clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


def yaw_rate_for_steering(steering: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Yaw rate of the kinematic bicycle model for a wheel angle (``_highway_sim`` twin)."""
    slip = torch.atan(0.5 * torch.tan(steering))
    return speed * torch.sin(slip) / (VEHICLE_LENGTH / 2.0)


def steering_for_yaw_rate(yaw_rate: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Wheel angle giving a yaw rate (``_highway_sim.steering_for_yaw_rate`` twin)."""
    sin_slip = (yaw_rate * (VEHICLE_LENGTH / 2.0) / not_zero(speed)).clamp(-1.0, 1.0)
    return torch.atan(2.0 * torch.tan(torch.asin(sin_slip)))


def traffic_control(
    scenes: HighwayScenes, lanes_count: int, adversarial: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``Road.act`` for the IDM/MOBIL traffic: lane policy, steering, IDM acceleration, noise.

    Returns:
        ``(acceleration, steering, target_lane, timer)``, ``[B, V]``; the ego's (vehicle 0)
        and crashed vehicles' commands are left for :func:`step_vehicles` to fill in.
    """
    batch, num_vehicles = scenes.x.shape
    device = scenes.x.device
    index = torch.arange(num_vehicles, device=device)
    acting = (index > 0) & ~scenes.crashed
    kin = _Kinematics.of(scenes)
    front, rear = neighbours(scenes, lanes_count)
    target, timer = _lane_change_policy(scenes, kin, acting, front, rear, lanes_count)
    steering = steering_control(scenes, target).clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
    # IDM in the current lane, and in the target lane during a change (the smaller wins)
    me = index.expand(batch, num_vehicles)
    fronts = torch.cat((front.gather(2, scenes.lane.unsqueeze(-1)), front.gather(2, target.unsqueeze(-1))), dim=1)
    both = _idm_dense(scenes, me, fronts.squeeze(-1))
    own, in_target = both[:, :num_vehicles], both[:, num_vehicles:]
    acceleration = torch.where(scenes.lane != target, torch.minimum(own, in_target), own)
    acceleration = acceleration.clamp(-ACC_MAX, ACC_MAX)
    if adversarial:
        nominal_yaw_rate = yaw_rate_for_steering(steering, scenes.speed)
        noisy_steering = steering_for_yaw_rate(nominal_yaw_rate + scenes.noise[..., 1], scenes.speed)
        steering = noisy_steering.clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
        acceleration = acceleration + scenes.noise[..., 0]
    return acceleration, steering, target, timer


def step_vehicles(
    scenes: HighwayScenes,
    acceleration: torch.Tensor,
    steering: torch.Tensor,
    dt: float,
    lanes_count: int,
) -> HighwayScenes:
    """``Road.step``'s vehicle part: ``Vehicle.clip_actions`` then the kinematic bicycle update.

    ``acceleration`` / ``steering`` (``[B, V]``) are the traffic's commands; the ego's come
    from the scenes (its held command, clipped in place across frames as highway-env does).
    """
    is_ego = torch.zeros_like(scenes.crashed)
    is_ego[:, 0] = True
    acceleration = torch.where(is_ego, scenes.ego_acceleration.unsqueeze(-1), acceleration)
    steering = torch.where(is_ego, scenes.ego_steering.unsqueeze(-1), steering)
    crashed = scenes.crashed
    steering = torch.where(crashed, torch.zeros_like(steering), steering)
    acceleration = torch.where(crashed, -1.0 * scenes.speed, acceleration)
    speed = scenes.speed
    acceleration = torch.where(
        speed > MAX_SPEED,
        torch.minimum(acceleration, 1.0 * (MAX_SPEED - speed)),
        torch.where(speed < MIN_SPEED, torch.maximum(acceleration, 1.0 * (MIN_SPEED - speed)), acceleration),
    )
    beta = torch.atan(1 / 2 * torch.tan(steering))
    x = scenes.x + speed * torch.cos(scenes.heading + beta) * dt
    y = scenes.y + speed * torch.sin(scenes.heading + beta) * dt
    x = torch.where(scenes.has_impact, x + scenes.impact[..., 0], x)
    y = torch.where(scenes.has_impact, y + scenes.impact[..., 1], y)
    crashed = crashed | scenes.has_impact
    heading = scenes.heading + speed * torch.sin(beta) / (VEHICLE_LENGTH / 2) * dt
    speed = speed + acceleration * dt
    timer = torch.where(is_ego, scenes.timer, scenes.timer + dt)
    lane = closest_lane(x, y, heading, lanes_count)
    return HighwayScenes(
        x=x,
        y=y,
        heading=heading,
        speed=speed,
        lane=lane,
        target_lane=torch.where(is_ego, lane, scenes.target_lane),
        target_speed=scenes.target_speed,
        delta=scenes.delta,
        timer=timer,
        crashed=crashed,
        impact=torch.zeros_like(scenes.impact),
        has_impact=torch.zeros_like(scenes.has_impact),
        noise=scenes.noise,
        ego_acceleration=acceleration[:, 0],
        ego_steering=steering[:, 0],
        time=scenes.time,
        previous_acceleration=scenes.previous_acceleration,
    )


def vehicle_corners(scenes: HighwayScenes) -> torch.Tensor:
    """``RoadObject.polygon`` without the closing point: ``[B, V, 4, 2]``."""
    dtype, device = scenes.x.dtype, scenes.x.device
    half_length, half_width = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    local = torch.tensor(
        [[-half_length, -half_width], [-half_length, half_width], [half_length, half_width], [half_length, -half_width]],
        dtype=dtype,
        device=device,
    )
    c, s = torch.cos(scenes.heading).unsqueeze(-1), torch.sin(scenes.heading).unsqueeze(-1)
    px, py = local[:, 0], local[:, 1]
    corner_x = c * px + -s * py + scenes.x.unsqueeze(-1)
    corner_y = s * px + c * py + scenes.y.unsqueeze(-1)
    return torch.stack((corner_x, corner_y), dim=-1)


def _interval_distance(min_a, max_a, min_b, max_b):
    return torch.where(min_a < min_b, min_b - max_a, min_a - max_b)


def polygons_intersecting(
    corners_a: torch.Tensor, corners_b: torch.Tensor, displacement_a: torch.Tensor, displacement_b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``highway_env.utils.are_polygons_intersecting`` for ``P`` pairs of rectangles.

    Args:
        corners_a, corners_b: ``[P, 4, 2]``.
        displacement_a, displacement_b: ``[P, 2]`` (velocity x dt).

    Returns:
        ``(intersecting, will_intersect, translation)``: ``[P]``, ``[P]``, ``[P, 2]``
        (the translation is meaningful where ``will_intersect``).
    """
    closed_a = torch.cat((corners_a, corners_a[:, :1]), dim=1)
    closed_b = torch.cat((corners_b, corners_b[:, :1]), dim=1)
    edges = torch.cat(
        (torch.stack((closed_a[:, :-1], closed_a[:, 1:]), dim=2), torch.stack((closed_b[:, :-1], closed_b[:, 1:]), dim=2)),
        dim=1,
    )  # [P, 8, 2 (p1, p2), 2 (x, y)]
    p1, p2 = edges[:, :, 0], edges[:, :, 1]
    normal = torch.stack((-p2[..., 1] + p1[..., 1], p2[..., 0] - p1[..., 0]), dim=-1)
    normal = normal / torch.sqrt(normal[..., 0] * normal[..., 0] + normal[..., 1] * normal[..., 1]).unsqueeze(-1)

    def project(corners):  # [P, 4, 2] on [P, 8, 2] -> [P, 8]
        projected = corners[:, None, :, 0] * normal[:, :, None, 0] + corners[:, None, :, 1] * normal[:, :, None, 1]
        return projected.amin(-1), projected.amax(-1)

    min_a, max_a = project(corners_a)
    min_b, max_b = project(corners_b)
    intersecting = ~(_interval_distance(min_a, max_a, min_b, max_b) > 0).any(-1)
    relative = displacement_a - displacement_b
    velocity_projection = normal[..., 0] * relative[:, None, 0] + normal[..., 1] * relative[:, None, 1]
    min_a = torch.where(velocity_projection < 0, min_a + velocity_projection, min_a)
    max_a = torch.where(velocity_projection < 0, max_a, max_a + velocity_projection)
    distance = _interval_distance(min_a, max_a, min_b, max_b)
    will_intersect = ~(distance > 0).any(-1)
    best = distance.abs().argmin(-1)  # first minimum, as highway-env's strict "<"
    min_distance = distance.abs().gather(1, best.unsqueeze(-1))
    axis = normal.gather(1, best.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)
    centre_difference = corners_a.mean(dim=1) - corners_b.mean(dim=1)
    facing = (centre_difference * axis).sum(-1) > 0
    axis = torch.where(facing.unsqueeze(-1), axis, -axis)
    return intersecting, will_intersect, min_distance * axis


def handle_collisions(scenes: HighwayScenes, dt: float) -> HighwayScenes:
    """``Road.step``'s collision part: every pair ``i < j`` as ``vehicles[i].handle_collisions(vehicles[j])``.

    Intersecting pairs crash at once; pairs that will intersect within ``dt`` at constant
    velocity get half the separating translation each, applied at the next frame. When a
    vehicle is in several such pairs the last one in highway-env's loop order wins.
    """
    batch, num_vehicles = scenes.x.shape
    device = scenes.x.device
    dx = scenes.x.unsqueeze(1) - scenes.x.unsqueeze(2)  # [B, i, j]: x_j - x_i
    dy = scenes.y.unsqueeze(1) - scenes.y.unsqueeze(2)
    distance = torch.sqrt(dx * dx + dy * dy)
    reach = (VEHICLE_DIAGONAL + VEHICLE_DIAGONAL) / 2 + scenes.speed.unsqueeze(2) * dt
    upper = torch.ones(num_vehicles, num_vehicles, dtype=torch.bool, device=device).triu(1)
    close = upper & ~(distance > reach)
    pairs = close.nonzero()
    if pairs.shape[0] == 0:
        return scenes
    b, i, j = pairs.unbind(-1)
    corners = vehicle_corners(scenes)
    direction = torch.stack((torch.cos(scenes.heading), torch.sin(scenes.heading)), dim=-1)
    displacement = scenes.speed.unsqueeze(-1) * direction * dt
    intersecting, will_intersect, translation = polygons_intersecting(
        corners[b, i], corners[b, j], displacement[b, i], displacement[b, j]
    )
    crashed = scenes.crashed.clone()
    hit = pairs[intersecting]
    crashed[hit[:, 0], hit[:, 1]] = True
    crashed[hit[:, 0], hit[:, 2]] = True
    impact, has_impact = scenes.impact, scenes.has_impact
    if bool(will_intersect.any()):
        # rank of each pair in highway-env's loop order, per vehicle: the largest rank wins
        rank = i * num_vehicles + j
        rank = torch.where(will_intersect, rank, -1)
        vehicle_rank = torch.full((batch, num_vehicles), -1, dtype=torch.long, device=device)
        flat = vehicle_rank.view(-1)
        flat.scatter_reduce_(0, b * num_vehicles + i, rank, reduce="amax")
        flat.scatter_reduce_(0, b * num_vehicles + j, rank, reduce="amax")
        impact = impact.clone()
        has_impact = has_impact.clone()
        for end, sign in ((i, 0.5), (j, -0.5)):
            wins = will_intersect & (vehicle_rank[b, end] == rank)
            impact[b[wins], end[wins]] = translation[wins] * sign
            has_impact[b[wins], end[wins]] = True
    return replace(scenes, crashed=crashed, impact=impact, has_impact=has_impact)


# ------------------------------------------------------------------------------- scenes
def spawn_scenes(
    batch: int,
    *,
    lanes_count: int,
    vehicles_count: int,
    vehicles_density: float,
    ego_spacing: float,
    generator: torch.Generator | None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> HighwayScenes:
    """``HighwayEnv._create_vehicles`` for ``batch`` scenes: the ego, then the traffic.

    As ``Vehicle.create_random``: every vehicle in a uniformly random lane, each placed
    ``offset * U(0.9, 1.1)`` ahead of the furthest one so far (the ego ``3 offset`` ahead of
    x = 0 as well), ``offset = spacing (12 + v) exp(-5 lanes / 40)`` with the ego's
    ``ego_spacing`` and the traffic's ``1 / vehicles_density``; the ego at 25 m/s, the
    traffic at ``U(0.7, 0.8) x`` the 30 m/s speed limit, IDM exponents ``U(3.5, 4.5)``
    (``randomize_behavior``), lane-change timers ``(x + y) pi mod 1``.
    """
    num_vehicles = 1 + vehicles_count
    shape = (batch, num_vehicles)

    def uniform(low: float, high: float) -> torch.Tensor:
        return torch.rand(shape, generator=generator, device=device, dtype=torch.float64) * (high - low) + low

    lane = torch.randint(lanes_count, shape, generator=generator, device=device)
    speed = uniform(0.7 * SPEED_LIMIT, 0.8 * SPEED_LIMIT)
    factor = uniform(0.9, 1.1)
    delta = uniform(*DELTA_RANGE)
    speed[:, 0] = EGO_SPEED
    delta[:, 0] = DELTA_DEFAULT
    spacing = torch.full(shape, 1 / vehicles_density, dtype=torch.float64, device=device)
    spacing[:, 0] = ego_spacing
    offset = spacing * (12 + 1.0 * speed) * math.exp(-5 / 40 * lanes_count)
    increment = offset * factor
    increment[:, 0] = increment[:, 0] + 3 * offset[:, 0]
    x = increment.cumsum(dim=1)
    y = lane.to(torch.float64) * LANE_WIDTH
    timer = torch.remainder((x + y) * math.pi, LANE_CHANGE_DELAY)
    timer[:, 0] = 0.0
    target_speed = speed.clone()
    target_speed[:, 0] = 0.0
    zeros = torch.zeros(shape, dtype=dtype, device=device)
    return HighwayScenes(
        x=x.to(dtype),
        y=y.to(dtype),
        heading=zeros.clone(),
        speed=speed.to(dtype),
        lane=lane,
        target_lane=lane.clone(),
        target_speed=target_speed.to(dtype),
        delta=delta.to(dtype),
        timer=timer,
        crashed=torch.zeros(shape, dtype=torch.bool, device=device),
        impact=torch.zeros(shape + (2,), dtype=dtype, device=device),
        has_impact=torch.zeros(shape, dtype=torch.bool, device=device),
        noise=torch.zeros(shape + (2,), dtype=dtype, device=device),
        ego_acceleration=torch.zeros(batch, dtype=dtype, device=device),
        ego_steering=torch.zeros(batch, dtype=dtype, device=device),
        time=torch.zeros(batch, dtype=torch.float64, device=device),
        previous_acceleration=torch.zeros(batch, dtype=dtype, device=device),
    )


def simulate(
    scenes: HighwayScenes,
    acceleration: torch.Tensor,
    steering: torch.Tensor,
    *,
    frames: int,
    dt: float,
    lanes_count: int,
    adversarial: bool,
    noise_draws: torch.Tensor | None = None,
    resample_every_frame: bool = True,
) -> HighwayScenes:
    """``AbstractEnv._simulate``: hold the ego's command for ``frames`` physics frames.

    The reference implementation in torch ops (any device);
    :func:`torchrl_srpo.envs.highway.frame_kernel.simulate_cpp` is the fused CPU kernel
    with the same arguments and results.

    Args:
        scenes: the state before the step.
        acceleration, steering: ``[B]`` the ego's physical command (m/s^2, rad).
        frames: simulation frames per agent step.
        dt: frame length [s].
        lanes_count: number of lanes.
        adversarial: perturb the traffic's control with ``scenes.noise``.
        noise_draws: ``[noise_draw_count(frames, resample_every_frame), B, V, 2]`` the step's
            pre-drawn (acceleration, yaw-rate) perturbations (adversarial only). With
            ``resample_every_frame`` draw ``f`` replaces the noise of the acting
            (non-crashed) traffic at frame ``f``; otherwise draw 0 replaces all the
            traffic's noise once, before the first frame.
        resample_every_frame: the adversary's ``noise_resampling == "frame"``.
    """
    scenes = replace(scenes, ego_acceleration=acceleration.to(scenes.x.dtype), ego_steering=steering.to(scenes.x.dtype))
    npc = torch.arange(scenes.num_vehicles, device=scenes.x.device) > 0
    if adversarial:
        noise_draws = checked_noise_draws(noise_draws, scenes, frames, resample_every_frame, "simulate")
    if adversarial and not resample_every_frame:
        scenes = replace(scenes, noise=torch.where(npc.view(1, -1, 1), noise_draws[0], scenes.noise))
    for frame in range(frames):
        if adversarial and resample_every_frame:
            mask = npc & ~scenes.crashed
            scenes = replace(scenes, noise=torch.where(mask.unsqueeze(-1), noise_draws[frame], scenes.noise))
        traffic_acceleration, traffic_steering, target_lane, timer = traffic_control(scenes, lanes_count, adversarial)
        scenes = replace(scenes, target_lane=target_lane, timer=timer)
        scenes = step_vehicles(scenes, traffic_acceleration, traffic_steering, dt, lanes_count)
        scenes = handle_collisions(scenes, dt)
    return scenes


def noise_draw_count(frames: int, resample_every_frame: bool) -> int:
    """How many ``[B, V, 2]`` noise draws one step of :func:`simulate` uses."""
    return frames if resample_every_frame else 1


def checked_noise_draws(
    noise_draws: torch.Tensor | None, scenes: HighwayScenes, frames: int, resample_every_frame: bool, caller: str
) -> torch.Tensor:
    """A step's ``noise_draws`` in the scenes' dtype, refused (naming ``caller``) unless its shape
    is ``[noise_draw_count(frames, resample_every_frame), B, V, 2]``."""
    expected = (noise_draw_count(frames, resample_every_frame), *scenes.x.shape, 2)
    if noise_draws is None or tuple(noise_draws.shape) != expected:
        got = None if noise_draws is None else list(noise_draws.shape)
        raise ValueError(f"{caller}: adversarial simulation needs noise_draws of shape {list(expected)}, got {got}")
    return noise_draws.to(scenes.x.dtype)


def observe(
    scenes: HighwayScenes,
    *,
    observed_vehicles: int,
    see_behind: bool,
    normalize: bool,
    lanes_count: int,
) -> torch.Tensor:
    """highway-env's absolute ``KinematicObservation`` (x, y, vx, vy; sorted, zero padding).

    Row 0 is the ego; then the ``observed_vehicles - 1`` vehicles within 200 m (centre
    distance) closest in |x - x_ego| (vehicle order on ties), ahead only unless
    ``see_behind`` (more than 10 m behind excluded). ``normalize`` maps x to [-1, 1] over
    +-200 m, y over +-4 lanes_count m and the velocities over +-80 m/s, unclipped.

    Returns:
        ``[B, observed_vehicles, 4]``.
    """
    x, y = scenes.x, scenes.y
    vx = scenes.speed * torch.cos(scenes.heading)
    vy = scenes.speed * torch.sin(scenes.heading)
    features = torch.stack((x, y, vx, vy), dim=-1)  # [B, V, 4]
    dx = x - x[:, :1]
    dy = y - y[:, :1]
    visible = torch.sqrt(dx * dx + dy * dy) < PERCEPTION_DISTANCE
    visible[:, 0] = False
    if not see_behind:
        visible = visible & (-2 * VEHICLE_LENGTH < dx)
    key = torch.where(visible, dx.abs(), torch.full_like(dx, math.inf))
    order = torch.sort(key, dim=1, stable=True).indices[:, : observed_vehicles - 1]
    count = min(observed_vehicles - 1, scenes.num_vehicles - 1)
    order = order[:, :count]
    rows = features.gather(1, order.unsqueeze(-1).expand(-1, -1, 4))
    rows = torch.where(visible.gather(1, order).unsqueeze(-1), rows, torch.zeros_like(rows))
    if normalize:
        low = torch.tensor([-PERCEPTION_DISTANCE, -LANE_WIDTH * lanes_count, -2 * MAX_SPEED, -2 * MAX_SPEED],
                           dtype=x.dtype, device=x.device)
        present = visible.gather(1, order).unsqueeze(-1)
        ego = -1 + (features[:, :1] - low) * 2 / (-2 * low)
        others = -1 + (rows - low) * 2 / (-2 * low)
        rows = torch.where(present, others, torch.zeros_like(rows))
    else:
        ego = features[:, :1]
    # Absent vehicles give zero rows; missing rows (fewer vehicles than rows) too.
    # highway-env drops absent vehicles and pads at the end, which sorting by (absent last) gives.
    observation = torch.zeros(x.shape[0], observed_vehicles, 4, dtype=x.dtype, device=x.device)
    observation[:, :1] = ego
    observation[:, 1 : 1 + count] = rows
    return observation


def ego_leader_gap(scenes: HighwayScenes) -> torch.Tensor:
    """``_highway_sim.gap_to_leader`` for the ego: bumper gap to its lane's front vehicle (inf if none)."""
    x, y = scenes.x, scenes.y
    lateral = y - lane_centre(scenes.lane[:, :1], y.dtype)
    candidate = on_lane(lateral, x, margin=1.0)
    candidate[:, 0] = False
    ahead = candidate & (x[:, :1] <= x)
    front_x = torch.where(ahead, x, torch.full_like(x, math.inf)).amin(-1)
    centre_distance = front_x - x[:, 0]
    return torch.where(torch.isinf(front_x), front_x, (centre_distance - VEHICLE_LENGTH).clamp(min=0.0))


def reward_terms(
    scenes: HighwayScenes,
    acceleration: torch.Tensor,
    previous_acceleration: torch.Tensor,
    steering: torch.Tensor,
    lane_changed: torch.Tensor,
    coefficients,
) -> dict[str, torch.Tensor]:
    """``_highway_sim.highway_reward_terms`` for the ego of every scene (``[B]`` each)."""
    c = coefficients
    speed = scenes.speed[:, 0] * torch.cos(scenes.heading[:, 0] - 0.0)
    gap = ego_leader_gap(scenes)
    inf = torch.full_like(gap, math.inf)
    headway = torch.where((speed <= 0) | torch.isinf(gap), inf, gap / speed)
    crashed_or_off_road = scenes.crashed[:, 0] | ~on_road(scenes)
    zero = torch.zeros_like(speed)
    return {
        "velocity": -((c.min_speed - speed).clamp(min=0.0) + (speed - c.max_speed).clamp(min=0.0)),
        "headway": torch.where(headway <= c.desired_time_headway, -(c.desired_time_headway - headway), zero),
        "impulsivity": -(acceleration - previous_acceleration).abs(),
        "risk": torch.where(gap < c.safe_distance, -(c.safe_distance - gap), zero),
        "lane": -c.lane_change_cost * lane_changed.to(speed.dtype) - c.steering_cost * steering.abs(),
        "crash": torch.where(crashed_or_off_road, torch.full_like(speed, -c.crash_penalty),
                             torch.full_like(speed, c.survival_bonus)),
    }


def normalized_reward(raw: torch.Tensor, crashed_or_off_road: torch.Tensor, lower: float, upper: float) -> torch.Tensor:
    """``HighwayRewardBounds.normalize`` for ``[B]`` raw reward sums: 0 where crashed or off-road,
    else ``(raw - lower) / (upper - lower)`` clipped to [0, 1]."""
    normalized = ((raw - lower) / (upper - lower)).clamp(0.0, 1.0)
    return torch.where(crashed_or_off_road, torch.zeros_like(normalized), normalized)
