"""Does ``compile=true`` pay for a whole run? One recipe trained eager and compiled, side by side.

Each setting trains the recipe with its defaults for the task (``env.name``), as its own
process, in a temporary run directory; the settings alternate (eager, compiled, eager, ...)
so a change in the machine's load hits both. Reported: each run's wall time from its
``summary.json`` (compiling included: the first gradient step compiles), the median ratio
compiled / eager, and the last logged training return of each (same seed: a sanity check
that both learned the same task, not a comparison).

Usage::

    python benchmarks/bench_compile_run.py                                  # PPO on highway, 150k frames
    python benchmarks/bench_compile_run.py --recipe ppo_srpo --env acc
    python benchmarks/bench_compile_run.py --repeats 2 --out benchmarks/results/compile_run.json
    python benchmarks/bench_compile_run.py collector.total_frames=20000     # extra overrides go to both
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from torchrl_srpo.training.registry import get_recipe
from torchrl_srpo.training.run import read_metrics_file

ROOT = Path(__file__).resolve().parents[1]


def train(recipe: str, env: str, compile: bool, root: Path, name: str, overrides: list[str]) -> dict:
    """Trains one run as its own process; returns its wall time and last training return."""
    command = [*get_recipe(recipe).argv(sys.executable), f"env.name={env}", f"compile={str(compile).lower()}",
               f"run.root={root}", f"run.name={name}", "run.progress=false", *overrides]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    summary = json.loads((root / name / "summary.json").read_text())
    rows = read_metrics_file(root / name / "metrics.csv")
    return {"wall_time_s": float(summary["wall_time_s"]), "frames": int(summary["frames"]),
            "last_train_return": float(rows[-1]["episode_return"]) if rows and rows[-1].get("episode_return") else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", default="ppo")
    parser.add_argument("--env", default="highway")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args, overrides = parser.parse_known_args()
    runs: dict[str, list[dict]] = {"eager": [], "compiled": []}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for setting, compile in (("eager", False), ("compiled", True)):
                result = train(args.recipe, args.env, compile, Path(tmp), f"{setting}{repeat}", overrides)
                runs[setting].append(result)
                print(f"{setting:9s} repeat {repeat}: {result['wall_time_s']:.1f} s for {result['frames']:,} frames, "
                      f"last training return {result['last_train_return']}", flush=True)
    ratios = [c["wall_time_s"] / e["wall_time_s"] for e, c in zip(runs["eager"], runs["compiled"])]
    report = {
        "command": " ".join(["python", "benchmarks/bench_compile_run.py", *sys.argv[1:]]),
        "machine": f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}",
        "recipe": args.recipe, "env": args.env, "overrides": overrides, "runs": runs,
        "median_ratio_compiled_over_eager": statistics.median(ratios),
    }
    print(f"compiled / eager wall time: {report['median_ratio_compiled_over_eager']:.2f} "
          f"(median of {len(ratios)}; < 1: compile pays for this run)")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"written: {args.out}")


if __name__ == "__main__":
    main()
