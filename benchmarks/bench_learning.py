"""Sample efficiency and wall time on ACC: PPO vs PPO+SRPO (ours) vs Stable-Baselines3's PPO, and SAC+SRPO variants.

For every method and seed, trains until the deterministic policy reaches the target score on a
fixed evaluation set, and records the frames (env steps) and the wall time it took.

**Target ("95 % of the oracle's return").** ACC rewards are <= 0, so "95 % of the oracle's
return" is taken on the normalised scale ``score = (R - R_random) / (R_oracle - R_random)``
(0 = uniform random policy, 1 = the oracle of :mod:`torchrl_srpo.envs.acc.oracle`), with ``R`` the
mean undiscounted return of the *deterministic* policy on a fixed set of evaluation scenarios
of the nominal task (``--eval-episodes`` initial states + noise, drawn once from
``--eval-seed``; the oracle and the random policy are scored on the same set). A method
reaches the target at the first evaluation with ``score >= --target`` (0.95). Policies are
evaluated every ``--eval-every`` iterations (ours: one iteration = one batch of
``num_envs x 200`` frames) or every ``n_steps`` = 2048 frames (SB3's rollout length, its
default); the frame count is the number of env steps consumed up to that evaluation.

**Wall time** is training time only: ``total - evaluation``, from building the env and the
model to the evaluation that hit the target (the evaluations themselves are excluded for every
method); **CPU time** (``time.process_time``, the same span, evaluations excluded) is reported
too, as it is less sensitive to other processes on shared cores. All methods run with
``torch.set_num_threads(--threads)`` (1 by default).

Every method has a frame budget (``--max-frames``, ``--sb3-max-frames``); a run that misses the
target within it is reported as "not reached within N frames", with its frames and wall time at
the cap and its best score. Each finished (method, seed) is appended to ``--out`` (JSON) at
once, and an interrupted benchmark rerun with the same command skips what is already there.

Usage::

    python benchmarks/bench_learning.py                        # 3 seeds, all methods (~4 min on 2 idle cores)
    python benchmarks/bench_learning.py --seeds 0 --methods ppo_srpo --max-frames 200000
    python benchmarks/bench_learning.py --quick                # smoke run (under a minute)
    python benchmarks/bench_learning.py --report               # print the table of --out and exit
    python benchmarks/bench_learning.py --methods sac_srpo sac_srpo_probe --seeds 0 1 2 3 4 \
        --max-frames 64000 --out benchmarks/results/learning_sac_probe.json   # SRPO's off-policy variants

**SAC+SRPO** (:mod:`torchrl_srpo.recipes.sac_srpo`'s loop and defaults, one iteration = 16 x 200 frames;
``sac`` is the same loop without SRPO):
``sac_srpo`` shapes each trajectory with its own score when it is written to the replay
buffer; ``sac_srpo_probe`` (``srpo.probe_episodes=8``) scores the current policy by 8 on-policy
probe episodes every ``srpo.update_interval`` = 5 iterations (and once before training) and
shapes replayed minibatches with the latest probe's score. Probe frames are counted in the
frames to target, and their rollouts in the wall time.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

from types import SimpleNamespace

import torch
from torchrl.objectives import SoftUpdate
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]

from torchrl_srpo.envs.acc.dynamics import ACCConfig  # noqa: E402
from torchrl_srpo.eval.acc import ACCTestSuite  # noqa: E402
from torchrl_srpo.training import builders  # noqa: E402
from torchrl_srpo.training.config import (  # noqa: E402
    ConfigError,
    PPOTrainConfig,
    SACTrainConfig,
    load_config,
    to_dataclass,
)
from torchrl_srpo.training.probes import OnPolicyProbes  # noqa: E402
from torchrl_srpo.training.registry import CONFIGS_DIR as CONFIGS  # noqa: E402

METHODS = {"ppo": "PPO (ours)", "ppo_srpo": "PPO+SRPO (ours)", "sb3_ppo": "SB3 PPO",
           "sac": "SAC (ours, no SRPO)", "sac_srpo": "SAC+SRPO, write-time scores (ours)",
           "sac_srpo_probe": "SAC+SRPO, probe scores (ours)"}
SAC_METHODS = {"sac": ["srpo.enabled=false"], "sac_srpo": [], "sac_srpo_probe": ["srpo.probe_episodes=8"]}  # of sac_srpo.yaml
GOAL_FRAME_RATIO = 0.7  # PPO+SRPO frames <= 0.7 x PPO frames
GOAL_SB3_SPEEDUP = 5.0  # PPO+SRPO wall time >= 5x faster than SB3's PPO
GOAL_WALL_S = 60.0  # PPO+SRPO under 60 s


class Evaluator:
    """The fixed nominal evaluation set, its oracle and random baseline, and the evaluation clock."""

    def __init__(self, config: ACCConfig, episodes: int, seed: int, oracle_iterations: int) -> None:
        # One scenario set for everything: the score is computed on the oracle's own set.
        self.suite = ACCTestSuite(
            config, {"nominal": {}}, episodes=1, seed=seed - 1, oracle_episodes=episodes,
            oracle_iterations=oracle_iterations,
        )
        reference = self.suite.references["nominal"]
        self.oracle_mean = float(reference.oracle_returns.mean())
        self.random_mean = float(reference.oracle_random_mean)
        self.seconds = 0.0
        self.cpu_seconds = 0.0

    def reset_clock(self) -> None:
        self.seconds = self.cpu_seconds = 0.0

    def score(self, policy: Any) -> tuple[float, float]:
        """``(normalised score, mean return)`` of the deterministic ``policy``; time is not training time."""
        start, cpu_start = time.perf_counter(), time.process_time()
        row = self.suite.score(policy)["nominal"]
        self.seconds += time.perf_counter() - start
        self.cpu_seconds += time.process_time() - cpu_start
        return row["normalized"], row["oracle_policy_mean"]


def run_ours(method: str, seed: int, args: argparse.Namespace, evaluator: Evaluator, bar: tqdm) -> dict:
    """PPO or PPO+SRPO built from the recipe's builders (the loop of :mod:`torchrl_srpo.recipes.ppo_srpo`) + evaluations."""
    defaults = CONFIGS / ("ppo_srpo.yaml" if method == "ppo_srpo" else "ppo.yaml")
    cfg = load_config(
        PPOTrainConfig, defaults, [f"seed={seed}", f"collector.total_frames={args.max_frames}", *args.override]
    )
    start, cpu_start = time.perf_counter(), time.process_time()
    evaluator.reset_clock()
    torch.manual_seed(cfg.seed)
    env = builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device)
    actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo, cfg.device)
    loss = builders.make_ppo_loss(actor, critic, cfg.ppo)
    srpo = None
    if cfg.srpo.enabled:
        srpo = to_dataclass(cfg.srpo).build(actor, cfg.ppo.gamma, **builders.RECIPE_SRPO_CHECKS)
        srpo.wire(loss)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr, fused=True)
    train_loss = builders.maybe_compile(loss, cfg.compile)
    collector = builders.make_collector(env, actor, cfg.collector, cfg.env, cfg.device)
    curve, frames, iteration, best = [], 0, 0, -math.inf
    reached = False
    env.set_seed(cfg.seed)
    for data in collector:
        if srpo is not None:
            data = srpo(data)
        with torch.no_grad():
            loss.value_estimator(data)
        updates.ppo_epochs(train_loss, optimizer, data, cfg.ppo)
        if srpo is not None:
            srpo.step(data)
        iteration += 1
        frames += data.numel()
        bar.update(data.numel())
        if iteration % args.eval_every == 0 or frames >= args.max_frames:
            score, mean_return = evaluator.score(actor)
            best = max(best, score)
            train_s = time.perf_counter() - start - evaluator.seconds
            curve.append({"frames": frames, "train_s": round(train_s, 3), "score": round(score, 4)})
            bar.set_postfix(score=f"{score:.3f}", ret=f"{mean_return:.1f}")
            if score >= args.target:
                reached = True
                break
        env.set_seed(cfg.seed + iteration)
    collector.shutdown()
    return _result(method, seed, reached, frames, time.perf_counter() - start, evaluator.seconds, best, curve,
                   time.process_time() - cpu_start - evaluator.cpu_seconds,
                   {"num_envs": cfg.env.num_envs, "frames_per_batch": data.numel(), "cap": args.max_frames})


