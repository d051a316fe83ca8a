"""The self-reflection score of SRPO (paper Sec. IV-A, Eqs. 2-4)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_srpo.transforms._base import TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import (
    TrajectorySegments,
    complete_trajectories,
    flagged_starts,
    read_step_tensor,
    write_step_tensor,
)

__all__ = ["ReturnReference", "SelfReflectionScore"]


@runtime_checkable
class ReturnReference(Protocol):
    """What :class:`SelfReflectionScore` needs from a reference: ``j_ref`` and ``sigma_j``.

    :class:`~torchrl_srpo.modules.ReferencePolicy` is one. An object may also expose
    ``initialized`` (bool) and ``observe(returns)``; then the first batch initialises it
    (Algorithm 1, line 1) and ``update_reference=True`` feeds it every batch's returns.
    """

    @property
    def j_ref(self) -> torch.Tensor | float: ...

    @property
    def sigma_j(self) -> torch.Tensor | float: ...


class SelfReflectionScore(TrajectoryBatchTransform):
    """Scores every trajectory of a batch against a reference policy's return.

    For each complete trajectory ``i`` it computes the discounted return
    ``G_i = sum_u gamma**u r_{i,u}`` (Eq. 2), the improvement ``Delta_i = G_i - J_ref`` (Eq. 3)
    and the self-reflection score ``g_i = clip(Delta_i / (sigma_J + eps), -g_max, g_max)``
    (Eq. 4), and writes ``G_i`` and ``g_i`` on each of the trajectory's steps.

    Trajectories are read from ``("collector", "traj_ids")`` when present, otherwise from the
    done flags along the last (time) batch dimension, so both a ``[*B, T]`` collector batch and
    a flat ``[N]`` batch of whole trajectories work.

    **Trajectories cut by the batch** are never scored as if complete. A trajectory is complete
    when its last step is done (terminated or truncated) *and* it did not begin in an earlier
    batch. Where the batch carries :class:`~torchrl.envs.transforms.InitTracker`'s ``"is_init"``
    flag, a trajectory began in this batch iff its first step is flagged. Otherwise the
    transform remembers the trajectories left open at the end of each call (by trajectory id,
    or by batch row when there are no ids), so the head of such a trajectory in the next batch
    is recognised as a continuation. Steps of incomplete trajectories get
    ``score = 0`` and ``valid = False``; :class:`RankCreditAssignment` gives them weight 0, i.e.
    they are left unshaped. Call :meth:`reset_trajectory_memory` when switching data streams.

    ``J_ref`` and ``sigma_J`` are read from ``reference`` and held fixed within the call, as the
    paper prescribes. After scoring, the batch's complete returns are passed to
    ``reference.observe`` (when the reference has one, as :class:`~torchrl_srpo.ReferencePolicy`
    does): they move ``sigma_J`` and become the next hard copy's ``J_ref``. With
    ``update_reference=False`` they do not, and ``J_ref`` stays at the first batch's estimate. If
    the reference reports ``initialized=False`` it is initialised from this batch's returns first.

    Its keys are set as a torchrl loss's are, with :meth:`set_keys` (the names are the fields of
    ``_AcceptedKeys``); the key arguments below do the same at construction.

    Args:
        reference: any object exposing ``j_ref`` and ``sigma_j`` (see :class:`ReturnReference`).
        gamma: discount factor of Eq. 2.
        g_max: clipping threshold of the score (paper: in [1, 3]). Must be > 0.
        eps: the epsilon of Eq. 4. Must be > 0.
        in_keys: ``[reward_key]``. Defaults to ``[("next", "reward")]``.
        out_keys: ``[return_key, score_key, valid_key]``. Defaults to
            ``["srpo_return", "srpo_score", "srpo_valid"]``.
        done_keys: keys marking the last step of a trajectory. Defaults to
            ``[("next", "done"), ("next", "truncated")]``.
        traj_key: per-step trajectory ids, used when present. Defaults to
            ``("collector", "traj_ids")``; ``None`` ignores them.
        mask_key: valid-step mask of padded trajectory batches; padding is never scored.
            Defaults to ``("collector", "mask")``.
        init_key: the episode-start flag written by ``InitTracker``; used when present.
        update_reference: call ``reference.observe(returns)`` with the returns of this batch's
            complete trajectories after scoring (default; skipped for a reference without
            ``observe``). ``False`` freezes ``sigma_J`` and ``J_ref`` at their first estimate.
        track_open_trajectories: remember trajectories cut by the batch end (see above).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from types import SimpleNamespace
        >>> ref = SimpleNamespace(j_ref=1.0, sigma_j=0.5)
        >>> score = SelfReflectionScore(ref, gamma=1.0)
        >>> done = torch.tensor([[False, True, False, True]]).unsqueeze(-1)
        >>> reward = torch.tensor([[1.0, 1.0, 0.0, 0.5]]).unsqueeze(-1)
        >>> td = TensorDict({"next": {"reward": reward, "done": done}}, batch_size=[1, 4])
        >>> score(td)["srpo_score"].squeeze(-1)
        tensor([[ 2.,  2., -1., -1.]])

        Reading the reward from ``("next", "cost")`` and writing the score to ``"g"``:

        >>> score = SelfReflectionScore(ref, gamma=1.0).set_keys(reward=("next", "cost"), score="g")
        >>> td = TensorDict({"next": {"cost": reward, "done": done}}, batch_size=[1, 4])
        >>> score(td)["g"].squeeze(-1)
        tensor([[ 2.,  2., -1., -1.]])
        >>> score.in_keys, score.out_keys
        ([('next', 'cost')], ['srpo_return', 'g', 'srpo_valid'])
    """

    @dataclass
    class _AcceptedKeys(TrajectoryBatchTransform._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            reward (NestedKey): the per-step reward that is discounted into ``G``.
                Defaults to ``("next", "reward")``.
            discounted_return (NestedKey): where the trajectory's return ``G`` is written.
                Defaults to ``"srpo_return"``.
            score (NestedKey): where the self-reflection score ``g`` is written.
                Defaults to ``"srpo_score"``.
            valid (NestedKey): where the complete-trajectory flag is written.
                Defaults to ``"srpo_valid"``.
            is_init (NestedKey): InitTracker's episode-start flag, used when present
                (``None``: not read). Defaults to ``"is_init"``.
            done (sequence of NestedKey): the keys marking the last step of a trajectory.
                Defaults to ``(("next", "done"), ("next", "truncated"))``.
            traj_ids (NestedKey): per-step trajectory ids, used when present (``None``: not read).
                Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): valid-step mask of padded trajectory batches (``None``: not read).
                Defaults to ``("collector", "mask")``.
        """

        reward: NestedKey = ("next", "reward")
        discounted_return: NestedKey = "srpo_return"
        score: NestedKey = "srpo_score"
        valid: NestedKey = "srpo_valid"
        is_init: NestedKey | None = "is_init"

    _in_key_fields = ("reward",)
    _out_key_fields = ("discounted_return", "score", "valid")
    _optional_key_fields = TrajectoryBatchTransform._optional_key_fields | {"is_init"}

    def __init__(
        self,
        reference: ReturnReference,
        gamma: float,
        g_max: float = 2.0,
        eps: float = 1e-8,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        done_keys: Sequence[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        mask_key: NestedKey | None = ("collector", "mask"),
        init_key: NestedKey | None = "is_init",
        update_reference: bool = True,
        track_open_trajectories: bool = True,
    ) -> None:
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"SelfReflectionScore: gamma must be in [0, 1], got gamma={gamma}.")
        if not (math.isfinite(g_max) and g_max > 0):
            raise ValueError(f"SelfReflectionScore: g_max must be finite and > 0, got g_max={g_max}.")
        if not (math.isfinite(eps) and eps > 0):
            raise ValueError(f"SelfReflectionScore: eps must be finite and > 0, got eps={eps}.")
        for name in ("j_ref", "sigma_j"):
            if not hasattr(reference, name):
                raise TypeError(
                    f"SelfReflectionScore: reference {type(reference).__name__} has no attribute "
                    f"{name!r}; pass a ReferencePolicy or an object exposing j_ref and sigma_j."
                )
        super().__init__()
        self._init_tensor_keys(
            **self._listed_keys(in_keys=(self._in_key_fields, in_keys), out_keys=(self._out_key_fields, out_keys)),
            done=done_keys, traj_ids=traj_key, mask=mask_key, is_init=init_key,
        )
        # Not a module attribute: a ReferencePolicy is an nn.Module and must not be registered
        # (and checkpointed) twice.
        self.__dict__["reference"] = reference
        self.gamma = float(gamma)
        self.g_max = float(g_max)
        self.eps = float(eps)
        self.update_reference = update_reference
        self.track_open_trajectories = track_open_trajectories
        self.last_returns: torch.Tensor | None = None
        self.reset_trajectory_memory()

    @property
    def reward_key(self) -> NestedKey:
        return self.tensor_keys.reward

    @property
    def return_key(self) -> NestedKey:
        return self.tensor_keys.discounted_return

    @property
    def score_key(self) -> NestedKey:
        return self.tensor_keys.score

    @property
    def valid_key(self) -> NestedKey:
        return self.tensor_keys.valid

    @property
    def init_key(self) -> NestedKey | None:
        return self.tensor_keys.is_init

    def reset_trajectory_memory(self) -> None:
        """Forgets the trajectories left open by the previous batch."""
        self._open_traj_ids: torch.Tensor | None = None
        self._open_rows: torch.Tensor | None = None

    def _continues_earlier_batch(self, segments: TrajectorySegments) -> torch.Tensor:
        continuation = torch.zeros_like(segments.starts_row)
        if segments.traj_ids is not None and self._open_traj_ids is not None:
            open_ids = self._open_traj_ids.to(segments.traj_ids.device)
            continuation = segments.starts_row & torch.isin(segments.traj_ids, open_ids)
        elif (
            segments.traj_ids is None
            and self._open_rows is not None
            and self._open_rows.numel() == segments.batch_shape[:-1].numel()
        ):
            continuation = segments.starts_row & self._open_rows.to(segments.row_ids.device)[segments.row_ids]
        return continuation

    def _remember_open(self, segments: TrajectorySegments) -> None:
        left_open = segments.ends_row & ~segments.ends_with_done & ~segments.padding
        if segments.traj_ids is not None:
            self._open_traj_ids = segments.traj_ids[left_open]
            self._open_rows = None
        else:
            num_rows = segments.batch_shape[:-1].numel()
            open_rows = torch.zeros(num_rows, dtype=torch.bool, device=left_open.device)
            open_rows[segments.row_ids[left_open]] = True
            self._open_rows = open_rows
            self._open_traj_ids = None

    def complete_trajectories(self, tensordict: TensorDictBase) -> tuple[TrajectorySegments, torch.Tensor]:
        """Segments the batch and tells which segments are complete trajectories.

        Does not update the memory of open trajectories.
        """
        segments = self.segments(tensordict)
        complete = complete_trajectories(tensordict, segments, self.init_key)
        if flagged_starts(tensordict, segments, self.init_key) is None and self.track_open_trajectories:
            complete = complete & ~self._continues_earlier_batch(segments)
        return segments, complete

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        rewards = read_step_tensor(tensordict, self.reward_key)
        segments, complete = self.complete_trajectories(tensordict)
        if self.track_open_trajectories:
            self._remember_open(segments)
        returns = segments.discounted_returns(rewards, self.gamma)
        complete_returns = returns[complete]
        self.last_returns = complete_returns

        reference = self.reference
        observed = False
        if not getattr(reference, "initialized", True) and complete_returns.numel() > 0:
            reference.observe(complete_returns)
            observed = True
        j_ref = torch.as_tensor(reference.j_ref, dtype=returns.dtype, device=returns.device)
        sigma_j = torch.as_tensor(reference.sigma_j, dtype=returns.dtype, device=returns.device)
        scores = ((returns - j_ref) / (sigma_j + self.eps)).clamp(-self.g_max, self.g_max)
        scores = torch.where(complete, scores, torch.zeros_like(scores))
        if self.update_reference and not observed and complete_returns.numel() > 0 and hasattr(reference, "observe"):
            reference.observe(complete_returns)

        write_step_tensor(tensordict, self.return_key, segments.broadcast(returns), like=self.reward_key)
        write_step_tensor(tensordict, self.score_key, segments.broadcast(scores), like=self.reward_key)
        write_step_tensor(tensordict, self.valid_key, segments.broadcast(complete), like=self.reward_key)
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(gamma={self.gamma}, g_max={self.g_max}, eps={self.eps}, "
            f"reward_key={self.reward_key}, out_keys={self.out_keys})"
        )
