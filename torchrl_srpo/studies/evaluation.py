"""Scoring trained run directories on the paper's test conditions, one column per method.

The library behind ``recipes/evaluate.py`` (its docstring lists the options) and the studies'
evaluation step: :func:`main` loads every run directory first (a bad one is refused before any
work), evaluates ACC runs on the noise and OOD conditions against the oracle
(:func:`evaluate_acc_runs`), highway runs on the nominal and adversarial test envs with the
Table I metrics (:func:`evaluate_highway_runs`) and gymnasium runs on fresh episodes of their own
task, beside their return at the end of training (:func:`evaluate_gym_runs`), writes the per-run
rows and the summary table, and draws the first episodes of each run when asked (:func:`render_runs`).
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import statistics
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from tqdm import tqdm

from torchrl_srpo.envs.gym import torch_threads
from torchrl_srpo.eval.acc import ACC_CONDITIONS, ACC_NOISE_CONDITIONS, ACC_OOD_CONDITIONS
from torchrl_srpo.eval.highway import HIGHWAY_CONDITION_SETS, HIGHWAY_CONDITIONS, HIGHWAY_TEST_CONDITIONS
from torchrl_srpo.eval.render import VIDEO_FORMATS, check_video_writer
from torchrl_srpo.studies.folder import JUDGE, numbers, read_eval, read_run_metrics
from torchrl_srpo.studies.judges import BATCHED, HIGHWAY_ENV, HIGHWAY_JUDGES, comparison_table, judge_comparison, table_rows
from torchrl_srpo.training.checkpoints import LoadedRun, load_run
from torchrl_srpo.training.config import ConfigError, parse_options, to_dataclass

OPTIONS: dict[str, Any] = {
    "episodes": 64,
    "oracle_episodes": 64,  # the oracle on every scored ACC episode: score and collisions from the same ones
    "oracle_iterations": 200,
    "highway_episodes": 10,
    "highway_judge": "highway_env",
    "batched_episodes": 64,
    "highway_env_seeds": 2,
    "planner_episodes": 4,
    "seed": 10_000,
    "acc_scenarios": "per_seed",  # each run seed its own draw (seed + run seed); "shared": one draw for all
    "conditions": "all",
    "highway_conditions": "test",
    "out": "",  # default: beside the runs (default_out)
    "progress": True,
    "render_episodes": 0,
    "video_format": "mp4",
    "workers": 1,
    "planner_only": False,
    "num_threads": 1,  # torch's intra-op threads, here and in each worker process (as training's num_threads)
}
CONDITION_SETS = {"all": ACC_CONDITIONS, "noise": ACC_NOISE_CONDITIONS, "ood": ACC_OOD_CONDITIONS}
ACC_SCENARIO_DRAWS = ("per_seed", "shared")


def acc_eval_seed(options: Mapping[str, Any], run_seed: int) -> int:
    """The seed of the ACC scenarios a run of seed ``run_seed`` is judged on: its own draw
    (``seed + run_seed``; the methods of one seed share it, so they are compared on the same
    episodes), or one draw for every run (``acc_scenarios=shared``, ``seed``).

    Examples:
        >>> acc_eval_seed({"seed": 10000, "acc_scenarios": "per_seed"}, 3), acc_eval_seed({"seed": 10000, "acc_scenarios": "shared"}, 3)
        (10003, 10000)
    """
    return int(options["seed"]) + (int(run_seed) if options["acc_scenarios"] == "per_seed" else 0)


PLANNER_SEED = "planner_seed"  # column of a row whose planner scenarios are not drawn from its eval_seed
HIGHWAY_METRICS = ("velocity_violation", "time_headway_violation", "impulsivity", "distance_violation")


def parse_arguments(argv: Sequence[str]) -> tuple[list[Path], dict[str, Any]]:
    """Splits the command line into run directories and ``key=value`` options (typed, checked).

    Raises:
        ConfigError: no run directory, an unknown option or a bad value, naming it.

    Examples:
        >>> parse_arguments(["runs/a", "episodes=8"])[1]["episodes"]
        8
    """
    words, options = parse_options(argv, OPTIONS)
    run_dirs = [Path(word) for word in words]
    if not run_dirs:
        raise ConfigError("no run directory given: python recipes/evaluate.py runs/<run dir> [runs/<run dir> ...]")
    for key in ("episodes", "highway_episodes", "batched_episodes", "workers", "num_threads"):
        if options[key] < 1:
            raise ConfigError(f"option '{key}' = {options[key]}: must be >= 1")
    for key in ("oracle_episodes", "oracle_iterations", "planner_episodes", "render_episodes", "highway_env_seeds"):
        if options[key] < 0:
            raise ConfigError(f"option '{key}' = {options[key]}: must be >= 0")
    if options["acc_scenarios"] not in ACC_SCENARIO_DRAWS:
        raise ConfigError(f"option 'acc_scenarios' = {options['acc_scenarios']!r}: must be one of "
                          f"{list(ACC_SCENARIO_DRAWS)}")
    if options["conditions"] not in CONDITION_SETS:
        raise ConfigError(f"option 'conditions' = {options['conditions']!r}: must be one of {list(CONDITION_SETS)}")
    if options["highway_conditions"] not in HIGHWAY_CONDITION_SETS:
        raise ConfigError(f"option 'highway_conditions' = {options['highway_conditions']!r}: must be one of "
                          f"{list(HIGHWAY_CONDITION_SETS)}")
    if options["highway_judge"] not in HIGHWAY_JUDGES:
        raise ConfigError(f"option 'highway_judge' = {options['highway_judge']!r}: must be one of {list(HIGHWAY_JUDGES)}")
    if options["render_episodes"] > options["episodes"]:
        raise ConfigError(f"option 'render_episodes' = {options['render_episodes']}: draws evaluation episodes, "
                          f"so at most 'episodes' = {options['episodes']}")
    if options["planner_only"] and options["render_episodes"] > 0:
        raise ConfigError("option 'planner_only' = true rescores the rows in 'out' only: it draws nothing "
                          "(render_episodes=0)")
    out = Path(options["out"] or default_out(run_dirs))  # no out=: beside the runs
    if out.is_dir() or options["out"].endswith(os.sep):
        raise ConfigError(f"option 'out' = {options['out']!r}: is a folder; name the CSV file the rows go to "
                          f"(e.g. out={out / 'eval.csv'})")
    blocking = next((p for p in out.parents if p.exists()), None)
    if blocking is not None and not blocking.is_dir():
        raise ConfigError(f"option 'out' = {str(out)!r}: '{blocking}' is a file, not a folder")
    if options["video_format"] not in VIDEO_FORMATS:
        raise ConfigError(f"option 'video_format' = {options['video_format']!r}: must be one of {list(VIDEO_FORMATS)}")
    return run_dirs, options


def default_out(run_dirs: Sequence[Path]) -> Path:
    """Where the rows go without ``out=``: ``<run dir>/eval.csv`` for one run, else ``eval.csv`` in the
    runs' common folder (``runs/`` for ``runs/ppo_srpo-* runs/ppo-*``).

    Examples:
        >>> default_out([Path("runs/a")])
        PosixPath('runs/a/eval.csv')
        >>> default_out([Path("runs/a"), Path("runs/b")])
        PosixPath('runs/eval.csv')
    """
    folders = list(dict.fromkeys(Path(path) for path in run_dirs))
    if len(folders) == 1:
        return folders[0] / "eval.csv"
    absolute = all(path.is_absolute() for path in folders)
    paths = [str(path if absolute else path.absolute()) for path in folders]
    common = Path(os.path.commonpath(paths))
    if not absolute and common.is_relative_to(Path.cwd()):
        common = common.relative_to(Path.cwd())
    return common / "eval.csv"


def scenario_header(options: dict, acc: bool, highway: bool, gym: bool = False) -> str:
    """The line that says what the evaluation scored: only the tasks its runs are on.

    Examples:
        >>> options = {"seed": 10000, "episodes": 64, "oracle_episodes": 64, "highway_episodes": 10,
        ...            "planner_episodes": 4, "acc_scenarios": "per_seed"}
        >>> scenario_header(options, acc=False, highway=True)
        'evaluation scenarios: seed 10000 + the run seed, 10 highway-env episodes per test env, 4 planner episodes'
        >>> print(scenario_header({**options, "highway_judge": "batched", "batched_episodes": 64,
        ...                        "highway_env_seeds": 2}, acc=False, highway=True))
        evaluation scenarios: seed 10000 + the run seed, 64 batched-env episodes per test env (highway-env: 10 episodes on the first 2 seeds of each method), 4 planner episodes
        >>> scenario_header(options, acc=True, highway=False)
        'evaluation scenarios: seed 10000 + the run seed, 64 episodes per ACC condition, the oracle on all of them'
        >>> scenario_header({**options, "oracle_episodes": 16, "acc_scenarios": "shared"}, acc=True, highway=False)
        'evaluation scenarios: seed 10000, 64 episodes per ACC condition, the oracle on the first 16 of them'
        >>> scenario_header(options, acc=False, highway=False, gym=True)
        "evaluation scenarios: seed 10000 + the run seed, 64 episodes of each gymnasium run's task"
    """
    per_seed = highway or gym or (acc and options.get("acc_scenarios") == "per_seed")
    parts = [f"seed {options['seed']}" + (" + the run seed" if per_seed else "")]
    if acc:
        parts.append(f"{options['episodes']} episodes per ACC condition")
        covered = min(options["oracle_episodes"], options["episodes"])
        parts.append("no oracle" if not covered else "the oracle on all of them" if covered == options["episodes"]
                     else f"the oracle on the first {covered} of them")
    if highway and options.get("highway_judge", HIGHWAY_ENV) == BATCHED:
        subset = (f"highway-env: {options['highway_episodes']} episodes on the first {options['highway_env_seeds']} "
                  "seeds of each method" if options["highway_env_seeds"] else "no highway-env subset")
        parts.append(f"{options['batched_episodes']} batched-env episodes per test env ({subset})")
    elif highway:
        parts.append(f"{options['highway_episodes']} highway-env episodes per test env")
    if highway:
        parts.append(f"{options['planner_episodes']} planner episodes" if options["planner_episodes"] else "no planner")
    if gym:
        parts.append(f"{options['episodes']} episodes of each gymnasium run's task")
    return "evaluation scenarios: " + ", ".join(parts)


# ---------------------------------------------------------------------------------------- evaluation
def evaluate_acc_runs(runs: list[LoadedRun], options: dict, progress: bool) -> list[dict]:
    """Rows ``{run, method, seed, env, condition, <ACC metrics>}`` of every ACC run on every condition."""
    from torchrl_srpo.eval.acc import ACCTestSuite

    conditions = CONDITION_SETS[options["conditions"]]
    # one suite per distinct (base task, scenario draw): its scenarios drawn and its oracle solved once
    suites: dict[tuple, ACCTestSuite] = {}
    suite_keys = []
    for run in runs:
        base = to_dataclass(run.cfg.env.acc)
        key = (dataclasses.astuple(base), acc_eval_seed(options, run.seed))
        suite_keys.append(key)
        if key not in suites:
            with tqdm(total=len(conditions), desc=f"ACC: scenarios + oracle (seed {key[1]})", unit="condition",
                      disable=not progress, dynamic_ncols=True) as bar:
                suites[key] = ACCTestSuite(
                    base, conditions, episodes=options["episodes"], seed=key[1],
                    oracle_episodes=options["oracle_episodes"], oracle_iterations=options["oracle_iterations"],
                    progress=lambda name: bar.update(1),
                )
    rows = []
    for run, key in tqdm(list(zip(runs, suite_keys)), desc="ACC: evaluating runs", unit="run", disable=not progress,
                         dynamic_ncols=True):
        for condition, metrics in suites[key].score(run.actor).items():
            rows.append({**_run_columns(run), "condition": condition, "eval_seed": key[1], **metrics})
    return rows


def highway_scenario_seed(options: dict, run: LoadedRun) -> int:
    """The evaluation seed of a highway or gymnasium run's scenarios: ``seed`` + the run's seed, so
    each seed of a study is judged on its own draw (and every method of one seed on the same one);
    in its rows' ``eval_seed``.

    Examples:
        >>> from types import SimpleNamespace
        >>> highway_scenario_seed({"seed": 10000}, SimpleNamespace(seed=3))
        10003
    """
    return int(options["seed"]) + int(run.seed)


def highway_env_subset(runs: Sequence[LoadedRun], seeds: int) -> list[LoadedRun]:
    """The runs highway-env judges beside the batched env: the ``seeds`` lowest seeds of every method.

    Examples:
        >>> from types import SimpleNamespace
        >>> runs = [SimpleNamespace(method=m, seed=k) for m in ("PPO", "SAC") for k in (2, 0, 1)]
        >>> [(run.method, run.seed) for run in highway_env_subset(runs, 2)]
        [('PPO', 0), ('PPO', 1), ('SAC', 0), ('SAC', 1)]
    """
    chosen = []
    for method in dict.fromkeys(run.method for run in runs):
        chosen += sorted((run for run in runs if run.method == method), key=lambda run: run.seed)[:seeds]
    return chosen


def evaluate_highway_runs(runs: list[LoadedRun], options: dict, progress: bool,
                          done: Path | None = None) -> list[dict]:
    """Rows of every highway run on each test env of ``options["highway_conditions"]`` (Table I metrics):
    the nominal and the adversarial one (``test``), the out-of-distribution ones
    (:data:`~torchrl_srpo.eval.highway.HIGHWAY_OOD_CONDITIONS`, ``ood``), or all.

    The judge (``options["highway_judge"]``, each row's ``judge``): ``highway_env`` scores every run
    on highway-env (``highway_episodes`` per env); ``batched`` scores every run on the step-exact
    batched env (``batched_episodes`` per env, all at once) and the first ``highway_env_seeds``
    seeds of every method on highway-env as well (:func:`highway_env_subset`), the two judgements
    of that subset set side by side by :func:`~torchrl_srpo.studies.judges.judge_comparison`.
    Each run is judged on the scenarios of its own evaluation seed (:func:`highway_scenario_seed`,
    each row's ``eval_seed``; each simulator draws its own scenarios from it).

    highway-env steps one scene at a time, so it is the long part of a highway evaluation: with
    ``options["workers"] > 1`` the jobs run in that many processes at once. Each finished job is
    appended to ``done`` (a JSON-lines file, when given), keyed by the policy's weights, the judge
    and the evaluation's settings; a rerun takes what it finds there instead of evaluating again,
    so an interrupted evaluation continues where it stopped.
    """
    judge = options.get("highway_judge", HIGHWAY_ENV)
    conditions = HIGHWAY_CONDITION_SETS[options.get("highway_conditions", "test")]
    judged = [(run, HIGHWAY_ENV) for run in runs] if judge == HIGHWAY_ENV else [(run, BATCHED) for run in runs] + [
        (run, HIGHWAY_ENV) for run in highway_env_subset(runs, options.get("highway_env_seeds", 0))]
    finished = _read_done(done)
    entries = []  # (run, judge, condition, settings, key)
    for run, by in judged:
        settings = _judge_settings(by, options, highway_scenario_seed(options, run))
        entries += [(run, by, condition, settings, _job_key(run, condition, settings)) for condition in conditions]
    results = {key: finished[key] for *_, key in entries if key in finished}
    todo = [entry for entry in entries if entry[-1] not in results]
    # a job: one (run, env) on highway-env (minutes), one run's envs at once on the batched env (seconds)
    jobs: dict[tuple, list] = {}
    for run, by, condition, settings, key in todo:
        jobs.setdefault((str(run.path), by, condition if by == HIGHWAY_ENV else ""), []).append(
            (run, condition, settings, key))
    with tqdm(total=len(entries), initial=len(entries) - len(todo), desc=f"highway: judging runs ({judge})",
              unit="env", disable=not progress, dynamic_ncols=True) as bar:
        for key, metrics in _highway_jobs(list(jobs.values()), options["workers"], options.get("num_threads", 1)):
            results[key] = metrics
            _append_done(done, key, metrics)
            bar.update(1)
    rows = [{**_run_columns(run), "condition": condition, JUDGE: by, "eval_seed": settings["seed"], **results[key]}
            for run, by, condition, settings, key in entries]
    if options["planner_episodes"] > 0:
        add_planner_scores(table_rows(rows), runs, options, progress)
    return rows


def _judge_settings(judge: str, options: dict, seed: int) -> dict:
    """What a judgement depends on besides the policy and the env (highway-env's keyed as before the batched judge)."""
    if judge == HIGHWAY_ENV:
        return {"highway_episodes": options["highway_episodes"], "seed": seed}
    return {"judge": BATCHED, "episodes": options["batched_episodes"], "seed": seed}


def _highway_jobs(jobs: list[list[tuple]], workers: int, threads: int = 1):
    """Yields ``(key, metrics)`` of every (run, env) of the jobs as it finishes (in this process when
    ``workers`` is 1, else in that many processes of ``threads`` torch threads each); a job is a list
    of ``(run, condition, settings, key)`` of one run."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            for run, condition, settings, key in job:
                yield key, _evaluate_highway_job(run.actor, run.cfg, condition, settings)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a forked torch with threads running is not safe; each worker runs `threads` torch threads
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                             initializer=torch.set_num_threads, initargs=(int(threads),)) as pool:
        futures = {pool.submit(_evaluate_highway_run_dir, str(job[0][0].path),
                               [(condition, settings) for _, condition, settings, _ in job]): job for job in jobs}
        for future in as_completed(futures):
            for (*_, key), metrics in zip(futures[future], future.result()):
                yield key, metrics


def _evaluate_highway_job(actor: Any, cfg: Any, condition: str, settings: dict) -> dict:
    from torchrl_srpo.eval.highway import evaluate_highway

    config, adversarial = HIGHWAY_CONDITIONS[condition].task(to_dataclass(cfg.env.highway))
    if settings.get("judge") == BATCHED:
        return evaluate_highway(actor, config, episodes=settings["episodes"], adversarial=adversarial,
                                seed=settings["seed"], backend="batched")
    return evaluate_highway(actor, config, episodes=settings["highway_episodes"], adversarial=adversarial,
                            seed=settings["seed"])


def _evaluate_highway_run_dir(run_dir: str, jobs: list[tuple[str, dict]]) -> list[dict]:
    run = load_run(Path(run_dir))
    return [_evaluate_highway_job(run.actor, run.cfg, condition, settings) for condition, settings in jobs]


def _job_key(run: LoadedRun, condition: str, settings: dict) -> str:
    """What a highway evaluation depends on: the policy's weights, its task, the condition and the settings
    (the paper's two test envs keyed as before the other conditions existed, so their saved results stay valid)."""
    adversarial = HIGHWAY_CONDITIONS[condition].adversarial
    digest = hashlib.sha256()
    for name, tensor in sorted({**dict(run.actor.named_parameters()), **dict(run.actor.named_buffers())}.items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    task = json.dumps(dataclasses.asdict(to_dataclass(run.cfg.env.highway)), sort_keys=True, default=str)
    which = {} if condition in HIGHWAY_TEST_CONDITIONS else {"condition": condition,
                                                            "changes": dict(HIGHWAY_CONDITIONS[condition].changes)}
    digest.update(json.dumps({"task": task, "adversarial": adversarial, **which, **settings}, sort_keys=True).encode())
    return digest.hexdigest()


def _read_done(path: Path | None) -> dict[str, dict]:
    if path is None or not path.is_file():
        return {}
    finished = {}
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
            finished[entry["key"]] = entry["metrics"]
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by a kill: that job is evaluated again
    return finished


def _append_done(path: Path | None, key: str, metrics: dict) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:  # one write per line: a kill cuts at most the last line
        handle.write(json.dumps({"key": key, "metrics": metrics}) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def add_planner_scores(rows: list[dict], runs: list[LoadedRun], options: dict, progress: bool) -> None:
    """Adds ``planner_mean``, ``planner_random_mean``, ``planner_idm_mean``, ``planner_policy_mean``
    and ``normalized`` to the highway rows: returns on ``planner_episodes`` scenarios per env of the
    planner, the random policy, the lane-keeping IDM controller and the run's policy.

    The scenarios are drawn from the run's own evaluation seed (:func:`highway_scenario_seed`), as
    its judges' are, and the planner is solved once per distinct (task, env, seed): the methods of
    one seed share it. The seed is the row's ``eval_seed``; a row judged on another seed (e.g. one
    written before each seed had its own draw, rescored by :func:`rescore_planner`) gets it in
    ``planner_seed``."""
    from torchrl_srpo.envs.highway.controllers import idm_policy
    from torchrl_srpo.envs.highway.planner import (
        HighwayPlanner,
        normalized_score,
        policy_episodes,
        random_policy,
        sample_highway_scenarios,
    )

    references: dict[tuple, tuple] = {}  # (task, adversarial, seed) -> (scenario, planner, random, IDM returns)
    jobs = [(run, adversarial) for run in runs for adversarial in (False, True)]
    for run, adversarial in tqdm(jobs, desc="highway: planner and scores", unit="env", disable=not progress,
                                 dynamic_ncols=True):
        config = to_dataclass(run.cfg.env.highway)
        seed = highway_scenario_seed(options, run)
        key = (dataclasses.astuple(config), adversarial, seed)
        if key not in references:
            scenario = sample_highway_scenarios(config, options["planner_episodes"], adversarial=adversarial,
                                                seed=seed)
            references[key] = (scenario, HighwayPlanner(config, seed=seed).run(scenario).returns,
                               policy_episodes(random_policy(seed), scenario).returns,
                               policy_episodes(idm_policy(config), scenario).returns)
        scenario, planner, random, idm = references[key]
        ours = policy_episodes(run.actor, scenario).returns
        condition = "adversarial" if adversarial else "nominal"
        row = next(r for r in rows if r["run"] == str(run.path) and r["condition"] == condition)
        row.update(planner_mean=float(planner.mean()), planner_random_mean=float(random.mean()),
                   planner_idm_mean=float(idm.mean()), planner_policy_mean=float(ours.mean()),
                   normalized=normalized_score(ours, planner, random))
        if row.get("eval_seed") == seed:
            row.pop(PLANNER_SEED, None)
        else:  # judged on another draw than the planner's: said in the row
            row[PLANNER_SEED] = seed


def rescore_planner(runs: list[LoadedRun], options: dict, progress: bool) -> list[dict]:
    """Recomputes the planner columns of the highway rows ``options["out"]`` already holds for
    ``runs`` (``planner_only=true``), keeps every other column and row, and rewrites the file
    atomically; returns all its rows.

    highway-env's evaluation is the long part and does not depend on the planner: this redoes
    only the scores (the planner, random and IDM references and the policy on their scenarios),
    drawn from each run's evaluation seed as :func:`add_planner_scores` draws them.

    Raises:
        ConfigError: a run that is not a highway run, ``out`` missing or unreadable, or a run
            without its nominal and adversarial rows there (each named), before any work.
    """
    out = Path(options["out"])
    not_highway = [str(run.path) for run in runs if run.env_name != "highway"]
    if not_highway:
        raise ConfigError(f"option 'planner_only' rescores highway runs; not highway: {not_highway}")
    if options["planner_episodes"] < 1:
        raise ConfigError("option 'planner_only' = true needs 'planner_episodes' >= 1")
    if not out.is_file():
        raise ConfigError(f"option 'planner_only' = true rescores the rows of 'out' = '{out}': no such file")
    rows = read_rows(out)
    scored = table_rows(rows)  # the planner columns go beside the rows the tables use
    names = [run.path.name for run in runs]
    if len(set(names)) < len(names):
        raise ConfigError(f"option 'planner_only' = true matches runs to the rows of '{out}' by folder name: "
                          f"names repeat in {names}")
    rescored = []
    for run in runs:
        for condition in ("nominal", "adversarial"):
            found = [row for row in scored if Path(str(row.get("run", ""))).name == run.path.name
                     and row.get("condition") == condition]
            if len(found) != 1:
                raise ConfigError(f"'{out}' holds {len(found)} {condition} rows of run '{run.path.name}' (needs "
                                  "one): evaluate it first, without planner_only")
            rescored.append((found[0], {**found[0], "run": str(run.path)}))
    add_planner_scores([copy for _, copy in rescored], runs, options, progress)
    for row, copy in rescored:
        row.update({key: value for key, value in copy.items() if key != "run"})
        if PLANNER_SEED not in copy:
            row.pop(PLANNER_SEED, None)
    write_csv(out, rows)
    tables = summary_tables(rows)
    write_summary_csv(out.with_name(f"{out.stem}_summary{out.suffix or '.csv'}"), tables)
    print(f"planner scores of {len(runs)} run(s) rewritten in {out}, the planner's scenarios drawn from each run's "
          f"evaluation seed (seed {options['seed']} + the run seed)")
    elsewhere = sum(PLANNER_SEED in row for row, _ in rescored)
    if elsewhere:
        print(f"{elsewhere} of these rows were judged on another seed (no or another eval_seed): "
              f"the planner's is in their '{PLANNER_SEED}'")
    print()
    print("\n\n".join(format_table(*table) for table in tables))
    return rows


# ---------------------------------------------------------------------------------------- gymnasium
TRAIN_RETURN_ITERATIONS = 10
"""A gym run's end-of-training return (``train_return``) averages the training episodes that ended in
its last 10 iterations (20,480 frames at the gym defaults' 2,048-frame batches): CleanRL's metric, the
mean episodic return of the stochastic policy at the end of training."""
TRAIN_RETURN, TRAIN_EPISODES = "train_return", "train_episodes"  # the gym rows' end-of-training columns
SAMPLED_RETURN, SAMPLED_RETURN_STD = "sampled_return", "sampled_return_std"
"""The gym rows' return of the stochastic policy (actions sampled, as in training) on the fresh evaluation
episodes: the final policy's counterpart of ``train_return``, on whole episodes no batch end cut."""


def final_training_return(metrics: Sequence[Mapping[str, Any]],
                          iterations: int = TRAIN_RETURN_ITERATIONS) -> dict[str, float | int]:
    """The mean return of the training episodes that ended in the last ``iterations`` rows of a run's
    ``metrics.csv``: each row's ``episode_return`` (the mean of its batch's finished episodes)
    weighted by its ``episodes``; NaN where none finished.

    Returns:
        ``train_return`` and ``train_episodes`` (how many episodes it averages).

    Examples:
        >>> rows = [{"episode_return": "10", "episodes": "1"}, {"episode_return": "40", "episodes": "3"},
        ...         {"episode_return": "nan", "episodes": "0"}]
        >>> final_training_return(rows, iterations=2)
        {'train_return': 40.0, 'train_episodes': 3}
        >>> final_training_return(rows)
        {'train_return': 32.5, 'train_episodes': 4}
    """
    total, episodes = 0.0, 0
    for row in list(metrics)[-int(iterations):]:
        count = int(float(row.get("episodes") or 0))
        value = float(row.get("episode_return") or "nan")
        if count > 0 and math.isfinite(value):
            total, episodes = total + value * count, episodes + count
    return {TRAIN_RETURN: total / episodes if episodes else math.nan, TRAIN_EPISODES: episodes}


def evaluate_gym_runs(runs: list[LoadedRun], options: dict, progress: bool,
                      trained: Sequence[Mapping[str, Any]] | None = None) -> list[dict]:
    """Rows ``{run, method, seed, env, frames, condition, <return metrics>, sampled_return,
    sampled_return_std, train_return, train_episodes}``, one per gymnasium run: the deterministic
    policy's episode return on ``options["episodes"]`` fresh episodes of the run's own task (its
    ``env.gym`` config; the task id is the row's ``condition``), seeded from ``seed`` + the run's seed
    (:func:`highway_scenario_seed`, the row's ``eval_seed``; training steps its envs from the run's
    seed + the iteration, so these episodes are new to it); the stochastic policy's return on the
    same episodes (``sampled_return``, its action draws seeded by ``eval_seed``); and the run's return
    at the end of training from its ``metrics.csv`` (:func:`final_training_return`).

    Args:
        runs: the gymnasium runs.
        options: the evaluation options (``episodes``, ``seed``).
        progress: show a progress bar.
        trained: each run's :func:`final_training_return`, where already read (:func:`main` reads
            them before any evaluation); default: read here, every run's before the first episode.

    Raises:
        ConfigError: a run's ``metrics.csv`` is missing or damaged, naming it.
    """
    from torchrl_srpo.eval.gym import evaluate_gym

    if trained is None:
        trained = [final_training_return(read_run_metrics(run.path)) for run in runs]
    rows = []
    for run, train in tqdm(list(zip(runs, trained)), desc="gym: evaluating runs", unit="run", disable=not progress,
                           dynamic_ncols=True):
        task = to_dataclass(run.cfg.env.gym)
        seed = highway_scenario_seed(options, run)
        metrics = evaluate_gym(run.actor, task, episodes=options["episodes"], seed=seed)
        sampled = evaluate_gym(run.actor, task, episodes=options["episodes"], seed=seed, deterministic=False)
        rows.append({**_run_columns(run), "condition": task.id, **metrics, SAMPLED_RETURN: sampled["return_mean"],
                     SAMPLED_RETURN_STD: sampled["return_std"], **train})
    return rows


# ---------------------------------------------------------------------------------------- reading
def read_rows(path: Path) -> list[dict]:
    """The rows of an ``eval.csv``, numbers as numbers (blank cells dropped): read strictly by
    :func:`~torchrl_srpo.studies.folder.read_eval`.

    Raises:
        ConfigError: the file is not an evaluation table or a row is damaged, naming the file and line.
    """
    return numbers(read_eval(path)[0])


# ---------------------------------------------------------------------------------------- rendering
def check_encoder(video_format: str) -> None:
    """Raises a one-line :class:`ConfigError` naming the package if ``video_format`` cannot be written."""
    try:
        check_video_writer(video_format)
    except ImportError as err:
        raise ConfigError(f"option 'video_format' = {video_format!r}: {err}") from None


def render_runs(runs: list[LoadedRun], options: dict, out_dir: Path | None = None,
                conditions: Sequence[str] | None = None) -> list[Path]:
    """Draws the first ``render_episodes`` evaluation episodes of every run; returns the files written.

    Args:
        runs: the runs.
        options: the evaluation options (``render_episodes``, ``video_format``, ``seed``, ...); each
            run's episodes are those of its own scenario draw, as it was scored.
        out_dir: where the files go: default ``<run dir>/episodes/``; given, all go there, each
            name starting with its run directory's name (so methods sit side by side).
        conditions: the ACC conditions and highway envs (``nominal``, ``adversarial``) to draw;
            default all that are evaluated.
    """
    if options["render_episodes"] < 1:
        return []
    written = []
    with torch_threads(options.get("num_threads", 1)):
        acc_runs = [run for run in runs if run.env_name == "acc"]
        if acc_runs:
            written += render_acc_runs(acc_runs, options, out_dir, conditions)
        for run in runs:
            if run.env_name == "highway":
                written += render_highway_run(run, options, out_dir, conditions)
    return written


def _episode_folder(run: LoadedRun, out_dir: Path | None) -> tuple[Path, str]:
    return (run.path / "episodes", "") if out_dir is None else (Path(out_dir), f"{run.path.name}-")


def render_acc_runs(runs: list[LoadedRun], options: dict, out_dir: Path | None = None,
                    conditions: Sequence[str] | None = None) -> list[Path]:
    """One PNG per run, condition and rendered episode: the policy beside the oracle on the same scenario.

    The scenarios are those the run was scored on (its evaluation seed, :func:`acc_eval_seed`,
    and the same episode count), and the oracle is solved once per condition for all runs that
    share a base task and a scenario draw.
    """
    from torchrl_srpo.envs.acc.oracle import oracle_return, sample_scenarios
    from torchrl_srpo.eval.acc import actor_as_policy
    from torchrl_srpo.eval.episode_plots import scenario_episodes, write_acc_episode_figure

    count = options["render_episodes"]
    evaluated = CONDITION_SETS[options["conditions"]]
    names = list(evaluated) if conditions is None else [name for name in conditions if name in evaluated]
    solved: dict[tuple, tuple] = {}  # (base task, eval seed, condition) -> (config, scenarios, oracle actions)
    written = []
    jobs = [(run, name) for run in runs for name in names]
    for run, name in tqdm(jobs, desc="ACC: drawing episodes", unit="figure", disable=not options["progress"],
                          dynamic_ncols=True):
        base = to_dataclass(run.cfg.env.acc)
        seed = acc_eval_seed(options, run.seed)
        key = (dataclasses.astuple(base), seed, name)
        if key not in solved:
            config = base.replace(**evaluated[name])
            scenario = sample_scenarios(config, options["episodes"], seed=seed)  # the evaluation's scenarios
            drawn = scenario_episodes(scenario, range(count))
            actions = oracle_return(drawn, iterations=options["oracle_iterations"]).actions
            episodes = [scenario_episodes(drawn, [k]) for k in range(count)]
            solved[key] = (config, episodes, actions)
        config, episodes, actions = solved[key]
        folder, prefix = _episode_folder(run, out_dir)
        policy = actor_as_policy(run.actor)
        for k, episode in enumerate(episodes):
            figure = write_acc_episode_figure(
                policy, episode, folder / f"{prefix}acc-{name}-episode{k}.png", config=config,
                label=f"{run.method} seed {run.seed}", oracle_actions=actions[k:k + 1],
                title=f"ACC {name}: evaluation episode {k} (scenario seed {seed})",
            )
            written.append(figure.path)
    return written


def render_highway_run(run: LoadedRun, options: dict, out_dir: Path | None = None,
                       conditions: Sequence[str] | None = None) -> list[Path]:
    """One top-down clip per env (nominal, adversarial) and rendered episode of a highway run: the
    first highway-env evaluation episodes of its own evaluation seed (:func:`highway_scenario_seed`)."""
    from torchrl_srpo.eval.render import record_highway_episodes

    folder, prefix = _episode_folder(run, out_dir)
    written = []
    for condition in ("nominal", "adversarial"):
        if conditions is not None and condition not in conditions:
            continue
        videos = record_highway_episodes(
            run.actor, to_dataclass(run.cfg.env.highway), episodes=options["render_episodes"],
            adversarial=condition == "adversarial", seed=highway_scenario_seed(options, run), out_dir=folder,
            prefix=prefix,
            video_format=options["video_format"],
        )
        written += [video.path for video in videos]
    return written


def _run_columns(run: LoadedRun) -> dict:
    return {"run": str(run.path), "method": run.method, "seed": run.seed, "env": run.env_name,
            "frames": run.state.frames}


# ---------------------------------------------------------------------------------------- tables
def _cell(rows: list[dict], mean_key: str, std_key: str | None, digits: int) -> str:
    values = [row[mean_key] for row in rows if mean_key in row and not _is_nan(row[mean_key])]
    if not values:
        return "-"
    if len(values) > 1:  # several runs: spread over runs
        return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"
    if std_key is not None and std_key in rows[0]:  # one run: spread over episodes
        return f"{values[0]:.{digits}f} ± {rows[0][std_key]:.{digits}f}"
    return f"{values[0]:.{digits}f}"


def _is_nan(value: Any) -> bool:
    return isinstance(value, float) and math.isnan(value)


def summary_tables(rows: list[dict]) -> list[tuple[str, list[str], list[list[str]]]]:
    """``[(title, header, body rows)]``: one ACC return table, one normalised-score table, the highway tables
    (from the rows of the judge the tables use, :func:`~torchrl_srpo.studies.judges.table_rows`), one gym
    table (per task, the evaluation and the end-of-training return) and, where highway runs were judged
    by both judges, the two judgements side by side."""
    comparisons = judge_comparison(rows)
    rows = table_rows(rows)
    methods = list(dict.fromkeys(row["method"] for row in rows))
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["env"], row["condition"], row["method"]), []).append(row)
    runs_per_method = {m: len({r["run"] for r in rows if r["method"] == m}) for m in methods}
    header_of = lambda env: ["condition"] + [  # noqa: E731
        f"{m} ({runs_per_method[m]} runs)" if runs_per_method[m] > 1 else m
        for m in methods if any(r["method"] == m and r["env"] == env for r in rows)
    ]
    tables = []
    acc_conditions = list(dict.fromkeys(r["condition"] for r in rows if r["env"] == "acc"))
    if acc_conditions:
        acc_methods = [m for m in methods if any(r["method"] == m and r["env"] == "acc" for r in rows)]
        body = [[c] + [_cell(groups.get(("acc", c, m), []), "return_mean", "return_std", 2) for m in acc_methods]
                for c in acc_conditions]
        tables.append(("ACC: episode return, deterministic policy (mean ± std over runs; one run: over episodes)",
                       header_of("acc"), body))
        if any("normalized" in r for r in rows if r["env"] == "acc"):
            body = [[c] + [_cell(groups.get(("acc", c, m), []), "normalized", None, 3) for m in acc_methods]
                    for c in acc_conditions]
            tables.append(("ACC: fraction of the oracle's return, (R - R_random) / (R_oracle - R_random) "
                           "(0 = random, 1 = oracle; mean ± std over runs)", header_of("acc"), body))
    highway_conditions = [c for c in ("nominal", "adversarial") if any(
        r["env"] == "highway" and r["condition"] == c for r in rows)]
    if highway_conditions:
        hw_methods = [m for m in methods if any(r["method"] == m and r["env"] == "highway" for r in rows)]
        body = []
        for metric in HIGHWAY_METRICS + ("crash_rate",):
            std_key = None if metric == "crash_rate" else f"{metric}_std"
            mean_key = metric if metric == "crash_rate" else f"{metric}_mean"
            for c in highway_conditions:
                body.append([f"{metric} ({c})"] + [_cell(groups.get(("highway", c, m), []), mean_key, std_key, 3)
                                                   for m in hw_methods])
        tables.append(("highway: Table I per-step violation metrics, lower is better (mean ± std over episodes; "
                       "several runs: over runs)", ["metric (env)"] + header_of("highway")[1:], body))
        ood = [c for c in HIGHWAY_CONDITIONS if c not in HIGHWAY_TEST_CONDITIONS
               and any(r["env"] == "highway" and r["condition"] == c for r in rows)]
        if ood:
            body = [[f"{metric} ({c})"] + [_cell(groups.get(("highway", c, m), []), key, std, digits)
                                           for m in hw_methods]
                    for metric, key, std, digits in (("return", "return_mean", "return_std", 2),
                                                     ("crash_rate", "crash_rate", None, 3)) for c in ood]
            tables.append(("highway: out-of-distribution test envs, episode return (higher is better) and crash "
                           "rate (mean ± std over episodes; several runs: over runs)",
                           ["metric (env)"] + header_of("highway")[1:], body))
        if any("planner_mean" in r for r in rows if r["env"] == "highway"):
            body = []
            for label, key, digits in (("return", "planner_policy_mean", 2), ("planner", "planner_mean", 2),
                                       ("IDM (lane keeping)", "planner_idm_mean", 2),
                                       ("random policy", "planner_random_mean", 2),
                                       ("normalised score", "normalized", 3)):
                for c in highway_conditions:
                    body.append([f"{label} ({c})"] + [_cell(groups.get(("highway", c, m), []), key, None, digits)
                                                      for m in hw_methods])
            tables.append(("highway: episode return on the planner's scenarios and the fraction of the planner's, "
                           "(R - R_random) / (R_planner - R_random) (0 = random, 1 = planner; -: the planner does "
                           "not beat random; mean ± std over runs)", ["return (env)"] + header_of("highway")[1:], body))
    gym_tasks = list(dict.fromkeys(r["condition"] for r in rows if r["env"] == "gym"))
    if gym_tasks:
        gym_methods = [m for m in methods if any(r["method"] == m and r["env"] == "gym" for r in rows)]
        body = [[f"{task}: {what}"] + [_cell(groups.get(("gym", task, m), []), key, std, 2) for m in gym_methods]
                for task in gym_tasks for what, key, std in (("evaluation", "return_mean", "return_std"),
                                                             ("sampled actions", SAMPLED_RETURN, SAMPLED_RETURN_STD),
                                                             ("end of training", TRAIN_RETURN, None))]
        tables.append((f"gym: episode return on fresh evaluation episodes (deterministic policy; sampled actions: "
                       f"the stochastic policy on the same episodes) and at the end of training (the training "
                       f"episodes of the last {TRAIN_RETURN_ITERATIONS} iterations, stochastic policy); mean ± std "
                       "over runs; one run: over its evaluation episodes",
                       ["task: return"] + header_of("gym")[1:], body))
    if comparisons:
        tables.append(comparison_table(comparisons))
    return tables


def format_table(title: str, header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(str(row[i])) for row in [header] + body) for i in range(len(header))]
    line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([title, line(header), line(["-" * w for w in widths])] + [line(r) for r in body])


def write_csv(path: Path, rows: list[dict]) -> None:
    """Writes ``rows`` to ``path`` through a temporary file and a rename: a kill leaves the old file whole."""
    columns = list(dict.fromkeys(key for row in rows for key in row))
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    try:
        with open(partial, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns, restval="")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(partial, path)
    except BaseException:  # a failed or interrupted write leaves the old file and no temp file
        partial.unlink(missing_ok=True)
        raise


def write_summary_csv(path: Path, tables: list[tuple[str, list[str], list[list[str]]]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        for title, header, body in tables:
            writer.writerow([title])
            writer.writerow(header)
            writer.writerows(body)
            writer.writerow([])


# ---------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> list[dict]:
    """Evaluates the run directories of ``argv``; returns the per-run, per-condition rows.

    Raises:
        ConfigError: a bad option, or a run directory that cannot be loaded (all are checked
            before any evaluation).

    Examples:
        >>> main(["runs/none"])
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: run directory 'runs/none' does not exist
    """
    run_dirs, options = parse_arguments(sys.argv[1:] if argv is None else argv)
    with torch_threads(options["num_threads"]):  # put back as it was for the caller (e.g. recipes/study.py)
        return _evaluate(run_dirs, options)


def _evaluate(run_dirs: list[Path], options: dict) -> list[dict]:
    runs = [load_run(path) for path in run_dirs]  # every run dir is checked before the long work
    options["out"] = options["out"] or str(default_out(run_dirs))
    if options["render_episodes"] > 0 and any(run.env_name == "highway" for run in runs):
        if options["render_episodes"] > options["highway_episodes"]:
            raise ConfigError(f"option 'render_episodes' = {options['render_episodes']}: draws evaluation episodes, "
                              f"so at most 'highway_episodes' = {options['highway_episodes']} on highway")
        check_encoder(options["video_format"])
    progress = bool(options["progress"])
    if options["planner_only"]:
        return rescore_planner(runs, options, progress)
    acc_runs = [run for run in runs if run.env_name == "acc"]
    highway_runs = [run for run in runs if run.env_name == "highway"]
    gym_runs = [run for run in runs if run.env_name == "gym"]
    trained = [final_training_return(read_run_metrics(run.path)) for run in gym_runs]  # a damaged one: refused now
    rows = []
    if acc_runs:
        rows += evaluate_acc_runs(acc_runs, options, progress)
    if highway_runs:
        out = Path(options["out"])
        rows += evaluate_highway_runs(highway_runs, options, progress, done=out.with_name(f"{out.stem}_progress.jsonl"))
    if gym_runs:
        rows += evaluate_gym_runs(gym_runs, options, progress, trained)
    out = Path(options["out"])
    write_csv(out, rows)
    tables = summary_tables(rows)
    summary_path = out.with_name(f"{out.stem}_summary{out.suffix or '.csv'}")
    write_summary_csv(summary_path, tables)
    print(f"{len(runs)} run(s): " + ", ".join(f"{run.method} seed {run.seed}" for run in runs))
    print(scenario_header(options, acc=bool(acc_runs), highway=bool(highway_runs), gym=bool(gym_runs)) + "\n")
    print("\n\n".join(format_table(*table) for table in tables))
    print(f"\nper-run rows: {out}\nsummary table: {summary_path}")
    drawn = render_runs(runs, options)
    for folder in dict.fromkeys(path.parent for path in drawn):
        print(f"episodes drawn: {sum(path.parent == folder for path in drawn)} files in {folder}")
    return rows


