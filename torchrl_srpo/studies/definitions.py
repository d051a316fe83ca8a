"""The paper's studies as data: which methods, which task, which test conditions.

A study trains every method for several seeds and then evaluates all of them on the same
scenarios (``recipes/study.py`` runs one from one command). Runs live in
``<root>/<study>/<method>-seed<k>``; a finished run (``summary.json``) is skipped and an
interrupted one resumes from its checkpoint, so rerunning the command continues the study.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from torchrl_srpo.studies.cell_process import run_action
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.registry import get_recipe

__all__ = ["CURVE_THRESHOLD", "METHODS", "STUDIES", "MethodSpec", "RunPlan", "Study", "plan_runs",
           "finished_runs", "gym_methods", "highway_recipe_methods", "resume_argv", "sensitivity_methods"]


@dataclass(frozen=True)
class MethodSpec:
    """One compared method: the recipe that trains it and its config overrides.

    Attributes:
        recipe: a name in :data:`~torchrl_srpo.training.registry.RECIPES` (its module and defaults).
        overrides: ``key=value`` changes on top of the recipe's defaults.
    """

    recipe: str
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        get_recipe(self.recipe)  # an unknown recipe fails when the table is built


ANNEALED_LAMBDA = ("srpo.lam=10", "srpo.lam_units=sigma", "srpo.lam_schedule=linear")
"""SRPO's strength that won at the smaller budgets (lambda = 10 sigma_J), decayed linearly to 0 at the
budget's end: the direct test of "speed early, no cost late"."""

# The methods of the paper's comparisons (Sec. VI): SRPO, its trajectory-level shaping ablation,
# and the PPO, SAC and RARL baselines; and SRPO with an annealed lambda.
METHODS: dict[str, MethodSpec] = {
    "srpo": MethodSpec("ppo_srpo"),
    "traj_shaping": MethodSpec("ppo_srpo", ("srpo.credit=uniform",)),
    "srpo_annealed": MethodSpec("ppo_srpo", ANNEALED_LAMBDA),
    "ppo": MethodSpec("ppo"),
    "sac": MethodSpec("sac"),
    "rarl": MethodSpec("rarl"),
}


CURVE_THRESHOLD = 0.95
"""The learning-speed threshold of every study unless its definition says otherwise (:attr:`Study.curve_threshold`)."""

PAPER_LAMBDA = ("srpo.lam=1.0", "srpo.lam_units=reward")  # the paper's: lambda = 1 in reward units


def sensitivity_methods() -> dict[str, MethodSpec]:
    """PPO against PPO+SRPO at a decade either side of the paper's ``lambda`` (1, in reward units),
    in reward and in ``sigma_J`` units, and with each rank proxy at the paper's ``lambda``: the
    sensitivity grid. Every setting is pinned, so the grid does not move with the recipe's default."""
    settings = {"ppo": METHODS["ppo"], "srpo": MethodSpec("ppo_srpo", PAPER_LAMBDA)}
    for units in ("reward", "sigma"):
        for lam in (0.1, 1.0, 10.0):
            if (units, lam) != ("reward", 1.0):  # the paper's: "srpo"
                settings[f"srpo-lam{lam:g}{units}"] = MethodSpec("ppo_srpo", (f"srpo.lam={lam}", f"srpo.lam_units={units}"))
    for proxy in ("return_to_go", "advantage"):
        settings[f"srpo-{proxy}"] = MethodSpec("ppo_srpo", (*PAPER_LAMBDA, f"srpo.proxy={proxy}"))
    settings["srpo-lam10sigma-annealed"] = MethodSpec("ppo_srpo", ANNEALED_LAMBDA)
    return settings


