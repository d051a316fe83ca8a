"""Rank-based step-level credit assignment of SRPO (paper Sec. IV-B, Eqs. 5-9)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.value.functional import reward2go

from torchrl_srpo.transforms._base import TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import (
    TrajectorySegments,
    read_step_tensor,
    write_step_tensor,
)

__all__ = ["CreditShapingTransform", "RankCreditAssignment", "average_ranks", "proxy_values", "rank_weights"]

PROXIES = ("reward", "return_to_go", "advantage")
CREDITS = ("rank", "uniform")


def _order_preserving_int(values: torch.Tensor) -> torch.Tensor:
    """Maps float32 values to int64 keys in [0, 2**32) with the same order (and -0.0 == 0.0)."""
    bits = values.contiguous().view(torch.int32).to(torch.int64)
    magnitude = bits & 0x7FFFFFFF
    return torch.where(bits < 0, -magnitude, magnitude) + 2**31


def _sorted_groups(values: torch.Tensor, segment_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sorts the steps by (segment, value).

    Returns:
        The sorting permutation, the segment of each sorted step, and a mask of the sorted steps
        that start a new group of equal (segment, value).
    """
    if values.dtype in (torch.float32, torch.float16, torch.bfloat16):
        # One sort of a packed (segment, value) int64 key instead of two stable sorts.
        keys, order = torch.sort((segment_ids << 32) | _order_preserving_int(values.float()))
        new_group = torch.ones_like(keys, dtype=torch.bool)
        new_group[1:] = keys[1:] != keys[:-1]
        return order, keys >> 32, new_group
    by_value = torch.sort(values, stable=True).indices
    order = by_value[torch.sort(segment_ids[by_value], stable=True).indices]
    sorted_segments, sorted_values = segment_ids[order], values[order]
    new_group = torch.ones_like(sorted_segments, dtype=torch.bool)
    new_group[1:] = (sorted_segments[1:] != sorted_segments[:-1]) | (sorted_values[1:] != sorted_values[:-1])
    return order, sorted_segments, new_group


def proxy_values(
    tensordict: TensorDictBase,
    rewards: torch.Tensor,
    segments: TrajectorySegments,
    proxy: str,
    *,
    gamma: float | None = None,
    advantage_key: NestedKey = "advantage",
) -> torch.Tensor:
    """``[M]`` per-step values that order the steps of each trajectory (the rank proxy ``s``).

    Args:
        tensordict: the batch (read for the ``"advantage"`` proxy).
        rewards: ``[M]`` flat rewards.
        segments: the batch's segmentation.
        proxy: ``"reward"``, ``"return_to_go"`` (discounted with ``gamma`` within each segment)
            or ``"advantage"`` (read from ``advantage_key``).
    """
    if proxy == "reward":
        return rewards
    if proxy == "advantage":
        return read_step_tensor(tensordict, advantage_key)
    segment_end = torch.zeros_like(rewards, dtype=torch.bool)
    segment_end[segments.ends] = True
    return reward2go(rewards.unsqueeze(-1), segment_end.unsqueeze(-1), gamma).reshape(-1)


def average_ranks(values: torch.Tensor, segments: TrajectorySegments) -> torch.Tensor:
    """Ascending ranks of ``values`` within each segment, ties sharing their average rank.

    Ranks start at 1 (the lowest value of the segment) and end at the segment's length. One
    lexicographic sort by (segment, value) serves all segments at once.

    Args:
        values: ``[M]`` per-step values (the proxy).
        segments: the batch's segmentation.

    Returns:
        ``[M]`` float ranks.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_srpo.transforms.segments import segment_batch
        >>> td = TensorDict({("next", "done"): torch.tensor([0, 0, 1, 0, 1]).bool()}, [5])
        >>> average_ranks(torch.tensor([3.0, 1.0, 3.0, 5.0, 2.0]), segment_batch(td))
        tensor([2.5000, 1.0000, 2.5000, 2.0000, 1.0000])
    """
    num_steps = values.numel()
    if num_steps == 0:
        return values.new_zeros(0)
    order, sorted_segments, new_group = _sorted_groups(values, segments.segment_ids)
    # Segments are contiguous in flat order, so in sorted order segment s still occupies
    # [starts[s], starts[s] + lengths[s]): the 0-based rank of sorted step i is i - starts[s].
    group_starts = new_group.nonzero().squeeze(-1)
    group_sizes = torch.diff(group_starts, append=group_starts.new_tensor([num_steps]))
    group_first = group_starts - segments.starts[sorted_segments[group_starts]]
    tied_rank = group_first.to(values.dtype) + (group_sizes.to(values.dtype) + 1) / 2
    group_ids = torch.cumsum(new_group, 0) - 1
    return torch.empty_like(values).scatter_(0, order, tied_rank[group_ids])


