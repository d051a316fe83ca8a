"""Table I of the SRPO paper: per-step violation metrics on ``highway-v0``.

Each metric is the negated, unweighted reward term of the same name, so the
metrics and the reward agree by construction:

================================  =====================================  ============
metric                            per-step value                         reward term
================================  =====================================  ============
``velocity_violation``            ``|v_min - v| 1{v<v_min} + |v - v_max| 1{v>v_max}``  ``-R_vel``
``time_headway_violation``        ``(T_des - THW) 1{THW <= T_des}``        ``-R_head``
``impulsivity``                   ``|a_t - a_{t-1}|`` [m/s^2]              ``-R_imp``
``distance_violation``            ``(d_safe - d) 1{d < d_safe}``          ``-R_risk``
================================  =====================================  ============

A metric is averaged over the steps of each episode, then reported as mean and
standard deviation (Bessel-corrected) over episodes, so every episode weighs the
same whatever its length.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from torchrl.envs.utils import ExplorationType, set_exploration_type

if TYPE_CHECKING:  # the env module pulls in highway-env; only evaluate_highway needs it
    from torchrl_srpo.envs.highway import HighwayConfig

HIGHWAY_METRIC_TERMS: dict[str, str] = {
    "velocity_violation": "velocity",
    "time_headway_violation": "headway",
    "impulsivity": "impulsivity",
    "distance_violation": "risk",
}
"""Table I metric name -> the reward term it negates."""


@dataclass(frozen=True)
class HighwayCondition:
    """A highway test condition: the task a run trained on, changed in a few settings, with nominal
    (IDM/MOBIL) or adversarial (noisy IDM/MOBIL) traffic.

    Every change is a field of :class:`~torchrl_srpo.envs.highway.HighwayConfig` (``"adversary.<field>"``
    for the perturbed env's), so one condition is one config of both simulators: highway-env's
    ``highway-v0`` through :func:`~torchrl_srpo.envs.highway.highway_env_config` and the batched
    env (:class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`), which the alignment tests
    hold step-exact with it on every condition.

    Attributes:
        name: the ``condition`` of its ``eval.csv`` rows.
        adversarial: noisy traffic (the paper's perturbed test env) or nominal traffic.
        changes: setting -> value, on top of the run's own task.
        description: what it tests, in words.

    Examples:
        >>> from torchrl_srpo.envs.highway import HighwayConfig
        >>> config, adversarial = HIGHWAY_CONDITIONS["three_lanes"].task(HighwayConfig())
        >>> config.lanes_count, config.vehicles_count, adversarial
        (3, 8, False)
        >>> HIGHWAY_CONDITIONS["strong_adversary"].task(HighwayConfig())[0].adversary.acceleration_noise_std
        4.0
    """

    name: str
    adversarial: bool
    changes: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    def task(self, base: HighwayConfig) -> tuple[HighwayConfig, bool]:
        """``(config, adversarial)``: ``base`` with this condition's changes, and its traffic."""
        top = {key: value for key, value in self.changes.items() if not key.startswith("adversary.")}
        adversary = {key.split(".", 1)[1]: value for key, value in self.changes.items() if key.startswith("adversary.")}
        for key in top:
            if not hasattr(base, key):
                raise ValueError(f"HighwayCondition {self.name!r}: HighwayConfig has no setting {key!r}")
        for key in adversary:
            if not hasattr(base.adversary, key):
                raise ValueError(f"HighwayCondition {self.name!r}: HighwayAdversaryConfig has no setting {key!r}")
        config = replace(base, **top, adversary=replace(base.adversary, **adversary))
        return config, self.adversarial


HIGHWAY_CONDITIONS: dict[str, HighwayCondition] = {
    condition.name: condition for condition in (
        HighwayCondition("nominal", False, {}, "the training task: 8 IDM/MOBIL vehicles on 4 lanes"),
        HighwayCondition("adversarial", True, {}, "the paper's perturbed test env: 20 vehicles, noisy "
                         "IDM/MOBIL (sigma_long 2 m/s^2, sigma_lat 0.2 rad/s)"),
        HighwayCondition("dense", False, {"vehicles_density": 2.0},
                         "nominal traffic spawned twice as densely (highway-env's vehicles_density 2): "
                         "half the gaps at the start"),
        HighwayCondition("crowded", False, {"vehicles_count": 20},
                         "20 noise-free IDM/MOBIL vehicles: the adversarial env's count without its noise"),
        HighwayCondition("three_lanes", False, {"lanes_count": 3},
                         "nominal traffic on 3 lanes instead of 4: a road the policy never saw, less room"),
        HighwayCondition("strong_adversary", True, {"adversary.acceleration_noise_std": 4.0,
                                                    "adversary.yaw_rate_noise_std": 0.4},
                         "the perturbed env with twice the paper's noise (sigma_long 4 m/s^2, sigma_lat "
                         "0.4 rad/s)"),
    )
}
"""Every highway test condition by name: the paper's two and the out-of-distribution ones."""
HIGHWAY_TEST_CONDITIONS: tuple[str, ...] = ("nominal", "adversarial")
"""The paper's test envs (Table I)."""
HIGHWAY_OOD_CONDITIONS: tuple[str, ...] = ("dense", "crowded", "three_lanes", "strong_adversary")
"""Out-of-distribution test envs beside the paper's (ACC's Table II analogue on highway)."""
HIGHWAY_CONDITION_SETS: dict[str, tuple[str, ...]] = {
    "test": HIGHWAY_TEST_CONDITIONS,
    "ood": HIGHWAY_OOD_CONDITIONS,
    "all": HIGHWAY_TEST_CONDITIONS + HIGHWAY_OOD_CONDITIONS,
}
"""Named sets of conditions (``recipes/evaluate.py highway_conditions=...``)."""


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


def _join(prefix: NestedKey, name: str) -> tuple[str, ...]:
    return (*_as_tuple(prefix), name)


def highway_episode_violations(
    rollout: TensorDictBase,
    reward_terms_key: NestedKey = ("next", "reward_terms"),
    done_key: NestedKey = ("next", "done"),
    include_incomplete: bool = True,
    first_episode_only: bool = False,
    reward_key: NestedKey = ("next", "reward"),
) -> dict[str, torch.Tensor]:
    """Per-episode, per-step mean of each Table I metric in a collected TensorDict.

    Args:
        rollout: a TensorDict whose last batch dimension is time (``[T]`` or
            ``[*batch, T]``, e.g. ``env.rollout`` or a collector batch), holding
            the highway reward terms and the done flags. Episodes are split at done flags.
        reward_terms_key: where the reward terms are.
        done_key: the end-of-episode flags.
        include_incomplete: keep the trailing episode of each row that has no
            done flag yet (otherwise it is dropped).
        first_episode_only: keep only the first episode of each row (e.g. a batched env's
            rollout, whose rows auto-reset after their first episode).
        reward_key: the reward; its per-episode sum is returned as ``"return"`` when present.

    Returns:
        ``{metric_name: tensor [num_episodes]}`` plus ``"steps"`` (episode lengths),
        ``"crashed"`` (1.0 where any step of the episode crashed or left the road) and,
        when the rollout holds ``reward_key``, ``"return"`` (undiscounted).

    Examples:
        >>> from tensordict import TensorDict
        >>> terms = TensorDict({n: -torch.ones(4, 1) for n in
        ...     ["velocity", "headway", "impulsivity", "risk", "crash"]}, [4])
        >>> td = TensorDict({"next": {"reward_terms": terms,
        ...     "done": torch.tensor([[False], [True], [False], [True]])}}, [4])
        >>> highway_episode_violations(td)["impulsivity"].tolist()
        [1.0, 1.0]
    """
    if rollout.batch_dims < 1:
        raise ValueError("highway_episode_violations: rollout needs a time dimension (batch_dims >= 1)")
    done = rollout.get(done_key, None)
    if done is None:
        raise KeyError(f"highway_episode_violations: no done flags at {done_key!r}")
    time_steps = rollout.shape[-1]
    done = done.reshape(-1, time_steps).to(torch.long)
    num_rows = done.shape[0]

    # Step t belongs to the episode that ends at the first done flag at or after t.
    episode_in_row = done.cumsum(-1) - done
    complete = episode_in_row < done.sum(-1, keepdim=True)
    row_offset = torch.arange(num_rows, device=done.device).unsqueeze(-1) * time_steps
    episode_id = (episode_in_row + row_offset).reshape(-1)
    keep = torch.ones_like(episode_id, dtype=torch.bool) if include_incomplete else complete.reshape(-1)
    if first_episode_only:
        keep = keep & (episode_in_row == 0).reshape(-1)

    def per_episode_sum(values: torch.Tensor) -> torch.Tensor:
        flat = values.reshape(-1).to(torch.float64)
        return torch.zeros(num_rows * time_steps, dtype=torch.float64, device=flat.device).index_add_(
            0, episode_id[keep], flat[keep]
        )

    counts = per_episode_sum(torch.ones_like(episode_id, dtype=torch.float64))
    present = counts > 0
    if not present.any():
        raise ValueError(
            "highway_episode_violations: no episode to evaluate (no done flag at "
            f"{done_key!r} and include_incomplete=False)"
        )
    counts = counts[present]

    def term(name: str) -> torch.Tensor:
        key = _join(reward_terms_key, name)
        values = rollout.get(key, None)
        if values is None:
            raise KeyError(
                f"highway_episode_violations: reward term {name!r} missing at {key!r}; "
                "was the rollout collected from make_highway_env with this reward_terms_key?"
            )
        return values.reshape(num_rows, time_steps)

    result = {
        metric: per_episode_sum(-term(name))[present] / counts
        for metric, name in HIGHWAY_METRIC_TERMS.items()
    }
    result["crashed"] = (per_episode_sum((term("crash") < 0).to(torch.float64))[present] > 0).to(
        torch.float64
    )
    result["steps"] = counts
    reward = rollout.get(reward_key, None)
    if reward is not None:
        result["return"] = per_episode_sum(reward.reshape(num_rows, time_steps))[present]
    return result


def highway_violation_metrics(
    rollout: TensorDictBase,
    reward_terms_key: NestedKey = ("next", "reward_terms"),
    done_key: NestedKey = ("next", "done"),
    include_incomplete: bool = True,
) -> dict[str, float]:
    """Table I metrics (mean and std over episodes of the per-step means) of a collected TensorDict.

    Args:
        rollout: see :func:`highway_episode_violations`.
        reward_terms_key: where the reward terms are.
        done_key: the end-of-episode flags.
        include_incomplete: keep episodes that have no done flag yet.

    Returns:
        ``{f"{metric}_mean", f"{metric}_std"}`` for the four metrics of
        :data:`HIGHWAY_METRIC_TERMS`, plus ``"crash_rate"`` (episodes ending in a
        collision or off-road), ``"episode_length_mean"``, ``"episodes"`` and, when the
        rollout holds the reward, ``"return_mean"`` / ``"return_std"``.

    Examples:
        >>> from torchrl_srpo.envs.highway import HighwayConfig, make_highway_env
        >>> env = make_highway_env(HighwayConfig(duration=2), seed=0)
        >>> metrics = highway_violation_metrics(env.rollout(5))
        >>> sorted(metrics)[:2]
        ['crash_rate', 'distance_violation_mean']
    """
    episodes = highway_episode_violations(rollout, reward_terms_key, done_key, include_incomplete)
    return _summarise(episodes)


def highway_episodes(
    policy: Callable[[TensorDictBase], TensorDictBase],
    config: HighwayConfig | None = None,
    episodes: int = 10,
    adversarial: bool = True,
    seed: int | None = 0,
    max_steps: int | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    reward_terms_key: NestedKey = "reward_terms",
    backend: str = "highway_env",
    scenes: Any = None,
    noise_source: Callable | None = None,
) -> dict[str, torch.Tensor]:
    """Run ``policy`` for ``episodes`` episodes and return the per-episode values of
    :func:`highway_episode_violations` (Table I metrics, crash, length, return).

    Args: as :func:`evaluate_highway`, and, on the batched backend only:
        scenes: the initial scenes to play (a :class:`~torchrl_srpo.envs.highway.batched.HighwayScenes`
            of ``episodes`` scenes, e.g. copies of highway-env's resets,
            :func:`~torchrl_srpo.envs.highway.alignment.scenes_from_highway_envs`) instead of scenes
            drawn from ``seed``.
        noise_source: the adversary's noise draws instead of the env's own (see
            :class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`).
    """
    from torchrl_srpo.envs.highway import HighwayConfig, make_highway_env

    if episodes < 1:
        raise ValueError(f"evaluate_highway: episodes must be >= 1, got {episodes}")
    if backend not in ("highway_env", "batched"):
        raise ValueError(f"evaluate_highway: backend must be 'highway_env' or 'batched', got {backend!r}")
    if backend != "batched" and (scenes is not None or noise_source is not None):
        raise ValueError("evaluate_highway: scenes and noise_source are the batched backend's (backend='batched')")
    config = HighwayConfig() if config is None else config
    if max_steps is None:
        max_steps = config.duration * config.policy_frequency
    terms_key = ("next", *_as_tuple(reward_terms_key))
    if backend == "batched":
        from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv

        env = BatchedHighwayEnv(config, batch_size=episodes, adversarial=adversarial, seed=seed,
                                reward_terms_key=reward_terms_key, noise_source=noise_source)
        start = None
        if scenes is not None:
            if scenes.batch_size != episodes:
                raise ValueError(f"evaluate_highway: {scenes.batch_size} scenes for {episodes} episodes")
            env.set_scenes(scenes)
            # the scenes' own observation: the env's _reset with nothing to reset keeps them (TorchRL's
            # reset() with an all-False "_reset" would hand back zeros for the observation)
            start = env._reset(TensorDict({"_reset": torch.zeros(episodes, 1, dtype=torch.bool)}, [episodes]))
        with torch.no_grad(), set_exploration_type(exploration_type):
            rollout = env.rollout(max_steps, policy, break_when_any_done=False, auto_reset=start is None,
                                  tensordict=start)
        rollout["next", "done"][:, -1] = True  # close episodes cut by max_steps
        return highway_episode_violations(rollout, terms_key, ("next", "done"), first_episode_only=True)
    env = make_highway_env(
        config, adversarial=adversarial, seed=seed, reward_terms_key=reward_terms_key
    )
    try:
        with torch.no_grad(), set_exploration_type(exploration_type):
            rollouts = [
                env.rollout(max_steps, policy, break_when_any_done=True)
                for _ in range(episodes)
            ]
    finally:
        env.close()
    # Each rollout is one episode; concatenating along time keeps them apart through
    # their final done flag, and an episode cut by max_steps is closed explicitly.
    for rollout in rollouts:
        rollout["next", "done"][-1] = True
    return highway_episode_violations(torch.cat(rollouts, 0), terms_key, ("next", "done"))


def evaluate_highway(
    policy: Callable[[TensorDictBase], TensorDictBase],
    config: HighwayConfig | None = None,
    episodes: int = 10,
    adversarial: bool = True,
    seed: int | None = 0,
    max_steps: int | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    reward_terms_key: NestedKey = "reward_terms",
    backend: str = "highway_env",
) -> dict[str, float]:
    """Run ``policy`` for ``episodes`` episodes on the highway task and return the Table I metrics.

    Args:
        policy: maps a TensorDict holding ``"observation"`` to one holding
            ``"action"`` (e.g. a ``TensorDictModule`` or a probabilistic actor).
        config: a :class:`~torchrl_srpo.envs.highway.env.HighwayConfig`; ``None`` gives the paper's.
        episodes: number of evaluation episodes (each starts from a fresh reset).
        adversarial: evaluate on the perturbed test env (the paper's Table I) or the nominal one.
        seed: seeds the simulator once before the first episode.
        max_steps: per-episode step cap; defaults to the episode duration in agent steps.
        exploration_type: exploration mode of the policy during evaluation.
        reward_terms_key: where the env writes its reward terms.
        backend: ``"highway_env"`` (default: highway-env itself) or ``"batched"`` (all episodes
            at once, the highway studies' judge, in a
            :class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv`, each row's first
            episode).

    Returns:
        The dict of :func:`highway_violation_metrics`.

    Examples:
        >>> from torchrl_srpo.envs.highway import HighwayConfig
        >>> def brake_gently(td):
        ...     return td.set("action", torch.tensor([-0.1, 0.0]).expand(*td.batch_size, 2))
        >>> metrics = evaluate_highway(brake_gently, HighwayConfig(duration=2), episodes=2)
        >>> metrics["episodes"]
        2.0
        >>> evaluate_highway(brake_gently, HighwayConfig(duration=2), episodes=3, backend="batched")["episodes"]
        3.0
    """
    per_episode = highway_episodes(policy, config, episodes, adversarial, seed, max_steps, exploration_type,
                                   reward_terms_key, backend)
    return _summarise(per_episode)


def _summarise(episodes: dict[str, torch.Tensor]) -> dict[str, float]:
    num_episodes = episodes["steps"].numel()
    metrics: dict[str, float] = {}
    for metric in HIGHWAY_METRIC_TERMS:
        values = episodes[metric]
        metrics[f"{metric}_mean"] = values.mean().item()
        metrics[f"{metric}_std"] = values.std().item() if num_episodes > 1 else 0.0
    if "return" in episodes:
        metrics["return_mean"] = episodes["return"].mean().item()
        metrics["return_std"] = episodes["return"].std().item() if num_episodes > 1 else 0.0
    metrics["crash_rate"] = episodes["crashed"].mean().item()
    metrics["episode_length_mean"] = episodes["steps"].mean().item()
    metrics["episodes"] = float(num_episodes)
    return metrics
