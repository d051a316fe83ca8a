"""Throughput of the SRPO highway-v0 task: raw gymnasium vs our TorchRL env vs ParallelEnv(2).

Measures, in one run and interleaved (so background load hits every variant alike):

* ``gym highway-v0``: ``gym.make("highway-v0")`` configured like the paper (continuous
  actions, 5x4 absolute observation, 8 vehicles) with highway-env's own reward;
* ``gym SRPOHighwayEnv``: our gymnasium subclass (same scene, the paper's reward);
* ``torchrl env``: :func:`make_highway_env` driven by ``env.rollout``;
* ``ParallelEnv(2)``: :func:`make_highway_parallel_env` with 2 workers (pipes,
  our default), and with ``--shm`` also ``ParallelEnv(2) shm`` with TorchRL's shared-memory
  buffers (``use_buffers=True``, whose parent process spin-polls the workers).

The wrapper overhead is ``1 - torchrl / gym highway-v0`` (goal <= 10 %), the
scaling is ``ParallelEnv(2) / torchrl env`` (goal >= 1.8x). All variants drive a
fixed "keep going straight" action ([0, 0]) and reset when an episode ends.
Finally one episode of the TorchRL env is profiled with cProfile.

With ``--batched`` it instead compares, interleaved and at the paper's setting (1 Hz
decisions, 15 frames per step), policy steps per second (wall clock and process CPU) of
:class:`BatchedHighwayEnv` with its C++ and its torch frame kernel at batch 1, 64, 1024 and
4096 (and the C++ kernel's scalar path at 1024, beside its default SIMD path) against our highway-env TorchRL env and EnvPool's C++ ``highway-v0`` (5 discrete
meta-actions only; ``pip install envpool``, optional), with 8 and 20 vehicles; then splits a
batch-1024 step's CPU time by layer (kernel, observation, reward, TorchRL) and profiles it.

Usage::

    python benchmarks/bench_highway.py                 # default, well under 2 minutes
    python benchmarks/bench_highway.py --steps 2000 --repeats 5 --adversarial
    python benchmarks/bench_highway.py --batched       # batched env vs highway-env vs EnvPool
"""
from __future__ import annotations

import argparse
import cProfile
import datetime
import functools
import io
import json
import os
import platform
import pstats
import statistics
import time
from collections import defaultdict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402, F401  (registers highway-v0)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_srpo.envs.highway import (  # noqa: E402
    HighwayConfig,
    SRPOHighwayEnv,
    highway_env_config,
    make_highway_env,
    make_highway_parallel_env,
)

SRPO_ONLY_KEYS = ("srpo_reward", "npc_noise", "flatten_observation")


def straight_action(td):
    return td.set("action", torch.zeros(td.batch_size + (2,)))


def gym_steps_per_second(env: gym.Env, steps: int, seed: int) -> tuple[float, float]:
    """(wall-clock, process-CPU-time) steps per second of a plain gymnasium loop."""
    action = np.zeros(2, dtype=np.float32)
    env.reset(seed=seed)
    env.reset()  # same scene sequence as the TorchRL run (set_seed resets, rollout resets again)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def torchrl_steps_per_second(env, steps_per_worker: int, seed: int) -> tuple[float, float]:
    """(wall-clock, parent-process-CPU-time) steps per second of ``env.rollout``."""
    env.set_seed(seed)
    wall, cpu = time.perf_counter(), time.process_time()
    td = env.rollout(steps_per_worker, straight_action, break_when_any_done=False)
    return td.numel() / (time.perf_counter() - wall), td.numel() / (time.process_time() - cpu)


def profile_episode(config: HighwayConfig, adversarial: bool, seed: int, top: int) -> str:
    env = make_highway_env(config, adversarial=adversarial, seed=seed)
    env.reset()
    profiler = cProfile.Profile()
    profiler.enable()
    # An episode's worth of agent steps (resetting after a crash), so short crashed
    # episodes do not make the profile unrepresentative.
    td = env.rollout(
        config.duration * config.policy_frequency, straight_action, break_when_any_done=False
    )
    profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    total = stats.total_tt
    resets = int(td["next", "done"].sum())
    stream.write(
        f"one episode's worth: {td.shape[0]} agent steps ({resets} episode ends), "
        f"{total:.3f} s under cProfile\n\n"
    )
    stream.write("own time (tottime) by component:\n")
    for component, seconds in sorted(component_times(stats).items(), key=lambda kv: -kv[1]):
        stream.write(f"  {100 * seconds / total:5.1f} %  {component}\n")
    stream.write(f"\ntop {top} functions by cumulative time:\n")
    stats.sort_stats("cumulative").print_stats(top)
    return stream.getvalue()


