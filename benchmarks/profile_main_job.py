"""Where the main job's wall time goes: one run of ``python recipes/ppo_srpo.py`` (:mod:`torchrl_srpo.recipes.ppo_srpo`), timed by phase.

Runs the recipe's ``main`` in this process with the given overrides and wraps the calls it
makes (wall clock, ``time.perf_counter``), then prints one line per phase:

- **imports**: from the start of this script to the recipe module loaded (torch, tensordict,
  torchrl and what they import);
- **setup**: config and run directory, env, networks, SRPO, loss, collector;
- **initial evaluation** (the quick one, no oracle);
- **collection**: the collector's batches, with the per-batch env re-seeding;
- **update**: ``updates.ppo_epochs`` (the PPO epochs; GAE, in the loop body, counts under the next line);
- **SRPO and bookkeeping**: the rest of the loop body (GAE, SRPO, the reference
  update, the batch metrics, logging and checkpoints; the last three also on their own lines);
- **final**: the evaluation with the oracle, the learning-curve plot, ``finish_run`` in all.

The wrappers cost a few microseconds per call: noise next to the phases they time.

Usage::

    python benchmarks/profile_main_job.py                                  # the main job, default config
    python benchmarks/profile_main_job.py collector.total_frames=32000     # a shorter run
    python benchmarks/profile_main_job.py env.num_envs=32 --json phases.json
"""
from __future__ import annotations

import time

START = time.perf_counter()

import argparse  # noqa: E402
import functools  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

RECIPE = "torchrl_srpo.recipes.ppo_srpo"


def _load_recipe() -> Any:
    return importlib.import_module(RECIPE)


def _timed(seconds: dict[str, float], name: str, fn: Callable) -> Callable:
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            seconds[name] += time.perf_counter() - start

    return wrapper


def profile(overrides: list[str]) -> dict[str, float]:
    """Runs the main job with ``overrides`` and returns the seconds of each phase (see the module doc)."""
    recipe = _load_recipe()
    from torchrl_srpo.training import builders, config, experiment, reporting, run, updates

    wrapped = [
        (experiment.Experiment, "from_command_line", "setup: config and run directory"),
        (builders, "make_env", "setup: env"),
        (builders, "make_ppo_actor_critic", "setup: networks"),
        (config.SRPOConfig, "build", "setup: SRPO"),
        (builders, "make_ppo_loss", "setup: loss"),
        (builders, "make_collector", "setup: collector"),
        (recipe, "evaluate_policy", "initial evaluation"),
        (updates, "ppo_epochs", "update (PPO epochs)"),
        (recipe, "batch_metrics", "  batch metrics"),
        (experiment.Experiment, "log", "  logging and checkpoints"),
        (experiment.Experiment, "save", "  of which checkpoints"),
        (reporting, "evaluate_policy", "final: evaluation with the oracle"),
        (run.RunDirectory, "plot_curve", "final: learning-curve plot"),
        (recipe, "finish_run", "final: finish_run in all"),
    ]
    names = [name for _, _, name in wrapped]
    # printed order; "loop body" (what the recipe does with a batch) becomes "SRPO and bookkeeping"
    seconds = dict.fromkeys(["imports", *names[:7], "collection", *names[7:9], "loop body", *names[9:]], 0.0)
    seconds["imports"] = time.perf_counter() - START
    originals = [(owner, attr, vars(owner)[attr]) for owner, attr, _ in wrapped]  # classmethods as such
    for owner, attr, name in wrapped:
        setattr(owner, attr, _timed(seconds, name, getattr(owner, attr)))
    batches = experiment.Experiment.batches

    def timed_batches(self, env, collector):
        iterator = batches(self, env, collector)
        while True:
            start = time.perf_counter()
            data = next(iterator, None)
            seconds["collection"] += time.perf_counter() - start
            if data is None:
                return
            start = time.perf_counter()
            yield data
            seconds["loop body"] += time.perf_counter() - start

    experiment.Experiment.batches = timed_batches
    start = time.perf_counter()
    try:
        recipe.main(overrides)
    finally:
        experiment.Experiment.batches = batches
        for owner, attr, original in originals:
            setattr(owner, attr, original)
    seconds["main() in all"] = time.perf_counter() - start
    seconds["whole (imports + main)"] = time.perf_counter() - START
    rest = seconds["loop body"] - seconds["update (GAE + PPO epochs)"]
    return {("SRPO and bookkeeping" if name == "loop body" else name): (rest if name == "loop body" else value)
            for name, value in seconds.items()}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="*", help="key=value overrides of recipes/ppo_srpo.py")
    parser.add_argument("--json", type=Path, help="also write the phases to this JSON file")
    args = parser.parse_args(argv)
    overrides = ["run.progress=false", *args.overrides]
    load = os.getloadavg()[0]
    seconds = profile(overrides)
    print(f"\nphases of python recipes/ppo_srpo.py {' '.join(overrides)} "
          f"(wall clock; 1-min load {load:.2f} -> {os.getloadavg()[0]:.2f}):")
    for name, value in seconds.items():
        print(f"  {name:36s} {value:8.2f} s")
    if args.json is not None:
        args.json.write_text(json.dumps({"overrides": overrides, "seconds": seconds}, indent=1))
    return seconds


if __name__ == "__main__":
    main()
