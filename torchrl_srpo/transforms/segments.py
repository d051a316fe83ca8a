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

import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["TrajectorySegments", "complete_trajectories", "flagged_starts", "key_under_next", "segment_batch",
           "read_step_tensor", "write_step_tensor"]


def key_under_next(key: NestedKey, what: str) -> NestedKey:
    """The part of ``key`` below ``"next"``: how torchrl's losses and value estimators name a reward.

    Args:
        key: a reward entry of a collected batch, e.g. ``("next", "shaped_reward")``.
        what: names the key in the error (e.g. ``"SRPO: the shaped_reward key"``).

    Raises:
        ValueError: ``key`` does not sit under ``"next"``.

    Examples:
        >>> key_under_next(("next", "shaped_reward"), "the shaped reward")
        'shaped_reward'
        >>> key_under_next(("next", "agent", "reward"), "the reward")
        ('agent', 'reward')
    """
    if not (isinstance(key, tuple) and len(key) > 1 and key[0] == "next"):
        raise ValueError(f"{what} must sit under 'next' (where torchrl's losses read rewards), got {key!r}.")
    return key[1] if len(key) == 2 else key[1:]


@dataclass
class TrajectorySegments:
    """Contiguous trajectory segments of a flattened batch.

    Attributes:
        batch_shape: the original batch shape (time last).
        segment_ids: ``[M]`` segment index of every flat step, non-decreasing.
        starts: ``[S]`` flat index of each segment's first step.
        lengths: ``[S]`` number of steps of each segment.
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
    ends_with_done: torch.Tensor
    starts_row: torch.Tensor
    ends_row: torch.Tensor
    traj_ids: torch.Tensor | None
    row_ids: torch.Tensor
    padding: torch.Tensor
    _position: torch.Tensor | None = field(default=None, repr=False)

    @property
    def position(self) -> torch.Tensor:
        """``[M]`` index of each step within its segment (0 at the first step)."""
        if self._position is None:
            flat_index = torch.arange(self.num_steps, device=self.segment_ids.device)
            self._position = flat_index - self.starts[self.segment_ids]
        return self._position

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
        """``[S]`` discounted return ``sum_u gamma**u r_u`` of each segment (Eq. 2)."""
        if gamma == 1.0:
            return self.segment_sum(rewards)
        discounts = torch.pow(
            torch.as_tensor(gamma, dtype=rewards.dtype, device=rewards.device), self.position.to(rewards.dtype)
        )
        return self.segment_sum(rewards * discounts)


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
        ValueError: if the batch has no batch dimension, no step (e.g. ``[0, T]``, ``[B, 0]``), or
            neither trajectory ids nor any done key.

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
    if batch_shape.numel() == 0:
        raise ValueError(
            f"SRPO transforms got an empty batch (batch_size={list(batch_shape)}): every batch dimension, "
            "time included, needs at least one step."
        )
    step_traj_ids = tensordict.get(traj_key, None) if traj_key is not None else None
    flags = {key: tensordict.get(key, None) for key in done_keys}
    mask = tensordict.get(mask_key, None) if mask_key is not None else None
    if step_traj_ids is None and all(flag is None for flag in flags.values()):
        raise ValueError(
            f"Cannot find trajectory boundaries: none of the done keys {list(done_keys)} nor the "
            f"trajectory-id key {traj_key!r} is in the batch."
        )
    sources = (step_traj_ids, mask, *flags.values())
    cached = _CACHE.lookup(batch_shape, sources)
    if cached is not None:
        return cached
    segments = _segment(batch_shape, tensordict.device, step_traj_ids, mask, list(flags.values()))
    _CACHE.store(batch_shape, sources, segments)
    return segments


def _segment(
    batch_shape: torch.Size,
    device: torch.device | None,
    step_traj_ids: torch.Tensor | None,
    mask: torch.Tensor | None,
    flags: list[torch.Tensor | None],
) -> TrajectorySegments:
    num_steps = batch_shape.numel()
    time_len = batch_shape[-1]
    num_rows = num_steps // time_len if time_len else 0
    row_start = torch.zeros(num_rows, time_len, dtype=torch.bool, device=device)
    row_start[:, 0] = True
    row_start = row_start.reshape(-1)

    done = None
    for flag in flags:
        if flag is not None:
            flag = flag.reshape(num_steps, -1).any(-1)
            done = flag if done is None else done | flag
    new_segment = row_start
    if step_traj_ids is not None:
        step_traj_ids = step_traj_ids.reshape(-1)
        new_segment[1:] |= step_traj_ids[1:] != step_traj_ids[:-1]
    else:
        new_segment[1:] |= done[:-1]
    if done is None:
        done = torch.zeros(num_steps, dtype=torch.bool, device=device)
    if mask is not None:
        mask = mask.reshape(num_steps, -1).any(-1)
        new_segment[1:] |= mask[1:] != mask[:-1]

    segment_ids = torch.cumsum(new_segment, 0) - 1
    starts = new_segment.nonzero().squeeze(-1)
    lengths = torch.diff(starts, append=starts.new_tensor([num_steps]))
    ends = starts + lengths - 1
    padding = ~mask[starts] if mask is not None else torch.zeros_like(starts, dtype=torch.bool)
    return TrajectorySegments(
        batch_shape=batch_shape,
        segment_ids=segment_ids,
        starts=starts,
        lengths=lengths,
        ends_with_done=done[ends] & ~padding,
        starts_row=(starts % time_len) == 0,
        ends_row=(ends % time_len) == time_len - 1,
        traj_ids=step_traj_ids[starts] if step_traj_ids is not None else None,
        row_ids=starts // time_len,
        padding=padding,
    )


class _SegmentCache:
    """Remembers the last few segmentations, keyed by the identity and version of their inputs.

    The SRPO transforms run one after the other on the same batch; this spares the second one
    the segmentation. An entry is reused only while every input tensor is the same object at
    the same in-place version (so a modified or replaced done/id tensor is segmented anew).
    """

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._entries: OrderedDict = OrderedDict()

    @staticmethod
    def _key(batch_shape, sources):
        return (tuple(batch_shape),) + tuple(
            None if t is None else (id(t), t._version, t.data_ptr(), tuple(t.shape)) for t in sources
        )

    def lookup(self, batch_shape, sources) -> TrajectorySegments | None:
        entry = self._entries.get(self._key(batch_shape, sources))
        if entry is None:
            return None
        refs, segments = entry
        if any((ref is None) != (t is None) or (ref is not None and ref() is not t) for ref, t in zip(refs, sources)):
            return None
        return segments

    def store(self, batch_shape, sources, segments: TrajectorySegments) -> None:
        refs = tuple(None if t is None else weakref.ref(t) for t in sources)
        self._entries[self._key(batch_shape, sources)] = (refs, segments)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)


_CACHE = _SegmentCache()


def flagged_starts(
    tensordict: TensorDictBase, segments: TrajectorySegments, init_key: NestedKey | None = "is_init"
) -> torch.Tensor | None:
    """``[S]`` whether each segment's first step carries InitTracker's episode-start flag.

    ``None`` when the batch has no ``init_key`` entry (or ``init_key`` is ``None``): then it is
    unknown whether a segment at the start of a row began in this batch.
    """
    is_init = tensordict.get(init_key, None) if init_key is not None else None
    if is_init is None:
        return None
    return is_init.reshape(-1)[segments.starts].bool()


def complete_trajectories(
    tensordict: TensorDictBase, segments: TrajectorySegments, init_key: NestedKey | None = "is_init"
) -> torch.Tensor:
    """``[S]`` whether each segment is a whole trajectory: it ends done (padding never does) and,
    where the batch carries InitTracker's ``init_key`` flag, it begins with a reset.

    Without the flag a segment at the start of a batch row may continue an earlier batch's
    trajectory; :class:`~torchrl_srpo.SelfReflectionScore` then remembers what was left open.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("next", "done"): torch.tensor([0, 1, 0, 1, 0]).bool(),
        ...                  "is_init": torch.tensor([0, 0, 1, 0, 1]).bool()}, [5])
        >>> complete_trajectories(td, segment_batch(td))  # cut at both ends of the batch
        tensor([False,  True, False])
    """
    complete = segments.ends_with_done
    started = flagged_starts(tensordict, segments, init_key)
    return complete if started is None else complete & started


def read_step_tensor(tensordict: TensorDictBase, key: NestedKey, *, check_finite: bool = True) -> torch.Tensor:
    """Reads a per-step scalar entry (e.g. the reward) as a flat ``[M]`` tensor.

    Raises:
        KeyError: naming the key when it is missing.
        TypeError: naming the key and dtype when it is not floating point (int or bool).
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
    if not value.is_floating_point():
        raise TypeError(
            f"SRPO: key {key!r} holds {value.dtype} values; it must be floating point (cast it, e.g. with "
            "torchrl's DTypeCastTransform, or .float())."
        )
    flat = value.reshape(-1)
    # A finite sum proves every value finite; only otherwise (NaN/inf, or overflow) look closer.
    if check_finite and flat.is_floating_point() and not torch.isfinite(flat.sum()) and not torch.isfinite(flat).all():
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
