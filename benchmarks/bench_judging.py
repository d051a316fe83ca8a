"""Time to judge a highway study: the batched judge of every policy and highway-env's subset, against
the old path (every policy on highway-env), in one command.

    python benchmarks/bench_judging.py runs/ppo-seed0 runs/ppo_srpo-seed0 [--methods 5 --seeds 10 --workers 2]

The study is ``methods x seeds`` policies, copies of the given run directories in turn (so a few
small trained runs stand for a whole study; the judges' cost does not depend on what the policy
learnt beyond how long its episodes last). Measured here: the batched judge of every policy on
every test condition (``batched_episodes`` each, ``workers`` processes, as ``recipes/study.py``
runs it), and highway-env's cost per episode of each condition (``--probe-episodes`` episodes of
the first run, one process); from that, the highway-env subset (``highway_env_seeds`` per method x
``highway_episodes`` per condition) and the old path (every policy, ``highway_episodes`` per
condition), both spread over ``workers`` cores. On a shared machine the wall time says little,
so the times on free cores are CPU seconds divided by ``workers`` (the judging is CPU-bound), and
the wall time is printed beside them.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import resource
import time
from pathlib import Path

import torch

from torchrl_srpo.eval.highway import HIGHWAY_CONDITION_SETS, HIGHWAY_CONDITIONS, evaluate_highway
from torchrl_srpo.studies.evaluation import OPTIONS, evaluate_highway_runs
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import to_dataclass


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (the evaluation's worker processes)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--methods", type=int, default=5)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batched-episodes", type=int, default=64)
    parser.add_argument("--highway-episodes", type=int, default=20)
    parser.add_argument("--highway-env-seeds", type=int, default=2)
    parser.add_argument("--probe-episodes", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = [load_run(path) for path in args.runs]
    study = []
    for m in range(args.methods):
        for k in range(args.seeds):
            run = loaded[(m * args.seeds + k) % len(loaded)]
            cfg = copy.deepcopy(run.cfg)
            cfg.seed = k  # the run's seed: its scenarios' evaluation seed
            study.append(dataclasses.replace(run, cfg=cfg, method=f"method{m}"))
    conditions = HIGHWAY_CONDITION_SETS["all"]
    options = {**OPTIONS, "highway_judge": "batched", "batched_episodes": args.batched_episodes,
               "highway_env_seeds": 0, "highway_conditions": "all", "planner_episodes": 0, "workers": args.workers}
    start, cpu = time.perf_counter(), _cpu_seconds()
    rows = evaluate_highway_runs(study, options, progress=False)
    batched_s, batched_cpu = time.perf_counter() - start, _cpu_seconds() - cpu
    assert len(rows) == len(study) * len(conditions)

    run = loaded[0]
    base = to_dataclass(run.cfg.env.highway)
    per_episode = {}
    for name in conditions:
        config, adversarial = HIGHWAY_CONDITIONS[name].task(base)
        start = time.process_time()  # CPU time: what a free core would take
        evaluate_highway(run.actor, config, episodes=args.probe_episodes, adversarial=adversarial, seed=10_000)
        per_episode[name] = (time.process_time() - start) / args.probe_episodes
    one_set = sum(per_episode.values())  # one highway-env episode of every condition
    subset_s = args.methods * args.highway_env_seeds * args.highway_episodes * one_set / args.workers
    old_s = len(study) * args.highway_episodes * one_set / args.workers
    batched_free = batched_cpu / args.workers
    result = {
        "policies": len(study), "conditions": len(conditions), "workers": args.workers,
        "batched_episodes": args.batched_episodes, "batched_judge_wall_s": round(batched_s, 1),
        "batched_judge_cpu_s": round(batched_cpu, 1),
        "batched_judge_s on free cores (cpu / workers)": round(batched_cpu / args.workers, 1),
        "highway_env_s_per_episode": {k: round(v, 2) for k, v in per_episode.items()},
        "highway_env_subset": f"{args.highway_env_seeds} seeds x {args.methods} methods x {args.highway_episodes} episodes",
        "highway_env_subset_s (extrapolated)": round(subset_s, 1),
        "new_total_s on free cores": round(batched_free + subset_s, 1),
        "old_path_s (extrapolated: every policy on highway-env, free cores)": round(old_s, 1),
        "ratio_old_over_new": round(old_s / (batched_free + subset_s), 1),
        "ratio_old_over_batched_judge": round(old_s / batched_free, 1),
    }
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
