"""Structured OmegaConf configs of the recipes, their loading from YAML + dot-list, and validation.

Each recipe has a dataclass config (the schema, with types and defaults), a YAML file of
defaults under ``torchrl_srpo/training/configs/`` and dot-list overrides from the command line::

    python recipes/ppo_srpo.py env.name=highway srpo.lam=0.5 seed=3
    python recipes/ppo_srpo.py print_config=true      # print the resolved config and exit

An unknown key, a value of the wrong type, a non-finite number (``inf``/``nan``, in any
float setting) or an impossible value stops the run before anything starts, with a
:class:`ConfigError` naming the key.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence, TypeVar

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
import torch

from torchrl_srpo.envs.acc.dynamics import ACCConfig
from torchrl_srpo.envs.gym import GymTaskConfig, check_gym_task, gym_episode_steps
from torchrl_srpo.envs.highway import frame_kernel
from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.modules.encoders import make_observation_encoder
from torchrl_srpo.modules.reference import MODES as REFERENCE_MODES
from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.modules.srpo import LAM_SCHEDULES, LAM_UNITS
from torchrl_srpo.transforms.rank_credit import CREDITS, PROXIES

__all__ = [
    "CollectorConfig",
    "ConfigError",
    "EnvConfig",
    "EvalConfig",
    "PPOConfig",
    "PPOTrainConfig",
    "RARLConfig",
    "RARLTrainConfig",
    "RunConfig",
    "SACConfig",
    "SACTrainConfig",
    "SRPOConfig",
    "parse_options",
    "TrainConfig",
    "load_config",
    "validate_config",
]

ENV_NAMES = ("acc", "highway", "gym")
LOGGERS = ("csv", "tensorboard", "none")
MAX_SEED = 2**31 - 1 - 20_000  # seeds are offset by up to 20,000 (evaluation) and must fit numpy's


class ConfigError(ValueError):
    """A configuration problem, naming the key (or file) at fault."""


@dataclass
class EnvConfig:
    """Which task to train on and how many copies to step at once.

    Attributes:
        name: ``"acc"`` (our batched ACC simulator), ``"highway"`` (highway-v0) or ``"gym"``
            (any registered gymnasium task with Box observation and action spaces, ``gym.id``).
        num_envs: ACC and batched highway: scenes of one batched env; highway with
            ``highway.backend=highway_env``: ``ParallelEnv`` workers (1 = no subprocess);
            gym: copies of the task in a ``SerialEnv`` (``gym.parallel=true``: a ``ParallelEnv``).
        observation_encoder: the encoder the networks apply to the observation
            (:mod:`torchrl_srpo.modules.encoders`): ``auto`` (``ego_relative`` on highway,
            ``running_norm`` on gym with the PPO recipes, ``none`` on ACC and with SAC), ``none``,
            ``ego_relative`` (highway's absolute Kinematics rows as ego-relative, unit-scale features) or ``running_norm``
            (running mean / variance normalisation clipped at 10, its statistics saved with the
            networks; the PPO recipes update them from each batch).
        acc: the ACC task parameters.
        highway: the highway task parameters.
        gym: the gymnasium task (``env.name=gym``).
    """

    name: str = "acc"
    num_envs: int = 64
    observation_encoder: str = "auto"
    acc: ACCConfig = field(default_factory=ACCConfig)
    highway: HighwayConfig = field(default_factory=HighwayConfig)
    gym: GymTaskConfig = field(default_factory=GymTaskConfig)


@dataclass
class CollectorConfig:
    """Data collection.

    Each iteration resets every env and collects ``rollout_steps`` steps from each, so a batch
    is ``[num_envs, rollout_steps]`` of trajectories that all start in it; a trajectory still
    running at the end is cut (SRPO leaves it unshaped).

    Attributes:
        total_frames: frames (env steps) to train for.
        rollout_steps: steps per env per iteration; ``None`` = one full episode (the ACC
            horizon, or highway's duration x policy frequency).
    """

    total_frames: int = 1_000_000
    rollout_steps: Optional[int] = None


LR_SCHEDULES = ("constant", "linear")
PPO_INITS = ("default", "orthogonal")
CRITIC_LOSSES = ("smooth_l1", "l2")
ACTION_DISTRIBUTIONS = ("tanh_normal", "clipped_normal")


@dataclass
class PPOConfig:
    """PPO hyper-parameters (clipped objective, GAE).

    Attributes:
        lr_schedule: ``constant``, or ``linear``: the learning rate falls from ``lr`` towards 0
            over the run's iterations, ``lr (1 - i / iterations)`` at iteration ``i`` (CleanRL's
            annealing). It is computed from the iteration count, so a resumed run follows it.
        reward_scaling: divide the reward the loss sees by a running standard deviation of the
            discounted return, clipped at ``reward_clip`` (CleanRL's and SB3's MuJoCo reward
            normalisation; :class:`~torchrl_srpo.transforms.RunningReturnScaling`). The env's
            reward, the logged returns and SRPO's score are left in the task's units.
        reward_clip: bound of the scaled reward.
        init: ``default`` (PyTorch's layer init, the actor's output layer scaled by 0.01) or
            ``orthogonal`` (CleanRL's: orthogonal weights of gain sqrt(2), the actor's output
            layer 0.01 and the critic's 1, zero biases).
        adam_eps: Adam's epsilon (CleanRL's PPO: 1e-5; PyTorch's default 1e-8).
        critic_loss: the critic's distance, ``smooth_l1`` (torchrl's default) or ``l2``; it is
            weighted by ``critic_coef`` (CleanRL's ``vf_coef * 0.5 * MSE`` is ``l2`` at 0.25).
        clip_value: clip the value update to ``clip_epsilon`` around the collecting critic's
            value, as the policy ratio is (CleanRL's ``clip_vloss``).
        action_distribution: ``tanh_normal`` (the Gaussian squashed into the action bounds) or
            ``clipped_normal`` (an unbounded Gaussian whose sample the env clips into its bounds,
            CleanRL's; gymnasium tasks only).
    """

    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    lr: float = 3e-4
    epochs: int = 10
    minibatch_size: int = 256
    entropy_coef: float = 1e-3
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    init_log_std: float = -0.5
    lr_schedule: str = "constant"
    reward_scaling: bool = False
    reward_clip: float = 10.0
    init: str = "default"
    adam_eps: float = 1e-8
    critic_loss: str = "smooth_l1"
    clip_value: bool = False
    action_distribution: str = "tanh_normal"


@dataclass
class SACConfig:
    """SAC hyper-parameters (torchrl's ``SACLoss`` v2: twin Q critics, learned temperature).

    Every iteration collects ``env.num_envs x rollout_steps`` frames (all written to the replay
    buffer at once, shaped there when SRPO is on), then takes ``round(utd_ratio x frames)``
    gradient steps. With a batched env the frames arrive many at a time, so the update-to-data
    ratio is counted in gradient steps per frame rather than one step per env step.

    Attributes:
        gamma: discount factor.
        lr: Adam learning rate of the actor, the critics and the temperature.
        batch_size: transitions per gradient step.
        buffer_size: replay buffer capacity (transitions).
        utd_ratio: gradient steps per collected frame. The default, 1/8 with batches of 1024,
            samples every transition ~128 times on average (SAC's usual one step of 256 per
            env step: 256) with an eighth of the gradient steps, whose CPU cost is mostly
            fixed overhead.
        warmup_frames: frames collected, by the initial stochastic policy, before the first
            gradient step (not uniform random actions, so SRPO's first ``J_ref`` is that of
            ``pi_0``, as Algorithm 1 prescribes).
        tau: soft-update coefficient of the target critics.
        alpha_init: initial entropy temperature.
        max_grad_norm: gradient-norm clip of each step (``None``: no clip).
        hidden_sizes: hidden layers of the actor and of each critic.
    """

    gamma: float = 0.99
    lr: float = 1e-3
    batch_size: int = 1024
    buffer_size: int = 200_000
    utd_ratio: float = 0.125
    warmup_frames: int = 3_200
    tau: float = 0.01
    alpha_init: float = 0.2
    max_grad_norm: Optional[float] = 10.0
    hidden_sizes: list[int] = field(default_factory=lambda: [128, 128])


@dataclass
class SRPOConfig:
    """The SRPO shaping (paper Sec. IV) and its reference policy.

    Attributes:
        enabled: shape the reward with SRPO (``False``: the plain baseline).
        lam: the reflection coefficient ``lambda >= 0``.
        lam_schedule: ``constant`` (the paper's), or ``linear`` / ``cosine``: ``lambda`` decays from
            its value to 0 at the end of ``collector.total_frames`` (speed early, no shaping late).
        lam_units: ``reward`` (the paper's: ``lambda`` in reward units) or ``sigma`` (in units of
            the reference's return dispersion ``sigma_J``: scale-free).
        g_max: clip of the self-reflection score.
        eps: epsilon of Eq. 4.
        proxy: rank proxy: ``reward``, ``return_to_go`` or ``advantage``.
        power: exponent ``p`` of ``rho(k) = k**p``.
        credit: ``rank`` or ``uniform`` (trajectory-level shaping ablation).
        max_shaping: optional clip of ``lambda g w``, in reward units.
        max_shaping_advantage_multiple: optional clip of ``lambda g w`` to this multiple ``c`` of
            the running mean advantage magnitude ``|A|`` (the paper's practical note iii; the
            running per-step reward scale where no advantage is computed, e.g. SAC). See
            :class:`~torchrl_srpo.RankCreditAssignment`.
        advantage_scale_beta: EMA coefficient of that running magnitude, in ``[0, 1)``.
        reference_mode: ``hard`` (copy every ``update_interval``) or ``ema``.
        update_interval: ``K``.
        beta: EMA coefficient of the reference parameters.
        sigma_beta: EMA coefficient of ``sigma_J``.
        probe_episodes: off-policy recipes (``sac_srpo``): 0 (default) shapes each trajectory
            with its own score when it is written to the replay buffer; ``> 0`` scores the
            policy instead by this many on-policy probe episodes every ``probe_interval``
            iterations (and once before training, for ``pi_0``'s ``J_ref``), and shapes
            replayed data with the latest probe's score when it is sampled (the paper's
            note ii; see :class:`~torchrl_srpo.ProbeScoreShaping`). Probe frames count in
            ``collector.total_frames`` and in the logged ``frames``.
        probe_interval: iterations between probes; ``null`` = ``update_interval``, so that
            each probe of the current policy is what the next reference copy's ``J_ref``
            comes from.
    """

    enabled: bool = True
    lam: float = 1.0
    lam_units: str = "reward"
    lam_schedule: str = "constant"
    g_max: float = 2.0
    eps: float = 1e-8
    proxy: str = "reward"
    power: float = 1.0
    credit: str = "rank"
    max_shaping: Optional[float] = None
    max_shaping_advantage_multiple: Optional[float] = None
    advantage_scale_beta: float = 0.9
    reference_mode: str = "hard"
    update_interval: int = ReferencePolicy.DEFAULT_UPDATE_INTERVAL
    beta: float = ReferencePolicy.DEFAULT_BETA
    sigma_beta: float = ReferencePolicy.DEFAULT_SIGMA_BETA
    probe_episodes: int = 0
    probe_interval: Optional[int] = None

    def build(self, actor: Any, gamma: float, *, critic: Any = None, gae_lambda: float = 0.95,
              lam_horizon_frames: int | None = None, **options: Any) -> Any:
        """The :class:`~torchrl_srpo.SRPO` object of these settings, for ``actor`` and discount ``gamma``.

        Args:
            actor: the online policy.
            gamma: the discount of the returns (the loss's).
            critic: the state-value network; ``proxy=advantage`` ranks steps by its GAE
                (``gae_lambda``) of the environment's reward, and needs it.
            gae_lambda: the lambda of that GAE.
            lam_horizon_frames: the frames SRPO shapes over the run (the budget), over which a
                decaying ``lam_schedule`` reaches 0.
            **options: further :class:`~torchrl_srpo.SRPO` arguments (e.g. ``min_shaping_ratio``).

        Raises:
            ConfigError: ``proxy=advantage`` without a critic.

        Examples:
            >>> import torch
            >>> from tensordict.nn import TensorDictModule
            >>> actor = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
            >>> SRPOConfig(lam=10.0, lam_units="sigma").build(actor, gamma=0.99).lam
            10.0
        """
        from torchrl.objectives.value import GAE

        from torchrl_srpo.modules.srpo import SRPO

        if self.lam_schedule != "constant" and lam_horizon_frames is None:
            raise ConfigError(f"srpo.lam_schedule={self.lam_schedule} decays lambda over the budget: "
                              "SRPOConfig.build needs lam_horizon_frames")
        advantage_estimator = None
        if self.proxy == "advantage":
            if critic is None:
                raise ConfigError("srpo.proxy=advantage ranks steps by an advantage: SRPOConfig.build needs the critic")
            advantage_estimator = GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic)
        return SRPO(
            actor, gamma, lam=self.lam, lam_units=self.lam_units, g_max=self.g_max, eps=self.eps,
            credit=self.credit, proxy=self.proxy, power=self.power, reference_mode=self.reference_mode,
            update_interval=self.update_interval, beta=self.beta, sigma_beta=self.sigma_beta,
            max_shaping=self.max_shaping, max_shaping_advantage_multiple=self.max_shaping_advantage_multiple,
            advantage_scale_beta=self.advantage_scale_beta, advantage_estimator=advantage_estimator,
            lam_schedule=self.lam_schedule, lam_horizon_frames=lam_horizon_frames, **options,
        )


@dataclass
class EvalConfig:
    """Evaluation at the end of training (and by ``recipes/evaluate.py``).

    Attributes:
        episodes: evaluation episodes per condition (ACC: per test condition; highway: highway-env
            episodes per test env, nominal and adversarial; the task's defaults ask for 4).
        oracle_episodes: how many of the ACC evaluation episodes (the first ones) the oracle is
            solved on, for the normalised score (0: skip the oracle; the default, ``episodes``:
            all of them, so the score, the return and the collisions describe the same episodes).
        oracle_iterations: gradient steps of the oracle's action-sequence optimisation.
        curve_interval: frames between the evaluations of the learning curve (``eval_curve.csv``:
            the deterministic policy on fixed scenarios, also before training); 0: no curve.
        curve_conditions: its test conditions (ACC: ``nominal`` and the paper's; highway:
            ``nominal``, ``adversarial``), scored on the batched simulators.
        curve_episodes: its episodes per condition (one fixed draw, shared by every run of a task).
    """

    episodes: int = 64
    oracle_episodes: int = 64
    oracle_iterations: int = 200
    curve_interval: int = 25_000
    curve_conditions: list[str] = field(default_factory=lambda: ["nominal"])
    curve_episodes: int = 64


@dataclass
class RunConfig:
    """Where outputs go, how often to checkpoint, logging.

    Attributes:
        root: parent folder of run directories.
        name: run directory name; ``None`` = ``<recipe>-<env>-seed<seed>-<timestamp>``.
        checkpoint_interval: iterations between checkpoints (the last iteration always saves).
        logger: ``csv`` (torchrl's CSVLogger), ``tensorboard`` or ``none`` (``metrics.csv``
            is always written).
        progress: show a tqdm progress bar.
        label: the name the run's method is reported under by evaluation and studies
            (``None``: derived from the config, e.g. ``"PPO+SRPO"``).
    """

    root: str = "runs"
    name: Optional[str] = None
    checkpoint_interval: int = 10
    logger: str = "csv"
    progress: bool = True
    label: Optional[str] = None


@dataclass
class TrainConfig:
    """What every recipe's config has: the run, the task, collection, SRPO, evaluation.

    Attributes:
        recipe: the recipe's name (``ppo_srpo``, ``ppo``, ``sac_srpo``, ``sac``, ``rarl``).
        seed: seed of torch, the envs and the evaluation scenarios.
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``mps``.
        num_threads: torch intra-op threads (``torch.set_num_threads``); ``null`` keeps torch's
            default. The networks are tiny: on a shared CPU extra threads mostly wait for a
            core, so the default is 1 (docs/benchmarks.md, "The second core").
        compile: PPO recipes (``ppo_srpo``, ``ppo``, ``rarl``): ``torch.compile`` the loss's
            forward and backward (:func:`~torchrl_srpo.training.builders.maybe_compile`). The
            first gradient step then compiles (tens of seconds, counted in the run's wall time),
            which does not pay off in the main job (docs/benchmarks.md). SAC recipes reject it:
            ``SACLoss`` recompiles for many steps and a compiled step is no faster.
        resume: a run directory to continue from its last checkpoint.
        print_config: print the resolved config and exit.
    """

    recipe: str = "ppo_srpo"
    seed: int = 0
    device: str = "cpu"
    num_threads: Optional[int] = 1
    compile: bool = False
    resume: Optional[str] = None
    print_config: bool = False
    env: EnvConfig = field(default_factory=EnvConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    srpo: SRPOConfig = field(default_factory=SRPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    run: RunConfig = field(default_factory=RunConfig)


@dataclass
class PPOTrainConfig(TrainConfig):
    """Config of :mod:`torchrl_srpo.recipes.ppo_srpo` (recipes ``ppo_srpo`` and ``ppo``)."""

    ppo: PPOConfig = field(default_factory=PPOConfig)


@dataclass
class SACTrainConfig(TrainConfig):
    """Config of :mod:`torchrl_srpo.recipes.sac_srpo` (recipes ``sac_srpo`` and ``sac``)."""

    recipe: str = "sac_srpo"
    sac: SACConfig = field(default_factory=SACConfig)


@dataclass
class RARLConfig:
    """The adversary of RARL (Pinto et al. 2017), trained by PPO on ``-reward``.

    The players take turns: ``protagonist_iterations`` PPO iterations of the protagonist (the
    adversary acts but is frozen), then ``adversary_iterations`` of the adversary (the
    protagonist frozen). Both players act in every collected batch; each batch updates one.

    Attributes:
        disturbance_scale: bound of the adversary's disturbance (ACC: m/s^2 added to the lead's
            acceleration; highway: added to the ego action, generic mode).
        protagonist_iterations: PPO iterations of the protagonist per turn.
        adversary_iterations: PPO iterations of the adversary per turn.
        adversary_init_log_std: initial log standard deviation of the adversary's Gaussian.
        eval_episodes: episodes of the final evaluation with and without the adversary.
    """

    disturbance_scale: float = 1.0
    protagonist_iterations: int = 1
    adversary_iterations: int = 1
    adversary_init_log_std: float = -0.5
    eval_episodes: int = 64


@dataclass
class RARLTrainConfig(TrainConfig):
    """Config of :mod:`torchrl_srpo.recipes.rarl` (SRPO off by default: RARL is a baseline)."""

    recipe: str = "rarl"
    ppo: PPOConfig = field(default_factory=PPOConfig)
    rarl: RARLConfig = field(default_factory=RARLConfig)
    srpo: SRPOConfig = field(default_factory=lambda: SRPOConfig(enabled=False))


T = TypeVar("T")


HIGHWAY_CURVE_CONDITIONS = {"nominal": False, "adversarial": True}
"""The highway test conditions of the learning curve: name -> adversarial."""


def curve_conditions(env_name: str) -> list[str]:
    """The condition names ``eval.curve_conditions`` may hold for task ``env_name``."""
    if env_name == "acc":
        from torchrl_srpo.eval.acc import ACC_CONDITIONS

        return ["nominal", *ACC_CONDITIONS]
    if env_name == "gym":
        return ["nominal"]
    return list(HIGHWAY_CURVE_CONDITIONS)


def _check(condition: bool, key: str, value: Any, requirement: str) -> None:
    if not condition:
        raise ConfigError(f"config key '{key}' = {value!r}: {requirement}")


def _float_settings(node: Any, prefix: str = "") -> Iterator[tuple[str, float]]:
    """Every float in a config tree (mappings, lists, dataclasses), with its dotted key."""
    if isinstance(node, DictConfig) or (dataclasses.is_dataclass(node) and not isinstance(node, type)):
        node = OmegaConf.to_container(OmegaConf.structured(node) if dataclasses.is_dataclass(node) else node,
                                      resolve=True, throw_on_missing=False)
    if isinstance(node, Mapping):
        for key, value in node.items():
            yield from _float_settings(value, f"{prefix}{key}.")
    elif isinstance(node, (list, tuple)):
        for index, value in enumerate(node):
            yield from _float_settings(value, f"{prefix[:-1]}[{index}].")
    elif isinstance(node, float):
        yield prefix[:-1], node


def check_finite(cfg: Any) -> None:
    """Refuses ``inf`` and ``nan`` in every float setting of a config, nested ones included.

    One rule for all the config dataclasses (recipes, envs, studies): no setting of this project
    means anything as a non-finite number (``null`` is how an optional one is switched off).

    Raises:
        ConfigError: naming the first non-finite setting's dotted key and value.

    Examples:
        >>> check_finite(load_config(PPOTrainConfig))
        >>> check_finite({"ppo": {"lr": float("inf")}})
        Traceback (most recent call last):
        ...
        torchrl_srpo.training.config.ConfigError: config key 'ppo.lr' = inf: must be a finite number (not inf or nan)
    """
    for key, value in _float_settings(cfg):
        _check(math.isfinite(value), key, value, "must be a finite number (not inf or nan)")


def _check_device(device: str) -> None:
    _check(device == "cpu" or device == "cuda" or device.startswith("cuda:") or device == "mps", "device", device,
           "must be 'cpu', 'cuda', 'cuda:N' or 'mps'")
    if device.startswith("cuda"):
        _check(torch.cuda.is_available(), "device", device, "CUDA is not available on this machine "
               "(torch.cuda.is_available() is False): use device=cpu")
        if ":" in device:
            index = device.split(":", 1)[1]
            _check(index.isdigit() and int(index) < torch.cuda.device_count(), "device", device,
                   f"this machine has {torch.cuda.device_count()} CUDA device(s): cuda:0 .. cuda:N-1")
    if device == "mps":
        _check(torch.backends.mps.is_available(), "device", device, "MPS is not available on this machine")


def _check_dataclass(node: Any, key: str) -> None:
    """Builds a config node's dataclass, so its own checks (``validate``, ``__post_init__``) run."""
    try:
        obj = OmegaConf.to_object(node) if isinstance(node, DictConfig) else node
        if hasattr(obj, "validate"):
            obj.validate()
    except (ValueError, TypeError) as err:
        found = re.match(r"^([A-Za-z]+Config)\.(\w+) ", str(err))  # e.g. "HighwayRewardConfig.min_speed must ..."
        where = f"{_nested_path(node, found.group(1))}.{found.group(2)}" if found else ""
        raise ConfigError(f"config key '{key}{where}': {err}") from None


def _nested_path(node: Any, class_name: str) -> str:
    """Where, below the config ``node``, the node of the dataclass ``class_name`` sits
    (``".reward"``; ``""``: ``node`` itself or not found)."""
    if not isinstance(node, DictConfig) or OmegaConf.get_type(node).__name__ == class_name:
        return ""
    for name in node:
        child = node._get_node(name)
        if isinstance(child, DictConfig):
            if OmegaConf.get_type(child).__name__ == class_name:
                return f".{name}"
            below = _nested_path(child, class_name)
            if below:
                return f".{name}{below}"
    return ""


def _check_gym(c: Any) -> None:
    """``env.gym``: a registered gymnasium task the recipes can train (made once, cached), and its horizon."""
    gym = c.env.gym
    _check(bool(str(gym.id).strip()), "env.gym.id", gym.id, "must name a registered gymnasium task, e.g. Hopper-v5")
    try:
        check_gym_task(str(gym.id))
    except ValueError as err:
        raise ConfigError(f"config key 'env.gym.id' = {gym.id!r}: {err}") from None
    if gym.max_episode_steps is not None:
        _check(gym.max_episode_steps >= 1, "env.gym.max_episode_steps", gym.max_episode_steps, "must be >= 1 or null")
    try:
        gym_episode_steps(to_dataclass(gym))
    except ValueError as err:
        raise ConfigError(f"config key 'env.gym.max_episode_steps': {err}") from None
    _check("rarl" not in c, "env.name", c.env.name,
           "RARL's adversary perturbs ACC's lead vehicle or highway's ego action: train rarl on env.name=acc or highway")


def _check_run_path(root: str, name: str | None) -> None:
    """``run.root`` is a folder (or not there yet) and ``run.name`` a folder inside it."""
    root_path = Path(root)
    _check(bool(str(root).strip()), "run.root", root, "must name a folder")
    parent = next((p for p in (root_path, *root_path.parents) if p.exists()), None)
    _check(parent is None or parent.is_dir(), "run.root", root,
           f"'{parent}' is a file, not a folder: pass another run.root=")
    if name is not None:
        _check(bool(str(name).strip()) and not Path(name).is_absolute(), "run.name", name,
               "must be a folder name inside run.root")
        inside = Path(os.path.normpath(root_path / name))
        _check(inside != Path(os.path.normpath(root_path)) and os.path.normpath(root_path) in
               (os.path.normpath(p) for p in inside.parents), "run.name", name,
               f"must stay inside run.root ('{root}'): no '..'")


def validate_config(cfg: Any, check_device: bool = True) -> None:
    """Checks values that are well typed but impossible, naming the key at fault.

    Args:
        cfg: a recipe config.
        check_device: also check that ``device`` exists on this machine (off when a saved
            config is only read, e.g. to evaluate a GPU-trained run on a CPU).

    Raises:
        ConfigError: for the first invalid value found (non-finite numbers first, anywhere).
    """
    c = cfg
    check_finite(c)
    _check(0 <= c.seed <= MAX_SEED, "seed", c.seed, f"must be in [0, {MAX_SEED}]")
    _check(c.env.name in ENV_NAMES, "env.name", c.env.name, f"must be one of {ENV_NAMES}")
    _check(c.env.num_envs >= 1, "env.num_envs", c.env.num_envs, "must be >= 1")
    if c.env.name == "gym":
        _check_gym(c)
    try:  # the networks' encoder is built (cheaply) by the function that checks its key
        make_observation_encoder(c.env)
    except ValueError as err:
        raise ConfigError(f"config key {err}") from None
    if "sac" in c:  # ("auto" is "none" there: builders.make_encoder)
        _check(c.env.observation_encoder != "running_norm", "env.observation_encoder", c.env.observation_encoder,
               "running_norm is for the PPO recipes (SAC's target critics would keep stale statistics): "
               "pass env.observation_encoder=none")
    _check(c.collector.total_frames > 0, "collector.total_frames", c.collector.total_frames, "must be > 0")
    if c.collector.rollout_steps is not None:
        _check(c.collector.rollout_steps >= 1, "collector.rollout_steps", c.collector.rollout_steps, "must be >= 1")
    if check_device:
        _check_device(c.device)
    _check_dataclass(c.env.acc, "env.acc")
    _check_dataclass(c.env.highway, "env.highway")
    if "ppo" in c:
        p = c.ppo
        _check(0 < p.gamma <= 1, "ppo.gamma", p.gamma, "must be in (0, 1]")
        _check(0 <= p.gae_lambda <= 1, "ppo.gae_lambda", p.gae_lambda, "must be in [0, 1]")
        _check(p.clip_epsilon > 0, "ppo.clip_epsilon", p.clip_epsilon, "must be > 0")
        _check(p.lr > 0, "ppo.lr", p.lr, "must be > 0")
        _check(p.epochs >= 1, "ppo.epochs", p.epochs, "must be >= 1")
        _check(p.minibatch_size >= 1, "ppo.minibatch_size", p.minibatch_size, "must be >= 1")
        _check(p.entropy_coef >= 0, "ppo.entropy_coef", p.entropy_coef, "must be >= 0")
        _check(p.critic_coef > 0, "ppo.critic_coef", p.critic_coef,
               "must be > 0 (the weight of the critic's loss: every PPO recipe trains a critic)")
        _check(p.max_grad_norm > 0, "ppo.max_grad_norm", p.max_grad_norm, "must be > 0")
        _check(p.lr_schedule in LR_SCHEDULES, "ppo.lr_schedule", p.lr_schedule, f"must be one of {LR_SCHEDULES}")
        _check(p.reward_clip > 0, "ppo.reward_clip", p.reward_clip, "must be > 0")
        _check(p.init in PPO_INITS, "ppo.init", p.init, f"must be one of {PPO_INITS}")
        _check(p.adam_eps > 0, "ppo.adam_eps", p.adam_eps, "must be > 0")
        _check(p.critic_loss in CRITIC_LOSSES, "ppo.critic_loss", p.critic_loss, f"must be one of {CRITIC_LOSSES}")
        _check(p.action_distribution in ACTION_DISTRIBUTIONS, "ppo.action_distribution", p.action_distribution,
               f"must be one of {ACTION_DISTRIBUTIONS}")
        if p.action_distribution == "clipped_normal":
            _check(c.env.name == "gym", "ppo.action_distribution", p.action_distribution,
                   "needs env.name=gym (the gym envs clip the action into its bounds; the ACC and highway "
                   "envs take bounded actions: use tanh_normal)")
        if p.reward_scaling:
            _check(c.srpo.max_shaping_advantage_multiple is None, "srpo.max_shaping_advantage_multiple",
                   c.srpo.max_shaping_advantage_multiple,
                   "must be null with ppo.reward_scaling=true (the advantage is in scaled units, SRPO's "
                   "shaping in the task's)")
        if c.recipe == "rarl":
            _check(p.lr_schedule == "constant", "ppo.lr_schedule", p.lr_schedule, "recipe rarl trains at a constant rate")
            _check(not p.reward_scaling, "ppo.reward_scaling", p.reward_scaling, "recipe rarl does not scale rewards")
        _check(len(p.hidden_sizes) >= 1 and all(h >= 1 for h in p.hidden_sizes), "ppo.hidden_sizes",
               list(p.hidden_sizes), "must be a non-empty list of positive sizes")
    if c.get("num_threads") is not None:
        _check(c.num_threads >= 1, "num_threads", c.num_threads, "must be >= 1 or null (torch's default)")
    if "sac" in c:
        _check(c.srpo.proxy != "advantage", "srpo.proxy", c.srpo.proxy,
               "ranks by an advantage, which SAC does not estimate: use reward or return_to_go")
        _check(not c.get("compile", False), "compile", c.get("compile"),
               "is for the PPO recipes: compiling SACLoss does not pay off (benchmarks/bench_updates.py)")
        s = c.sac
        _check(0 < s.gamma <= 1, "sac.gamma", s.gamma, "must be in (0, 1]")
        _check(s.lr > 0, "sac.lr", s.lr, "must be > 0")
        _check(s.batch_size >= 1, "sac.batch_size", s.batch_size, "must be >= 1")
        _check(s.buffer_size >= s.batch_size, "sac.buffer_size", s.buffer_size, "must be >= sac.batch_size")
        _check(s.utd_ratio > 0, "sac.utd_ratio", s.utd_ratio, "must be > 0 (gradient steps per frame)")
        _check(s.warmup_frames >= 0, "sac.warmup_frames", s.warmup_frames, "must be >= 0")
        _check(s.warmup_frames <= s.buffer_size, "sac.warmup_frames", s.warmup_frames, "must be <= sac.buffer_size")
        _check(0 < s.tau <= 1, "sac.tau", s.tau, "must be in (0, 1]")
        _check(s.alpha_init > 0, "sac.alpha_init", s.alpha_init, "must be > 0")
        if s.max_grad_norm is not None:
            _check(s.max_grad_norm > 0, "sac.max_grad_norm", s.max_grad_norm, "must be > 0 or null")
        _check(len(s.hidden_sizes) >= 1 and all(h >= 1 for h in s.hidden_sizes), "sac.hidden_sizes",
               list(s.hidden_sizes), "must be a non-empty list of positive sizes")
    if "rarl" in c:
        r = c.rarl
        _check(r.disturbance_scale > 0, "rarl.disturbance_scale", r.disturbance_scale, "must be > 0")
        _check(r.protagonist_iterations >= 1, "rarl.protagonist_iterations", r.protagonist_iterations, "must be >= 1")
        _check(r.adversary_iterations >= 1, "rarl.adversary_iterations", r.adversary_iterations, "must be >= 1")
        _check(r.eval_episodes >= 1, "rarl.eval_episodes", r.eval_episodes, "must be >= 1")
    s = c.srpo
    _check(s.lam >= 0, "srpo.lam", s.lam, "must be >= 0 (lambda)")
    _check(s.lam_units in LAM_UNITS, "srpo.lam_units", s.lam_units, f"must be one of {LAM_UNITS}")
    _check(s.lam_schedule in LAM_SCHEDULES, "srpo.lam_schedule", s.lam_schedule, f"must be one of {LAM_SCHEDULES}")
    _check(s.g_max > 0, "srpo.g_max", s.g_max, "must be > 0")
    _check(s.eps > 0, "srpo.eps", s.eps, "must be > 0")
    _check(s.proxy in PROXIES, "srpo.proxy", s.proxy, f"must be one of {PROXIES}")
    _check(s.power > 0, "srpo.power", s.power, "must be > 0")
    _check(s.credit in CREDITS, "srpo.credit", s.credit, f"must be one of {CREDITS}")
    if s.max_shaping is not None:
        _check(s.max_shaping > 0, "srpo.max_shaping", s.max_shaping, "must be > 0 or null")
    if s.max_shaping_advantage_multiple is not None:
        _check(s.max_shaping_advantage_multiple > 0, "srpo.max_shaping_advantage_multiple",
               s.max_shaping_advantage_multiple, "must be > 0 (a multiple of the running |A|) or null")
    _check(0 <= s.advantage_scale_beta < 1, "srpo.advantage_scale_beta", s.advantage_scale_beta, "must be in [0, 1)")
    _check(s.reference_mode in REFERENCE_MODES, "srpo.reference_mode", s.reference_mode,
           f"must be one of {REFERENCE_MODES}")
    _check(s.update_interval >= 1, "srpo.update_interval", s.update_interval, "must be >= 1")
    _check(0 < s.beta < 1, "srpo.beta", s.beta, "must be in (0, 1)")
    _check(0 <= s.sigma_beta < 1, "srpo.sigma_beta", s.sigma_beta, "must be in [0, 1)")
    _check(s.probe_episodes >= 0, "srpo.probe_episodes", s.probe_episodes, "must be >= 0 (0: no probes)")
    if s.probe_interval is not None:
        _check(s.probe_interval >= 1, "srpo.probe_interval", s.probe_interval, "must be >= 1 or null")
    if s.enabled and s.probe_episodes > 0:
        _check("sac" in c, "srpo.probe_episodes", s.probe_episodes,
               "probe scoring is an option of the off-policy recipe (sac_srpo); on-policy batches score themselves")
        _check(s.proxy != "advantage", "srpo.proxy", s.proxy,
               "cannot be 'advantage' with srpo.probe_episodes > 0 (no advantage when replay data is written)")
        _check(s.max_shaping_advantage_multiple is None, "srpo.max_shaping_advantage_multiple",
               s.max_shaping_advantage_multiple, "is not supported with srpo.probe_episodes > 0 (use srpo.max_shaping)")
    _check(c.eval.episodes >= 1, "eval.episodes", c.eval.episodes, "must be >= 1")
    _check(c.eval.oracle_episodes >= 0, "eval.oracle_episodes", c.eval.oracle_episodes, "must be >= 0")
    _check(c.eval.curve_interval >= 0, "eval.curve_interval", c.eval.curve_interval, "must be >= 0 (0: no curve)")
    _check(c.eval.curve_episodes >= 1, "eval.curve_episodes", c.eval.curve_episodes, "must be >= 1")
    known = curve_conditions(c.env.name)
    unknown = [name for name in c.eval.curve_conditions if name not in known]
    _check(not unknown and len(c.eval.curve_conditions) >= 1, "eval.curve_conditions", list(c.eval.curve_conditions),
           f"must be a non-empty list of {c.env.name} conditions: {known}")
    _check(c.eval.oracle_iterations >= 0, "eval.oracle_iterations", c.eval.oracle_iterations, "must be >= 0")
    if c.eval.oracle_episodes > 0:
        _check(c.eval.oracle_iterations >= 1, "eval.oracle_iterations", c.eval.oracle_iterations,
               "must be >= 1 (Adam steps of the oracle; eval.oracle_episodes=0 skips the oracle)")
    _check_run_path(c.run.root, c.run.name)
    try:
        frame_kernel.check_environment()
    except ValueError as err:
        raise ConfigError(str(err)) from None
    _check(c.run.checkpoint_interval >= 1, "run.checkpoint_interval", c.run.checkpoint_interval, "must be >= 1")
    _check(c.run.logger in LOGGERS, "run.logger", c.run.logger, f"must be one of {LOGGERS}")
    if c.run.logger == "tensorboard":
        _check(importlib.util.find_spec("tensorboard") is not None, "run.logger", c.run.logger,
               "needs the tensorboard package (pip install 'torchrl-srpo[tensorboard]')")


REMOVED_KEYS = ("ppo.anneal_lr", "srpo.eval_episodes")
"""Keys that did nothing and were removed: dropped from files written before (``config.yaml`` of
older runs), refused on the command line."""


def without_removed_keys(node: DictConfig) -> DictConfig:
    for key in REMOVED_KEYS:
        parent, _, leaf = key.rpartition(".")
        section = OmegaConf.select(node, parent) if parent else node
        if isinstance(section, DictConfig) and leaf in section:
            section.pop(leaf)
    return node


def _format_omegaconf_error(err: OmegaConfBaseException, source: str, cfg: Any = None) -> ConfigError:
    key = getattr(err, "full_key", None) or getattr(err, "key", None)
    message = str(err).split("\n")[0]
    where = f"config key '{key}'" if key else "config"
    if key and "is not a ListConfig" in message:  # a scalar given to a list key: say what to write
        value = getattr(err, "value", None)
        current = OmegaConf.select(cfg, str(key), default=None) if cfg is not None else None
        length = len(current) if isinstance(current, ListConfig) and len(current) else 1
        example = ",".join([str(value)] * length) if value not in (None, "") else "..."
        message = f"{value} is not a list; write a list, e.g. {key}=[{example}] (no spaces)"
    return ConfigError(f"{where} ({source}): {message}")


def load_config(
    schema: type[T],
    defaults_file: str | Path | Sequence[str | Path] | None = None,
    overrides: Sequence[str] = (),
    check_device: bool = True,
) -> T:
    """Builds a recipe config: schema defaults <- YAML defaults <- dot-list overrides.

    Args:
        schema: the recipe's config dataclass (e.g. :class:`PPOTrainConfig`).
        defaults_file: YAML file of the recipe's defaults, or several, each overriding the ones before.
        overrides: ``key=value`` strings, e.g. ``["srpo.lam=0.5", "seed=3"]``.
        check_device: check that ``device`` exists on this machine (see :func:`validate_config`).

    Returns:
        The merged config, as a typed OmegaConf ``DictConfig`` backed by ``schema``.

    Raises:
        ConfigError: unreadable file, malformed override, unknown key, wrong type or an
            impossible value; the message names the file or the key.

    Examples:
        >>> cfg = load_config(PPOTrainConfig, overrides=["srpo.lam=0.5", "seed=3"])
        >>> cfg.srpo.lam, cfg.seed
        (0.5, 3)
    """
    cfg = OmegaConf.structured(schema)
    OmegaConf.set_struct(cfg, True)
    if defaults_file is None:
        files = []
    elif isinstance(defaults_file, (str, Path)):
        files = [defaults_file]
    else:
        files = list(defaults_file)
    for path in map(Path, files):
        if not path.is_file():
            raise ConfigError(f"config file '{path}' does not exist")
        try:
            cfg = OmegaConf.merge(cfg, without_removed_keys(OmegaConf.load(path)))
        except OmegaConfBaseException as err:
            raise _format_omegaconf_error(err, f"in {path}", cfg) from None
        except Exception as err:  # YAML syntax errors
            raise ConfigError(f"config file '{path}' cannot be parsed: {err}") from None
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise ConfigError(f"override {item!r} is not of the form key=value (e.g. srpo.lam=0.5)")
    try:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    except OmegaConfBaseException as err:
        raise _format_omegaconf_error(err, "command line", cfg) from None
    validate_config(cfg, check_device=check_device)
    return cfg


def to_container(cfg: Any) -> dict:
    """The config as plain Python data (for saving and printing)."""
    return OmegaConf.to_container(cfg, resolve=True)


def to_dataclass(node: Any) -> Any:
    """A config node as its dataclass instance (e.g. ``cfg.env.acc`` -> :class:`ACCConfig`)."""
    obj = OmegaConf.to_object(node) if isinstance(node, DictConfig) else node
    return dataclasses.replace(obj) if dataclasses.is_dataclass(obj) else obj


def parse_options(argv: Sequence[str], defaults: Mapping[str, Any]) -> tuple[list[str], dict[str, Any]]:
    """Splits a script's command line into positional words and ``key=value`` options.

    Each option takes the type of its default (``bool``: true/false/1/0; ``int``: digits, ``_``
    allowed; anything else: the string as given).

    Args:
        argv: the command line, without the program.
        defaults: every known option and its default value.

    Returns:
        ``(positional, options)``: the words without ``=``, and ``defaults`` updated by ``argv``.

    Raises:
        ConfigError: an unknown option or a value of the wrong type, naming it.

    Examples:
        >>> parse_options(["runs/a", "episodes=1_000", "progress=false"], {"episodes": 64, "progress": True})
        (['runs/a'], {'episodes': 1000, 'progress': False})
    """
    positional, options = [], dict(defaults)
    for item in argv:
        if "=" not in item:
            positional.append(item)
            continue
        key, value = item.split("=", 1)
        if key not in defaults:
            raise ConfigError(f"option '{key}' is unknown; known options: {', '.join(defaults)}")
        default = defaults[key]
        if isinstance(default, bool):
            if value.lower() not in ("true", "false", "1", "0"):
                raise ConfigError(f"option '{key}' = {value!r}: must be true or false")
            options[key] = value.lower() in ("true", "1")
        elif isinstance(default, int):
            try:
                options[key] = int(value.replace("_", ""))
            except ValueError:
                raise ConfigError(f"option '{key}' = {value!r}: must be an integer") from None
        else:
            options[key] = value
    return positional, options