def run_sac(method: str, seed: int, args: argparse.Namespace, evaluator: Evaluator, bar: tqdm) -> dict:
    """SAC+SRPO, write-time or probe scoring, built from the recipe's builders (the loop of :mod:`torchrl_srpo.recipes.sac_srpo`)."""
    cfg = load_config(SACTrainConfig, CONFIGS / "sac_srpo.yaml",
                      [f"seed={seed}", f"collector.total_frames={args.max_frames}", *SAC_METHODS[method]])
    start, cpu_start = time.perf_counter(), time.process_time()
    evaluator.reset_clock()
    torch.manual_seed(cfg.seed)
    env = builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device)
    actor, qvalue = builders.make_sac_actor_critic(env, cfg.sac, cfg.device)
    frames_per_batch = builders.episode_steps(cfg.env) * cfg.env.num_envs
    loss = builders.make_sac_loss(actor, qvalue, cfg.sac)
    probes, srpo, reference, shaping = None, None, None, None
    if cfg.srpo.enabled and cfg.srpo.probe_episodes > 0:
        score, shaping, reference = builders.make_probe_srpo(cfg.srpo, actor, cfg.sac.gamma)
        probe_env = builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device, num_envs=cfg.srpo.probe_episodes)
        probes = OnPolicyProbes(probe_env, score, shaping, episodes=cfg.srpo.probe_episodes,
                                steps=builders.episode_steps(cfg.env),
                                interval=cfg.srpo.probe_interval or cfg.srpo.update_interval, seed=cfg.seed)
        iterations = probes.planned_iterations(cfg.collector.total_frames, frames_per_batch)
        loss.set_keys(reward=shaping.shaped_reward_key[-1])
    else:
        if cfg.srpo.enabled:
            shaping = srpo = to_dataclass(cfg.srpo).build(actor, cfg.sac.gamma, **builders.RECIPE_SRPO_CHECKS)
            reference = srpo.reference
            srpo.wire(loss)
        iterations = math.ceil(cfg.collector.total_frames / frames_per_batch)
    replay_buffer = builders.make_replay_buffer(cfg.sac, shaping)
    target_updater = SoftUpdate(loss, tau=cfg.sac.tau)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.sac.lr, fused=True)  # as torchrl_srpo.recipes.sac_srpo
    collector = builders.make_collector(
        env, actor, SimpleNamespace(total_frames=iterations * frames_per_batch, rollout_steps=None), cfg.env, cfg.device)
    curve, frames, probe_frames, iteration, best, reached = [], 0, 0, 0, -math.inf, False
    env.set_seed(cfg.seed)
    for data in collector:
        probed = 0
        if probes is not None and not reference.initialized:
            probed += probes(actor, iteration).numel()
        replay_buffer.extend(data.reshape(-1))
        steps = round(cfg.sac.utd_ratio * data.numel()) if len(replay_buffer) >= cfg.sac.warmup_frames else 0
        updates.sac_update(loss, optimizer, target_updater, replay_buffer, cfg.sac, steps)
        if probes is not None and probes.due_after(iteration, iterations):
            probed += probes(actor, iteration + 1).numel()
        if srpo is not None:
            srpo.step()
        elif reference is not None:
            reference.step()
        iteration += 1
        frames += data.numel() + probed
        probe_frames += probed
        bar.update(data.numel() + probed)
        if iteration % args.eval_every == 0 or iteration == iterations:
            score_value, mean_return = evaluator.score(actor)
            best = max(best, score_value)
            train_s = time.perf_counter() - start - evaluator.seconds
            curve.append({"frames": frames, "train_s": round(train_s, 3), "score": round(score_value, 4)})
            bar.set_postfix(score=f"{score_value:.3f}", ret=f"{mean_return:.1f}")
            if score_value >= args.target and not reached:
                reached = True
                at_target = (frames, time.perf_counter() - start, evaluator.seconds,
                             time.process_time() - cpu_start - evaluator.cpu_seconds, probe_frames)
                if not args.fixed_budget:
                    break
        env.set_seed(cfg.seed + iteration)
    collector.shutdown()
    if not reached:
        at_target = (frames, time.perf_counter() - start, evaluator.seconds,
                     time.process_time() - cpu_start - evaluator.cpu_seconds, probe_frames)
    frames, total_s, eval_s, cpu_s, probe_frames = at_target
    return _result(method, seed, reached, frames, total_s, eval_s, best, curve, cpu_s,
                   {"num_envs": cfg.env.num_envs, "frames_per_batch": frames_per_batch, "cap": args.max_frames,
                    "probe_frames": probe_frames, "config_overrides": SAC_METHODS[method]})


