"""The policy-invariant, bounds-based SRPO shaping (paper Sec. V-A, Eqs. 10-11)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_srpo.transforms._base import TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import read_step_tensor, write_step_tensor
from torchrl_srpo.transforms.self_reflection import ReturnReference

__all__ = ["BoundsShaping"]

HORIZONS = ("infinite", "episode")


class BoundsShaping(TrajectoryBatchTransform):
    """Bounds-based shaping that provably keeps the optimal policies (Theorem 1).

    With ``Delta = J(pi) - c`` (``c`` the reference's return) and rewards bounded in
    ``[r_min, r_max]`` it writes

    * ``r + lam (r - r_min) Delta / (J(pi) - b_min)`` when ``Delta > 0`` (Eq. 10),
    * ``r + lam (r_max - r) Delta / (b_max - J(pi))`` when ``Delta < 0`` (Eq. 11),
    * ``r`` when ``Delta = 0``,

    so that the expected shaped return is ``(1 + lam) J(pi) - lam c``.

    The bounds ``b_min, b_max`` are the smallest and largest possible discounted returns. The
    paper's infinite-horizon values ``r/(1-gamma)`` (``horizon="infinite"``) make Theorem 1
    exact only for non-terminating tasks. For episodic tasks use ``horizon="episode"``: each
    trajectory's bounds are ``r * sum_{u<T_i} gamma**u`` and the normalisers use their batch
    means, for which Theorem 1 holds again in expectation (the proof only needs
    ``E[G - b_min] = J - E[b_min]``).

    ``J(pi)`` is the batch mean of the complete trajectories' discounted returns unless
    ``policy_return`` is given; ``c`` is ``reference_return`` or ``reference.j_ref``.

    Its keys are set as a torchrl loss's are, with :meth:`set_keys` (the names are the fields of
    ``_AcceptedKeys``); the key arguments below do the same at construction.

    Args:
        r_min: lower bound of the per-step reward.
        r_max: upper bound of the per-step reward (> r_min).
        lam: shaping coefficient ``lambda >= 0``.
        gamma: discount factor in [0, 1) (``horizon="infinite"``) or [0, 1] (``"episode"``).
        reference: object exposing ``j_ref`` (e.g. a ReferencePolicy); used when
            ``reference_return`` is ``None``.
        reference_return: the fixed ``c``.
        policy_return: the exact ``J(pi)``, if known.
        horizon: ``"infinite"`` (the paper's bounds) or ``"episode"`` (see above).
        check_bounds: raise if a reward falls outside ``[r_min, r_max]`` (the theory's assumption).
        in_keys: ``[reward_key]``. Defaults to ``[("next", "reward")]``.
        out_keys: ``[shaped_reward_key]``. Defaults to ``[("next", "shaped_reward")]``.
        done_keys: keys marking the last step of a trajectory.
        traj_key: per-step trajectory ids, used when present.
        mask_key: valid-step mask of padded trajectory batches; padding is left unshaped.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.tensor([[1.0], [0.0]]),
        ...                           "done": torch.tensor([[False], [True]])}}, [2])
        >>> t = BoundsShaping(r_min=0.0, r_max=1.0, lam=1.0, gamma=1.0, reference_return=0.5,
        ...                   horizon="episode")
        >>> t(td)["next", "shaped_reward"].squeeze(-1)  # J = 1, Delta = 0.5, b_min = 0
        tensor([1.5000, 0.0000])
        >>> t.set_keys(shaped_reward=("next", "bounded"))(td)["next", "bounded"].squeeze(-1)
        tensor([1.5000, 0.0000])
    """

    @dataclass
    class _AcceptedKeys(TrajectoryBatchTransform._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            reward (NestedKey): the environment's per-step reward. Defaults to ``("next", "reward")``.
            shaped_reward (NestedKey): where the shaped reward is written.
                Defaults to ``("next", "shaped_reward")``.
            done (sequence of NestedKey): the keys marking the last step of a trajectory.
                Defaults to ``(("next", "done"), ("next", "truncated"))``.
            traj_ids (NestedKey): per-step trajectory ids, used when present (``None``: not read).
                Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): valid-step mask of padded trajectory batches (``None``: not read).
                Defaults to ``("collector", "mask")``.
        """

        reward: NestedKey = ("next", "reward")
        shaped_reward: NestedKey = ("next", "shaped_reward")

    _in_key_fields = ("reward",)
    _out_key_fields = ("shaped_reward",)

    def __init__(
        self,
        r_min: float,
        r_max: float,
        lam: float,
        gamma: float,
        *,
        reference: ReturnReference | None = None,
        reference_return: float | None = None,
        policy_return: float | None = None,
        horizon: str = "infinite",
        check_bounds: bool = True,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        done_keys: Sequence[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        mask_key: NestedKey | None = ("collector", "mask"),
    ) -> None:
        if not (math.isfinite(r_min) and math.isfinite(r_max)):
            raise ValueError(f"BoundsShaping: r_min and r_max must be finite, got r_min={r_min}, r_max={r_max}.")
        if not r_max > r_min:
            raise ValueError(f"BoundsShaping: need r_max > r_min, got r_min={r_min}, r_max={r_max}.")
        if not (math.isfinite(lam) and lam >= 0):
            raise ValueError(f"BoundsShaping: lam must be finite and >= 0, got lam={lam}.")
        if horizon not in HORIZONS:
            raise ValueError(f"BoundsShaping: horizon must be one of {HORIZONS}, got horizon={horizon!r}.")
        if not (0.0 <= gamma < 1.0 or (horizon == "episode" and gamma == 1.0)):
            raise ValueError(
                f"BoundsShaping: gamma must be in [0, 1) (or 1 with horizon='episode'), got gamma={gamma}."
            )
        if reference is None and reference_return is None:
            raise ValueError("BoundsShaping: pass reference (exposing j_ref) or reference_return.")
        super().__init__()
        self._init_tensor_keys(
            **self._listed_keys(in_keys=(self._in_key_fields, in_keys), out_keys=(self._out_key_fields, out_keys)),
            done=done_keys, traj_ids=traj_key, mask=mask_key,
        )
        self.r_min, self.r_max = float(r_min), float(r_max)
        self.lam = float(lam)
        self.gamma = float(gamma)
        self.__dict__["reference"] = reference
        self.reference_return = reference_return
        self.policy_return = policy_return
        self.horizon = horizon
        self.check_bounds = check_bounds

    @property
    def reward_key(self) -> NestedKey:
        return self.tensor_keys.reward

    @property
    def shaped_reward_key(self) -> NestedKey:
        return self.tensor_keys.shaped_reward

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward_key, shaped_key = self.reward_key, self.shaped_reward_key
        rewards = read_step_tensor(tensordict, reward_key)
        if self.check_bounds and ((rewards < self.r_min).any() or (rewards > self.r_max).any()):
            raise ValueError(
                f"BoundsShaping: {reward_key!r} has values in [{rewards.min().item():.4g}, "
                f"{rewards.max().item():.4g}], outside the declared bounds [{self.r_min}, {self.r_max}]."
            )
        segments = self.segments(tensordict)
        complete = segments.ends_with_done
        if self.policy_return is not None:
            policy_return = torch.as_tensor(self.policy_return, dtype=torch.float64)
        else:
            if not complete.any():
                raise ValueError(
                    "BoundsShaping: the batch holds no complete trajectory to estimate J(pi) from; "
                    "pass policy_return or collect whole trajectories."
                )
            policy_return = segments.discounted_returns(rewards, self.gamma)[complete].double().mean()
        c = self.reference_return if self.reference_return is not None else self.reference.j_ref
        delta = policy_return - torch.as_tensor(c, dtype=torch.float64)

        if self.horizon == "infinite":
            horizon_sum = torch.tensor(1.0 / (1.0 - self.gamma), dtype=torch.float64)
        else:
            lengths = segments.lengths.double()
            if self.gamma == 1.0:
                sums = lengths
            else:
                sums = (1 - self.gamma**lengths) / (1 - self.gamma)
            horizon_sum = sums[complete].mean() if complete.any() else sums.mean()
        b_min, b_max = self.r_min * horizon_sum, self.r_max * horizon_sum
        r = rewards.double()
        if delta > 0:
            shaping = self.lam * (r - self.r_min) * delta / (policy_return - b_min).clamp_min(1e-12)
        elif delta < 0:
            shaping = self.lam * (self.r_max - r) * delta / (b_max - policy_return).clamp_min(1e-12)
        else:
            shaping = torch.zeros_like(r)
        shaping = torch.where(segments.broadcast(segments.padding), torch.zeros_like(shaping), shaping)
        write_step_tensor(tensordict, shaped_key, (r + shaping).to(rewards.dtype), like=reward_key)
        return tensordict
