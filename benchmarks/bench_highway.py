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

Usage::

    python benchmarks/bench_highway.py                 # default, well under 2 minutes
    python benchmarks/bench_highway.py --steps 2000 --repeats 5 --adversarial
"""
from __future__ import annotations

import argparse
import cProfile
import datetime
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
    args = parser.parse_args()

    torch.set_num_threads(1)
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
        f"load_avg={'/'.join(f'{x:.1f}' for x in os.getloadavg())}"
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
