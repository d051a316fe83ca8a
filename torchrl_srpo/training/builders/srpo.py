"""The SRPO shaping chains (self-reflection score + rank credit assignment) and their reference policy."""
from __future__ import annotations

from typing import Any

from torch import nn
from torchrl.envs import Compose
from torchrl.objectives.value import GAE

from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.transforms import AdvantageEstimate, ProbeScoreShaping, RankCreditAssignment, SelfReflectionScore

__all__ = ["SHAPED_REWARD_KEY", "make_probe_srpo", "make_srpo"]

SHAPED_REWARD_KEY = "shaped_reward"
"""Where the shaping writes ``r + lambda g w`` (under ``"next"``), and the losses read it."""


def _make_reference(srpo_cfg: Any, actor: nn.Module, gamma: float) -> ReferencePolicy:
    return ReferencePolicy(
        actor,
        mode=srpo_cfg.reference_mode,
        update_interval=srpo_cfg.update_interval,
        beta=srpo_cfg.beta,
        sigma_beta=srpo_cfg.sigma_beta,
        gamma=gamma,
    )


def _make_score(srpo_cfg: Any, reference: ReferencePolicy, gamma: float) -> SelfReflectionScore:
    return SelfReflectionScore(reference, gamma=gamma, g_max=srpo_cfg.g_max, eps=srpo_cfg.eps, update_reference=True)


def _credit_arguments(srpo_cfg: Any, reference: ReferencePolicy, gamma: float) -> dict:
    """The rank-weight arguments shared by ``RankCreditAssignment`` and ``ProbeScoreShaping``."""
    return {
        "lam": srpo_cfg.lam,
        "proxy": srpo_cfg.proxy,
        "power": srpo_cfg.power,
        "credit": srpo_cfg.credit,
        "gamma": gamma,
        "lam_scale": reference if srpo_cfg.lam_units == "sigma" else None,
        "max_shaping": srpo_cfg.max_shaping,
    }


def make_srpo(srpo_cfg: Any, actor: nn.Module, gamma: float, *, critic: nn.Module | None = None,
              gae_lambda: float = 0.95):
    """The SRPO shaping chain and its reference policy, or ``(None, None)`` when disabled.

    With ``srpo.proxy=advantage`` the chain starts with an :class:`AdvantageEstimate`: GAE of the
    env reward under ``critic`` (required then), which the rank proxy reads.

    ``J_ref`` is taken from the batch that made the reference (Algorithm 1); the reference's
    optional evaluation rollouts (``ReferencePolicy(eval_env=...)``) are not used by the recipes.

    Returns:
        ``(shaping, reference)``: ``Compose(SelfReflectionScore, RankCreditAssignment)``,
        which writes ``("next", "shaped_reward")``, and the :class:`ReferencePolicy`. The
        chain's ``state_dict`` holds the running scales of ``srpo.max_shaping_advantage_multiple``
        (checkpoint it); ``shaping[-1].observe_advantage(batch)`` after GAE feeds the running
        ``|A|``.
    """
    if not srpo_cfg.enabled:
        return None, None
    reference = _make_reference(srpo_cfg, actor, gamma)
    proxy = []
    if srpo_cfg.proxy == "advantage":
        if critic is None:
            raise ValueError("srpo.proxy=advantage ranks steps by an advantage: make_srpo needs the critic")
        proxy = [AdvantageEstimate(GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic))]
    shaping = Compose(
        *proxy,
        _make_score(srpo_cfg, reference, gamma),
        RankCreditAssignment(
            **_credit_arguments(srpo_cfg, reference, gamma),
            max_shaping_advantage_multiple=srpo_cfg.max_shaping_advantage_multiple,
            advantage_scale_beta=srpo_cfg.advantage_scale_beta,
        ).set_keys(shaped_reward=("next", SHAPED_REWARD_KEY)),
    )
    return shaping, reference


def make_probe_srpo(srpo_cfg: Any, actor: nn.Module, gamma: float):
    """Off-policy SRPO scored by on-policy probes (``srpo.probe_episodes > 0``), or ``None``s when disabled.

    Returns:
        ``(score, shaping, reference)``: the :class:`SelfReflectionScore` that scores each probe
        batch (and feeds the probe's returns to the reference), the
        :class:`~torchrl_srpo.ProbeScoreShaping` that goes in the replay buffer *not*
        inverted (``make_replay_buffer(..., invert=False)``), and the :class:`ReferencePolicy`.
    """
    if not srpo_cfg.enabled:
        return None, None, None
    reference = _make_reference(srpo_cfg, actor, gamma)
    score = _make_score(srpo_cfg, reference, gamma)
    shaping = ProbeScoreShaping(**_credit_arguments(srpo_cfg, reference, gamma)).set_keys(
        shaped_reward=("next", SHAPED_REWARD_KEY)
    )
    return score, shaping, reference