@dataclass(frozen=True)
class Study:
    """A study of the paper.

    Attributes:
        description: what it reproduces.
        env: ``acc``, ``highway`` or ``gym`` (the task then named by each method's ``env.gym.id``).
        methods: the compared methods by name (run folders are ``<name>-seed<k>``);
            default: the paper's five and the annealed SRPO, :data:`METHODS`.
        overrides: ``key=value`` applied to every method (e.g. highway's smaller batches).
        evaluation: options of ``recipes/evaluate.py``.
        seeds: the seeds a study runs unless told otherwise (``seeds=`` on the command line).
        reference: the method (its name in ``methods``) the report compares with every other one.
        screening_seeds: the seeds on which this study is a screen (a sensitivity grid: its best
            settings were picked on them); a report calls its verdicts on these seeds
            exploratory and names the other seeds as the fresh ones.
        chosen_on: per method label (as the rows carry it, e.g. ``"PPO+SRPO (lambda=10 sigma_J)"``),
            the seeds on which that setting was picked as a default (in another study, on runs
            with the same config and seeds as this one's); a report treats them as that
            method's screening seeds.
        curve_threshold: the learning-speed threshold of the evaluated learning curves, fixed
            before the runs: on each curve condition, this fraction of the way from the untrained
            policy's IQM return to PPO's final IQM return (both over PPO's seeds; the reference's
            where the study has no PPO); a report gives each run's frames to reach it
            (:mod:`torchrl_srpo.studies.learning_speed`).
    """

    description: str
    env: str
    methods: Mapping[str, MethodSpec] = field(default_factory=lambda: dict(METHODS))
    overrides: tuple[str, ...] = ()
    evaluation: tuple[str, ...] = ()
    seeds: tuple[int, ...] = tuple(range(10))
    reference: str = "srpo"
    screening_seeds: tuple[int, ...] = ()
    chosen_on: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    curve_threshold: float = CURVE_THRESHOLD

    def __post_init__(self) -> None:
        if self.reference not in self.methods:
            raise ValueError(f"Study.reference = {self.reference!r}: not one of its methods {list(self.methods)}")
        if not 0 < self.curve_threshold <= 1:
            raise ValueError(f"Study.curve_threshold = {self.curve_threshold!r}: must be in (0, 1]")

    def reference_label(self, rows: Sequence[Mapping[str, Any]]) -> str | None:
        """The label the reference method's runs were reported under in ``rows`` (evaluation rows,
        whose ``run`` is ``<root>/<method>-seed<k>``), or ``None`` when it was not evaluated.

        The label is the runs' own (:func:`~torchrl_srpo.training.registry.method_label`): it
        names a non-default setting, so it is read from the rows, not assumed.
        """
        prefix = f"{self.reference}-seed"
        return next((str(row["method"]) for row in rows
                     if Path(str(row["run"])).name.startswith(prefix)
                     and Path(str(row["run"])).name[len(prefix):].isdigit()), None)


def highway_recipe_methods() -> dict[str, MethodSpec]:
    """What makes PPO and SAC drive on highway-v0: one factor changed at a time from a base recipe.

    The base is PPO on the normalised reward (``env.highway.reward.normalize=true``) at 150k
    frames with 64 scenes a batch; each other method changes one thing. SAC, about five times
    PPO's cost per frame, trains 60k frames of the same task. Every method carries its own
    ``run.label``, so the report keeps them apart.
    """
    base = ("env.num_envs=64", "env.highway.reward.normalize=true", "collector.total_frames=150000")
    factors = {
        "ppo-base": ("PPO base", ()),
        "ppo-400k": ("PPO 400k frames", ("collector.total_frames=400000",)),
        "ppo-logstd-1.5": ("PPO init log std -1.5", ("ppo.init_log_std=-1.5",)),
        "ppo-envs128-mb1024": ("PPO 128 envs, minibatch 1024", ("env.num_envs=128", "ppo.minibatch_size=1024")),
        "ppo-entropy0.01": ("PPO entropy 0.01", ("ppo.entropy_coef=0.01",)),
        "ppo-raw-obs": ("PPO raw observation", ("env.observation_encoder=none",)),
        "ppo-literal": ("PPO literal reward", ("env.highway.reward.normalize=false",)),
        "sac-base": ("SAC 60k frames", ("collector.total_frames=60000",)),  # ~5x PPO's cost per frame
    }
    ppo_base = ("ppo.init_log_std=-0.5",)  # the schema's spread, pinned: the recipe's highway default is the factor's
    return {
        name: MethodSpec("sac", (*base, *changes, f"run.label={label}")) if name.startswith("sac")
        else MethodSpec("ppo", (*base, *ppo_base, *changes, f"run.label={label}"))
        for name, (label, changes) in factors.items()
    }