def rank_weights(
    ranks: torch.Tensor, scores: torch.Tensor, segments: TrajectorySegments, power: float = 1.0
) -> torch.Tensor:
    """Step weights of Eqs. 6-7 with ``rho(k) = k**power``; ``1/T`` where the score is 0.

    High ranks are emphasised when a trajectory's score is positive, low ranks when negative.
    Weights are non-negative and sum to one over each segment.

    Args:
        ranks: ``[M]`` ascending ranks (1 = lowest).
        scores: ``[M]`` the trajectory score broadcast to its steps.
        segments: the batch's segmentation.
        power: the exponent ``p`` of ``rho``; 1 gives the closed form of Eq. 8.
    """
    lengths = segments.broadcast(segments.lengths).to(ranks.dtype)
    emphasised = torch.where(scores < 0, lengths - ranks + 1, ranks)
    rho = emphasised if power == 1.0 else emphasised.pow(power)
    weights = rho / segments.broadcast(segments.segment_sum(rho))
    return torch.where(scores == 0, 1.0 / lengths, weights)


def credit_weights(
    tensordict: TensorDictBase,
    rewards: torch.Tensor,
    segments: TrajectorySegments,
    scores: torch.Tensor,
    *,
    credit: str,
    proxy: str,
    power: float,
    gamma: float | None = None,
    advantage_key: NestedKey | None = None,
) -> torch.Tensor:
    """How a trajectory's score is spread over its steps: ``1/T`` (``credit="uniform"``) or the
    rank weights of Eqs. 6-7 over the ``proxy``'s average ranks (``credit="rank"``).

    Args:
        tensordict: the batch (the proxy may read its advantage).
        rewards: ``[M]`` per-step rewards.
        segments: the batch's segmentation.
        scores: ``[M]`` the score (or only its sign) broadcast to the steps.
        credit, proxy, power, gamma, advantage_key: as :class:`RankCreditAssignment` takes them.
    """
    if credit == "uniform":
        return 1.0 / segments.broadcast(segments.lengths).to(rewards.dtype)
    ranks = average_ranks(proxy_values(tensordict, rewards, segments, proxy, gamma=gamma, advantage_key=advantage_key),
                          segments)
    return rank_weights(ranks, scores, segments, power)


def scaled_shaping(
    scores: torch.Tensor | float, weights: torch.Tensor, lam: float, lam_scale: object | None, max_shaping: float | None
) -> torch.Tensor:
    """``lam * g * w`` (``lam`` in units of ``lam_scale.sigma_j`` when given), clipped to ``max_shaping``."""
    if lam_scale is not None:
        lam = lam * float(lam_scale.sigma_j)
    shaping = lam * scores * weights
    return shaping if max_shaping is None else shaping.clamp(-max_shaping, max_shaping)


