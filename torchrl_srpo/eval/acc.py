"""Evaluation of ACC policies on the paper's test conditions, against the random policy and the oracle.

Every policy is scored on the same scenarios (initial states and noise drawn up front by
:func:`~torchrl_srpo.envs.oracle.sample_scenarios`), so differences between policies, the
random baseline and the oracle are not sampling noise.
"""
from __future__ import annotations

from typing import Callable, Mapping

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_srpo.envs._acc_dynamics import ACCConfig
from torchrl_srpo.envs.oracle import (
    normalized_return,
    oracle_return,
    policy_return,
    random_policy_return,
    sample_scenarios,
)

__all__ = [
    "ACC_NOISE_CONDITIONS",
    "ACC_OOD_CONDITIONS",
    "ACC_CONDITIONS",
    "actor_as_policy",
    "evaluate_acc",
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
    """Undiscounted episode returns of ``policy`` on each condition.

    Args:
        policy: an actor module (run deterministically) or an observation -> action callable.
        config: the base task; each condition's fields replace its values.
        conditions: name -> ACC config changes; default ``{"nominal": {}}``.
        episodes: evaluation episodes per condition (the same scenarios for every policy).
        seed: seed of the scenarios.
        oracle_episodes: size of a second scenario set on which the oracle is solved and the
            policy and the random policy are scored again, giving the normalised score
            ``(R - R_random) / (R_oracle - R_random)`` (0: no oracle).
        oracle_iterations: Adam steps of the oracle.
        device: device of the simulation.

    Returns:
        ``{condition: {"return_mean", "return_std", "collision_rate", "random_mean"[,
        "oracle_mean", "oracle_policy_mean", "normalized"]}}``.

    Examples:
        >>> results = evaluate_acc(lambda obs: torch.zeros(obs.shape[0], 1), episodes=4)
        >>> sorted(results["nominal"])[:2]
        ['collision_rate', 'random_mean']
    """
    config = config if config is not None else ACCConfig()
    conditions = conditions if conditions is not None else {"nominal": {}}
    act = actor_as_policy(policy) if isinstance(policy, nn.Module) else policy
    results: dict[str, dict[str, float]] = {}
    for name, changes in conditions.items():
        scenario = sample_scenarios(config.replace(**changes), episodes, seed=seed, device=device)
        ours = policy_return(scenario, act)
        random = random_policy_return(scenario, seed=seed)
        row = {
            "return_mean": float(ours.returns.mean()),
            "return_std": float(ours.returns.std()) if episodes > 1 else 0.0,
            "collision_rate": float(ours.collided.float().mean()),
            "random_mean": float(random.returns.mean()),
        }
        if oracle_episodes > 0:
            # The oracle costs ~50 ms per episode: it is solved on a smaller scenario set, on
            # which the policy and the random baseline are scored again for the normalisation.
            subset = sample_scenarios(config.replace(**changes), oracle_episodes, seed=seed + 1, device=device)
            best = oracle_return(subset, iterations=oracle_iterations)
            ours_subset = policy_return(subset, act).returns
            random_subset = random_policy_return(subset, seed=seed).returns
            row["oracle_mean"] = float(best.returns.mean())
            row["oracle_policy_mean"] = float(ours_subset.mean())
            row["normalized"] = float(normalized_return(ours_subset, best.returns, random_subset))
        results[name] = row
    return results