COMPONENTS = (
    ("highway_env/vehicle/behavior.py", "IDM/MOBIL decisions (vehicle/behavior.py)"),
    ("highway_env/vehicle/controller.py", "lane-keeping controllers (vehicle/controller.py)"),
    ("highway_env/vehicle/kinematics.py", "vehicle kinematics (vehicle/kinematics.py)"),
    ("highway_env/vehicle/objects.py", "collision checks and distances (vehicle/objects.py)"),
    ("highway_env/road/", "road network and neighbour search (road/)"),
    ("highway_env/envs/common/observation.py", "Kinematics observation (observation.py)"),
    ("highway_env/", "other highway-env"),
    ("pandas/", "pandas (used by the Kinematics observation)"),
    ("numpy/", "numpy python-level"),
    ("torchrl_srpo/", "torchrl_srpo (paper reward, noise, info reader)"),
    ("torchrl/", "torchrl wrapper"),
    ("tensordict/", "tensordict"),
    ("torch/", "torch python-level"),
)


def component_times(stats: pstats.Stats) -> dict[str, float]:
    totals: dict[str, float] = defaultdict(float)
    for (filename, _, _), (_, _, own_time, _, _) in stats.stats.items():
        path = filename.replace(os.sep, "/")
        label = next((name for marker, name in COMPONENTS if marker in path), None)
        if label is None:
            label = "builtins / C (numpy ufuncs, math, ...)" if filename.startswith("~") else "other python"
        totals[label] += own_time
    return totals


def envpool_steps_per_second(vehicles: int, batch: int, steps: int, seed: int) -> tuple[float, float] | None:
    """(wall, process-CPU) steps per second of EnvPool's highway-v0 (one thread, ``batch`` envs,
    action 1 = IDLE); ``None`` if not installed."""
    try:
        import envpool
    except ImportError:
        return None
    env = envpool.make("highway-v0", env_type="gymnasium", num_envs=batch, batch_size=batch, num_threads=1,
                       seed=seed, vehicles_count=vehicles)
    env.reset()
    action = np.ones(batch, dtype=np.int32)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        env.step(action)
    rates = steps * batch / (time.perf_counter() - wall), steps * batch / (time.process_time() - cpu)
    env.close()
    return rates


def scalar_path_env(config: HighwayConfig, batch: int, seed: int):
    """A C++-kernel env that keeps to the kernel's scalar path (``simulate_cpp(simd=False)``),
    to set it beside the default (SIMD for float64 where the CPU has it)."""
    from torchrl_srpo.envs.highway.frame_kernel import simulate_cpp
    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    env = BatchedHighwayEnv(config, batch_size=batch, seed=seed, kernel="cpp")
    env._simulate = functools.partial(simulate_cpp, simd=False)
    return env


def batched_steps_per_second(env, steps: int) -> tuple[float, float]:
    """(wall, process-CPU) steps per second of ``env.rollout`` (done scenes reset alone)."""
    start_td = env.reset()
    wall, cpu = time.perf_counter(), time.process_time()
    td = env.rollout(steps, straight_action, break_when_any_done=False, auto_reset=False, tensordict=start_td)
    return td.numel() / (time.perf_counter() - wall), td.numel() / (time.process_time() - cpu)


def scene_bytes(env) -> float:
    from dataclasses import fields

    scenes = env.scenes
    total = sum(getattr(scenes, f.name).element_size() * getattr(scenes, f.name).numel() for f in fields(scenes))
    return total / scenes.batch_size


