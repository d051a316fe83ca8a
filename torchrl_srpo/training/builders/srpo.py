"""Off-policy SRPO scored by on-policy probes: its score, its replay-buffer shaping and its reference policy.

The on-policy shaping is one object, :class:`~torchrl_srpo.SRPO` (``cfg.srpo.build(actor, gamma)``).
"""
from __future__ import annotations

from typing import Any

from torch import nn

from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.transforms import ProbeScoreShaping, SelfReflectionScore

__all__ = ["RECIPE_SRPO_CHECKS", "SHAPED_REWARD_KEY", "make_probe_srpo"]

SHAPED_REWARD_KEY = "shaped_reward"
"""Where the shaping writes ``r + lambda g w`` (under ``"next"``), and the losses read it."""

RECIPE_SRPO_CHECKS = {"min_shaping_ratio": None, "max_unshaped_fraction": None}
"""The recipes' :class:`~torchrl_srpo.SRPO` warnings left off: each run logs its shaping
(``srpo_shaping_abs``, ``srpo_unshaped_fraction``) and its summary states the shaping scale; highway
episodes that end early leave a cut trajectory at the end of each batch by design."""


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
