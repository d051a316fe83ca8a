"""Vectorised trajectory segmentation of TensorDict batches.

Both batch layouts TorchRL produces are handled by one code path, because in both of them
time runs along the *last* batch dimension:

* ``[*B, T]``: a plain collector batch (or ``env.rollout`` output). Rows are environments;
  trajectory boundaries come from the done/truncated flags, or from
  ``("collector", "traj_ids")`` when present.
* ``[N]``: whole trajectories concatenated by ``Collector(..., traj_format="cat")``. The single
  dimension is a concatenation of trajectories; boundaries come from the trajectory ids.

The batch is flattened row-major, so every trajectory becomes a contiguous run of flat steps
("segment"), numbered in order of appearance. All per-trajectory work is then done with
``index_add``/``gather`` over segment ids: there is no Python loop over trajectories or steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["TrajectorySegments", "segment_batch", "read_step_tensor", "write_step_tensor"]


@dataclass
class TrajectorySegments:
    """Contiguous trajectory segments of a flattened batch.

    Attributes:
        batch_shape: the original batch shape (time last).
        segment_ids: ``[M]`` segment index of every flat step, non-decreasing.
        starts: ``[S]`` flat index of each segment's first step.
        lengths: ``[S]`` number of steps of each segment.
        position: ``[M]`` index of each step within its segment (0 at the first step).
        ends_with_done: ``[S]`` whether the segment's last step is done (or truncated).
        starts_row: ``[S]`` whether the segment begins at the first step of a batch row, i.e.
            it may continue a trajectory that began in an earlier batch.
        ends_row: ``[S]`` whether the segment reaches the last step of a batch row.
        traj_ids: ``[S]`` trajectory id of each segment, when the batch carries trajectory ids.
        row_ids: ``[S]`` flat index of the batch row holding each segment.
        padding: ``[S]`` whether the segment is padding (masked out by the collector's
            ``("collector", "mask")`` in the padded trajectory layout).
    """

    batch_shape: torch.Size
    segment_ids: torch.Tensor
    starts: torch.Tensor
    lengths: torch.Tensor
    position: torch.Tensor
    ends_with_done: torch.Tensor
    starts_row: torch.Tensor
    ends_row: torch.Tensor
    traj_ids: torch.Tensor | None
    row_ids: torch.Tensor
    padding: torch.Tensor

    @property
    def num_segments(self) -> int:
        return self.lengths.numel()

    @property
    def num_steps(self) -> int:
        return self.segment_ids.numel()

    @property
    def ends(self) -> torch.Tensor:
        """``[S]`` flat index of each segment's last step."""
        return self.starts + self.lengths - 1

    def segment_sum(self, values: torch.Tensor) -> torch.Tensor:
        """Sums ``[M]`` per-step values into ``[S]`` per-segment totals."""
        out = values.new_zeros(self.num_segments)
        return out.index_add_(0, self.segment_ids, values)

    def broadcast(self, per_segment: torch.Tensor) -> torch.Tensor:
        """Spreads ``[S]`` per-segment values over their ``[M]`` steps."""
        return per_segment[self.segment_ids]

    def discounted_returns(self, rewards: torch.Tensor, gamma: float) -> torch.Tensor:
        """``[S]`` discounted return ``sum_u gamma**u r_u`` of each segment (Eq. 2).

        Accumulated in float64 so long trajectories keep their precision.
        """
        discounts = torch.pow(
            torch.as_tensor(gamma, dtype=torch.float64, device=rewards.device),
            self.position.to(torch.float64),
        )
        return self.segment_sum(rewards.to(torch.float64) * discounts).to(rewards.dtype)


