"""Proof that :class:`BatchedHighwayEnv` is highway-v0: copy live highway-env scenes in, step both.

As EnvPool's highway alignment tests do: every vehicle's state is copied from a live
highway-env scene (position, heading, speed, lane and target lane, target speed, IDM
exponent, lane-change timer, crashed flag, pending impact, control noise), both simulators
are driven by the same ego actions and, adversarially, the same injected noise draws, and
every output is compared step by step: observation, reward (raw or normalised, as the
config says), each reward term, terminated, truncated, and the full state of every vehicle.

``python scripts/highway_alignment.py`` runs the acceptance study (>= 200 scenes per
setting); tests/envs/highway/test_highway_batched.py runs a slice of it.

Examples:
    >>> report = align_episodes(scenes=2, vehicles_count=4, adversarial=False, policy="zero", seed=0)
    >>> report.agreeing, report.scenes
    (2, 2)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_srpo.envs.highway import simulator as sim
from torchrl_srpo.envs.highway.config import HighwayConfig, highway_env_config
from torchrl_srpo.envs.highway.task import REWARD_TERM_NAMES, NoisyIDMVehicle, SRPOHighwayEnv
from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv, HighwayScenes

__all__ = [
    "AlignmentReport",
    "side_by_side",
    "NoiseTable",
    "align_episodes",
    "lane_keeping_action",
    "scenes_from_highway_envs",
]

POLICIES = ("random", "zero", "lane_keeping")
STATE_FIELDS = ("x", "y", "heading", "speed", "lane", "target_lane", "crashed")


def _vehicle_state(vehicle) -> dict[str, float]:
    impact = getattr(vehicle, "impact", None)
    return {
        "x": float(vehicle.position[0]),
        "y": float(vehicle.position[1]),
        "heading": float(vehicle.heading),
        "speed": float(vehicle.speed),
        "lane": int(vehicle.lane_index[2]),
        "target_lane": int(getattr(vehicle, "target_lane_index", vehicle.lane_index)[2]),
        "target_speed": float(getattr(vehicle, "target_speed", 0.0)),
        "delta": float(getattr(vehicle, "DELTA", sim.DELTA_DEFAULT)),
        "timer": float(getattr(vehicle, "timer", 0.0)),
        "crashed": bool(vehicle.crashed),
        "impact_x": 0.0 if impact is None else float(impact[0]),
        "impact_y": 0.0 if impact is None else float(impact[1]),
        "has_impact": impact is not None,
        "noise_acceleration": float(getattr(vehicle, "acceleration_noise", 0.0)),
        "noise_yaw_rate": float(getattr(vehicle, "yaw_rate_noise", 0.0)),
    }


def scenes_from_highway_envs(
    envs: list[SRPOHighwayEnv], dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
) -> HighwayScenes:
    """The state of live highway-env scenes (one per env, same vehicle count) as :class:`HighwayScenes`.

    Vehicle order is ``road.vehicles``' (the ego first), so pairwise loop orders agree.
    """
    states = [[_vehicle_state(v) for v in env.unwrapped.road.vehicles] for env in envs]
    counts = {len(scene) for scene in states}
    if len(counts) != 1:
        raise ValueError(f"scenes_from_highway_envs: scenes have different vehicle counts {sorted(counts)}")

    def column(name, column_dtype=dtype):
        return torch.tensor([[v[name] for v in scene] for scene in states], dtype=column_dtype, device=device)

    ego_actions = [env.unwrapped.vehicle.action for env in envs]
    return HighwayScenes(
        x=column("x"),
        y=column("y"),
        heading=column("heading"),
        speed=column("speed"),
        lane=column("lane", torch.long),
        target_lane=column("target_lane", torch.long),
        target_speed=column("target_speed"),
        delta=column("delta"),
        timer=column("timer", torch.float64),
        crashed=column("crashed", torch.bool),
        impact=torch.stack((column("impact_x"), column("impact_y")), dim=-1),
        has_impact=column("has_impact", torch.bool),
        noise=torch.stack((column("noise_acceleration"), column("noise_yaw_rate")), dim=-1),
        ego_acceleration=torch.tensor([float(a["acceleration"]) for a in ego_actions], dtype=dtype, device=device),
        ego_steering=torch.tensor([float(a["steering"]) for a in ego_actions], dtype=dtype, device=device),
        time=torch.tensor([float(env.unwrapped.time) for env in envs], dtype=torch.float64, device=device),
        previous_acceleration=torch.tensor(
            [float(env.unwrapped._previous_acceleration) for env in envs], dtype=dtype, device=device
        ),
    )


class NoiseTable:
    """Pre-drawn adversarial noise fed to both simulators: ``[scenes, frames, vehicles, 2]``.

    :meth:`install` makes every ``NoisyIDMVehicle`` of a highway-env scene read its draw
    from the table (indexed by the env's frame counter) instead of its RNG; the table is
    also the batched env's ``noise_source``, called once per step for that step's draws
    (one per frame, or the step's first frame's with ``noise_resampling="policy_step"``).
    """

    def __init__(self, scenes: int, frames: int, vehicles: int, std: tuple[float, float], seed: int, frames_per_step: int):
        rng = np.random.default_rng(seed)
        self.values = rng.normal(0.0, std, size=(scenes, frames, vehicles, 2))
        self.frames_per_step = frames_per_step
        self._calls = 0

    def install(self, env: SRPOHighwayEnv, scene: int) -> None:
        env = env.unwrapped
        for index, vehicle in enumerate(env.road.vehicles):
            if isinstance(vehicle, NoisyIDMVehicle):

                def resample(vehicle=vehicle, index=index):
                    vehicle.acceleration_noise, vehicle.yaw_rate_noise = map(
                        float, self.values[scene, env.steps, index]
                    )

                vehicle.resample_control_noise = resample

    def __call__(self, scenes: HighwayScenes, draws: int) -> torch.Tensor:
        frame = self._calls * self.frames_per_step
        self._calls += 1
        values = self.values[:, frame : frame + draws].swapaxes(0, 1)  # [draws, scenes, vehicles, 2]
        return torch.as_tensor(np.ascontiguousarray(values), dtype=scenes.x.dtype, device=scenes.x.device)


def lane_keeping_action(observation: np.ndarray, config: HighwayConfig, target_speed: float = 27.0) -> np.ndarray:
    """A simple lane-keeping controller on the (unnormalised) observation: steer to the
    nearest lane centre, accelerate towards ``target_speed``; ``[2]`` float32 in [-1, 1].

    One observation through :func:`~torchrl_srpo.envs.highway.controllers.lane_keeping_policy`.
    """
    from torchrl_srpo.envs.highway.controllers import lane_keeping_policy  # eval builds on envs: lazily

    td = TensorDict({"observation": torch.as_tensor(np.asarray(observation, dtype=np.float64))}, [])
    return lane_keeping_policy(config, target_speed)(td)["action"].numpy()


@dataclass
class AlignmentReport:
    """Outcome of :func:`align_episodes`.

    Attributes:
        scenes: scenes compared.
        agreeing: scenes whose every step agreed within tolerance until the episode ended.
        steps: agent steps compared in all.
        max_error: largest absolute difference seen, per quantity (agreeing scenes and up
            to the first disagreement of the others).
        divergences: for each disagreeing scene, ``(scene, step, what)``.
        events: what the compared steps exercised, counted on highway-env's side:
            ``lane_change_starts`` and ``lane_change_aborts`` of the traffic (MOBIL and its
            abort rule), ``traffic_crashes`` (vehicles newly crashed, ego excluded),
            ``impacts`` (predicted-collision corrections pending), ``ego_crashes``,
            ``ego_off_road``.
    """

    scenes: int
    agreeing: int
    steps: int
    max_error: dict[str, float] = field(default_factory=dict)
    divergences: list[tuple[int, int, str]] = field(default_factory=list)
    events: dict[str, int] = field(default_factory=dict)

    @property
    def fraction(self) -> float:
        return self.agreeing / max(self.scenes, 1)


def _close(ours: np.ndarray, theirs: np.ndarray, rtol: float, atol: float) -> tuple[bool, float]:
    error = np.abs(ours - theirs)
    bound = atol + rtol * np.abs(theirs)
    return bool((error <= bound).all()), float(error.max(initial=0.0))


def align_episodes(
    scenes: int,
    vehicles_count: int = 8,
    adversarial: bool = False,
    policy: str | Callable = "random",
    seed: int = 0,
    steps: int | None = None,
    dtype: torch.dtype = torch.float64,
    config: HighwayConfig | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    progress: bool = False,
    prepare: Callable[[SRPOHighwayEnv, int], None] | None = None,
    kernel: str = "auto",
) -> AlignmentReport:
    """Reset ``scenes`` highway-env scenes, copy them into one :class:`BatchedHighwayEnv`, step both.

    Args:
        scenes: number of scenes (highway-env resets with seeds ``seed, seed + 1, ...``).
        vehicles_count: traffic vehicles (the adversarial test's count when ``adversarial``).
        adversarial: the perturbed test env, both sides fed the same :class:`NoiseTable`.
        policy: ``"random"`` (uniform actions, the same for both), ``"zero"``,
            ``"lane_keeping"`` (:func:`lane_keeping_action` on highway-env's observation,
            fed to both), or a callable ``(observation, rng) -> action``.
        seed: seeds the resets, the actions and the noise.
        steps: agent steps per episode (default: the whole episode).
        dtype: the batched env's precision.
        config: base task config (default: the paper's).
        rtol, atol: tolerances (default 1e-6 / 1e-6 in float64, 1e-3 / 1e-3 in float32).
        kernel: the batched env's frame kernel (``"auto"``: the C++ one on CPU).
        progress: show a tqdm bar.
        prepare: ``prepare(env, scene)`` edits each highway-env scene after its reset, before
            it is copied (e.g. to stage a collision); lanes and the observation are then
            recomputed from the edited state.

    Returns:
        An :class:`AlignmentReport`.
    """
    base = HighwayConfig() if config is None else config
    if adversarial:
        config = replace(base, adversary=replace(base.adversary, vehicles_count=vehicles_count))
    else:
        config = replace(base, vehicles_count=vehicles_count)
    if not callable(policy) and policy not in POLICIES:
        raise ValueError(f"align_episodes: policy must be one of {POLICIES} or a callable, got {policy!r}")
    rtol = rtol if rtol is not None else (1e-6 if dtype == torch.float64 else 1e-3)
    atol = atol if atol is not None else (1e-6 if dtype == torch.float64 else 1e-3)
    steps = steps or config.duration * config.policy_frequency
    frames = config.simulation_frequency // config.policy_frequency
    rng = np.random.default_rng(seed)

    envs = [SRPOHighwayEnv(config=highway_env_config(config, adversarial=adversarial)) for _ in range(scenes)]
    observations = [env.reset(seed=seed + k)[0] for k, env in enumerate(envs)]
    if prepare is not None:
        for k, env in enumerate(envs):
            prepare(env, k)
            for vehicle in env.unwrapped.road.vehicles:
                vehicle.on_state_update()
            observations[k] = env.unwrapped._format_observation(env.unwrapped.observation_type.observe())
    noise = None
    if adversarial:
        a = config.adversary
        noise = NoiseTable(
            scenes, steps * frames, 1 + vehicles_count, (a.acceleration_noise_std, a.yaw_rate_noise_std), seed,
            frames_per_step=frames,
        )
        for k, env in enumerate(envs):
            noise.install(env, k)
    batched = BatchedHighwayEnv(
        config, batch_size=scenes, adversarial=adversarial, dtype=dtype, noise_source=noise, kernel=kernel
    )
    batched.set_scenes(scenes_from_highway_envs(envs, dtype=dtype))

    live = np.ones(scenes, dtype=bool)
    before = [[_vehicle_state(v) for v in env.unwrapped.road.vehicles] for env in envs]
    agreeing = np.ones(scenes, dtype=bool)
    report = AlignmentReport(scenes=scenes, agreeing=0, steps=0)

    def record(name: str, ok: bool, error: float, scene: int, step: int) -> None:
        if agreeing[scene]:
            report.max_error[name] = max(report.max_error.get(name, 0.0), error)
            if not ok:
                agreeing[scene] = False
                report.divergences.append((scene, step, name))

    iterator = range(steps)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=f"align {scenes} scenes", unit="step")
    for step in iterator:
        if not live.any():
            break
        actions = np.zeros((scenes, 2), dtype=np.float32)
        for k in range(scenes):
            if policy == "random":
                actions[k] = rng.uniform(-1, 1, size=2).astype(np.float32)
            elif policy == "lane_keeping":
                actions[k] = lane_keeping_action(observations[k], config)
            elif callable(policy):
                actions[k] = np.asarray(policy(observations[k], rng), dtype=np.float32)
        action = TensorDict({"action": torch.from_numpy(actions)}, batch_size=[scenes])
        td = batched.step(action)["next"]
        ours_state = batched.scenes
        for k in np.flatnonzero(live):
            observation, reward, terminated, truncated, info = envs[k].step(actions[k])
            observations[k] = observation
            report.steps += 1
            # highway-env's observation and our outputs are float32: compare at float32 rounding
            ok, error = _close(td["observation"][k].double().numpy(), observation.astype(np.float64), max(rtol, 1e-6), atol)
            record("observation", ok, error, k, step)
            ok, error = _close(td["reward"][k].double().numpy(), np.asarray([reward], dtype=np.float64),
                               max(rtol, 1e-6), atol)
            record("reward", ok, error, k, step)
            for name in REWARD_TERM_NAMES:
                ok, error = _close(
                    td[batched._term_keys[name]][k].double().numpy(), np.asarray([info["rewards"][name]]), rtol, atol
                )
                record(f"reward_{name}", ok, error, k, step)
            for name, value in (("terminated", terminated), ("truncated", truncated)):
                record(name, bool(td[name][k].item()) == bool(value), 0.0, k, step)
            theirs = [_vehicle_state(v) for v in envs[k].unwrapped.road.vehicles]
            _count_events(report.events, before[k], theirs, info)
            before[k] = theirs
            for name in STATE_FIELDS:
                mine = getattr(ours_state, name)[k].double().numpy()
                ref = np.asarray([float(v[name]) for v in theirs])
                if name in ("lane", "target_lane", "crashed"):
                    record(f"state_{name}", bool((mine == ref).all()), float(np.abs(mine - ref).max()), k, step)
                else:
                    ok, error = _close(mine, ref, rtol, max(atol, 0.0))
                    record(f"state_{name}", ok, error, k, step)
            if terminated or truncated:
                live[k] = False
    report.agreeing = int(agreeing.sum())
    for env in envs:
        env.close()
    return report


def side_by_side(highway_env: SRPOHighwayEnv, batched: BatchedHighwayEnv, index: int = 0) -> np.ndarray:
    """One frame of a highway-env scene above the batched env's scene ``index``, same renderer.

    For looking at a divergence: after :func:`scenes_from_highway_envs` both halves are
    pixel-identical; after stepping, any difference shows where the states part.

    Examples:
        >>> env = SRPOHighwayEnv({"vehicles_count": 3})
        >>> _ = env.reset(seed=0)
        >>> batched = BatchedHighwayEnv(HighwayConfig(vehicles_count=3), batch_size=1)
        >>> batched.set_scenes(scenes_from_highway_envs([env]))
        >>> frame = side_by_side(env, batched)
        >>> top, bottom = frame[:168], frame[168:]
        >>> bool((top[18:] == bottom[18:]).all())
        True
    """
    from torchrl_srpo.envs.highway.drawing import render_highway_scene

    live = highway_env.unwrapped
    top = render_highway_scene(live.road, live.vehicle.position, caption="highway-env")
    bottom = batched.render_scene(index, caption="BatchedHighwayEnv")
    return np.concatenate((top, bottom), axis=0)


def _count_events(events: dict[str, int], before: list[dict], after: list[dict], info: dict) -> None:
    def add(name: str, count: int) -> None:
        events[name] = events.get(name, 0) + int(count)

    for old, new in zip(before[1:], after[1:]):
        started = old["target_lane"] == old["lane"] and new["target_lane"] != new["lane"]
        aborted = old["target_lane"] != old["lane"] and new["target_lane"] == old["lane"] == new["lane"]
        add("lane_change_starts", started)
        add("lane_change_aborts", aborted)
        add("traffic_crashes", new["crashed"] and not old["crashed"])
        add("impacts", new["has_impact"])
    add("ego_crashes", after[0]["crashed"] and not before[0]["crashed"])
    add("ego_off_road", info["rewards"]["crash"] < 0 and not after[0]["crashed"])


def spawn_samples(resets: int, config: HighwayConfig, adversarial: bool = False, seed: int = 0,
                  backend: str = "batched") -> dict[str, np.ndarray]:
    """Per-reset spawn statistics of either simulator, for two-sample tests.

    Returns:
        ``ego_lane``, ``ego_x`` (one per reset), ``traffic_lane``, ``traffic_speed``,
        ``traffic_delta``, ``gap`` (x spacing to the previously spawned vehicle),
        ``traffic_timer`` (one per traffic vehicle) and ``lane_count`` (vehicles per lane,
        one per lane and reset).
    """
    if backend == "batched":
        env = BatchedHighwayEnv(config, batch_size=resets, adversarial=adversarial, dtype=torch.float64, seed=seed)
        s = env.scenes
        x, lane = s.x.numpy(), s.lane.numpy()
        speed, delta, timer = s.speed.numpy(), s.delta.numpy(), s.timer.numpy()
    elif backend == "highway_env":
        env = SRPOHighwayEnv(config=highway_env_config(config, adversarial=adversarial))
        rows = []
        for k in range(resets):
            env.reset(seed=seed + k)
            rows.append([_vehicle_state(v) for v in env.unwrapped.road.vehicles])
        env.close()
        x = np.asarray([[v["x"] for v in r] for r in rows])
        lane = np.asarray([[v["lane"] for v in r] for r in rows])
        speed = np.asarray([[v["speed"] for v in r] for r in rows])
        delta = np.asarray([[v["delta"] for v in r] for r in rows])
        timer = np.asarray([[v["timer"] for v in r] for r in rows])
    else:
        raise ValueError(f"spawn_samples: backend must be 'batched' or 'highway_env', got {backend!r}")
    lanes = np.arange(config.lanes_count)
    return {
        "ego_lane": lane[:, 0].astype(float),
        "ego_x": x[:, 0],
        "traffic_lane": lane[:, 1:].ravel().astype(float),
        "traffic_speed": speed[:, 1:].ravel(),
        "traffic_delta": delta[:, 1:].ravel(),
        "traffic_timer": timer[:, 1:].ravel(),
        "gap": np.diff(x, axis=1).ravel(),
        "lane_count": (lane[:, :, None] == lanes).sum(1).ravel().astype(float),
    }

