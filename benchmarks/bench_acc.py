"""Throughput of the ACC simulator: batched TorchRL env vs its gymnasium twin vs plain numpy.

Measures env steps per second (random policy) of

- :class:`~torchrl_srpo.envs.acc.env.ACCEnv` at batch 1, 64, 1024, 4096, through ``env.rollout``
  and through a bare ``step_and_maybe_reset`` loop, and through ``env.rollout`` without its
  per-step action check (shape + one ``isfinite().all()``: the check's cost is the gap);
- a trivial 4-state ``EnvBase`` (TorchRL's own per-step floor) through ``env.rollout``;
- the gymnasium twin ``torchrl_srpo/ACC-v0``, one env stepped at a time;
- a plain numpy single-env loop of the same equations (what a user would otherwise write);

and prints a markdown table and the speed-up ratios. Goal: >= 5M steps/s at batch 4096
through ``env.rollout`` and >= 50x the numpy loop.

Usage::

    python benchmarks/bench_acc.py            # full run (about a minute)
    python benchmarks/bench_acc.py --quick    # smoke run (a few seconds)
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

import torchrl_srpo.envs.acc.env as acc_module
from torchrl_srpo.envs import ACC_GYM_ID, ACCConfig, ACCEnv

GOAL_STEPS_PER_SECOND = 5e6
GOAL_RATIO_VS_NUMPY = 50.0


class TrivialEnv(EnvBase):
    """A 4-state env doing one addition per step: TorchRL's per-step overhead, nothing else."""

    def __init__(self, num_envs: int) -> None:
        super().__init__(batch_size=[num_envs])
        self.observation_spec = Composite(observation=Unbounded((num_envs, 4)), shape=(num_envs,))
        self.action_spec = Bounded(-1.0, 1.0, (num_envs, 1))
        self.reward_spec = Unbounded((num_envs, 1))
        self._state = torch.zeros(num_envs, 4)
        self._false = torch.zeros(num_envs, 1, dtype=torch.bool)

    def _reset(self, tensordict=None, **kwargs):
        return TensorDict(
            {"observation": self._state.clone(), "done": self._false, "terminated": self._false}, self.batch_size
        )

    def _step(self, tensordict):
        self._state = self._state + tensordict["action"]
        return TensorDict(
            {"observation": self._state, "reward": self._state[:, :1], "done": self._false, "terminated": self._false},
            self.batch_size,
        )

    def _set_seed(self, seed):
        pass


class NumpyACC:
    """The ACC equations for one env in plain numpy, as a user would hand-write them."""

    def __init__(self, config: ACCConfig, seed: int = 0) -> None:
        self.c = config
        self.rng = np.random.default_rng(seed)
        g = 9.81
        self.drive = min(config.max_drive_acceleration, config.friction * g * config.drive_axle_load_share)
        self.brake = min(config.max_brake_deceleration, config.friction * g * config.brake_load_share)
        self.lead_drive, self.lead_brake = config.friction * g * config.drive_axle_load_share, config.friction * g
        self.noise_std = np.sqrt(config.lead_noise_variance)
        self.center = np.array([config.obs_gap_center, config.obs_speed_center, config.obs_speed_center, 0.0])
        self.scale = np.array([config.obs_gap_scale, config.obs_speed_scale, config.obs_speed_scale, 1.0])

    def reset(self) -> np.ndarray:
        c = self.c
        gap = self.rng.uniform(c.init_gap_min, c.init_gap_max)
        speed = self.rng.uniform(c.init_speed_min, c.init_speed_max)
        lead = self.rng.uniform(c.init_lead_speed_min, c.init_lead_speed_max)
        self.state = np.array([gap, speed, lead, np.clip(c.lead_gain * (c.lead_desired_speed - lead), -1, 1)])
        self.t = 0
        return ((self.state - self.center) / self.scale).astype(np.float32)

    def step(self, action: np.ndarray):
        c = self.c
        gap, speed, lead, _ = self.state
        a = float(np.clip(action[0], -1, 1))
        accel = a * (self.drive if a >= 0 else self.brake) - (c.rolling_resistance * 9.81 + c.drag_coefficient * speed**2)
        lead_accel = np.clip(c.lead_gain * (c.lead_desired_speed - lead), -c.lead_control_limit, c.lead_control_limit)
        lead_accel = np.clip(lead_accel + self.noise_std * self.rng.standard_normal(), -self.lead_brake, self.lead_drive)
        new_speed = max(speed + accel * c.dt, 0.0)
        new_lead = max(lead + lead_accel * c.dt, 0.0)
        new_gap = gap + 0.5 * c.dt * ((lead + new_lead) - (speed + new_speed))
        self.state = np.array([new_gap, new_speed, new_lead, lead_accel])
        safety = -max(c.safe_distance - new_gap, 0.0)
        efficiency = -max(c.min_speed - new_speed, 0.0) - max(new_speed - c.max_speed, 0.0)
        reward = safety + c.efficiency_weight * efficiency - c.comfort_weight * abs(a)
        self.t += 1
        terminated, truncated = new_gap <= 0, self.t >= c.horizon
        return ((self.state - self.center) / self.scale).astype(np.float32), reward, terminated, truncated, {}


