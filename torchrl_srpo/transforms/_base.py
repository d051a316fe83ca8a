"""Common base of the SRPO batch transforms."""
from __future__ import annotations

from typing import Sequence

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_srpo.transforms.segments import TrajectorySegments, segment_batch

__all__ = ["TrajectoryBatchTransform"]


class TrajectoryBatchTransform(Transform):
    """A transform that works on whole batches of trajectories, never inside an environment.

    SRPO needs whole trajectories (their returns and the ranks of their steps), which an env
    step never sees. Like torchrl's :class:`~torchrl.envs.transforms.Reward2GoTransform`, these
    transforms therefore refuse to be appended to an environment. They run

    * called directly on a collected batch, before the advantage is computed;
    * inside a :class:`~torchrl.envs.transforms.Compose`;
    * at replay-buffer write time, with ``rb.append_transform(t, invert=True)`` (the forward
      pass then runs in ``extend``, and sampling leaves the stored values untouched).

    Subclasses implement :meth:`_apply_batch` and call :meth:`_set_trajectory_keys` in their
    constructor.
    """

    DEFAULT_DONE_KEYS = (("next", "done"), ("next", "truncated"))

    ENV_ERR = (
        "{name} works on batches of whole trajectories and cannot be appended to an environment. "
        "Call it on the collected batch (or inside Compose), or add it to a replay buffer with "
        "`rb.append_transform(transform, invert=True)` so that it runs when data is written."
    )

    def _set_trajectory_keys(
        self,
        done_keys: Sequence[NestedKey] | None,
        traj_key: NestedKey | None,
        mask_key: NestedKey | None,
    ) -> None:
        """Stores the keys :meth:`segments` reads (``done_keys=None``: done or truncated)."""
        self.done_keys = tuple(done_keys) if done_keys is not None else self.DEFAULT_DONE_KEYS
        self.traj_key = traj_key
        self.mask_key = mask_key

    def segments(self, tensordict: TensorDictBase) -> TrajectorySegments:
        """The batch's trajectory segmentation, read through this transform's keys."""
        return segment_batch(tensordict, done_keys=self.done_keys, traj_key=self.traj_key, mask_key=self.mask_key)

    def _env_error(self) -> ValueError:
        return ValueError(self.ENV_ERR.format(name=type(self).__name__))

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase) or getattr(container, "parent", None) is not None:
            raise self._env_error()
        super().set_container(container)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Reached from an env step (refused) or, through torchrl's inverted-transform wrapper,
        # from a replay buffer's write path (a batch).
        if self.parent is not None:
            raise self._env_error()
        return self._apply_batch(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise self._env_error()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._apply_batch(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Identity on the inverse path: with `append_transform(..., invert=True)` the replay
        # buffer calls `forward` at write time and this at sample time.
        return tensordict

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError
