"""Common base of the SRPO transforms: their configurable tensordict keys, and the batch transforms."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_srpo.transforms.segments import TrajectorySegments, segment_batch

__all__ = ["TensorKeysTransform", "TrajectoryBatchTransform"]

DEFAULT_DONE_KEYS = (("next", "done"), ("next", "truncated"))


def _is_nested_key(value: Any) -> bool:
    """A str or a non-empty tuple of str (a key list holds several of these)."""
    return isinstance(value, str) or (
        isinstance(value, tuple) and len(value) > 0 and all(isinstance(part, str) for part in value)
    )


class TensorKeysTransform(Transform):
    """A transform whose tensordict keys are configured as torchrl's losses configure theirs.

    Each subclass declares its keys, with their defaults, in a nested ``_AcceptedKeys``
    dataclass; ``transform.tensor_keys`` holds the current ones and
    ``transform.set_keys(name=key, ...)`` changes them (as ``loss.set_keys(reward=...)`` does
    for a :class:`~torchrl.objectives.LossModule`), then refreshes ``in_keys`` and ``out_keys``,
    which :class:`~torchrl.envs.transforms.Compose`, environments and replay buffers read.

    Subclasses name, in ``_in_key_fields`` and ``_out_key_fields``, the fields that make up
    ``in_keys`` and ``out_keys`` (in that order); fields in ``_optional_key_fields`` may be
    ``None`` (the entry is not read); fields in ``_key_list_fields`` hold a sequence of keys.
    The constructor calls :meth:`_init_tensor_keys` with its key arguments.
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.
        """

    _in_key_fields: ClassVar[tuple[str, ...]] = ()
    _out_key_fields: ClassVar[tuple[str, ...]] = ()
    _optional_key_fields: ClassVar[frozenset[str]] = frozenset()
    _key_list_fields: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def default_keys(cls) -> _AcceptedKeys:
        """A fresh ``_AcceptedKeys`` holding the defaults."""
        return cls._AcceptedKeys()

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The current keys (an ``_AcceptedKeys`` instance); change them with :meth:`set_keys`."""
        return self.__dict__["_tensor_keys"]

    @classmethod
    def accepted_keys(cls) -> tuple[str, ...]:
        """The names :meth:`set_keys` accepts."""
        return tuple(field.name for field in dataclasses.fields(cls._AcceptedKeys))

    def _normalised_keys(self, kwargs: dict[str, Any]) -> dict[str, Any]:
        """Checks every name and value before any is set; ``None`` is resolved as :meth:`set_keys` says."""
        name, accepted = type(self).__name__, self.accepted_keys()
        defaults = self.default_keys()
        keys = {}
        for field, value in kwargs.items():
            if field not in accepted:
                raise ValueError(
                    f"{name}: {field!r} is not an accepted tensordict key. Accepted keys are: {accepted}."
                )
            if value is None:
                keys[field] = None if field in self._optional_key_fields else getattr(defaults, field)
            elif field in self._key_list_fields:
                values = [value] if _is_nested_key(value) else value
                if not isinstance(values, (list, tuple)) or not all(_is_nested_key(key) for key in values):
                    raise ValueError(
                        f"{name}: key {field!r} must be a nested key (a str or a tuple of str) or a sequence "
                        f"of them, got {value!r}."
                    )
                keys[field] = tuple(unravel_key(key) for key in values)
            elif _is_nested_key(value):
                keys[field] = unravel_key(value)
            else:
                raise ValueError(
                    f"{name}: key {field!r} must be a nested key (a str or a tuple of str), got {value!r}."
                )
        return keys

    @classmethod
    def _listed_keys(cls, **lists: tuple[tuple[str, ...], Sequence[NestedKey] | None]) -> dict[str, NestedKey]:
        """Maps key-list constructor arguments (``in_keys=[...]``) onto fields, checking their lengths.

        Args:
            **lists: ``argument=(fields, keys)``; ``keys=None`` leaves the fields to their defaults.
        """
        keys = {}
        for argument, (fields, values) in lists.items():
            if values is None:
                continue
            values = list(values)
            if len(values) != len(fields):
                raise ValueError(
                    f"{cls.__name__}: {argument} must hold {len(fields)} keys, [{', '.join(fields)}] (as named "
                    f"by set_keys), got {argument}={values}."
                )
            keys.update(zip(fields, values))
        return keys

    def _init_tensor_keys(self, **keys: Any) -> None:
        """Starts from the defaults and applies the constructor's key arguments (``None``: as in set_keys)."""
        self.__dict__["_tensor_keys"] = self.default_keys()
        self._assign_keys(keys)

    def _assign_keys(self, kwargs: dict[str, Any]) -> None:
        keys = self._normalised_keys(kwargs)
        # A new instance, not an in-place update: a shallow ``clone()`` shares the old one.
        previous = self.tensor_keys
        self.__dict__["_tensor_keys"] = dataclasses.replace(previous, **keys)
        try:
            self._set_in_keys()
        except Exception:
            # E.g. a value estimator refused a forwarded key: leave the keys as they were.
            self.__dict__["_tensor_keys"] = previous
            self._set_in_keys()
            raise

    def set_keys(self, **kwargs: Any) -> TensorKeysTransform:
        """Sets tensordict key names, as :meth:`torchrl.objectives.LossModule.set_keys` does.

        A value of ``None`` restores the key's default, except for the keys that may be absent
        (documented as "``None``: not read"), where it means the entry is not read. All names
        and values are checked before any key changes.

        Args:
            **kwargs: ``name=key`` pairs, ``name`` one of the fields of ``_AcceptedKeys``.

        Returns:
            The transform itself, so that ``t = Transform(...).set_keys(...)`` works.

        Raises:
            ValueError: a name is not an accepted key (the error lists those accepted), or a value
                is not a nested key.
        """
        self._assign_keys(kwargs)
        return self

    def _set_in_keys(self) -> None:
        """Refreshes ``in_keys`` and ``out_keys`` from :attr:`tensor_keys`."""
        self.in_keys = [getattr(self.tensor_keys, field) for field in self._in_key_fields]
        self.out_keys = [getattr(self.tensor_keys, field) for field in self._out_key_fields]