def run_sb3(seed: int, args: argparse.Namespace, evaluator: Evaluator, bar: tqdm) -> dict:
    """Stable-Baselines3 PPO with its defaults on the gymnasium twin ``torchrl_srpo/ACC-v0``."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    import torchrl_srpo.envs  # noqa: F401  (registers torchrl_srpo/ACC-v0)

    start, cpu_start = time.perf_counter(), time.process_time()
    evaluator.reset_clock()
    state: dict[str, Any] = {"curve": [], "best": -math.inf, "reached": False}

    def deterministic_policy(model) -> Callable[[torch.Tensor], torch.Tensor]:
        def act(observation: torch.Tensor) -> torch.Tensor:
            action, _ = model.predict(observation.numpy(), deterministic=True)  # clipped to [-1, 1]
            return torch.as_tensor(action)

        return act

    class EvaluateAfterRollout(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            # Called before each rollout: the previous rollout's update is done (0 frames at first).
            self._evaluate()

        def _evaluate(self) -> None:
            frames = self.num_timesteps
            bar.update(frames - bar.n)
            score, mean_return = evaluator.score(deterministic_policy(self.model))
            state["best"] = max(state["best"], score)
            train_s = time.perf_counter() - start - evaluator.seconds
            state["curve"].append({"frames": frames, "train_s": round(train_s, 3), "score": round(score, 4)})
            bar.set_postfix(score=f"{score:.3f}", ret=f"{mean_return:.1f}")
            if score >= args.target:
                state["reached"] = True
                raise _TargetReached

    env = gym.make("torchrl_srpo/ACC-v0")
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    callback = EvaluateAfterRollout()
    try:
        model.learn(total_timesteps=args.sb3_max_frames, callback=callback)
        if not state["reached"]:
            callback._evaluate()  # the last rollout's update
    except _TargetReached:
        pass
    frames = state["curve"][-1]["frames"] if state["curve"] else model.num_timesteps
    return _result("sb3_ppo", seed, state["reached"], frames, time.perf_counter() - start, evaluator.seconds,
                   state["best"], state["curve"], time.process_time() - cpu_start - evaluator.cpu_seconds,
                   {"n_steps": model.n_steps, "cap": args.sb3_max_frames})


class _TargetReached(Exception):
    """Stops SB3's ``learn`` from the callback once the target is reached."""


