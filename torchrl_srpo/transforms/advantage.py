"""The advantage of the environment's reward, written before the shaping: the ``advantage`` rank proxy."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform
from torchrl.objectives.value import ValueEstimatorBase

__all__ = ["AdvantageEstimate"]


class AdvantageEstimate(Transform):
    """Runs a value estimator (e.g. torchrl's ``GAE``) on a collected batch, without gradients.

    :class:`~torchrl_srpo.RankCreditAssignment` with ``proxy="advantage"`` orders a trajectory's
    steps by their advantage, which the loss only computes later, and on the shaped reward.
    Placed before it in the shaping chain, this transform writes the advantage of the
    environment's reward under the current critic (the estimator's ``advantage`` key), so the
    ranking never reads the shaping it produces. The loss's own estimator overwrites the entry
    afterwards with the advantage of the shaped reward.

    Args:
        estimator: a value estimator reading the env reward, writing the advantage key that
            ``RankCreditAssignment(advantage_key=...)`` reads. Its value network is not part
            of this transform's ``state_dict`` (nor moved by its ``.to``): it is the loss's.

    Examples:
        >>> from torch import nn
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from torchrl.modules import ValueOperator
        >>> from torchrl.objectives.value import GAE
        >>> from torchrl_srpo.envs import ACCEnv
        >>> env = TransformedEnv(ACCEnv(batch_size=2, seed=0), InitTracker())
        >>> critic = ValueOperator(nn.Linear(env.observation_spec["observation"].shape[-1], 1), in_keys=["observation"])
        >>> batch = env.rollout(20, break_when_any_done=False)
        >>> batch = AdvantageEstimate(GAE(gamma=0.99, lmbda=0.95, value_network=critic))(batch)
        >>> batch["advantage"].shape, batch["advantage"].requires_grad
        (torch.Size([2, 20, 1]), False)
        >>> len(AdvantageEstimate(GAE(gamma=0.99, lmbda=0.95, value_network=critic)).state_dict())
        0
    """

    def __init__(self, estimator: ValueEstimatorBase) -> None:
        super().__init__()
        # Not a submodule: the critic belongs to the loss, which saves and moves it; registered
        # here too, a checkpoint of the shaping chain would hold its weights a second time.
        self.__dict__["estimator"] = estimator

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # Checkpoints written before the critic left this state hold it under "estimator.": the
        # loss's own entry restores the same weights.
        for key in [key for key in state_dict if key.startswith(f"{prefix}estimator.")]:
            del state_dict[key]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self.estimator(tensordict)
