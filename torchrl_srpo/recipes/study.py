"""Reruns one of the paper's studies from one command: every method, several seeds, one evaluation.

    python recipes/study.py acc                       # Sec. VI-B: Fig. 5, Fig. 6, Table II; 10 seeds (~10 min / seed)
    python recipes/study.py highway                   # Sec. VI-A: Fig. 3, Table I; 10 seeds (~4 min / seed)
    python recipes/study.py acc_sensitivity           # lambda (reward / sigma_J units) and proxy vs PPO; 5 seeds
    python recipes/study.py mujoco backend=pool workers=16   # PPO and PPO+SRPO on 3 MuJoCo tasks, 1M frames, 3 seeds
    python recipes/study.py acc seeds=0,1,2 methods=srpo,ppo root=studies
    python recipes/study.py acc seeds=0 collector.total_frames=50000   # dotted keys go to every recipe
    python recipes/study.py acc backend=pool workers=2                # 2 runs at once on this machine
    python recipes/study.py highway backend=ray ray.address=10.0.0.1:6379   # one Ray task per run
    python -m torchrl_srpo.recipes.study acc          # the same, from an installed package

Methods: ``srpo`` (PPO+SRPO), ``traj_shaping`` (its trajectory-level shaping ablation,
``srpo.credit=uniform``), ``srpo_annealed`` (PPO+SRPO with lambda = 10 sigma_J decaying linearly
to 0 at the budget's end), ``ppo``, ``sac``, ``rarl`` — each trained by its own recipe with its
defaults (``torchrl_srpo/training/configs/``), as its own process (the script the recipe registry names, so
its env workers end with it). Runs go to ``<root>/<study>/<method>-seed<k>``: a finished run is
skipped, an interrupted one resumes from its checkpoint, so rerunning the same command continues
the study (each resume gets the command's overrides again: a larger ``collector.total_frames``
extends finished runs, and a change to what a run was trained with is refused before training).
Then ``recipes/evaluate.py`` scores these runs, and every run of the study an earlier invocation finished
in the same root (so ``eval.csv`` covers the folder), on the same scenarios (tables printed, ``eval.csv``
and ``eval_summary.csv`` written; on highway every policy is judged on the step-exact batched env
and the first 2 seeds of every method on highway-env beside it, the report setting the two side by
side; with ``backend=pool`` the evaluation scores ``workers`` runs at once, and an interrupted
evaluation continues from ``eval_progress.jsonl``). Then the first seed of every method is
drawn on the same evaluation episode into ``episodes/``, to compare the methods by eye: on ACC
one figure per method (nominal task, the policy beside the oracle), on highway one clip per
method (the adversarial test env). Last, the statistics report goes to ``report/``
(``report.md``, ``stats_<table>.csv``, PNGs: every method's mean and IQM with 95 %
stratified-bootstrap intervals, SRPO's probability of improvement over each baseline, Welch and
permutation tests, the smallest difference the seeds can detect; ``recipes/study_report.py``
rewrites it from the results). Each invocation's command and machine are appended to
``study.json``, which the report cites.

The ``mujoco`` study trains PPO and PPO+SRPO on Hopper-v5, HalfCheetah-v5 and Walker2d-v5
(``ppo-hopper``, ``srpo-hopper``, ...; about 20 minutes of a free core per run), scores each
run on 64 fresh episodes of its task beside its end-of-training return, and reports them per
task beside CleanRL's published PPO returns (docs/benchmarks.md).

The sensitivity studies (``acc_sensitivity``, ``highway_sensitivity``) compare PPO with PPO+SRPO at
``lambda`` = 0.1, 1, 10 in reward units and in ``sigma_J`` units and with each rank proxy
(``srpo-lam0.1sigma``, ``srpo-advantage``, ...; see ``torchrl_srpo/studies/definitions.py``).

Options: ``seeds`` (comma list, default the study's: 0-9, sensitivity 0-4), ``methods`` (comma list, default all of the study's),
``root`` (``studies``), ``episodes`` / ``oracle_episodes`` (evaluation; default the study's:
ACC 1024 / 1024, else 64 / 64; given here, they override the study's),
highway's judging (default the study's: ``batched_episodes`` 64 per env on the batched env,
``highway_env_seeds`` 2 seeds per method on highway-env with ``highway_episodes`` 20 per env; e.g.
``highway_env_seeds=0`` for no highway-env subset),
``render_episodes`` (episodes drawn per method, default 1; 0 = none), ``video_format``
(``mp4`` or ``gif``), ``report_reps`` (bootstrap replications of the report, default 2000); any
dotted ``key=value`` other than ``ray.*`` is passed to every recipe (it must exist in every
method's config), but ``srpo.*`` keys only to the methods that train with SRPO (the study says so).

Where the runs train (:mod:`torchrl_srpo.studies.backends`): ``backend=inprocess`` (the
default: one after another), ``pool`` (``workers`` at once on this machine, default its CPU
count) or ``ray`` (one Ray task per run, ``pip install 'torchrl-srpo[ray]'``). Ray options:
``ray.address`` (``local``, the default: a Ray started for the study, with room for ``workers``
runs when given; ``auto`` or ``host:port``: a running cluster, whose nodes see the project and
``root`` at the same paths), ``ray.num_cpus`` / ``ray.num_gpus`` (what each run's task reserves;
default: what its config uses, its torch threads or highway-env workers, a GPU on CUDA). Every
backend runs each run as its own recipe process, so the run directories, the evaluation, the
tables and the report are the same. Everything is checked before any training starts (an
address that does not answer within 5 s is refused, naming it). Ctrl-C or SIGTERM stops the
runs in training at their next safe point, each with a checkpoint; the same command continues.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Sequence

from torchrl_srpo.recipes import command as recipe_command
from torchrl_srpo.studies import evaluation as evaluate
from torchrl_srpo.studies.statistics import DEFAULT_REPS
from torchrl_srpo.studies.report import record_invocation, write_study_report
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.config import ConfigError, parse_options
from torchrl_srpo.training.run import run_cli
from torchrl_srpo.studies.definitions import STUDIES, finished_runs, methods_without_srpo, plan_runs
from torchrl_srpo.studies.backends import (
    BACKEND_OPTIONS,
    grid_cells,
    make_backend,
    parse_backend_options,
    run_grid,
)

# evaluation options: blank = the study's definition (else the evaluation's default); given, they win
JUDGING_OPTIONS = ("episodes", "oracle_episodes", "batched_episodes", "highway_episodes", "highway_env_seeds")
OPTIONS = {"seeds": "", "methods": "", "root": "studies",
           **{key: "" for key in JUDGING_OPTIONS}, "render_episodes": 1, "video_format": "mp4", "report_reps": DEFAULT_REPS, **BACKEND_OPTIONS}
RENDERED_CONDITION = {"acc": "noise_var_0", "highway": "adversarial"}  # what the per-method drawings show (gym: none)


def parse_arguments(argv: Sequence[str]) -> tuple[str, dict[str, Any], list[str]]:
    """Splits the command line into the study name, the study's options and the recipes' overrides.

    Examples:
        >>> name, options, extra = parse_arguments(["acc", "seeds=0,1", "collector.total_frames=1000"])
        >>> name, options["seeds"], options["methods"][:2], extra
        ('acc', [0, 1], ['srpo', 'traj_shaping'], ['collector.total_frames=1000'])
    """
    extra = [a for a in argv if "=" in a and "." in a.split("=", 1)[0] and a.split("=", 1)[0] not in OPTIONS]
    ray_keys = [a.split("=", 1)[0] for a in extra if a.startswith("ray.")]
    if ray_keys:  # the study's own dotted keys
        raise ConfigError(f"unknown option '{ray_keys[0]}'; Ray options: {[k for k in OPTIONS if k.startswith('ray.')]}")
    names, options = parse_options([a for a in argv if a not in extra], OPTIONS)
    if len(names) != 1 or names[0] not in STUDIES:
        raise ConfigError(f"name one study, one of {sorted(STUDIES)} (got {names or 'none'})")
    study = STUDIES[names[0]]
    try:
        options["seeds"] = [int(s) for s in options["seeds"].split(",")] if options["seeds"] else list(study.seeds)
    except ValueError as err:
        raise ConfigError(f"option 'seeds' = {options['seeds']!r}: a comma list of integers ({err})") from None
    if options["report_reps"] < 1:
        raise ConfigError(f"option 'report_reps' = {options['report_reps']}: must be >= 1")
    known = list(study.methods)
    options["methods"] = options["methods"].split(",") if options["methods"] else known
    unknown = [m for m in options["methods"] if m not in known]
    if unknown:
        raise ConfigError(f"option 'methods': unknown method(s) {unknown}; study '{names[0]}' has {known}")
    options["grid"] = parse_backend_options({key: str(options.pop(key)) for key in BACKEND_OPTIONS})
    return names[0], options, extra


def evaluation_workers(grid) -> int:
    """How many runs the evaluation scores at once: the pool's ``workers`` (its CPUs by default), else 1."""
    if grid.backend != "pool":
        return 1
    return grid.workers or os.cpu_count() or 1


