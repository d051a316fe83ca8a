"""The two players of RARL: where each reads and writes in a batch, and whose turn it is."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tensordict.utils import NestedKey

__all__ = ["ADVERSARY_KEYS", "PlayerKeys", "rarl_player"]


@dataclass(frozen=True)
class PlayerKeys:
    """Where one player of the two-player game reads and writes in a batch.

    The protagonist uses TorchRL's defaults; the adversary (:data:`ADVERSARY_KEYS`) has its own
    entries, so both actors, critics and PPO losses work on the same collected batch.
    """

    action: NestedKey = "action"
    log_prob: NestedKey = "action_log_prob"
    reward: NestedKey = "reward"
    value: NestedKey = "state_value"
    advantage: NestedKey = "advantage"
    value_target: NestedKey = "value_target"
    loc: NestedKey = "loc"
    scale: NestedKey = "scale"


ADVERSARY_KEYS = PlayerKeys(
    action=("adversary", "action"),
    log_prob=("adversary", "action_log_prob"),
    reward=("adversary", "reward"),
    value=("adversary", "state_value"),
    advantage=("adversary", "advantage"),
    value_target=("adversary", "value_target"),
    loc=("adversary", "loc"),
    scale=("adversary", "scale"),
)


def rarl_player(iteration: int, rarl_cfg: Any) -> str:
    """Whose turn iteration ``iteration`` (0-based) is: ``"protagonist"`` or ``"adversary"``.

    Turns repeat with period ``protagonist_iterations + adversary_iterations``, protagonist first.
    """
    period = int(rarl_cfg.protagonist_iterations) + int(rarl_cfg.adversary_iterations)
    return "protagonist" if iteration % period < int(rarl_cfg.protagonist_iterations) else "adversary"