class TrajectoryBatchTransform(TensorKeysTransform):
    """A transform that works on whole batches of trajectories, never inside an environment.

    SRPO needs whole trajectories (their returns and the ranks of their steps), which an env
    step never sees. Like torchrl's :class:`~torchrl.envs.transforms.Reward2GoTransform`, these
    transforms therefore refuse to be appended to an environment. They run

    * called directly on a collected batch (``t(batch)`` or ``t.inv(batch)``), before the
      advantage is computed, or as a collector's ``postproc``;
    * inside a :class:`~torchrl.envs.transforms.Compose`;
    * in a replay buffer, ``rb.append_transform(t)`` or ``ReplayBuffer(transform=t)``: with
      ``Reward2GoTransform``'s direction, the inverse pass runs when data is written
      (``extend``) and shapes it; the forward pass of sampling leaves the stored values as they
      are (a replay buffer puts its transforms in eval mode, and in eval mode the forward pass
      is the identity). ``append_transform(t, invert=True)`` would shape sampled minibatches,
      which hold no whole trajectory: it is refused at the first ``extend``.

    Their keys, those of the trajectory segmentation (``done``, ``traj_ids``, ``mask``) included,
    are set with :meth:`set_keys`. Subclasses implement :meth:`_apply_batch`, extend this
    class's ``_AcceptedKeys`` and call :meth:`_init_tensor_keys` in their constructor.
    """

    @dataclass
    class _AcceptedKeys:
        """The keys of the trajectory segmentation, shared by the SRPO batch transforms.

        Attributes:
            done (sequence of NestedKey): the keys marking the last step of a trajectory.
                Defaults to ``(("next", "done"), ("next", "truncated"))``.
            traj_ids (NestedKey): per-step trajectory ids, used when present (``None``: not read).
                Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): valid-step mask of padded trajectory batches (``None``: not read).
                Defaults to ``("collector", "mask")``.
        """

        done: tuple = DEFAULT_DONE_KEYS
        traj_ids: NestedKey | None = ("collector", "traj_ids")
        mask: NestedKey | None = ("collector", "mask")

    _optional_key_fields = frozenset({"traj_ids", "mask"})
    _key_list_fields = frozenset({"done"})

    DEFAULT_DONE_KEYS = DEFAULT_DONE_KEYS

    ENV_ERR = (
        "{name} works on batches of whole trajectories and cannot be appended to an environment. "
        "Call it on the collected batch (or inside Compose), or add it to a replay buffer with "
        "`rb.append_transform(transform)` so that it runs when data is written."
    )
    INVERTED_ERR = (
        "{name} was appended to a replay buffer with invert=True, which would run it on sampled minibatches "
        "(they hold no whole trajectory). Append it without invert, `rb.append_transform(transform)`: like "
        "torchrl's Reward2GoTransform, it works when data is written and sampling passes the stored values through."
    )

    @property
    def done_keys(self) -> tuple[NestedKey, ...]:
        return self.tensor_keys.done

    @property
    def traj_key(self) -> NestedKey | None:
        return self.tensor_keys.traj_ids

    @property
    def mask_key(self) -> NestedKey | None:
        return self.tensor_keys.mask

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
        # Reached from an env step, or from a replay buffer's write path through torchrl's
        # inverting wrapper (append_transform(t, invert=True)): both refused.
        if self.parent is not None:
            raise self._env_error()
        raise ValueError(self.INVERTED_ERR.format(name=type(self).__name__))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise self._env_error()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.training:  # a direct call on a batch, a collector's postproc, a Compose of one's own
            return self._apply_batch(tensordict)
        # Eval mode, as a replay buffer sets its transforms: this is its sampling pass, and the
        # stored values were computed when the data was written.
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The write pass of a replay buffer (`extend`), `t.inv(batch)`, or `postproc=t.inv`.
        return self._apply_batch(tensordict)

    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError
