"""Evaluation of ACC policies on the paper's test conditions, against the random policy and the oracle.

Every policy is scored on the same scenarios (initial states and noise drawn up front by
:func:`~torchrl_srpo.envs.acc.oracle.sample_scenarios`), so differences between policies, the
random baseline and the oracle are not sampling noise. The oracle is solved on the scored
episodes themselves (the first ``oracle_episodes`` of them; all of them by default), so the
normalised score, the return and the collision rate describe the same episodes. :class:`ACCTestSuite` draws each
condition's scenarios and solves the random baseline and the oracle once, then scores any
number of policies on exactly those scenarios (``recipes/evaluate.py`` compares checkpoints,
``benchmarks/bench_learning.py`` scores a policy every iteration); :func:`evaluate_acc` is a
one-off suite.

Scores, per condition (ACC rewards are <= 0):

- ``normalized`` = ``(R - R_random) / (R_oracle - R_random)`` on the episodes the oracle was
  solved on (0 = uniform random policy, 1 = oracle): "the fraction of the oracle's return";
- ``oracle_ratio`` = ``R_oracle / R`` on the same episodes (1 = oracle, 0.5 = twice its cost).

Either is NaN where it is undefined (the oracle not beating the random policy; a return >= 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_srpo.envs.acc.dynamics import ACCConfig
from torchrl_srpo.envs.acc.oracle import (
    ACCScenario,
    normalized_return,
    oracle_ratio,
    oracle_return,
    policy_return,
    random_policy_return,
    sample_scenarios,
)

Policy = Callable[[torch.Tensor], torch.Tensor]

__all__ = [
    "ACC_NOISE_CONDITIONS",
    "ACC_OOD_CONDITIONS",
    "ACC_CONDITIONS",
    "ACCConditionReference",
    "ACCTestSuite",
    "actor_as_policy",
    "evaluate_acc",
    "first_episodes",
]

# The paper's robustness study (Fig. 6): variance of the lead-acceleration noise.
ACC_NOISE_CONDITIONS: dict[str, dict[str, float]] = {
    f"noise_var_{v:g}": {"lead_noise_variance": float(v)} for v in (0, 1, 2, 4)
}
# The paper's OOD study (Table II): friction E1 and perception E2.
ACC_OOD_CONDITIONS: dict[str, dict[str, float]] = {
    "env1_low_friction": {"friction": 0.2, "perception": 1.0},
    "env2_low_perception": {"friction": 0.5, "perception": 0.2},
    "env3_high_friction": {"friction": 1.0, "perception": 1.0},
}
ACC_CONDITIONS = {**ACC_NOISE_CONDITIONS, **ACC_OOD_CONDITIONS}


def first_episodes(scenario: ACCScenario, count: int) -> ACCScenario:
    """The first ``count`` episodes of ``scenario`` (every per-episode tensor cut to them)."""
    episodes = scenario.initial_states.shape[0]

    def cut(value):
        per_episode = isinstance(value, torch.Tensor) and value.ndim >= 1 and value.shape[0] == episodes
        return value[:count] if per_episode else value

    return ACCScenario(type(scenario.params)(*(cut(value) for value in scenario.params)),
                       *(cut(value) for value in scenario[1:]))


def actor_as_policy(
    actor: nn.Module,
    observation_key="observation",
    action_key="action",
    exploration: ExplorationType = ExplorationType.DETERMINISTIC,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Wraps a TensorDict actor as ``observation [N, 4] -> action [N, 1]`` (deterministic by default)."""

    @torch.no_grad()
    def policy(observation: torch.Tensor) -> torch.Tensor:
        with set_exploration_type(exploration):
            td = TensorDict({observation_key: observation}, batch_size=observation.shape[:1])
            return actor(td)[action_key]

    return policy


def evaluate_acc(
    policy: nn.Module | Callable[[torch.Tensor], torch.Tensor],
    config: ACCConfig | None = None,
    conditions: Mapping[str, Mapping[str, float]] | None = None,
    *,
    episodes: int = 64,
    seed: int = 0,
    oracle_episodes: int = 0,
    oracle_iterations: int = 200,
    device: str | torch.device = "cpu",
) -> dict[str, dict[str, float]]:
    """Undiscounted episode returns of ``policy`` on each condition (a one-off :class:`ACCTestSuite`).

    Args:
        policy: an actor module (run deterministically) or an observation -> action callable.
        config: the base task; each condition's fields replace its values.
        conditions: name -> ACC config changes; default ``{"nominal": {}}``.
        episodes: evaluation episodes per condition (the same scenarios for every policy).
        seed: seed of the scenarios.
        oracle_episodes: how many of the scored episodes (the first ones) the oracle is solved on,
            giving the normalised score ``(R - R_random) / (R_oracle - R_random)`` on them
            (0: no oracle; ``>= episodes``: all of them).
        oracle_iterations: Adam steps of the oracle.
        device: device of the simulation.

    Returns:
        ``{condition: {"return_mean", "return_std", "collision_rate", "random_mean"[,
        "oracle_mean", "oracle_policy_mean", "oracle_random_mean", "normalized", "oracle_ratio"]}}``.

    Examples:
        >>> results = evaluate_acc(lambda obs: torch.zeros(obs.shape[0], 1), episodes=4)
        >>> sorted(results["nominal"])[:2]
        ['collision_rate', 'random_mean']
    """
    suite = ACCTestSuite(
        config,
        conditions,
        episodes=episodes,
        seed=seed,
        oracle_episodes=oracle_episodes,
        oracle_iterations=oracle_iterations,
        device=device,
    )
    return suite.score(policy)