def _flat_bool(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
    value = tensordict.get(key, None)
    if value is None:
        return None
    value = value.reshape(*tensordict.batch_size, -1)
    return value.any(-1).reshape(-1)


def segment_batch(
    tensordict: TensorDictBase,
    *,
    done_keys: tuple[NestedKey, ...] = (("next", "done"), ("next", "truncated")),
    traj_key: NestedKey | None = ("collector", "traj_ids"),
    mask_key: NestedKey | None = ("collector", "mask"),
) -> TrajectorySegments:
    """Splits a batch into contiguous trajectory segments.

    When ``traj_key`` is present it defines the trajectories (a new segment starts wherever the
    id changes or a batch row starts); otherwise a new segment starts after every step flagged
    by one of ``done_keys``. Time must be the last batch dimension.

    Args:
        tensordict: the batch, of shape ``[*B, T]`` or ``[N]``.
        done_keys: keys whose ``True`` values end a trajectory. Missing keys are skipped, but
            at least one of them (or ``traj_key``) must be present.
        traj_key: key of per-step trajectory ids, or ``None`` to ignore them.
        mask_key: key of the valid-step mask of padded trajectory batches
            (``Collector(..., trajs_per_batch=k, traj_format="padded")``); masked-out steps form
            padding segments. ``None`` ignores it.

    Returns:
        The :class:`TrajectorySegments` of the batch.

    Raises:
        ValueError: if the batch has no batch dimension, or neither trajectory ids nor any done key.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([False, True, False, False, True]).unsqueeze(-1)
        >>> td = TensorDict({("next", "done"): done}, batch_size=[5])
        >>> segment_batch(td).lengths
        tensor([2, 3])
    """
    batch_shape = tensordict.batch_size
    if len(batch_shape) == 0:
        raise ValueError(
            "SRPO transforms need a time dimension: got a TensorDict with batch_size=[] "
            f"and keys {list(tensordict.keys(True, True))[:8]}. Pass a batch of shape [*B, T] "
            "(time last) or a flat batch of whole trajectories with ('collector', 'traj_ids')."
        )
    num_steps = batch_shape.numel()
    time_len = batch_shape[-1]
    device = tensordict.device
    flat_index = torch.arange(num_steps, device=device)
    row_start = (flat_index % time_len) == 0 if time_len > 0 else flat_index.bool()

    step_traj_ids = tensordict.get(traj_key, None) if traj_key is not None else None
    done = None
    for key in done_keys:
        flag = _flat_bool(tensordict, key)
        if flag is not None:
            done = flag if done is None else done | flag
    if step_traj_ids is None and done is None:
        raise ValueError(
            f"Cannot find trajectory boundaries: none of the done keys {list(done_keys)} nor the "
            f"trajectory-id key {traj_key!r} is in the batch."
        )
    if step_traj_ids is not None:
        step_traj_ids = step_traj_ids.reshape(-1)
        new_segment = row_start.clone()
        new_segment[1:] |= step_traj_ids[1:] != step_traj_ids[:-1]
    else:
        new_segment = row_start.clone()
        new_segment[1:] |= done[:-1]
    if done is None:
        done = torch.zeros(num_steps, dtype=torch.bool, device=device)
    mask = _flat_bool(tensordict, mask_key) if mask_key is not None else None
    if mask is not None:
        new_segment[1:] |= mask[1:] != mask[:-1]

    segment_ids = torch.cumsum(new_segment.long(), 0) - 1
    starts = flat_index[new_segment]
    lengths = torch.diff(starts, append=torch.tensor([num_steps], device=device))
    position = flat_index - starts[segment_ids]
    ends = starts + lengths - 1
    padding = ~mask[starts] if mask is not None else torch.zeros_like(starts, dtype=torch.bool)
    return TrajectorySegments(
        batch_shape=batch_shape,
        segment_ids=segment_ids,
        starts=starts,
        lengths=lengths,
        position=position,
        ends_with_done=done[ends] & ~padding,
        starts_row=row_start[starts],
        ends_row=(ends % time_len) == time_len - 1,
        traj_ids=step_traj_ids[starts] if step_traj_ids is not None else None,
        row_ids=starts // time_len,
        padding=padding,
    )


def read_step_tensor(tensordict: TensorDictBase, key: NestedKey, *, check_finite: bool = True) -> torch.Tensor:
    """Reads a per-step scalar entry (e.g. the reward) as a flat ``[M]`` tensor.

    Raises:
        KeyError: naming the key when it is missing.
        ValueError: naming the key when it holds NaN/inf or more than one value per step.
    """
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"SRPO: key {key!r} not found in the batch (available: "
            f"{sorted(map(str, tensordict.keys(True, True)))})."
        )
    batch_numel = tensordict.batch_size.numel()
    if value.numel() != batch_numel:
        raise ValueError(
            f"SRPO: key {key!r} must hold one value per step (shape {tuple(tensordict.batch_size)} "
            f"or {tuple(tensordict.batch_size) + (1,)}), got shape {tuple(value.shape)}."
        )
    flat = value.reshape(-1)
    if check_finite and flat.is_floating_point() and not torch.isfinite(flat).all():
        bad = (~torch.isfinite(flat)).sum().item()
        raise ValueError(f"SRPO: key {key!r} holds {bad} non-finite value(s) (NaN or inf).")
    return flat


def write_step_tensor(
    tensordict: TensorDictBase, key: NestedKey, flat: torch.Tensor, like: NestedKey | None = None
) -> None:
    """Writes a flat ``[M]`` tensor back with the batch shape plus a trailing singleton dim."""
    shape = tuple(tensordict.batch_size) + (1,)
    if like is not None:
        ref = tensordict.get(like, None)
        if ref is not None and ref.numel() == flat.numel():
            shape = tuple(ref.shape)
    tensordict.set(key, flat.reshape(shape))