def step_breakdown(vehicles: int, batch: int, steps: int) -> dict[str, float]:
    """Process-CPU milliseconds per policy step of ``batch`` scenes, by layer: each frame kernel
    alone, the observation, the reward terms, ``BatchedHighwayEnv._step`` (kernel + outputs),
    TorchRL's ``env.step`` and ``env.rollout`` (with the partial resets of done scenes)."""
    from tensordict import TensorDict

    from torchrl_srpo.envs.highway import simulator as sim
    from torchrl_srpo.envs.highway.frame_kernel import simulate_cpp
    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    env = BatchedHighwayEnv(HighwayConfig(vehicles_count=vehicles), batch_size=batch, seed=0, kernel="cpp")
    zeros = torch.zeros(batch, dtype=env.sim_dtype)
    c = env.config
    scenes = env.scenes

    def per_step(function) -> float:
        function()  # warm-up
        start = time.process_time()
        for _ in range(steps):
            function()
        return 1e3 * (time.process_time() - start) / steps

    simulate = dict(frames=env.frames, dt=env.dt, lanes_count=c.lanes_count, adversarial=False)
    action = TensorDict({"action": torch.zeros(batch, 2)}, [batch])
    times = {
        "C++ frame kernel (simulate_cpp)": per_step(lambda: simulate_cpp(scenes, zeros, zeros, **simulate)),
        "C++ frame kernel, scalar path (simd=False)": per_step(
            lambda: simulate_cpp(scenes, zeros, zeros, simd=False, **simulate)
        ),
        "torch frame kernel (simulate)": per_step(lambda: sim.simulate(scenes, zeros, zeros, **simulate)),
        "observation (observe, torch)": per_step(lambda: env._observation(scenes)),
        "reward terms (torch)": per_step(
            lambda: sim.reward_terms(scenes, zeros, zeros, zeros, zeros.bool(), c.reward)
        ),
        "BatchedHighwayEnv._step (C++)": per_step(lambda: env._step(action)),
        "EnvBase.step (TorchRL)": per_step(lambda: env.step(action.clone())),
    }
    env.reset()
    start = time.process_time()
    env.rollout(steps, straight_action, break_when_any_done=False)
    times["EnvBase.rollout per step (with resets)"] = 1e3 * (time.process_time() - start) / steps
    return times


def profile_batched_step(vehicles: int, batch: int, top: int) -> str:
    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    env = BatchedHighwayEnv(HighwayConfig(vehicles_count=vehicles), batch_size=batch, seed=0)
    env.rollout(1, straight_action)
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    env.rollout(10, straight_action, break_when_any_done=False)
    profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    stream.write(f"10 steps of {batch} scenes, {vehicles} vehicles ({env.kernel} kernel): "
                 f"{stats.total_tt:.2f} s process CPU under cProfile\n")
    stats.sort_stats("tottime").print_stats(top)
    return stream.getvalue()


def _ratio_line(label: str, ours: tuple[float, float], theirs: tuple[float, float], goal: float) -> str:
    wall, cpu = ours[0] / theirs[0], ours[1] / theirs[1]
    verdict = "met" if wall >= goal else "MISSED"
    return f"{'':8s} {label:34s} {wall:8.2f}x wall  {cpu:8.2f}x cpu  (goal >= {goal:g}x: {verdict} on wall)"