def evaluation_options(study: Any, options: dict[str, Any]) -> list[str]:
    """The evaluation's ``key=value`` options: the study definition's, then those given to the study command.

    Examples:
        >>> from torchrl_srpo.studies.definitions import STUDIES
        >>> _, options, _ = parse_arguments(["acc", "episodes=8"])
        >>> evaluation_options(STUDIES["acc"], options)[-2:]  # the command's episodes over the study's 1024
        ['oracle_episodes=1024', 'episodes=8']
    """
    return [f"workers={evaluation_workers(options['grid'])}", *study.evaluation,
            *(f"{key}={options[key]}" for key in JUDGING_OPTIONS if options[key] != "")]


def main(argv: list[str] | None = None) -> list[dict]:
    argv = sys.argv[1:] if argv is None else argv
    name, options, extra = parse_arguments(argv)
    study = STUDIES[name]
    root = Path(options["root"]) / name
    plans = plan_runs(study, root, options["seeds"], options["methods"], extra)
    cells = grid_cells(study, plans, options["grid"])  # every config is checked before any training starts
    evaluation = evaluation_options(study, options)
    drawing = [f"render_episodes={options['render_episodes']}", f"video_format={options['video_format']}"]
    _, drawing_options = evaluate.parse_arguments([str(root), *evaluation, *drawing])  # and the evaluation's options
    if drawing_options["render_episodes"] > 0 and study.env == "highway":
        evaluate.check_encoder(drawing_options["video_format"])
    backend = make_backend(options["grid"], cells)  # Ray importable, its address answering
    print(f"study '{name}': {study.description}")
    print(f"{len(plans)} runs in {root}: " + ", ".join(f"{p.run_dir.name} ({p.action})" for p in plans))
    srpo_keys = [a.split("=", 1)[0] for a in extra if a.startswith("srpo.")]
    without_srpo = methods_without_srpo(study, options["methods"], extra) if srpo_keys else []
    if without_srpo:
        print(f"{', '.join(srpo_keys)}: given to the SRPO methods only ({', '.join(without_srpo)} train without SRPO)")
    command = f"{recipe_command('study')} {' '.join(argv)}"
    # recorded once the backend runs: an invocation it refused (e.g. ray.init failing) trained nothing
    run_grid(cells, backend, f"study {name} ({backend.name})", finished=len(plans) - len(cells),
             on_start=lambda: record_invocation(root, command))

    planned = [plan.run_dir for plan in plans]
    earlier = [run_dir for run_dir in finished_runs(study, root) if run_dir not in planned]
    if earlier:
        print(f"evaluated with them, so that eval.csv covers {root}: {len(earlier)} earlier finished run(s) "
              + ", ".join(run_dir.name for run_dir in earlier))
    rows = evaluate.main([str(d) for d in [*planned, *earlier]] + [f"out={root / 'eval.csv'}", *evaluation])
    first_seeds = [load_run(plan.run_dir) for plan in plans if plan.seed == options["seeds"][0]]
    drawn = evaluate.render_runs(first_seeds, drawing_options, out_dir=root / "episodes",
                                 conditions=[RENDERED_CONDITION.get(study.env, "")])
    if drawn:
        print(f"episodes drawn, the same one for every method: {len(drawn)} files in {drawn[0].parent}")
    # the study's reference method, when it was evaluated (methods= may leave it out): the report's default else
    reference = study.reference_label(rows)
    written = write_study_report(root, root / "report", reps=options["report_reps"], reference=reference,
                                 command=f"written by `{command}` after its evaluation",
                                 run_dirs=[*planned, *earlier])
    print(f"statistics report: {written[0]} ({len(written) - 1} tables and figures beside it; "
          f"rewrite it with {recipe_command('study_report')} {root})")
    return rows


if __name__ == "__main__":
    run_cli(main)