def _result(method, seed, reached, frames, total_s, eval_s, best, curve, cpu_s, extra) -> dict:
    return {
        "method": method, "seed": seed, "reached": reached, "frames": frames,
        "wall_s": round(total_s - eval_s, 3), "cpu_s": round(cpu_s, 3), "eval_s": round(eval_s, 3),
        "best_score": round(best, 4),
        "final_score": curve[-1]["score"] if curve else None, "curve": curve, **extra,
    }


# ---------------------------------------------------------------------------------------- report
def _mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:,.0f}" if values[0] >= 100 else f"{values[0]:.1f}"
    mean, std = statistics.mean(values), statistics.stdev(values)
    return f"{mean:,.0f} ± {std:,.0f}" if mean >= 100 else f"{mean:.1f} ± {std:.1f}"


def summarize(results: list[dict], target: float, override: list[str] | None = None) -> tuple[str, dict[str, Any]]:
    """The markdown table and the goal checks of a set of results (``override``: labels our methods' rows)."""
    suffix = f" [{' '.join(override)}]" if override else ""
    by_method: dict[str, list[dict]] = {}
    for row in results:
        by_method.setdefault(row["method"], []).append(row)
    lines = [
        f"| method | seeds reaching score ≥ {target:g} | frames to target | train wall time to target (s) "
        "| train CPU time to target (s) | per seed: frames / wall s (✗ = not reached at the cap) |",
        "|---|---|---|---|---|---|",
    ]
    stats: dict[str, Any] = {}
    for method in [m for m in METHODS if m in by_method]:
        rows = sorted(by_method[method], key=lambda r: r["seed"])
        hit = [r for r in rows if r["reached"]]
        per_seed = ", ".join(
            f"s{r['seed']}: {r['frames']:,} / {r['wall_s']:.0f}" + ("" if r["reached"] else f" ✗ (best {r['best_score']:.3f})")
            for r in rows
        )
        frames = [r["frames"] for r in rows]
        walls = [r["wall_s"] for r in rows]
        cpus = [r["cpu_s"] for r in rows if "cpu_s" in r]
        censored = len(hit) < len(rows)
        prefix = "≥ " if censored else ""
        label = METHODS[method] + ("" if method == "sb3_ppo" else suffix)
        lines.append(
            f"| {label} | {len(hit)}/{len(rows)} | {prefix}{_mean_std(frames)} | {prefix}{_mean_std(walls)} "
            f"| {prefix if cpus else ''}{_mean_std(cpus)} | {per_seed} |"
        )
        stats[method] = {"frames": statistics.mean(frames), "wall_s": statistics.mean(walls), "censored": censored,
                         "all_reached": not censored}
    goals: dict[str, Any] = {}
    if "ppo" in stats and "ppo_srpo" in stats:
        ratio = stats["ppo_srpo"]["frames"] / stats["ppo"]["frames"]
        exact = not stats["ppo_srpo"]["censored"] and not stats["ppo"]["censored"]
        goals["frame_ratio"] = (ratio, ratio <= GOAL_FRAME_RATIO if exact or not stats["ppo_srpo"]["censored"] else False,
                                exact)
    if "sb3_ppo" in stats and "ppo_srpo" in stats:
        speedup = stats["sb3_ppo"]["wall_s"] / stats["ppo_srpo"]["wall_s"]
        goals["sb3_speedup"] = (speedup, speedup >= GOAL_SB3_SPEEDUP and not stats["ppo_srpo"]["censored"],
                                not stats["sb3_ppo"]["censored"] and not stats["ppo_srpo"]["censored"])
    if "ppo_srpo" in stats:
        wall = stats["ppo_srpo"]["wall_s"]
        goals["wall"] = (wall, wall < GOAL_WALL_S and not stats["ppo_srpo"]["censored"], not stats["ppo_srpo"]["censored"])
    notes = []
    if "frame_ratio" in goals:
        value, met, exact = goals["frame_ratio"]
        notes.append(f"- PPO+SRPO frames / PPO frames = {value:.2f}{'' if exact else ' (a bound: some runs hit the cap)'}"
                     f" (goal ≤ {GOAL_FRAME_RATIO}): {'met' if met else 'NOT met'}")
    if "sb3_speedup" in goals:
        value, met, exact = goals["sb3_speedup"]
        notes.append(f"- SB3 PPO wall / PPO+SRPO wall = {value:.1f}x{'' if exact else ' (SB3 at its cap: a lower bound)'}"
                     f" (goal ≥ {GOAL_SB3_SPEEDUP:g}x): {'met' if met else 'NOT met'}")
    if "sac_srpo" in stats and "sac_srpo_probe" in stats:
        write, probe = by_method["sac_srpo"], by_method["sac_srpo_probe"]
        paired = {r["seed"]: r["frames"] for r in write}
        diffs = [r["frames"] - paired[r["seed"]] for r in probe if r["seed"] in paired]
        spread = f" ± {statistics.stdev(diffs):,.0f}" if len(diffs) > 1 else ""
        notes.append(f"- SAC+SRPO probe / write-time frames to target = "
                     f"{stats['sac_srpo_probe']['frames'] / stats['sac_srpo']['frames']:.2f}, wall "
                     f"{stats['sac_srpo_probe']['wall_s'] / stats['sac_srpo']['wall_s']:.2f}; paired per-seed "
                     f"difference {statistics.mean(diffs):,.0f}{spread} frames over {len(diffs)} seed(s)"
                     + ("" if not (stats["sac_srpo"]["censored"] or stats["sac_srpo_probe"]["censored"])
                        else " (some runs hit the cap: bounds)"))
    for method in [m for m in SAC_METHODS if m in by_method]:
        rows = sorted(by_method[method], key=lambda r: r["seed"])
        if all(r["curve"] and r["curve"][-1]["frames"] >= r["cap"] for r in rows):  # trained to the budget
            finals = [r["curve"][-1]["score"] for r in rows]
            means = [statistics.mean(point["score"] for point in r["curve"]) for r in rows]
            spread = (lambda v: f" ± {statistics.stdev(v):.3f}" if len(v) > 1 else "")
            notes.append(f"- {METHODS[method]}: score at the budget ({rows[0]['curve'][-1]['frames']:,} frames) "
                         f"{statistics.mean(finals):.3f}{spread(finals)}; mean score over the run's evaluations "
                         f"{statistics.mean(means):.3f}{spread(means)} (per seed: "
                         + ", ".join(f"s{r['seed']}: {f:.3f}" for r, f in zip(rows, finals)) + ")")
    if "wall" in goals:
        value, met, _ = goals["wall"]
        notes.append(f"- PPO+SRPO train wall time to target = {value:.1f} s (goal < {GOAL_WALL_S:g} s): "
                     f"{'met' if met else 'NOT met'}")
    return "\n".join(lines + [""] + notes), goals


