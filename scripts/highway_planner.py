"""What good driving reaches on highway-v0: the planner against the fixed controllers and random driving.

    python scripts/highway_planner.py                        # 8 episodes per env, default planner
    python scripts/highway_planner.py --episodes 4 --out docs/results/highway_planner.json

On the same fixed scenarios per env (nominal, adversarial: initial scenes and noise drawn up
front from ``--seed``), it runs :class:`~torchrl_srpo.envs.highway.planner.HighwayPlanner`
(default settings), the lane-keeping IDM and lane-keeping controllers
(:mod:`torchrl_srpo.envs.highway.controllers`) and the uniform random policy, and prints each
one's return under the normalised and the raw reward, crash rate, episode length and time per
episode (``--out``: the same as JSON).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import torch

from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.envs.highway.planner import HighwayPlanner, policy_episodes, random_policy, sample_highway_scenarios
from torchrl_srpo.envs.highway.controllers import idm_policy, lane_keeping_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8, help="scenarios per env")
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    config = HighwayConfig()
    planner = HighwayPlanner(config, seed=args.seed)
    results = {"meta": {
        "command": f"python scripts/highway_planner.py --episodes {args.episodes} --seed {args.seed}",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}",
        "planner": {name: getattr(planner, name) for name in (
            "horizon", "samples", "iterations", "elites", "lanes", "initial_std", "min_std", "noise", "noise_samples")},
    }}
    for condition in ("nominal", "adversarial"):
        scenario = sample_highway_scenarios(config, args.episodes, adversarial=condition == "adversarial",
                                            seed=args.seed)
        runs = {
            "planner": planner.run(scenario),
            "idm": policy_episodes(idm_policy(config), scenario),
            "lane_keeping": policy_episodes(lane_keeping_policy(config), scenario),
            "random": policy_episodes(random_policy(args.seed), scenario),
        }
        print(f"{condition}, {args.episodes} episodes of {scenario.steps} steps:")
        print(f"  {'':13}{'normalised':>22}{'raw':>22}{'crash rate':>12}{'length':>8}{'s / episode':>13}")
        cell = {}
        for name, run in runs.items():
            row = {
                "normalized_mean": float(run.normalized_returns.mean()),
                "normalized_std": float(run.normalized_returns.std()),
                "raw_mean": float(run.raw_returns.mean()),
                "raw_std": float(run.raw_returns.std()),
                "crash_rate": float(run.crashed.float().mean()),
                "length_mean": float(run.lengths.float().mean()),
                "seconds_per_episode": run.seconds / args.episodes,
                "normalized": run.normalized_returns.tolist(),
                "raw": run.raw_returns.tolist(),
            }
            cell[name] = row
            print(f"  {name:13}{row['normalized_mean']:>13.2f} ± {row['normalized_std']:<6.2f}"
                  f"{row['raw_mean']:>13.1f} ± {row['raw_std']:<6.1f}{row['crash_rate']:>12.2f}"
                  f"{row['length_mean']:>8.1f}{row['seconds_per_episode']:>13.2f}")
        wins = int((runs["planner"].normalized_returns > runs["idm"].normalized_returns).sum())
        print(f"  planner > idm (normalised) in {wins} of {args.episodes} episodes")
        cell["planner_beats_idm"] = wins
        results[condition] = cell
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
        print(f"written: {args.out}")


if __name__ == "__main__":
    main()