def batched_benchmark(args) -> None:
    from torchrl_srpo.envs.highway.frame_kernel import load_kernel
    from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

    batches = (1, 64, 1024, 4096)
    kernels = {"C++": "cpp", "torch": "torch"}
    results: dict = {"load_avg_start": os.getloadavg()}
    print(
        f"# bench_highway --batched  {datetime.datetime.now().isoformat(timespec='minutes')}  "
        f"{platform.processor() or platform.machine()}  cpus={os.cpu_count()}  1 torch thread  "
        f"load_avg={'/'.join(f'{x:.1f}' for x in os.getloadavg())}  "
        f"C++ kernel: {load_kernel().highway_simd_lanes()} float64 scenes per vector"
    )
    print(f"{'vehicles':>8s} {'variant':34s} {'wall st/s':>10s} {'cpu st/s':>10s}   wall runs")
    for vehicles in (8, 20):
        config = HighwayConfig(vehicles_count=vehicles)
        reference = make_highway_env(config, seed=args.seed)
        envs = {
            f"{label} kernel, batch {b}": (b, BatchedHighwayEnv(config, batch_size=b, seed=args.seed, kernel=kernel))
            for b in batches
            for label, kernel in kernels.items()
        }
        envs["C++ kernel, scalar path, batch 1024"] = (1024, scalar_path_env(config, 1024, args.seed))
        runs: dict[str, list[tuple[float, float]]] = defaultdict(list)
        for repeat in range(args.repeats):
            runs["highway-env (torchrl env)"].append(torchrl_steps_per_second(reference, args.steps, args.seed + repeat))
            rate = envpool_steps_per_second(vehicles, 1024, max(2, args.steps // 2), args.seed + repeat)
            if rate is not None:
                runs["EnvPool highway-v0, 1024"].append(rate)
            for name, (b, env) in envs.items():
                runs[name].append(batched_steps_per_second(env, max(2, min(args.steps, 20_000 // b))))
        median = {name: tuple(statistics.median(r[k] for r in v) for k in (0, 1)) for name, v in runs.items()}
        for name, values in runs.items():
            print(f"{vehicles:8d} {name:34s} {median[name][0]:10.0f} {median[name][1]:10.0f}   "
                  f"({', '.join(f'{v[0]:.0f}' for v in values)})")
        ours = median["C++ kernel, batch 1024"]
        print(_ratio_line("C++ batch 1024 / highway-env", ours, median["highway-env (torchrl env)"], 1000))
        if "EnvPool highway-v0, 1024" in median:
            print(_ratio_line("C++ batch 1024 / EnvPool 1024", ours, median["EnvPool highway-v0, 1024"], 10))
        print(_ratio_line("C++ / torch kernel, batch 1024", ours, median["torch kernel, batch 1024"], 1))
        print(_ratio_line("C++ SIMD / scalar path, batch 1024", ours,
                          median["C++ kernel, scalar path, batch 1024"], 1))
        print(f"{'':8s} state per scene: {scene_bytes(envs['C++ kernel, batch 1024'][1]):.0f} bytes")
        results[f"{vehicles} vehicles"] = {
            "runs_wall_cpu": runs, "median_wall_cpu": median,
            "bytes_per_scene": scene_bytes(envs["C++ kernel, batch 1024"][1]),
        }
    print("\nprocess-CPU ms per policy step, batch 1024 (share of the rollout step)")
    for vehicles in (8, 20):
        breakdown = step_breakdown(vehicles, 1024, max(2, args.steps // 2))
        total = breakdown["EnvBase.rollout per step (with resets)"]
        for name, ms in breakdown.items():
            print(f"{vehicles:8d} {name:40s} {ms:8.2f} ms  ({100 * ms / total:5.1f} %)")
        results[f"{vehicles} vehicles"]["breakdown_cpu_ms_per_step"] = breakdown
    results["load_avg_end"] = os.getloadavg()
    print(f"# load_avg at the end: {'/'.join(f'{x:.1f}' for x in os.getloadavg())}")
    if not args.no_profile:
        profile = profile_batched_step(8, 1024, args.profile_top)
        print("\n" + profile)
        results["profile"] = profile
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"args": vars(args), **results}, handle, indent=2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100, help="agent steps per measurement (per worker for ParallelEnv)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repetitions; the median is reported")
    parser.add_argument("--vehicles", type=int, default=8, help="other vehicles (paper: 8 nominal)")
    parser.add_argument("--adversarial", action="store_true", help="benchmark the perturbed test env (20 vehicles)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile-top", type=int, default=25, help="functions listed in the profile")
    parser.add_argument("--shm", action="store_true", help="also time ParallelEnv with use_buffers=True")
    parser.add_argument("--no-profile", action="store_true")
    parser.add_argument("--profile-only", action="store_true", help="skip the throughput runs")
    parser.add_argument("--json", type=str, default=None, help="also write the numbers to this file")
    parser.add_argument("--batched", action="store_true", help="batched env vs highway-env vs EnvPool")
    args = parser.parse_args()

    torch.set_num_threads(1)
    if args.batched:
        batched_benchmark(args)
        return
    config = HighwayConfig(vehicles_count=args.vehicles)
    if args.profile_only:
        print(profile_episode(config, args.adversarial, args.seed, args.profile_top))
        return
    gym_config = highway_env_config(config, adversarial=args.adversarial)
    stock_config = {k: v for k, v in gym_config.items() if k not in SRPO_ONLY_KEYS}
    if args.adversarial:
        # stock highway-v0 cannot load noisy vehicles without our npc_noise settings
        stock_config["other_vehicles_type"] = "highway_env.vehicle.behavior.IDMVehicle"

    stock = gym.make("highway-v0", config=stock_config)
    ours_gym = SRPOHighwayEnv(gym_config)
    ours_torchrl = make_highway_env(config, adversarial=args.adversarial, seed=args.seed)
    parallel = make_highway_parallel_env(2, config, adversarial=args.adversarial, seed=args.seed)
    parallel.reset()  # start the workers outside the timed region
    parallel_shm = None
    if args.shm:
        parallel_shm = make_highway_parallel_env(
            2, config, adversarial=args.adversarial, seed=args.seed, use_buffers=True
        )
        parallel_shm.reset()

    # Each variant is timed on the wall clock and, for the single-process ones, on the
    # process CPU clock too: on a machine shared with other jobs the CPU clock is the
    # steadier measure of our own cost (it does not count time the scheduler gave away).
    variants = {
        "gym highway-v0": lambda seed: gym_steps_per_second(stock, args.steps, seed),
        "gym SRPOHighwayEnv": lambda seed: gym_steps_per_second(ours_gym, args.steps, seed),
        "torchrl env": lambda seed: torchrl_steps_per_second(ours_torchrl, args.steps, seed),
        "ParallelEnv(2)": lambda seed: torchrl_steps_per_second(parallel, args.steps, seed),
    }
    if parallel_shm is not None:
        variants["ParallelEnv(2) shm"] = lambda seed: torchrl_steps_per_second(
            parallel_shm, args.steps, seed
        )
    wall: dict[str, list[float]] = defaultdict(list)
    cpu: dict[str, list[float]] = defaultdict(list)
    for repeat in range(args.repeats):
        for name, measure in variants.items():
            wall_sps, cpu_sps = measure(args.seed + repeat)
            wall[name].append(wall_sps)
            cpu[name].append(cpu_sps)
    parallel.close()
    if parallel_shm is not None:
        parallel_shm.close()

    median = {name: statistics.median(values) for name, values in wall.items()}
    median_cpu = {name: statistics.median(cpu[name]) for name in list(variants)[:3]}
    overhead = 1.0 - median["torchrl env"] / median["gym highway-v0"]
    overhead_cpu = 1.0 - median_cpu["torchrl env"] / median_cpu["gym highway-v0"]
    wrapper_only_cpu = 1.0 - median_cpu["torchrl env"] / median_cpu["gym SRPOHighwayEnv"]
    scaling = median["ParallelEnv(2)"] / median["torchrl env"]
    scaling_shm = median["ParallelEnv(2) shm"] / median["torchrl env"] if args.shm else None
    print(
        f"# bench_highway  {datetime.datetime.now().isoformat(timespec='minutes')}  "
        f"{platform.processor() or platform.machine()}  cpus={os.cpu_count()}  "
        f"load_avg={'/'.join(f'{x:.1f}' for x in os.getloadavg())}  "
        f"C++ kernel: {load_kernel().highway_simd_lanes()} float64 scenes per vector"
    )
    print(f"# steps={args.steps} repeats={args.repeats} vehicles={args.vehicles} adversarial={args.adversarial}")
    print(f"{'variant':22s} {'wall steps/s':>12s} {'cpu steps/s':>12s}   wall runs")
    for name, values in wall.items():
        cpu_text = f"{median_cpu[name]:12.1f}" if name in median_cpu else f"{'-':>12s}"
        spread = ", ".join(f"{v:.1f}" for v in values)
        print(f"{name:22s} {median[name]:12.1f} {cpu_text}   ({spread})")
    verdict = "met" if overhead_cpu <= 0.10 else "MISSED"
    print(f"overhead vs stock highway-v0 : {100 * overhead_cpu:5.1f} % cpu, {100 * overhead:5.1f} % wall  (goal <= 10 %: {verdict} on cpu time)")
    print(f"  of which the TorchRL layer : {100 * wrapper_only_cpu:5.1f} % cpu  (vs our gymnasium env)")
    print(f"ParallelEnv(2) scaling       : {scaling:5.2f}x wall  (goal >= 1.8x: {'met' if scaling >= 1.8 else 'MISSED'})")
    if scaling_shm is not None:
        print(f"ParallelEnv(2) shm scaling   : {scaling_shm:5.2f}x wall  (use_buffers=True)")

    profile = None
    if not args.no_profile:
        profile = profile_episode(config, args.adversarial, args.seed, args.profile_top)
        print("\n" + profile)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {"args": vars(args), "wall_runs": wall, "cpu_runs": cpu, "median_wall": median,
                 "median_cpu": median_cpu, "overhead_wall": overhead, "overhead_cpu": overhead_cpu,
                 "torchrl_layer_overhead_cpu": wrapper_only_cpu, "scaling": scaling,
                 "scaling_shared_memory": scaling_shm,
                 "load_avg": os.getloadavg(), "profile": profile},
                handle, indent=2,
            )


if __name__ == "__main__":
    main()