class CreditShapingTransform(TrajectoryBatchTransform):
    """The options shared by the transforms that spread a score over a trajectory's steps.

    :class:`RankCreditAssignment` and :class:`~torchrl_srpo.ProbeScoreShaping` both shape the
    reward with ``lam * g * w``, ``w`` from :func:`credit_weights`; this base checks and stores
    the arguments that define ``w`` and the scale of ``lam``.
    """

    def _set_credit_options(
        self,
        *,
        lam: float,
        proxy: str,
        proxies: Sequence[str],
        credit: str,
        power: float,
        gamma: float | None,
        max_shaping: float | None,
        lam_scale: object | None,
    ) -> None:
        """Checks and stores the credit options.

        Raises:
            ValueError / TypeError: naming the transform and the argument at fault.
        """
        name = type(self).__name__
        if not (math.isfinite(lam) and lam >= 0):
            raise ValueError(f"{name}: lam must be finite and >= 0, got lam={lam}.")
        if proxy not in proxies:
            raise ValueError(f"{name}: proxy must be one of {tuple(proxies)}, got proxy={proxy!r}.")
        if credit not in CREDITS:
            raise ValueError(f"{name}: credit must be one of {CREDITS}, got credit={credit!r}.")
        if not (math.isfinite(power) and power > 0):
            raise ValueError(f"{name}: power must be finite and > 0, got power={power}.")
        if proxy == "return_to_go" and gamma is None:
            raise ValueError(f"{name}: proxy='return_to_go' needs gamma.")
        if gamma is not None and not 0.0 <= gamma <= 1.0:
            raise ValueError(f"{name}: gamma must be in [0, 1], got gamma={gamma}.")
        if max_shaping is not None and not (math.isfinite(max_shaping) and max_shaping > 0):
            raise ValueError(f"{name}: max_shaping must be finite and > 0 (or None), got max_shaping={max_shaping}.")
        if lam_scale is not None and not hasattr(lam_scale, "sigma_j"):
            raise TypeError(
                f"{name}: lam_scale {type(lam_scale).__name__} has no attribute 'sigma_j'; "
                "pass a ReferencePolicy (or an object exposing sigma_j) or None."
            )
        self.lam = float(lam)
        self.proxy = proxy
        self.power = float(power)
        self.credit = credit
        self.gamma = None if gamma is None else float(gamma)
        # Not a module attribute: a ReferencePolicy must not be registered (and saved) twice.
        self.__dict__["lam_scale"] = lam_scale
        self.max_shaping = None if max_shaping is None else float(max_shaping)

    def _credit_repr(self) -> str:
        return f"lam={self.lam}, proxy={self.proxy!r}, power={self.power}, credit={self.credit!r}"


