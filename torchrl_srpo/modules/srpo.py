"""SRPO as one TorchRL object: the self-reflection score, the rank credit and the reference policy."""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Binary, Bounded, Composite, TensorSpec, Unbounded
from torchrl.objectives import LossModule
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_srpo.modules.reference import ReferencePolicy
from torchrl_srpo.transforms import AdvantageEstimate, RankCreditAssignment, SelfReflectionScore, TrajectoryBatchTransform
from torchrl_srpo.transforms.segments import key_under_next, read_step_tensor

__all__ = ["LAM_SCHEDULES", "LAM_UNITS", "SRPO", "SRPOWarning", "lam_factor"]

LAM_UNITS = ("reward", "sigma")
"""The units of ``lam``: the reward's (the paper's) or the reference's return dispersion ``sigma_J``."""

LAM_SCHEDULES = ("constant", "linear", "cosine")
"""How ``lam`` moves over training: held, or decayed from its value to 0 at the end of the budget."""


def lam_factor(schedule: str, progress: float) -> float:
    """The multiple of ``lam`` at ``progress`` (0 = start, 1 = the budget's end) of ``schedule``.

    Examples:
        >>> [round(lam_factor(s, 0.5), 3) for s in LAM_SCHEDULES]
        [1.0, 0.5, 0.5]
        >>> lam_factor("cosine", 0.25), lam_factor("linear", 2.0)
        (0.8535533905932737, 0.0)
    """
    progress = min(max(float(progress), 0.0), 1.0)
    if schedule == "linear":
        return 1.0 - progress
    if schedule == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    return 1.0


class SRPOWarning(UserWarning):
    """SRPO is used in a way that leaves the reward unshaped, or nearly so."""


