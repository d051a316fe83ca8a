"""The advantage of the environment's reward, written before the shaping: the ``advantage`` rank proxy."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_srpo.transforms._base import TensorKeysTransform

__all__ = ["AdvantageEstimate"]


class AdvantageEstimate(TensorKeysTransform):
    """Runs a value estimator (e.g. torchrl's ``GAE``) on a collected batch, without gradients.

    :class:`~torchrl_srpo.RankCreditAssignment` with ``proxy="advantage"`` orders a trajectory's
    steps by their advantage, which the loss only computes later, and on the shaped reward.
    Placed before it in the shaping chain, this transform writes the advantage of the
    environment's reward under the current critic (the estimator's ``advantage`` key), so the
    ranking never reads the shaping it produces. The loss's own estimator overwrites the entry
    afterwards with the advantage of the shaped reward.

    Its keys are the estimator's, set with :meth:`set_keys`, which forwards them to
    ``estimator.set_keys`` as a torchrl loss does; e.g. ``set_keys(advantage="env_advantage")``
    with ``RankCreditAssignment(proxy="advantage").set_keys(advantage="env_advantage")`` keeps
    the ranking's advantage apart from the loss's.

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
        >>> estimate = AdvantageEstimate(GAE(gamma=0.99, lmbda=0.95, value_network=critic))
        >>> estimate = estimate.set_keys(advantage="env_advantage")
        >>> estimate(batch)["env_advantage"].shape, estimate.estimator.tensor_keys.advantage
        (torch.Size([2, 20, 1]), 'env_advantage')
        >>> len(AdvantageEstimate(GAE(gamma=0.99, lmbda=0.95, value_network=critic)).state_dict())
        0
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values. They are the estimator's (``set_keys`` forwards them to
        ``estimator.set_keys``, as a torchrl loss does), and start as the estimator's current keys.

        Attributes:
            advantage (NestedKey): where the advantage is written. Defaults to ``"advantage"``.
            value_target (NestedKey): where the value target is written. Defaults to ``"value_target"``.
            value (NestedKey): the critic's state value (one of its ``out_keys``).
                Defaults to ``"state_value"``.
            reward (NestedKey): the reward, read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): the done flag, read under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): the terminated flag, read under ``"next"``.
                Defaults to ``"terminated"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    def __init__(self, estimator: ValueEstimatorBase) -> None:
        if not hasattr(estimator, "tensor_keys") or not hasattr(estimator, "set_keys"):
            raise TypeError(
                f"AdvantageEstimate: estimator {type(estimator).__name__} has no tensor_keys/set_keys; pass a "
                "torchrl value estimator (e.g. GAE)."
            )
        super().__init__()
        # Not a submodule: the critic belongs to the loss, which saves and moves it; registered
        # here too, a checkpoint of the shaping chain would hold its weights a second time.
        self.__dict__["estimator"] = estimator
        self._init_tensor_keys(**{name: getattr(estimator.tensor_keys, name) for name in self.accepted_keys()})

    def _set_in_keys(self) -> None:
        # Forwards the keys that differ from the estimator's, then reads its in_keys / out_keys.
        estimator_keys = self.estimator.tensor_keys
        changed = {
            name: getattr(self.tensor_keys, name)
            for name in self.accepted_keys()
            if getattr(self.tensor_keys, name) != getattr(estimator_keys, name)
        }
        if changed:
            self.estimator.set_keys(**changed)
        self.in_keys = self.estimator.in_keys
        self.out_keys = self.estimator.out_keys

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # Checkpoints written before the critic left this state hold it under "estimator.": the
        # loss's own entry restores the same weights.
        for key in [key for key in state_dict if key.startswith(f"{prefix}estimator.")]:
            del state_dict[key]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self.estimator(tensordict)
