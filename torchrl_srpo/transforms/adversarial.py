"""A second agent's bounded disturbance, for robust adversarial RL (RARL).

:class:`AdversarialPerturbation` turns any env into a two-player zero-sum game without
touching the protagonist's interface: the adversary writes its action under its own key,
the transform injects it as a bounded disturbance, and exposes ``-reward`` as the
adversary's reward, so both players train with stock TorchRL losses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_srpo.transforms._base import TensorKeysTransform

__all__ = ["AdversarialPerturbation"]

PerturbationMode = Literal["lead", "action"]


class AdversarialPerturbation(TensorKeysTransform):
    """Injects an adversary's action as a bounded disturbance and pays it ``-reward``.

    The adversary's action ``u`` lives in ``[-1, 1]`` (declared in the state spec, so the
    protagonist's ``env.action_spec`` is unchanged) and is clipped to it before use:

    - ``mode="lead"`` (ACC): ``bound * u`` m/s^2 is added to the lead vehicle's acceleration,
      through the base env's ``lead_disturbance_key`` (see
      :class:`~torchrl_srpo.envs.acc.env.ACCEnv`); ``u`` has shape ``[*B, 1]``.
    - ``mode="action"`` (any env): ``bound * u`` is added to the protagonist's action, and the
      sum is clipped to the action spec's bounds when it has any; ``u`` has the action's shape.

    On reset the adversary action is zero; if the key is absent from a step's input the
    transform does nothing (evaluation without an adversary). The adversary's reward
    ``-reward`` is written under ``adversary_reward_key`` (an observation entry, so
    ``env.reward_key`` still names the protagonist's unchanged reward).

    Its keys are set as a torchrl loss's are, with :meth:`set_keys` (the names are the fields of
    ``_AcceptedKeys``; in an env, its specs are then recomputed); the key arguments below do the
    same at construction.

    Args:
        bound: Largest disturbance magnitude (m/s^2 in ``"lead"`` mode, action units in
            ``"action"`` mode). Must be > 0.
        mode: ``"lead"`` or ``"action"``.
        adversary_action_key: Where the adversary's policy writes ``u``.
        adversary_reward_key: Where the adversary's reward is written (under ``"next"``).
        action_key: The protagonist's action key.
        reward_key: The protagonist's reward key.
        lead_disturbance_key: Input key of the lead disturbance in ``"lead"`` mode; defaults
            to the base env's ``lead_disturbance_key`` attribute.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_srpo.envs import ACCEnv
        >>> env = TransformedEnv(ACCEnv(batch_size=4, seed=0), AdversarialPerturbation(bound=1.0))
        >>> td = env.rollout(3)
        >>> td["next", "adversary", "reward"].shape
        torch.Size([4, 3, 1])
        >>> foe = AdversarialPerturbation(bound=1.0).set_keys(adversary_reward=("foe", "reward"))
        >>> TransformedEnv(ACCEnv(batch_size=4, seed=0), foe).rollout(3)["next", "foe", "reward"].shape
        torch.Size([4, 3, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            adversary_action (NestedKey): where the adversary's policy writes ``u``.
                Defaults to ``("adversary", "action")``.
            adversary_reward (NestedKey): where the adversary's reward is written (under
                ``"next"``). Defaults to ``("adversary", "reward")``.
            action (NestedKey): the protagonist's action. Defaults to ``"action"``.
            reward (NestedKey): the protagonist's reward. Defaults to ``"reward"``.
            lead_disturbance (NestedKey): input key of the lead disturbance in ``"lead"`` mode
                (``None``: the base env's ``lead_disturbance_key``). Defaults to ``None``.
        """

        adversary_action: NestedKey = ("adversary", "action")
        adversary_reward: NestedKey = ("adversary", "reward")
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        lead_disturbance: NestedKey | None = None

    _in_key_fields = ("reward",)
    _out_key_fields = ("adversary_reward",)
    _optional_key_fields = frozenset({"lead_disturbance"})

    def __init__(
        self,
        bound: float,
        *,
        mode: PerturbationMode = "lead",
        adversary_action_key: NestedKey = ("adversary", "action"),
        adversary_reward_key: NestedKey = ("adversary", "reward"),
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        lead_disturbance_key: NestedKey | None = None,
    ) -> None:
        if not (math.isfinite(float(bound)) and float(bound) > 0):
            raise ValueError(f"AdversarialPerturbation bound must be finite and > 0, got {bound!r}")
        if mode not in ("lead", "action"):
            raise ValueError(f"AdversarialPerturbation mode must be 'lead' or 'action', got {mode!r}")
        super().__init__()
        self.bound = float(bound)
        self.mode = mode
        # Filled when the container computes its specs; used to build zeros on reset.
        self._adversary_spec: Bounded | None = None
        self._adversary_reward_spec: Unbounded | None = None
        self._init_tensor_keys(
            adversary_action=adversary_action_key, adversary_reward=adversary_reward_key, action=action_key,
            reward=reward_key, lead_disturbance=lead_disturbance_key,
        )

    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        # Keys changed in an env: its cached specs (which declare the adversary's entries) are stale.
        container = self.container if "_container" in self.__dict__ else None
        if container is not None:
            container.empty_cache()

    @property
    def adversary_action_key(self) -> NestedKey:
        return self.tensor_keys.adversary_action

    @property
    def adversary_reward_key(self) -> NestedKey:
        return self.tensor_keys.adversary_reward

    @property
    def action_key(self) -> NestedKey:
        return self.tensor_keys.action

    @property
    def reward_key(self) -> NestedKey:
        return self.tensor_keys.reward

    @property
    def lead_disturbance_key(self) -> NestedKey:
        """The base env's input key for the lead disturbance (``"lead"`` mode)."""
        if self.tensor_keys.lead_disturbance is not None:
            return self.tensor_keys.lead_disturbance
        parent = self.parent
        base_env = getattr(parent, "base_env", parent)
        key = getattr(base_env, "lead_disturbance_key", None)
        if key is None:
            raise ValueError(
                f"AdversarialPerturbation(mode='lead') needs a base env with a 'lead_disturbance_key' "
                f"(e.g. ACCEnv), got {type(base_env).__name__}; use mode='action' for other envs"
            )
        return key

    def _protagonist_action_spec(self):
        return self.parent.full_action_spec[self.action_key]

    def _adversary_action_spec(self, batch_shape: torch.Size, action_spec) -> Bounded:
        shape = (*batch_shape, 1) if self.mode == "lead" else action_spec.shape
        return Bounded(-1.0, 1.0, shape, device=action_spec.device, dtype=torch.float32)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        adversary_action = tensordict.get(self.adversary_action_key, None)
        if adversary_action is None:
            return tensordict
        disturbance = self.bound * adversary_action.clamp(-1.0, 1.0)
        if self.mode == "lead":
            tensordict.set(self.lead_disturbance_key, disturbance)
            return tensordict
        action = tensordict.get(self.action_key)
        perturbed = action + disturbance.to(action.dtype)
        space = getattr(self._protagonist_action_spec(), "space", None)
        if hasattr(space, "low") and hasattr(space, "high"):
            perturbed = torch.maximum(torch.minimum(perturbed, space.high), space.low)
        tensordict.set(self.action_key, perturbed)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.adversary_reward_key, -next_tensordict.get(self.reward_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._adversary_spec is None or self._adversary_reward_spec is None:
            self.container.specs  # noqa: B018 -- computing the specs records the shapes we need
        tensordict_reset.set(self.adversary_action_key, self._adversary_spec.zero())
        tensordict_reset.set(self.adversary_reward_key, self._adversary_reward_spec.zero())
        return tensordict_reset

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"][self.action_key]
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
            input_spec["full_state_spec"] = state_spec
        self._adversary_spec = self._adversary_action_spec(input_spec.shape, action_spec)
        state_spec[self.adversary_action_key] = self._adversary_spec.clone()
        return input_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        reward_spec = output_spec["full_reward_spec"][self.reward_key]
        self._adversary_reward_spec = Unbounded(reward_spec.shape, device=reward_spec.device, dtype=reward_spec.dtype)
        output_spec["full_observation_spec"][self.adversary_reward_key] = self._adversary_reward_spec.clone()
        return output_spec