class RankCreditAssignment(CreditShapingTransform):
    """Spreads each trajectory's self-reflection score over its steps and shapes the reward.

    Reads the per-step score ``g`` written by :class:`SelfReflectionScore` and computes weights
    ``w`` from the ascending ranks of a per-step proxy within each trajectory (ties get their
    average rank), with ``rho(k) = k**power`` (Eqs. 6-7; Eq. 8 for ``power=1``): high ranks get
    more weight when ``g > 0``, low ranks when ``g < 0``, and ``w = 1/T`` when ``g = 0``. The
    weights of a trajectory sum to one, so its total shaping is ``lam * g``. It writes the
    weights and the shaped reward ``r + lam * g * w`` (Eq. 9) to a *new* key, so the
    environment's reward is never rewritten. Point the loss at it, e.g.
    ``ClipPPOLoss(...).set_keys(reward="shaped_reward")`` (GAE then reads
    ``("next", "shaped_reward")``).

    Steps whose ``valid`` entry is ``False`` (trajectories cut by the batch, see
    :class:`SelfReflectionScore`) get weight 0 and keep their raw reward.

    Its keys are set as the loss's are, with :meth:`set_keys` (the names are the fields of
    ``_AcceptedKeys``), e.g. ``credit.set_keys(shaped_reward=("next", "my_reward"))``; the key
    arguments below do the same at construction.

    Args:
        lam: the reflection coefficient ``lambda >= 0``.
        proxy: what orders the steps: ``"reward"`` (default), ``"return_to_go"``
            (discounted with ``gamma``) or ``"advantage"`` (reads ``advantage_key``, so the
            advantage must have been computed before this transform runs).
        power: exponent ``p > 0`` of ``rho(k) = k**p``.
        credit: ``"rank"`` (default) or ``"uniform"`` (``w = 1/T`` always: the paper's
            trajectory-level shaping ablation).
        gamma: discount of the ``"return_to_go"`` proxy (required for it).
        lam_scale: if given (e.g. a :class:`~torchrl_srpo.ReferencePolicy`), ``lam`` is in units of
            its current return dispersion ``sigma_j``: the shaping is ``lam * sigma_J * g * w``, so
            a trajectory's total shaping is ``lam * sigma_J * g`` (``~ lam * (G - J_ref)`` when
            unclipped), whatever the reward scale. ``None`` (default): ``lam`` in reward units,
            as in the paper.
        max_shaping: if given, ``lam * g * w`` is clipped to ``[-max_shaping, max_shaping]``
            (an absolute bound, in reward units).
        max_shaping_advantage_multiple: if given (``c > 0``), ``lam * g * w`` is clipped to
            ``[-c * m, c * m]`` with ``m`` a running mean of the advantage magnitude ``|A|``
            (the paper's practical note iii: "clip to a small multiple of the typical
            advantage magnitude"). ``m`` is an EMA, over calls, of the batch's mean ``|A|``:
            fed by batches that carry ``advantage_key`` when they reach this transform, and by
            :meth:`observe_advantage` (call it after the advantage is computed, e.g. after GAE
            on the shaped reward, so the next batch is clipped to it). Until an advantage has
            been seen (always, for off-policy losses that compute none), ``m`` is the running
            per-step reward scale instead: an EMA of the batch's mean absolute deviation
            ``mean |r - mean(r)|``. Both statistics are buffers, so ``state_dict`` holds them.
            Both bounds apply when both are given.
        advantage_scale_beta: EMA coefficient, in ``[0, 1)``, of the two running scales (the
            first observation sets a scale directly).
        in_keys: ``[reward_key, score_key, valid_key]``. Defaults to
            ``[("next", "reward"), "srpo_score", "srpo_valid"]``. A missing valid key means all
            steps are valid.
        out_keys: ``[weight_key, shaped_reward_key]``. Defaults to
            ``["srpo_weight", ("next", "shaped_reward")]``.
        advantage_key: key of the advantage proxy. Defaults to ``"advantage"``.
        done_keys: keys marking the last step of a trajectory. Defaults to
            ``[("next", "done"), ("next", "truncated")]``.
        traj_key: per-step trajectory ids, used when present. Defaults to
            ``("collector", "traj_ids")``.
        mask_key: valid-step mask of padded trajectory batches; padding gets weight 0.
            Defaults to ``("collector", "mask")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(
        ...     {"next": {"reward": torch.tensor([[0.0], [2.0], [1.0]]),
        ...               "done": torch.tensor([[False], [False], [True]])},
        ...      "srpo_score": torch.full((3, 1), 1.5)},
        ...     batch_size=[3],
        ... )
        >>> td = RankCreditAssignment(lam=1.0)(td)
        >>> td["srpo_weight"].squeeze(-1)  # ranks 1, 3, 2 -> rank / (T (T + 1) / 2)
        tensor([0.1667, 0.5000, 0.3333])
        >>> td["next", "shaped_reward"].squeeze(-1)
        tensor([0.2500, 2.7500, 1.5000])

        The same, written to ``("next", "my_reward")``:

        >>> credit = RankCreditAssignment(lam=1.0).set_keys(shaped_reward=("next", "my_reward"))
        >>> credit(td)["next", "my_reward"].squeeze(-1)
        tensor([0.2500, 2.7500, 1.5000])
        >>> credit.out_keys
        ['srpo_weight', ('next', 'my_reward')]

        Clipped to ``c = 0.5`` times the running advantage magnitude (here ``mean |A| = 1``):

        >>> credit = RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=0.5)
        >>> credit.observe_advantage(torch.tensor([1.0, -1.0]))
        >>> td = credit(td)
        >>> (td["next", "shaped_reward"] - td["next", "reward"]).squeeze(-1)
        tensor([0.2500, 0.5000, 0.5000])
    """

    @dataclass
    class _AcceptedKeys(CreditShapingTransform._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            reward (NestedKey): the environment's per-step reward. Defaults to ``("next", "reward")``.
            score (NestedKey): the self-reflection score ``g`` of each step's trajectory.
                Defaults to ``"srpo_score"``.
            valid (NestedKey): the complete-trajectory flag; a missing entry means all steps are
                valid. Defaults to ``"srpo_valid"``.
            weight (NestedKey): where the step weights ``w`` are written. Defaults to ``"srpo_weight"``.
            shaped_reward (NestedKey): where ``r + lam * g * w`` is written.
                Defaults to ``("next", "shaped_reward")``.
            advantage (NestedKey): the advantage read by ``proxy="advantage"`` and by the relative
                clip. Defaults to ``"advantage"``.
            done (sequence of NestedKey): the keys marking the last step of a trajectory.
                Defaults to ``(("next", "done"), ("next", "truncated"))``.
            traj_ids (NestedKey): per-step trajectory ids, used when present (``None``: not read).
                Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): valid-step mask of padded trajectory batches (``None``: not read).
                Defaults to ``("collector", "mask")``.
        """

        reward: NestedKey = ("next", "reward")
        score: NestedKey = "srpo_score"
        valid: NestedKey = "srpo_valid"
        weight: NestedKey = "srpo_weight"
        shaped_reward: NestedKey = ("next", "shaped_reward")
        advantage: NestedKey = "advantage"

    _in_key_fields = ("reward", "score", "valid")
    _out_key_fields = ("weight", "shaped_reward")

    def __init__(
        self,
        lam: float,
        proxy: str = "reward",
        power: float = 1.0,
        credit: str = "rank",
        *,
        gamma: float | None = None,
        lam_scale: object | None = None,
        max_shaping: float | None = None,
        max_shaping_advantage_multiple: float | None = None,
        advantage_scale_beta: float = 0.9,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        advantage_key: NestedKey = "advantage",
        done_keys: Sequence[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        mask_key: NestedKey | None = ("collector", "mask"),
    ) -> None:
        if max_shaping_advantage_multiple is not None and not (
            math.isfinite(max_shaping_advantage_multiple) and max_shaping_advantage_multiple > 0
        ):
            raise ValueError(
                "RankCreditAssignment: max_shaping_advantage_multiple must be finite and > 0, got "
                f"max_shaping_advantage_multiple={max_shaping_advantage_multiple}."
            )
        if not 0.0 <= advantage_scale_beta < 1.0:
            raise ValueError(
                f"RankCreditAssignment: advantage_scale_beta must be in [0, 1), got {advantage_scale_beta}."
            )
        super().__init__()
        self._init_tensor_keys(
            **self._listed_keys(in_keys=(self._in_key_fields, in_keys), out_keys=(self._out_key_fields, out_keys)),
            advantage=advantage_key, done=done_keys, traj_ids=traj_key, mask=mask_key,
        )
        self._set_credit_options(lam=lam, proxy=proxy, proxies=PROXIES, credit=credit, power=power, gamma=gamma,
                                 max_shaping=max_shaping, lam_scale=lam_scale)
        self.max_shaping_advantage_multiple = (
            None if max_shaping_advantage_multiple is None else float(max_shaping_advantage_multiple)
        )
        self.advantage_scale_beta = float(advantage_scale_beta)
        # Running scales of the relative clip (checkpointed with the module's state_dict); a
        # count of 0 means "not observed yet".
        self.register_buffer("advantage_scale", torch.zeros((), dtype=torch.float64))
        self.register_buffer("advantage_scale_count", torch.zeros((), dtype=torch.long))
        self.register_buffer("reward_scale", torch.zeros((), dtype=torch.float64))
        self.register_buffer("reward_scale_count", torch.zeros((), dtype=torch.long))

    @property
    def reward_key(self) -> NestedKey:
        return self.tensor_keys.reward

    @property
    def score_key(self) -> NestedKey:
        return self.tensor_keys.score

    @property
    def valid_key(self) -> NestedKey:
        return self.tensor_keys.valid

    @property
    def weight_key(self) -> NestedKey:
        return self.tensor_keys.weight

    @property
    def shaped_reward_key(self) -> NestedKey:
        return self.tensor_keys.shaped_reward

    @property
    def advantage_key(self) -> NestedKey:
        return self.tensor_keys.advantage

    @staticmethod
    @torch.no_grad()
    def _update_scale(scale: torch.Tensor, count: torch.Tensor, value: torch.Tensor, beta: float) -> None:
        value = value.to(scale)
        if bool(count == 0):
            scale.copy_(value)
        else:
            scale.mul_(beta).add_((1.0 - beta) * value)
        count.add_(1)

    def observe_advantage(self, advantage: torch.Tensor | TensorDictBase) -> None:
        """Feeds the running advantage magnitude with a batch's mean ``|A|``.

        Args:
            advantage: the advantages, or a tensordict holding them at ``advantage_key``.
                Non-finite entries (none in a sound batch) are ignored.
        """
        if isinstance(advantage, TensorDictBase):
            advantage = advantage.get(self.advantage_key)
        magnitude = advantage.detach().abs().reshape(-1)
        magnitude = magnitude[torch.isfinite(magnitude)]
        if magnitude.numel():
            self._update_scale(self.advantage_scale, self.advantage_scale_count, magnitude.mean(),
                               self.advantage_scale_beta)

    @property
    def shaping_bound_scale(self) -> torch.Tensor | None:
        """The scale ``m`` the relative clip multiplies: running ``|A|``, else the reward scale, else ``None``."""
        if bool(self.advantage_scale_count > 0):
            return self.advantage_scale
        if bool(self.reward_scale_count > 0):
            return self.reward_scale
        return None

    def _clip_relative(
        self, tensordict: TensorDictBase, rewards: torch.Tensor, shaping: torch.Tensor, steps: torch.Tensor
    ) -> torch.Tensor:
        if self.advantage_key in tensordict.keys(True):
            self.observe_advantage(read_step_tensor(tensordict, self.advantage_key)[steps])
        real = rewards[steps]
        if real.numel():
            self._update_scale(self.reward_scale, self.reward_scale_count, (real - real.mean()).abs().mean(),
                               self.advantage_scale_beta)
        scale = self.shaping_bound_scale
        if scale is None:
            return shaping
        bound = (self.max_shaping_advantage_multiple * scale).to(shaping)
        return torch.maximum(torch.minimum(shaping, bound), -bound)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.score_key not in tensordict.keys(True):
            # torchrl runs a chain's inverse passes (a replay buffer's writes) from last to first.
            raise KeyError(
                f"RankCreditAssignment: the batch has no score {self.score_key!r} to spread. In a replay buffer, "
                "torchrl runs the transforms' write passes last to first, so Compose(SelfReflectionScore, "
                "RankCreditAssignment) would run the credit first: append torchrl_srpo.SRPO, which holds both, or "
                "append RankCreditAssignment before SelfReflectionScore."
            )
        return super()._inv_call(tensordict)

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        rewards = read_step_tensor(tensordict, self.reward_key)
        scores = read_step_tensor(tensordict, self.score_key).to(rewards.dtype)
        valid = tensordict.get(self.valid_key, None)
        segments = self.segments(tensordict)
        weights = credit_weights(tensordict, rewards, segments, scores, credit=self.credit, proxy=self.proxy,
                                 power=self.power, gamma=self.gamma, advantage_key=self.advantage_key)
        unshaped = segments.broadcast(segments.padding)
        if valid is not None:
            unshaped = unshaped | ~valid.reshape(-1).bool()
        weights = torch.where(unshaped, torch.zeros_like(weights), weights)
        shaping = scaled_shaping(scores, weights, self.lam, self.lam_scale, self.max_shaping)
        if self.max_shaping_advantage_multiple is not None:
            shaping = self._clip_relative(tensordict, rewards, shaping, ~segments.broadcast(segments.padding))
        write_step_tensor(tensordict, self.weight_key, weights, like=self.reward_key)
        write_step_tensor(tensordict, self.shaped_reward_key, rewards + shaping, like=self.reward_key)
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self._credit_repr()}, max_shaping={self.max_shaping}, "
            f"max_shaping_advantage_multiple={self.max_shaping_advantage_multiple})"
        )
