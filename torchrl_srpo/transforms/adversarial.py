"""A second agent's bounded disturbance, for robust adversarial RL (RARL).

:class:`AdversarialPerturbation` turns any env into a two-player zero-sum game without
touching the protagonist's interface: the adversary writes its action under its own key,
the transform injects it as a bounded disturbance, and exposes ``-reward`` as the
adversary's reward, so both players train with stock TorchRL losses.
"""
from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["AdversarialPerturbation"]

PerturbationMode = Literal["lead", "action"]


class AdversarialPerturbation(Transform):
    """Injects an adversary's action as a bounded disturbance and pays it ``-reward``.

    The adversary's action ``u`` lives in ``[-1, 1]`` (declared in the state spec, so the
    protagonist's ``env.action_spec`` is unchanged) and is clipped to it before use:

    - ``mode="lead"`` (ACC): ``bound * u`` m/s^2 is added to the lead vehicle's acceleration,
      through the base env's ``lead_disturbance_key`` (see
      :class:`~torchrl_srpo.envs.acc.ACCEnv`); ``u`` has shape ``[*B, 1]``.
    - ``mode="action"`` (any env): ``bound * u`` is added to the protagonist's action, and the
      sum is clipped to the action spec's bounds when it has any; ``u`` has the action's shape.

    On reset the adversary action is zero; if the key is absent from a step's input the
    transform does nothing (evaluation without an adversary). The adversary's reward
    ``-reward`` is written under ``adversary_reward_key`` (an observation entry, so
    ``env.reward_key`` still names the protagonist's unchanged reward).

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
    """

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
        super().__init__(in_keys=[reward_key], out_keys=[adversary_reward_key])
        self.bound = float(bound)
        self.mode = mode
        self.adversary_action_key = adversary_action_key
        self.adversary_reward_key = adversary_reward_key
        self.action_key = action_key
        self.reward_key = reward_key
        self._lead_disturbance_key = lead_disturbance_key
        # Filled when the container computes its specs; used to build zeros on reset.
        self._adversary_spec: Bounded | None = None
        self._adversary_reward_spec: Unbounded | None = None

    @property
    def lead_disturbance_key(self) -> NestedKey:
        """The base env's input key for the lead disturbance (``"lead"`` mode)."""
        if self._lead_disturbance_key is not None:
            return self._lead_disturbance_key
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
