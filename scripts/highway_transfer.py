"""Does a policy trained on the batched highway-v0 score the same on highway-env itself?

    python scripts/highway_transfer.py runs/<highway run> --episodes 100 --out docs/results/highway_transfer.json
    python scripts/highway_transfer.py lane_keeping --episodes 100     # a fixed controller instead
    python scripts/highway_transfer.py idm --episodes 100              # (lane_keeping, idm, road_exit:
                                                                       #  torchrl_srpo/envs/highway/controllers.py)

Evaluates the run's deterministic policy on the nominal and the adversarial test env of both
simulators (``--episodes`` each, same seed), and for the return, the crash rate, the episode
length and the four Table I metrics prints each simulator's mean with its 95 % t-interval,
whether highway-env's mean lies inside the batched env's interval, and a Welch test.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.envs.highway.controllers import REFERENCE_CONTROLLERS
from torchrl_srpo.eval.highway import HIGHWAY_METRIC_TERMS, highway_episodes
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import to_dataclass

QUANTITIES = ("return", "crashed", "steps", *HIGHWAY_METRIC_TERMS)


def interval(values: np.ndarray) -> tuple[float, float, float]:
    mean = float(values.mean())
    if len(values) < 2 or values.std() == 0:
        return mean, mean, mean
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return mean, mean - half, mean + half


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a highway run directory, or a fixed controller: "
                        + ", ".join(REFERENCE_CONTROLLERS))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error(f"--episodes must be >= 2, got {args.episodes}")
    torch.set_num_threads(1)
    if str(args.run) in REFERENCE_CONTROLLERS:
        config = HighwayConfig()
        policy, method, frames = REFERENCE_CONTROLLERS[str(args.run)](config), f"{args.run} controller", 0
    else:
        try:
            run = load_run(args.run)
        except (FileNotFoundError, ValueError) as err:
            sys.exit(f"highway_transfer: {err}")
        if run.cfg.env.name != "highway":
            sys.exit(f"highway_transfer: {args.run} trained on {run.cfg.env.name!r}, not highway")
        config, policy = to_dataclass(run.cfg.env.highway), run.actor
        method, frames = run.method, run.state.frames
    results = {"run": str(args.run), "method": method, "frames": frames,
               "episodes": args.episodes, "seed": args.seed,
               "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
               "command": "python scripts/highway_transfer.py " + " ".join(sys.argv[1:])}
    print(f"{method}, {frames:,} frames trained on the batched env; "
          f"{args.episodes} deterministic episodes per cell, 95 % t-intervals")
    for condition, adversarial in (("nominal", False), ("adversarial", True)):
        per_backend = {
            backend: {k: v.numpy() for k, v in highway_episodes(
                policy, config, episodes=args.episodes, adversarial=adversarial, seed=args.seed,
                backend=backend).items()}
            for backend in ("batched", "highway_env")
        }
        rows = {}
        print(f"\n{condition}: {'quantity':24s} {'batched env':>26s} {'highway-env':>26s}  inside  Welch p")
        for name in QUANTITIES:
            ours, theirs = per_backend["batched"][name], per_backend["highway_env"][name]
            (m1, lo1, hi1), (m2, lo2, hi2) = interval(ours), interval(theirs)
            inside = lo1 <= m2 <= hi1
            p = float(stats.ttest_ind(ours, theirs, equal_var=False).pvalue) if ours.std() + theirs.std() > 0 else 1.0
            rows[name] = {"batched": [m1, lo1, hi1], "highway_env": [m2, lo2, hi2], "inside": bool(inside), "welch_p": p}
            print(f"{'':12s} {name:24s} {m1:9.3f} [{lo1:7.3f}, {hi1:7.3f}] {m2:9.3f} [{lo2:7.3f}, {hi2:7.3f}]"
                  f"  {'yes' if inside else 'NO ':3s}   {p:.3f}")
        results[condition] = rows
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