@dataclass
class ACCConditionReference:
    """The fixed scenarios of one test condition and the baselines' returns on them.

    Attributes:
        scenario: the evaluation episodes (``episodes`` of them).
        random_mean: mean return of the uniform random policy on ``scenario``.
        oracle_scenario: the scored episodes the oracle is solved on (the first ones), or ``None``.
        oracle_returns: the oracle's per-episode returns on ``oracle_scenario``.
        oracle_random_mean: mean return of the random policy on ``oracle_scenario``.
    """

    scenario: ACCScenario
    random_mean: float
    oracle_scenario: ACCScenario | None = None
    oracle_returns: torch.Tensor | None = None
    oracle_random_mean: float | None = None


class ACCTestSuite:
    """ACC test conditions with their scenarios, random baseline and oracle solved once.

    Args:
        config: the base task; each condition's fields replace its values.
        conditions: name -> ACC config changes (e.g.
            :data:`~torchrl_srpo.eval.acc.ACC_CONDITIONS`); default ``{"nominal": {}}``.
        episodes: evaluation episodes per condition.
        seed: seed of the scenarios.
        oracle_episodes: how many of each condition's scored episodes (the first ones) the oracle
            is solved on (0: no oracle, no normalised score; ``>= episodes``: all of them, so the
            normalised score, the return and the collision rate come from the same episodes).
        oracle_iterations: Adam steps of the oracle.
        device: device of the simulation.
        progress: a callable called with each condition name as its oracle is solved
            (e.g. a tqdm bar's ``update``), or ``None``.

    Examples:
        >>> suite = ACCTestSuite(episodes=4, oracle_episodes=2, oracle_iterations=5)
        >>> row = suite.score(lambda obs: torch.zeros(obs.shape[0], 1))["nominal"]
        >>> 0.0 < row["normalized"] < 1.0
        True
    """

    def __init__(
        self,
        config: ACCConfig | None = None,
        conditions: Mapping[str, Mapping[str, float]] | None = None,
        *,
        episodes: int = 64,
        seed: int = 10_000,
        oracle_episodes: int = 64,
        oracle_iterations: int = 200,
        device: str | torch.device = "cpu",
        progress: Callable[[str], None] | None = None,
    ) -> None:
        if episodes < 1:
            raise ValueError(f"ACCTestSuite: episodes must be >= 1, got {episodes}")
        if oracle_episodes < 0:
            raise ValueError(f"ACCTestSuite: oracle_episodes must be >= 0, got {oracle_episodes}")
        self.config = config if config is not None else ACCConfig()
        self.conditions = dict(conditions) if conditions is not None else {"nominal": {}}
        self.episodes, self.seed = int(episodes), int(seed)
        self.oracle_episodes = min(int(oracle_episodes), self.episodes)
        self.references: dict[str, ACCConditionReference] = {}
        for name, changes in self.conditions.items():
            condition_config = self.config.replace(**changes)
            scenario = sample_scenarios(condition_config, self.episodes, seed=self.seed, device=device)
            random_returns = random_policy_return(scenario, seed=self.seed).returns
            reference = ACCConditionReference(scenario, float(random_returns.mean()))
            if self.oracle_episodes > 0:
                subset = first_episodes(scenario, self.oracle_episodes)
                reference.oracle_scenario = subset
                reference.oracle_returns = oracle_return(subset, iterations=oracle_iterations).returns
                reference.oracle_random_mean = float(random_returns[: self.oracle_episodes].mean())
            self.references[name] = reference
            if progress is not None:
                progress(name)

    def score(self, policy: nn.Module | Policy, conditions: list[str] | None = None) -> dict[str, dict[str, float]]:
        """Deterministic returns of ``policy`` on every (or the named) condition.

        Args:
            policy: a TensorDict actor (run deterministically) or an observation -> action callable.
            conditions: a subset of the suite's condition names; default all.

        Returns:
            ``{condition: {"return_mean", "return_std", "collision_rate", "random_mean"[,
            "oracle_mean", "oracle_policy_mean", "oracle_random_mean", "normalized",
            "oracle_ratio", "oracle_episodes"]}}``; the ``oracle_*`` returns are on the episodes the
            oracle was solved on (all the scored ones unless ``oracle_episodes`` < ``episodes``).
        """
        act = actor_as_policy(policy) if isinstance(policy, nn.Module) else policy
        names = list(self.references) if conditions is None else conditions
        unknown = [name for name in names if name not in self.references]
        if unknown:
            raise KeyError(f"ACCTestSuite.score: unknown condition(s) {unknown}; known: {list(self.references)}")
        results: dict[str, dict[str, float]] = {}
        for name in names:
            reference = self.references[name]
            ours = policy_return(reference.scenario, act)
            row = {
                "return_mean": float(ours.returns.mean()),
                "return_std": float(ours.returns.std()) if self.episodes > 1 else 0.0,
                "collision_rate": float(ours.collided.float().mean()),
                "random_mean": reference.random_mean,
            }
            if reference.oracle_scenario is not None:
                ours_subset = ours.returns[: self.oracle_episodes]
                row["oracle_episodes"] = self.oracle_episodes
                row["oracle_mean"] = float(reference.oracle_returns.mean())
                row["oracle_policy_mean"] = float(ours_subset.mean())
                row["oracle_random_mean"] = reference.oracle_random_mean
                # Undefined (NaN) where the oracle does not beat the random policy, e.g. a short
                # horizon on which crashing early costs less than driving on.
                row["normalized"] = (
                    normalized_return(ours_subset, reference.oracle_returns, reference.oracle_random_mean)
                    if row["oracle_mean"] > reference.oracle_random_mean
                    else float("nan")
                )
                row["oracle_ratio"] = (
                    oracle_ratio(ours_subset, reference.oracle_returns)
                    if row["oracle_policy_mean"] < 0 and row["oracle_mean"] < 0
                    else float("nan")
                )
            results[name] = row
        return results