def _time(run: Callable[[], int], repeats: int) -> float:
    """Best steps/s over ``repeats`` runs of ``run`` (which returns the number of env steps)."""
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        steps = run()
        best = max(best, steps / (time.perf_counter() - start))
    return best


@contextlib.contextmanager
def without_action_check() -> Iterator[None]:
    """ACCEnv steps without its action check (shape and NaN/inf), to measure what the check costs."""
    check = acc_module.check_batched_action
    acc_module.check_batched_action = lambda *args: None
    try:
        yield
    finally:
        acc_module.check_batched_action = check


def bench_rollout(env: EnvBase, steps: int, repeats: int) -> float:
    env.rollout(3, break_when_any_done=False)  # warm-up
    return _time(lambda: env.rollout(steps, break_when_any_done=False).numel(), repeats)


def bench_step_loop(env: EnvBase, steps: int, repeats: int) -> float:
    def run() -> int:
        td = env.reset()
        for _ in range(steps):
            td.set("action", env.action_spec.rand())
            _, td = env.step_and_maybe_reset(td)
        return steps * env.batch_size.numel()

    run()
    return _time(run, repeats)


def bench_single(make_env: Callable, steps: int, repeats: int) -> float:
    env = make_env()
    sample = (lambda: env.action_space.sample()) if hasattr(env, "action_space") else None

    def run() -> int:
        env.reset()
        for _ in range(steps):
            action = sample() if sample is not None else np.random.uniform(-1, 1, size=1).astype(np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return steps

    return _time(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--batched-steps", type=int, default=200, help="steps per rollout of the batched env")
    parser.add_argument("--single-steps", type=int, default=5000, help="steps of the single-env loops")
    parser.add_argument("--repeats", type=int, default=3, help="best of N runs")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run")
    args = parser.parse_args()
    if args.quick:
        args.batch_sizes, args.batched_steps, args.single_steps, args.repeats = [1, 64], 20, 200, 1
    torch.set_num_threads(args.threads)

    import gymnasium as gym

    config = ACCConfig()
    numpy_sps = bench_single(lambda: NumpyACC(config), args.single_steps, args.repeats)
    gym_sps = bench_single(lambda: gym.make(ACC_GYM_ID).unwrapped, args.single_steps, args.repeats)

    rows = []
    for batch in args.batch_sizes:
        steps = max(args.batched_steps, 2000 // batch) if not args.quick else args.batched_steps
        default_env = ACCEnv(config, batch_size=batch, seed=0)
        lean_env = ACCEnv(config, batch_size=batch, seed=0, reward_terms_keys=None, collision_key=None)
        with without_action_check():
            unchecked = bench_rollout(default_env, steps, args.repeats)
        rows.append(
            {
                "batch": batch,
                "rollout": bench_rollout(default_env, steps, args.repeats),
                "rollout_unchecked": unchecked,
                "rollout_lean": bench_rollout(lean_env, steps, args.repeats),
                "step_loop": bench_step_loop(default_env, steps, args.repeats),
                "trivial_rollout": bench_rollout(TrivialEnv(batch), steps, args.repeats),
            }
        )

    load = ", ".join(f"{value:.1f}" for value in os.getloadavg())
    print(f"# ACC throughput, {datetime.date.today()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores (load average {load}), {torch.get_num_threads()} torch thread(s), "
          f"torch {torch.__version__}")
    print(f"numpy single-env loop: {numpy_sps:,.0f} steps/s; gymnasium twin: {gym_sps:,.0f} steps/s\n")
    print("| batch | ACCEnv rollout | without the action check | ACCEnv rollout (no info keys) | ACCEnv step loop "
          "| trivial EnvBase rollout | rollout / numpy | rollout / gym twin |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(
            f"| {row['batch']} | {row['rollout']:,.0f} | {row['rollout_unchecked']:,.0f} "
            f"| {row['rollout_lean']:,.0f} | {row['step_loop']:,.0f} "
            f"| {row['trivial_rollout']:,.0f} | {row['rollout'] / numpy_sps:.1f}x | {row['rollout'] / gym_sps:.1f}x |"
        )
    largest = max(rows, key=lambda row: row["batch"])
    met_speed = largest["rollout"] >= GOAL_STEPS_PER_SECOND
    met_ratio = largest["rollout"] / numpy_sps >= GOAL_RATIO_VS_NUMPY
    print(
        f"\nGoal at batch {largest['batch']}: >= {GOAL_STEPS_PER_SECOND / 1e6:.0f}M steps/s through env.rollout: "
        f"{'MET' if met_speed else 'MISSED'} ({largest['rollout'] / 1e6:.2f}M); "
        f">= {GOAL_RATIO_VS_NUMPY:.0f}x numpy: {'MET' if met_ratio else 'MISSED'} "
        f"({largest['rollout'] / numpy_sps:.0f}x)"
    )


if __name__ == "__main__":
    main()