# ---------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--target", type=float, default=0.95, help="normalised score to reach (default 0.95)")
    parser.add_argument("--max-frames", type=int, default=1_000_000, help="frame cap of our PPO / PPO+SRPO")
    parser.add_argument("--sb3-max-frames", type=int, default=300_000, help="frame cap of SB3's PPO")
    parser.add_argument("--eval-every", type=int, default=1, help="our iterations between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=64, help="episodes of the fixed evaluation set")
    parser.add_argument("--eval-seed", type=int, default=20_000, help="seed of the evaluation scenarios")
    parser.add_argument("--oracle-iterations", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of every method")
    parser.add_argument("--override", nargs="*", default=[], metavar="KEY=VALUE",
                        help="config overrides of our PPO / PPO+SRPO (e.g. env.num_envs=128)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "learning.json")
    parser.add_argument("--fresh", action="store_true", help="ignore (overwrite) existing results in --out")
    parser.add_argument("--report", action="store_true", help="print the table of the results in --out and exit")
    parser.add_argument("--quick", action="store_true", help="smoke run: 1 seed, tiny budgets, separate --out")
    parser.add_argument("--fixed-budget", action="store_true",
                        help="SAC methods: train the whole --max-frames budget (frames to target are still those "
                             "of the first evaluation at the target; the curve goes on to the budget)")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.max_frames, args.sb3_max_frames = [0], 25_600, 4096
        args.eval_episodes, args.oracle_iterations = 16, 50
        if args.out == parser.get_default("out"):
            args.out = ROOT / "benchmarks" / "results" / "learning_quick.json"
    for name in ("max_frames", "sb3_max_frames", "eval_every", "eval_episodes", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 0 < args.target <= 1.5:
        parser.error("--target must be in (0, 1.5]")
    return args


def settings_of(args: argparse.Namespace) -> dict:
    """What makes results comparable: a rerun with other settings starts afresh."""
    keys = ("target", "max_frames", "sb3_max_frames", "eval_every", "eval_episodes", "eval_seed",
            "oracle_iterations", "threads", "override")
    settings = {key: getattr(args, key) for key in keys}
    if args.fixed_budget:  # only when set, so that earlier results files still match their settings
        settings["fixed_budget"] = True
    return settings


def load_results(args: argparse.Namespace) -> list[dict]:
    if args.fresh or not args.out.is_file():
        return []
    try:
        saved = json.loads(args.out.read_text())
    except json.JSONDecodeError as err:
        raise SystemExit(f"error: results file '{args.out}' is not valid JSON ({err}); pass --fresh to overwrite it")
    if args.report:  # label the table with the saved run's overrides
        args.override = saved.get("settings", {}).get("override", args.override)
    elif saved.get("settings") != settings_of(args):
        raise SystemExit(
            f"error: '{args.out}' holds results of other settings ({saved.get('settings')}); "
            "pass --fresh to overwrite it or --out to write elsewhere"
        )
    return saved.get("results", [])


def write_results(args: argparse.Namespace, results: list[dict], machine: dict) -> None:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps({"settings": settings_of(args), "machine": machine, "results": results}, indent=1))
    os.replace(tmp, args.out)


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    results = load_results(args)
    if args.report:
        print(summarize(results, args.target, args.override)[0])
        return results
    if "sb3_ppo" in args.methods:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            raise SystemExit("error: --methods sb3_ppo needs stable-baselines3 (bash scripts/bootstrap.sh test bench)")
    try:  # bad overrides fail here, before the oracle is solved
        cfg = load_config(PPOTrainConfig, CONFIGS / "ppo_srpo.yaml", list(args.override))
    except ConfigError as err:
        raise SystemExit(f"error: --override: {err}")
    if cfg.env.name != "acc":
        raise SystemExit("error: --override env.name: this benchmark runs on ACC only")
    torch.set_num_threads(args.threads)
    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": args.threads,
               "torch": torch.__version__, "python": sys.version.split()[0]}
    done = {(r["method"], r["seed"]) for r in results}
    # Seed-major: the methods of one seed run back to back, so they share the machine's load.
    todo = [(m, s) for s in args.seeds for m in args.methods if (m, s) not in done]
    print(f"{len(done)} run(s) already in {args.out}, {len(todo)} to do. Target: normalised score >= {args.target} "
          f"(0 = random, 1 = oracle) of the deterministic policy on {args.eval_episodes} fixed nominal ACC scenarios.")
    if todo:
        print("solving the oracle on the evaluation scenarios ...", flush=True)
        evaluator = Evaluator(to_dataclass(cfg.env.acc), args.eval_episodes, args.eval_seed, args.oracle_iterations)
        print(f"  oracle return {evaluator.oracle_mean:.2f}, random {evaluator.random_mean:.2f}: target return "
              f"{evaluator.random_mean + args.target * (evaluator.oracle_mean - evaluator.random_mean):.2f}")
    for method, seed in tqdm(todo, desc="runs", unit="run", dynamic_ncols=True, position=0):
        cap = args.sb3_max_frames if method == "sb3_ppo" else args.max_frames
        load_before = os.getloadavg()[0]
        with tqdm(total=cap, desc=f"{method} seed {seed}", unit="frames", dynamic_ncols=True, leave=False,
                  position=1) as bar:
            if method == "sb3_ppo":
                row = run_sb3(seed, args, evaluator, bar)
            elif method in SAC_METHODS:
                row = run_sac(method, seed, args, evaluator, bar)
            else:
                row = run_ours(method, seed, args, evaluator, bar)
        row["oracle_mean"], row["random_mean"] = evaluator.oracle_mean, evaluator.random_mean
        row["load_avg"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]  # 1-min load, start and end
        results.append(row)
        write_results(args, results, machine)
        status = "reached" if row["reached"] else f"NOT reached within {cap:,} frames (best {row['best_score']:.3f})"
        tqdm.write(f"{METHODS[method]} seed {seed}: {status}: {row['frames']:,} frames, {row['wall_s']:.1f} s train, "
                   f"{row['cpu_s']:.1f} s CPU (+{row['eval_s']:.1f} s evaluation; load {row['load_avg'][0]:.1f} -> "
                   f"{row['load_avg'][1]:.1f})")
    table, _ = summarize(results, args.target, args.override)
    print(f"\nACC, target: normalised score >= {args.target} on {args.eval_episodes} fixed nominal scenarios "
          f"(deterministic policy); wall time excludes evaluations; torch threads = {args.threads}.")
    print(table)
    print(f"results: {args.out}")
    return results


if __name__ == "__main__":
    main()