HIGHWAY_JUDGING = ("highway_judge=batched", "batched_episodes=64", "highway_env_seeds=2")
"""How the highway studies judge: every policy on the batched env, 2 seeds per method on highway-env too."""


MUJOCO_TASKS = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5")
"""The MuJoCo tasks of the PPO benchmark against CleanRL's published 1M-step returns (its v4 tasks)."""


def gym_methods(tasks: Sequence[str], overrides: Sequence[str] = ()) -> dict[str, MethodSpec]:
    """PPO (``ppo-<task>``) and PPO+SRPO (``srpo-<task>``, the gym default lambda = 1 sigma_J) on each
    gymnasium task of ``tasks``, with the gym defaults (torchrl_srpo/training/configs/gym/) and
    ``overrides``; ``<task>`` is the id's name before its version, lower case.

    Each method keeps its recipe's label (``PPO``, ``PPO+SRPO (lambda=1 sigma_J)``) whatever its task:
    the evaluation names the task in each row (its ``condition``), so the report compares the two
    methods task by task.

    Examples:
        >>> methods = gym_methods(["Hopper-v5"], ["collector.total_frames=1000000"])
        >>> list(methods), methods["srpo-hopper"].overrides
        (['ppo-hopper', 'srpo-hopper'], ('env.gym.id=Hopper-v5', 'collector.total_frames=1000000'))
    """
    methods = {}
    for task in tasks:
        short = task.split("-")[0].lower()
        for name, recipe in (("ppo", "ppo"), ("srpo", "ppo_srpo")):
            methods[f"{name}-{short}"] = MethodSpec(recipe, (f"env.gym.id={task}", *overrides))
    return methods


def mujoco_methods() -> dict[str, MethodSpec]:
    """PPO and PPO+SRPO on each of :data:`MUJOCO_TASKS` at 1M frames (:func:`gym_methods`): CleanRL's
    MuJoCo PPO hyper-parameters, the gym defaults."""
    return gym_methods(MUJOCO_TASKS, ("collector.total_frames=1000000",))