class SRPO(TrajectoryBatchTransform):
    """Self-Reflection Policy Optimization: one transform that shapes whole collected batches.

    It holds the paper's three pieces and runs them in order on a batch of whole trajectories:

    1. :class:`~torchrl_srpo.SelfReflectionScore`: each complete trajectory's discounted return
       ``G`` against the reference's ``J_ref``, ``g = clip((G - J_ref) / (sigma_J + eps), +-g_max)``
       (Eqs. 2-4); the batch's returns feed ``sigma_J`` (and the next hard copy's ``J_ref``).
    2. :class:`~torchrl_srpo.RankCreditAssignment`: ``g`` spread over the trajectory's steps by
       the rank weights ``w`` of a per-step proxy (Eqs. 5-8), written as a *new* reward entry
       ``r + lam g w`` (Eq. 9); the environment's reward is never rewritten.
    3. :class:`~torchrl_srpo.ReferencePolicy` (:attr:`reference`): the slowly updated
       ``pi_ref``, moved by :meth:`step` after each policy update (a hard copy every
       ``update_interval`` steps, or an EMA of the parameters).

    **Where it goes.** It works on a batch, never inside an environment:

    * on a collected batch, ``data = srpo(data)``, or as the collector's ``postproc``;
    * in a replay buffer, ``rb.append_transform(srpo)`` (or ``ReplayBuffer(transform=srpo)``),
      where it shapes each batch of trajectories when it is *written*, as torchrl's
      ``Reward2GoTransform`` does; sampled minibatches pass through with their stored shaped
      reward. Appending it with ``invert=True`` is refused.

    **What reads the shaped reward.** Every reader of the reward must be pointed at
    :attr:`shaped_reward_key`: ``srpo.wire(loss)`` does it for a torchrl loss (and the value
    estimator it made), ``srpo.wire(gae)`` for a standalone value estimator; :meth:`step` warns
    once when nothing was wired.

    **No silent no-op.** An :class:`SRPOWarning` names, once each: a batch with no complete
    trajectory (nothing is shaped: collect whole episodes, e.g. ``frames_per_batch`` a multiple
    of the episode length with ``reset_at_each_iter=True``, or ``trajs_per_batch``), a batch
    with at least ``max_unshaped_fraction`` of its steps in trajectories cut by the batch (they
    stay unshaped),
    and, after ``warmup_batches`` batches, a shaping smaller than ``min_shaping_ratio`` of the
    mean ``|r|`` (raise ``lam``, or give it in ``sigma_J`` units). :attr:`shaping_scale` and
    :meth:`batch_metrics` report the measured size of the shaping.

    Its keys are set as a torchrl loss's are, with :meth:`set_keys` (the fields of
    ``_AcceptedKeys``); they reach every piece.

    Args:
        actor: the online policy (its parameters must be initialised: run a lazy module once).
        gamma: the discount of the returns ``G`` (the loss's).
        lam: the reflection coefficient ``lambda >= 0``.
        lam_units: ``"reward"`` (the paper's) or ``"sigma"``: ``lambda`` in units of the current
            ``sigma_J``, so a trajectory's total shaping is about ``lam (G - J_ref)`` whatever the
            reward scale.
        g_max: clip of the score (paper: 1 to 3).
        eps: epsilon of Eq. 4.
        credit: ``"rank"`` (Eqs. 6-8) or ``"uniform"`` (``w = 1/T``: trajectory-level shaping).
        proxy: what ranks the steps: ``"reward"``, ``"return_to_go"`` or ``"advantage"`` (needs
            ``advantage_estimator``).
        power: exponent ``p`` of ``rho(k) = k**p``.
        reference_mode: ``"hard"`` or ``"ema"`` (see :class:`~torchrl_srpo.ReferencePolicy`).
        update_interval: ``K``, policy updates between hard copies.
        beta: EMA coefficient of the reference's parameters.
        sigma_beta: EMA coefficient of ``sigma_J``.
        max_shaping: optional clip of ``lam g w``, in reward units.
        max_shaping_advantage_multiple: optional clip of ``lam g w`` to this multiple of the
            running mean ``|A|`` (paper note iii), fed by :meth:`step`.
        advantage_scale_beta: EMA coefficient of that running magnitude.
        advantage_estimator: a value estimator of the environment's reward (e.g. ``GAE`` with
            the critic), run before the ranking for ``proxy="advantage"``.
        lam_schedule: ``"constant"`` (default), or ``"linear"`` / ``"cosine"``: ``lam`` decays to 0
            over ``lam_horizon_frames`` frames shaped (speed early, no shaping late).
        lam_horizon_frames: the frames over which a decaying ``lam`` reaches 0 (the budget).
        min_shaping_ratio: the warning threshold of the no-op check (``None``: no check).
        warmup_batches: shaped batches before the no-op check.
        max_unshaped_fraction: the warning threshold of the cut-trajectory check, a fraction of
            a batch's steps (``None``: no check; a batch with no complete trajectory is always named).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
        >>> srpo = SRPO(actor, gamma=1.0, lam=1.0)
        >>> done = torch.tensor([[False, False, True], [False, False, True]]).unsqueeze(-1)
        >>> reward = torch.tensor([[0.0, 2.0, 1.0], [0.0, 0.0, 0.0]]).unsqueeze(-1)
        >>> batch = srpo(TensorDict({"next": {"reward": reward, "done": done}}, [2, 3]))
        >>> batch["srpo_score"][:, 0].squeeze(-1)  # G = 3 and 0 against J_ref = 1.5, sigma_J = 1.5
        tensor([ 1., -1.])
        >>> batch["next", "shaped_reward"][0].squeeze(-1)  # r + g w, w = rank / 6
        tensor([0.1667, 2.5000, 1.3333])
        >>> srpo.shaped_reward_key
        ('next', 'shaped_reward')

        Wired into a standalone GAE (``srpo.wire(loss)`` does the same for a loss and its estimator):

        >>> from torchrl.modules import ValueOperator
        >>> from torchrl.objectives.value import GAE
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> srpo.wire(GAE(gamma=0.99, lmbda=0.95, value_network=critic)).tensor_keys.reward
        'shaped_reward'
    """

    @dataclass
    class _AcceptedKeys(TrajectoryBatchTransform._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using ``.set_keys(key_name=key_value)``
        and their default values.

        Attributes:
            reward (NestedKey): the environment's reward. Defaults to ``("next", "reward")``.
            shaped_reward (NestedKey): where ``r + lam g w`` is written; under ``"next"``, where
                the losses read rewards. Defaults to ``("next", "shaped_reward")``.
            discounted_return (NestedKey): each step's trajectory return ``G``.
                Defaults to ``"srpo_return"``.
            score (NestedKey): each step's trajectory score ``g``. Defaults to ``"srpo_score"``.
            valid (NestedKey): whether the step's trajectory is complete (shaped).
                Defaults to ``"srpo_valid"``.
            weight (NestedKey): the rank weights ``w``. Defaults to ``"srpo_weight"``.
            advantage (NestedKey): the advantage read by ``proxy="advantage"``, by the relative
                clip and by :meth:`step`. Defaults to ``"advantage"``.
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
        shaped_reward: NestedKey = ("next", "shaped_reward")
        discounted_return: NestedKey = "srpo_return"
        score: NestedKey = "srpo_score"
        valid: NestedKey = "srpo_valid"
        weight: NestedKey = "srpo_weight"
        advantage: NestedKey = "advantage"
        is_init: NestedKey | None = "is_init"

    _in_key_fields = ("reward",)
    _out_key_fields = ("discounted_return", "score", "valid", "weight", "shaped_reward")
    _optional_key_fields = TrajectoryBatchTransform._optional_key_fields | {"is_init"}

    def __init__(
        self,
        actor: nn.Module,
        gamma: float,
        *,
        lam: float = 1.0,
        lam_units: str = "reward",
        g_max: float = 2.0,
        eps: float = 1e-8,
        credit: str = "rank",
        proxy: str = "reward",
        power: float = 1.0,
        reference_mode: str = "hard",
        update_interval: int = ReferencePolicy.DEFAULT_UPDATE_INTERVAL,
        beta: float = ReferencePolicy.DEFAULT_BETA,
        sigma_beta: float = ReferencePolicy.DEFAULT_SIGMA_BETA,
        max_shaping: float | None = None,
        max_shaping_advantage_multiple: float | None = None,
        advantage_scale_beta: float = 0.9,
        advantage_estimator: ValueEstimatorBase | None = None,
        lam_schedule: str = "constant",
        lam_horizon_frames: int | None = None,
        min_shaping_ratio: float | None = 0.01,
        warmup_batches: int = 3,
        max_unshaped_fraction: float | None = 0.25,
    ) -> None:
        if lam_units not in LAM_UNITS:
            raise ValueError(f"SRPO: lam_units must be one of {LAM_UNITS}, got lam_units={lam_units!r}.")
        if proxy == "advantage" and advantage_estimator is None:
            raise ValueError(
                "SRPO: proxy='advantage' ranks steps by an advantage of the environment's reward: pass "
                "advantage_estimator=GAE(gamma=..., lmbda=..., value_network=critic)."
            )
        if lam_schedule not in LAM_SCHEDULES:
            raise ValueError(f"SRPO: lam_schedule must be one of {LAM_SCHEDULES}, got lam_schedule={lam_schedule!r}.")
        if lam_schedule != "constant" and not (lam_horizon_frames is not None and int(lam_horizon_frames) >= 1):
            raise ValueError(
                f"SRPO: lam_schedule={lam_schedule!r} decays lam to 0 over lam_horizon_frames frames: pass the "
                f"training budget (>= 1), got lam_horizon_frames={lam_horizon_frames}."
            )
        if min_shaping_ratio is not None and not (math.isfinite(min_shaping_ratio) and min_shaping_ratio >= 0):
            raise ValueError(f"SRPO: min_shaping_ratio must be finite and >= 0 (or None), got {min_shaping_ratio}.")
        if max_unshaped_fraction is not None and not 0.0 <= max_unshaped_fraction <= 1.0:
            raise ValueError(f"SRPO: max_unshaped_fraction must be in [0, 1] (or None), got {max_unshaped_fraction}.")
        if int(warmup_batches) < 1:
            raise ValueError(f"SRPO: warmup_batches must be >= 1, got {warmup_batches}.")
        super().__init__()
        self.reference = ReferencePolicy(actor, mode=reference_mode, update_interval=update_interval, beta=beta,
                                         sigma_beta=sigma_beta, gamma=gamma)
        self.advantage_estimate = AdvantageEstimate(advantage_estimator) if advantage_estimator is not None else None
        self.score = SelfReflectionScore(self.reference, gamma=gamma, g_max=g_max, eps=eps, update_reference=True)
        self.credit = RankCreditAssignment(
            lam, proxy, power, credit, gamma=gamma, lam_scale=self.reference if lam_units == "sigma" else None,
            max_shaping=max_shaping, max_shaping_advantage_multiple=max_shaping_advantage_multiple,
            advantage_scale_beta=advantage_scale_beta,
        )
        self.gamma = float(gamma)
        self.lam_units = lam_units
        self.base_lam = float(lam)
        self.lam_schedule = lam_schedule
        self.lam_horizon_frames = None if lam_horizon_frames is None else int(lam_horizon_frames)
        self.min_shaping_ratio = None if min_shaping_ratio is None else float(min_shaping_ratio)
        self.warmup_batches = int(warmup_batches)
        self.max_unshaped_fraction = max_unshaped_fraction
        self._wired = False
        self._warned: set[str] = set()
        # Running sums of what the shaping measured (float64; in state_dict, so a resumed run goes on).
        self.register_buffer("shaping_abs_sum", torch.zeros((), dtype=torch.float64))
        self.register_buffer("reward_abs_sum", torch.zeros((), dtype=torch.float64))
        self.register_buffer("shaped_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("unshaped_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("advantage_abs_sum", torch.zeros((), dtype=torch.float64))
        self.register_buffer("advantage_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("num_batches", torch.zeros((), dtype=torch.long))
        self.register_buffer("frames_shaped", torch.zeros((), dtype=torch.long))
        self._init_tensor_keys()

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        segmentation = {"done": keys.done, "traj_ids": keys.traj_ids, "mask": keys.mask}
        self.score.set_keys(reward=keys.reward, discounted_return=keys.discounted_return, score=keys.score,
                            valid=keys.valid, is_init=keys.is_init, **segmentation)
        self.credit.set_keys(reward=keys.reward, score=keys.score, valid=keys.valid, weight=keys.weight,
                             shaped_reward=keys.shaped_reward, advantage=keys.advantage, **segmentation)
        if self.advantage_estimate is not None:
            self.advantage_estimate.set_keys(advantage=keys.advantage, reward=key_under_next(keys.reward, "SRPO: the reward key"))
        super()._set_in_keys()

    @property
    def shaped_reward_key(self) -> NestedKey:
        """Where ``r + lam g w`` is written (``("next", "shaped_reward")`` by default)."""
        return self.tensor_keys.shaped_reward

    @property
    def lam(self) -> float:
        """The reflection coefficient (in :attr:`lam_units`), before its schedule."""
        return self.base_lam

    @lam.setter
    def lam(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"SRPO: lam must be finite and >= 0, got lam={value}.")
        self.base_lam = float(value)

    @property
    def current_lam(self) -> float:
        """The ``lam`` the next batch is shaped with: :attr:`lam` times its schedule's factor."""
        if self.lam_schedule == "constant":
            return self.base_lam
        return self.base_lam * lam_factor(self.lam_schedule, int(self.frames_shaped) / self.lam_horizon_frames)

    def wire(self, *readers: LossModule | ValueEstimatorBase):
        """Points each reader of the reward (a torchrl loss, a value estimator) at the shaped reward.

        A loss's ``set_keys(reward=...)`` also reaches the value estimator it made; a standalone
        estimator (e.g. the ``GAE`` of torchrl's PPO tutorial) must be wired itself.

        Returns:
            The last reader, so ``loss = srpo.wire(ClipPPOLoss(...))`` works.

        Raises:
            TypeError: a reader that is neither a loss nor a value estimator.
        """
        if not readers:
            raise TypeError("SRPO.wire: pass the loss and/or value estimator(s) that read the reward.")
        leaf = key_under_next(self.shaped_reward_key, "SRPO: the shaped_reward key")
        for reader in readers:
            if not isinstance(reader, (LossModule, ValueEstimatorBase)):
                raise TypeError(
                    f"SRPO.wire: {type(reader).__name__} is neither a torchrl LossModule nor a value estimator; "
                    f"point its reward key at {self.shaped_reward_key!r} yourself."
                )
            reader.set_keys(reward=leaf)
        self._wired = True
        return readers[-1]

    def written_spec(self, reward_spec: TensorSpec | None = None) -> Composite:
        """The specs of the entries a shaped batch gains, for a batch whose reward has ``reward_spec``.

        Args:
            reward_spec: the env's reward spec (``env.reward_spec``); ``None``: a float32 scalar.
        """
        if reward_spec is None:
            reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        if isinstance(reward_spec, Composite):
            (reward_spec,) = reward_spec.values(True, True)
        shape, dtype, device = reward_spec.shape, reward_spec.dtype, reward_spec.device
        keys, g_max = self.tensor_keys, self.score.g_max
        return Composite({
            keys.discounted_return: Unbounded(shape=shape, dtype=dtype, device=device),
            keys.score: Bounded(-g_max, g_max, shape=shape, dtype=dtype, device=device),
            keys.valid: Binary(shape=shape, dtype=torch.bool, device=device),
            keys.weight: Bounded(0.0, 1.0, shape=shape, dtype=dtype, device=device),
            keys.shaped_reward: Unbounded(shape=shape, dtype=dtype, device=device),
        }, device=device)

    _MEASURED = ("shaping_abs_sum", "reward_abs_sum", "shaped_steps", "unshaped_steps", "advantage_abs_sum",
                 "advantage_steps", "num_batches", "frames_shaped")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # A state saved before the running sums existed restores everything else; the sums start at zero.
        for name in self._MEASURED:
            state_dict.setdefault(prefix + name, getattr(self, name).clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ the shaping
    def _apply_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.advantage_estimate is not None:
            tensordict = self.advantage_estimate(tensordict)
        self.credit.lam = self.current_lam
        tensordict = self.credit._apply_batch(self.score._apply_batch(tensordict))
        self._measure(tensordict)
        self.frames_shaped += tensordict.numel()
        return tensordict

    @torch.no_grad()
    def _measure(self, tensordict: TensorDictBase) -> None:
        keys = self.tensor_keys
        reward = read_step_tensor(tensordict, keys.reward).double()
        shaping = read_step_tensor(tensordict, keys.shaped_reward).double() - reward
        valid = tensordict.get(keys.valid).reshape(-1)
        shaped = int(valid.sum())
        self.shaping_abs_sum += shaping[valid].abs().sum()
        self.reward_abs_sum += reward[valid].abs().sum()
        self.shaped_steps += shaped
        self.unshaped_steps += valid.numel() - shaped
        self.num_batches += 1
        if shaped == 0:
            self._warn_once("no_trajectory", (
                f"SRPO: this batch of {valid.numel()} steps holds no complete trajectory, so nothing was shaped "
                "(and the reference has no J_ref yet if none came before). Collect whole episodes: "
                "frames_per_batch a multiple of num_envs x episode length with reset_at_each_iter=True, or "
                "Collector(trajs_per_batch=...)."))
        elif (self.max_unshaped_fraction is not None
              and valid.numel() - shaped >= self.max_unshaped_fraction * valid.numel()):
            self._warn_once("cut_trajectories", (
                f"SRPO: {100 * (valid.numel() - shaped) / valid.numel():.0f} % of this batch's steps belong to "
                "trajectories cut by the batch and were left unshaped. Collect whole episodes "
                "(reset_at_each_iter=True with frames_per_batch a multiple of the episode length, or "
                "trajs_per_batch) to shape them all."))
        ratio = self.shaping_scale["reward"]
        if (self.min_shaping_ratio is not None and int(self.num_batches) == self.warmup_batches
                and ratio is not None and ratio < self.min_shaping_ratio):
            units = "sigma_J units" if self.lam_units == "sigma" else "reward units"
            self._warn_once("no_op", (
                f"SRPO: the shaping |lam g w| is {100 * ratio:.2g} % of |r| after {self.warmup_batches} batches "
                f"(lam = {self.lam:g} in {units}): it will barely change learning. Raise lam, or give it in "
                "sigma_J units (lam_units='sigma')."))

    def _warn_once(self, kind: str, message: str) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            warnings.warn(message, SRPOWarning, stacklevel=3)

    def step(self, batch: TensorDictBase | None = None) -> bool:
        """After a policy update: feeds the batch's advantage (if any), then moves the reference.

        Args:
            batch: the batch the update was computed on; its ``advantage`` entry (when present)
                feeds the running ``|A|`` of the relative clip and of :attr:`shaping_scale`.

        Returns:
            Whether the reference was copied (hard mode) this step.
        """
        if not self._wired:
            self._warn_once("not_wired", (
                f"SRPO.step: wire() was never called. Unless every reader of the reward (the loss and any "
                f"standalone value estimator such as GAE) reads {self.shaped_reward_key!r}, SRPO's shaping is "
                "ignored: call srpo.wire(loss) (and srpo.wire(gae) for a standalone estimator)."))
        if batch is not None and self.tensor_keys.advantage in batch.keys(True):
            advantage = batch.get(self.tensor_keys.advantage).detach().reshape(-1).double()
            advantage = advantage[torch.isfinite(advantage)]
            self.credit.observe_advantage(advantage)
            self.advantage_abs_sum += advantage.abs().sum()
            self.advantage_steps += advantage.numel()
        return self.reference.step()

    # ------------------------------------------------------------------ what it measured
    @property
    def shaping_scale(self) -> dict[str, float | None]:
        """The mean per-step ``|lam g w|`` over every shaped step so far, divided by the mean
        ``|r|`` of those steps (``"reward"``) and by the mean ``|A|`` fed to :meth:`step`
        (``"advantage"``); ``None`` where nothing was measured."""
        steps = int(self.shaped_steps)
        shaping = float(self.shaping_abs_sum) / steps if steps else None
        reward = float(self.reward_abs_sum) / steps if steps else None
        advantage = float(self.advantage_abs_sum) / int(self.advantage_steps) if int(self.advantage_steps) else None
        return {
            "reward": shaping / reward if shaping is not None and reward else None,
            "advantage": shaping / advantage if shaping is not None and advantage else None,
        }

    def batch_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        """What the shaping did to one shaped batch: the reference's ``J_ref`` and ``sigma_J``, the
        mean score of its complete trajectories, the mean per-step ``|lam g w|`` and the fraction
        of its steps left unshaped (trajectories cut by the batch)."""
        keys = self.tensor_keys
        valid = batch.get(keys.valid).reshape(-1)
        score = batch.get(keys.score).reshape(-1)
        shaping = read_step_tensor(batch, keys.shaped_reward) - read_step_tensor(batch, keys.reward)
        return {
            "j_ref": float(self.reference.j_ref),
            "sigma_j": float(self.reference.sigma_j),
            "srpo_score_mean": float(score[valid].mean()) if valid.any() else float("nan"),
            "srpo_shaping_abs": float(shaping.abs().mean()),
            "srpo_unshaped_fraction": float((~valid).float().mean()),
            "srpo_lam": float(self.credit.lam),
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(lam={self.lam:g} in {self.lam_units} units ({self.lam_schedule}), "
            f"credit={self.credit.credit!r}, "
            f"proxy={self.credit.proxy!r}, g_max={self.score.g_max:g}, reference={self.reference.extra_repr()})"
        )