STUDIES: dict[str, Study] = {
    "acc": Study(
        "Sec. VI-B (ACC, our simulator instead of CARLA): training curves (Fig. 5), returns at "
        "lead-noise variances 0/1/2/4 (Fig. 6) and in the three OOD environments (Table II)",
        env="acc",
        # 1,024 episodes per condition and run seed, the oracle on all of them: the standard error of a
        # run's mean return is then 0.15-0.43 of the spread over seeds (docs/studies.md)
        evaluation=("conditions=all", "episodes=1024", "oracle_episodes=1024"),
        # lambda = 10 sigma_J, the ACC default for a while, was picked on the 150k sensitivity grid's seeds;
        # the paper's lambda = 1 was kept as the default after the 300k grid, whose PPO+SRPO runs on seeds
        # 0-4 are this study's (same config and seeds; training is deterministic given the seed)
        chosen_on={"PPO+SRPO (lambda=10 sigma_J)": tuple(range(5)), "PPO+SRPO": tuple(range(5))},
    ),
    "highway": Study(
        "Sec. VI-A (highway-v0): training curves (Fig. 3), the Table I violation metrics on the "
        "nominal and the adversarial test env, and return and crash rate on four out-of-distribution "
        "test envs (denser traffic, 20 vehicles, three lanes, a stronger adversary)",
        env="highway",
        # trained on the batched highway-v0 with each recipe's highway defaults
        # (torchrl_srpo/training/configs/highway/), judged on the batched env too (step-exact with highway-env,
        # 64 episodes per policy and test env in about a second: docs/studies.md says why 64), and on
        # highway-env itself for the first 2 seeds of every method (20 episodes per env; highway-env steps one
        # scene at a time, about 1.3 s a nominal and 3.6 s an adversarial episode on one core), the report
        # setting the two judgements side by side; the paper's two test envs and the OOD ones (docs/highway.md)
        evaluation=HIGHWAY_JUDGING + ("highway_episodes=20", "highway_conditions=all"),
        # PPO+SRPO's highway default, lambda = 10 sigma_J, was made so by its 10-seed comparison with PPO in
        # highway_sensitivity (seeds 0-9, the same configs and seeds as this study's runs)
        chosen_on={"PPO+SRPO (lambda=10 sigma_J)": tuple(range(10))},
    ),
    "acc_sensitivity": Study(
        "SRPO's sensitivity on ACC: lambda at 0.1/1/10 in reward units and in sigma_J units, and the "
        "rank proxy (reward / return-to-go / advantage), against PPO (nominal task and the noise/OOD tests)",
        env="acc",
        methods=sensitivity_methods(),
        # at the ACC study's and the main job's budget (the recipes' 300k frames): a setting chosen at a
        # smaller budget did not carry over to it
        evaluation=("conditions=all",),
        seeds=tuple(range(5)),
        reference="ppo",  # every setting against PPO
        screening_seeds=tuple(range(5)),  # a screen: settings were picked on its first five seeds
    ),
    "highway_recipe": Study(
        "What makes PPO and SAC drive on highway-v0: the initial action spread, the frame budget, "
        "envs per batch and minibatch size, entropy, the observation encoder and the reward's "
        "normalisation, one at a time (trained and judged on the batched env, highway-env beside it on 2 seeds)",
        env="highway",
        methods=highway_recipe_methods(),
        evaluation=HIGHWAY_JUDGING + ("highway_episodes=30",),
        seeds=tuple(range(3)),
        reference="ppo-base",
        screening_seeds=tuple(range(3)),  # a screen: the highway recipes' defaults were picked on it
    ),
    "mujoco": Study(
        "Our PPO against CleanRL's published MuJoCo returns (ppo_continuous_action.py, 1M steps), and "
        "PPO+SRPO against it, on Hopper, HalfCheetah and Walker2d (gymnasium v5 tasks)",
        env="gym",
        methods=mujoco_methods(),
        # 64 fresh deterministic episodes per run (seed 10000 + the run seed), beside the training return
        # of the last iterations (CleanRL's metric); PPO+SRPO against PPO on each task
        evaluation=("episodes=64",),
        seeds=tuple(range(3)),  # CleanRL's seed count
        reference="srpo-hopper",  # its label, PPO+SRPO (lambda=1 sigma_J), is that of every task's srpo-<task>
    ),
    "highway_sensitivity": Study(
        "SRPO's sensitivity on highway-v0: the ACC sensitivity grid, trained on the batched env and "
        "judged on it, highway-env beside it on 2 seeds",
        env="highway",
        methods=sensitivity_methods(),
        evaluation=HIGHWAY_JUDGING + ("highway_episodes=10",),  # a screen; highway-env: 10 episodes x 2 seeds
        seeds=tuple(range(5)),
        reference="ppo",  # every setting against PPO
        screening_seeds=tuple(range(5)),  # a screen: settings were picked on its first five seeds
    ),
}


@dataclass
class RunPlan:
    """What to do for one (method, seed) of a study.

    Attributes:
        method: the method's name.
        seed: the seed.
        run_dir: where the run lives.
        action: ``"skip"`` (finished), ``"resume"`` (has a checkpoint) or ``"train"``.
        argv: the recipe's command line.
        overrides: the study's ``key=value`` overrides of this run (the method's, the study's
            and the command's); every resume of the run passes them again, so that e.g. a
            larger ``collector.total_frames`` reaches a run that was interrupted or finished.
        config: for an existing run, the config its resume trains with (checked); ``None``
            for a fresh run.
    """

    method: str
    seed: int
    run_dir: Path
    action: str
    argv: list[str] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    config: Any = None


def methods_without_srpo(study: Study, methods: Sequence[str], extra: Sequence[str] = ()) -> list[str]:
    """The methods of ``methods`` that train without SRPO, ``extra`` applied (e.g. ``ppo``, ``sac``,
    ``rarl``): :func:`plan_runs` gives them no ``srpo.*`` key of ``extra``, which their recipe refuses.

    Examples:
        >>> methods_without_srpo(STUDIES["acc"], ["srpo", "ppo", "rarl"])
        ['ppo', 'rarl']
        >>> methods_without_srpo(STUDIES["acc"], ["srpo", "ppo", "rarl"], ["srpo.enabled=true"])
        []
    """
    from torchrl_srpo.training.config import load_config

    found = []
    for method in methods:
        spec = study.methods[method]
        recipe = get_recipe(spec.recipe)
        overrides = [*spec.overrides, *study.overrides, *extra]
        if not load_config(recipe.schema, recipe.defaults_files(study.env), overrides, check_device=False).srpo.enabled:
            found.append(method)
    return found


def plan_runs(
    study: Study, root: Path, seeds: Sequence[int], methods: Sequence[str], extra: Sequence[str] = ()
) -> list[RunPlan]:
    """The runs of a study and whether each is to be trained, resumed or skipped.

    A run directory without a checkpoint holds nothing resumable (the run died before its
    first checkpoint): it is trained again (the recipe clears the leftovers). An existing
    run is checked against the study's overrides here, before any training starts: a change
    a resume may not make (:func:`~torchrl_srpo.training.experiment.resume_config`) is
    refused, naming the run and the keys; a finished run asked for more frames is resumed.

    Args:
        study: the study.
        root: the study's folder (``<root>/<study name>``).
        seeds: the seeds.
        methods: names in ``study.methods``.
        extra: ``key=value`` overrides for every method, after the study's own; its ``srpo.*``
            keys go only to the methods that train with SRPO (:func:`methods_without_srpo`).

    Raises:
        ConfigError: an existing run was trained with other values than the study asks for.
    """
    from torchrl_srpo.training.experiment import ResumeRefused, resume_config

    without_srpo = methods_without_srpo(study, methods, extra) if any(a.startswith("srpo.") for a in extra) else []
    plans = []
    for seed in seeds:  # seed-major: an interrupted grid holds every method for its first seeds
        for method in methods:
            run_dir = root / f"{method}-seed{seed}"
            given = [a for a in extra if not a.startswith("srpo.")] if method in without_srpo else list(extra)
            overrides = [*study.methods[method].overrides, *study.overrides, *given]
            action = run_action(run_dir)
            if action != "train":
                try:
                    _, cfg, _ = resume_config(run_dir, overrides)
                except ResumeRefused as err:  # other values than the study's runs have: new runs, elsewhere
                    raise ConfigError(f"{err} (for a study: pass another root= to train them as new runs)") from None
                action = run_action(run_dir, cfg.collector.total_frames)
            if action == "skip":
                plans.append(RunPlan(method, seed, run_dir, "skip", overrides=overrides, config=cfg))
            elif action == "resume":
                plans.append(RunPlan(method, seed, run_dir, "resume", resume_argv(run_dir, overrides), overrides, cfg))
            else:
                argv = [
                    f"env.name={study.env}",
                    f"seed={seed}",
                    f"run.root={root}",
                    f"run.name={run_dir.name}",
                    "run.progress=false",
                    *overrides,
                ]
                plans.append(RunPlan(method, seed, run_dir, "train", argv, overrides))
    return plans


def finished_runs(study: Study, root: Path) -> list[Path]:
    """Every finished run of ``study`` in ``root``: the ``<method>-seed<k>`` folders of its methods
    that hold a ``summary.json``, seed-major as :func:`plan_runs` orders them.

    The study evaluates all of them, not only those one invocation names, so that ``eval.csv``
    and the report always cover the whole folder: a later invocation with fewer seeds or
    methods adds to the results instead of replacing them.
    """
    found = []
    for path in root.glob("*-seed*/summary.json"):
        method, _, seed = path.parent.name.rpartition("-seed")
        if method in study.methods and seed.isdigit():
            found.append((int(seed), list(study.methods).index(method), path.parent))
    return [run_dir for *_, run_dir in sorted(found)]


def resume_argv(run_dir: Path, overrides: Sequence[str] = ()) -> list[str]:
    """The recipe's command line that continues the run in ``run_dir`` from its checkpoint.

    Examples:
        >>> resume_argv(Path("studies/acc/ppo-seed0"), ["collector.total_frames=60000"])
        ['resume=studies/acc/ppo-seed0', 'run.progress=false', 'collector.total_frames=60000']
    """
    return [f"resume={run_dir}", "run.progress=false", *overrides]
