"""The slowly updated reference policy of SRPO and its return statistics (paper Sec. IV-A)."""
from __future__ import annotations

import math
import copy

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_srpo.transforms.segments import read_step_tensor, segment_batch

__all__ = ["ReferencePolicy"]

MODES = ("hard", "ema")


def _uninitialised_parameters(module: nn.Module) -> list[str]:
    return [name for name, param in module.named_parameters() if isinstance(param, nn.parameter.UninitializedParameter)]


class ReferencePolicy(nn.Module):
    """A slowly moving copy of the actor, with the return estimate ``J_ref`` and dispersion ``sigma_J``.

    The reference policy ``pi_ref`` follows the online actor either by a hard copy every
    ``update_interval`` calls of :meth:`step` (``mode="hard"``) or by an exponential moving
    average of the parameters, ``theta_ref <- beta theta_ref + (1 - beta) theta``, at every
    call (``mode="ema"``).

    Statistics:

    * ``J_ref`` is the mean of a small buffer of returns of the reference. The buffer is
      "the batch that created it": at each hard copy it is refilled with the returns last
      passed to :meth:`observe` (the batch collected just before the copy). In EMA mode, where
      the reference moves a little every step, ``J_ref`` follows the returns with the same
      EMA, ``J_ref <- beta J_ref + (1 - beta) mean(returns)``. Either way, if ``eval_env`` is
      given, every ``update_interval`` steps the buffer is refreshed by ``eval_episodes``
      rollouts of the reference itself, which makes the estimate exact for the copied weights.
    * ``sigma_J`` is an EMA (coefficient ``sigma_beta``) of the standard deviation of the last
      ``window`` observed returns, floored at ``min_sigma``. (torchrl's normalisation statistics,
      e.g. ``VecNorm``, track per-step observations and rewards, not per-trajectory returns, so
      they do not fit here.)
    * The first :meth:`observe` initialises ``J_ref`` and ``sigma_J`` from that batch
      (Algorithm 1, line 1). :class:`~torchrl_srpo.SelfReflectionScore` does so itself when it
      meets an uninitialised reference.

    It is an ``nn.Module`` whose ``state_dict`` holds the reference weights and every
    statistic, so checkpoints restore it exactly. The online actor is not registered as a
    submodule (it is saved with the rest of the model).

    Args:
        actor: the online policy module (e.g. a ``ProbabilisticActor``).
        mode: ``"hard"`` or ``"ema"``.
        update_interval: ``K``, the number of :meth:`step` calls between hard copies (and
            between evaluation refreshes).
        beta: EMA coefficient of the parameters (and of ``J_ref`` in EMA mode), in (0, 1).
        sigma_beta: EMA coefficient of ``sigma_J``, in [0, 1).
        window: how many recent returns ``sigma_J`` is measured over.
        min_sigma: floor of ``sigma_J``.
        buffer_size: how many of the reference's returns are kept for ``J_ref``.
        eval_env: optional environment for refreshing ``J_ref`` with rollouts of the reference.
        eval_episodes: number of such rollouts (one per sub-env of a batched env; rounded up).
        eval_max_steps: step limit of each evaluation rollout.
        gamma: discount of the evaluation returns (must match the score's gamma).
        reward_key: reward key of the evaluation rollouts.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
        >>> ref = ReferencePolicy(actor, mode="hard", update_interval=2)
        >>> ref.observe(torch.tensor([1.0, 3.0]))
        >>> ref.j_ref, ref.sigma_j
        (tensor(2.), tensor(1.))
        >>> ref.step()
        False
        >>> ref.step()  # every second call: hard copy, J_ref from the latest batch
        True
    """

    DEFAULT_UPDATE_INTERVAL = 5
    DEFAULT_BETA = 0.95
    DEFAULT_SIGMA_BETA = 0.9

    def __init__(
        self,
        actor: nn.Module,
        mode: str = "hard",
        update_interval: int = DEFAULT_UPDATE_INTERVAL,
        beta: float = DEFAULT_BETA,
        sigma_beta: float = DEFAULT_SIGMA_BETA,
        window: int = 256,
        min_sigma: float = 1e-3,
        buffer_size: int = 256,
        *,
        eval_env: EnvBase | None = None,
        eval_episodes: int = 0,
        eval_max_steps: int = 1000,
        gamma: float = 0.99,
        reward_key=("next", "reward"),
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"ReferencePolicy: mode must be one of {MODES}, got mode={mode!r}.")
        if int(update_interval) < 1:
            raise ValueError(f"ReferencePolicy: update_interval must be >= 1, got {update_interval}.")
        if not 0.0 < beta < 1.0:
            raise ValueError(f"ReferencePolicy: beta must be in (0, 1), got beta={beta}.")
        if not 0.0 <= sigma_beta < 1.0:
            raise ValueError(f"ReferencePolicy: sigma_beta must be in [0, 1), got sigma_beta={sigma_beta}.")
        if not (math.isfinite(min_sigma) and min_sigma > 0):
            raise ValueError(f"ReferencePolicy: min_sigma must be finite and > 0, got min_sigma={min_sigma}.")
        if window < 2 or buffer_size < 1:
            raise ValueError(
                f"ReferencePolicy: need window >= 2 and buffer_size >= 1, got window={window}, "
                f"buffer_size={buffer_size}."
            )
        if eval_episodes < 0:
            raise ValueError(f"ReferencePolicy: eval_episodes must be >= 0, got {eval_episodes}.")
        lazy = _uninitialised_parameters(actor)
        if lazy:
            raise ValueError(
                f"ReferencePolicy: the actor's parameters {lazy[:3]} are not initialised yet (a lazy module, e.g. "
                "LazyLinear): run the actor once on a batch (e.g. `actor(env.reset())`) before building the "
                "reference, which copies its weights."
            )
        self.__dict__["actor"] = actor
        self.module = copy.deepcopy(actor).requires_grad_(False)
        self.mode = mode
        self.update_interval = int(update_interval)
        self.beta = float(beta)
        self.sigma_beta = float(sigma_beta)
        self.min_sigma = float(min_sigma)
        self.__dict__["eval_env"] = eval_env
        self.eval_episodes = int(eval_episodes)
        self.eval_max_steps = int(eval_max_steps)
        self.gamma = float(gamma)
        self.reward_key = reward_key
        self.register_buffer("_j_ref", torch.zeros((), dtype=torch.float64))
        self.register_buffer("_sigma_j", torch.ones((), dtype=torch.float64))
        self.register_buffer("_initialized", torch.zeros((), dtype=torch.bool))
        self.register_buffer("num_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("num_copies", torch.zeros((), dtype=torch.long))
        # Ring buffers, with explicit fill counts so that they round-trip through state_dict.
        self.register_buffer("_recent", torch.zeros(window, dtype=torch.float64))
        self.register_buffer("_recent_count", torch.zeros((), dtype=torch.long))
        self.register_buffer("_latest", torch.zeros(buffer_size, dtype=torch.float64))
        self.register_buffer("_latest_count", torch.zeros((), dtype=torch.long))
        self.register_buffer("reference_returns", torch.zeros(buffer_size, dtype=torch.float64))
        self.register_buffer("_reference_count", torch.zeros((), dtype=torch.long))

    @property
    def initialized(self) -> bool:
        """Whether ``J_ref`` and ``sigma_J`` have been set from a first batch."""
        return bool(self._initialized)

    @property
    def j_ref(self) -> torch.Tensor:
        """The reference return estimate ``J_ref`` (float32 scalar)."""
        return self._j_ref.float()

    @property
    def sigma_j(self) -> torch.Tensor:
        """The running return dispersion ``sigma_J`` (float32 scalar)."""
        return self._sigma_j.float()

    @staticmethod
    def _store(buffer: torch.Tensor, count: torch.Tensor, values: torch.Tensor) -> None:
        values = values[-buffer.numel():]
        buffer.zero_()
        buffer[: values.numel()] = values
        count.fill_(values.numel())

    def _push_recent(self, values: torch.Tensor) -> None:
        size = self._recent.numel()
        combined = torch.cat([self._recent[: int(self._recent_count)], values])[-size:]
        self._store(self._recent, self._recent_count, combined)

    def _recent_std(self) -> torch.Tensor:
        recent = self._recent[: int(self._recent_count)]
        if recent.numel() < 2:
            return self._sigma_j.clone()
        return recent.std(unbiased=False).clamp_min(self.min_sigma)

    @torch.no_grad()
    def observe(self, returns: torch.Tensor) -> None:
        """Records the returns of the batch just collected by the online policy.

        Updates ``sigma_J``; the first call also sets ``J_ref`` (and the reference buffer).

        Args:
            returns: 1-D tensor of the discounted returns of complete trajectories.
        """
        returns = torch.as_tensor(returns).detach().reshape(-1).to(self._recent.device, torch.float64)
        if returns.numel() == 0:
            return
        if not torch.isfinite(returns).all():
            raise ValueError("ReferencePolicy.observe: returns hold NaN or inf values.")
        self._push_recent(returns)
        self._store(self._latest, self._latest_count, returns)
        if not self.initialized:
            self._set_reference_returns(returns)
            self._sigma_j.copy_(self._recent_std() if returns.numel() > 1 else returns.abs().mean().clamp_min(1.0))
            self._initialized.fill_(True)
        else:
            self._sigma_j.mul_(self.sigma_beta).add_((1 - self.sigma_beta) * self._recent_std())
        self._sigma_j.clamp_(min=self.min_sigma)

    def _set_reference_returns(self, returns: torch.Tensor) -> None:
        self._store(self.reference_returns, self._reference_count, returns)
        self._j_ref.copy_(self.reference_returns[: int(self._reference_count)].mean())

    @torch.no_grad()
    def step(self) -> bool:
        """Advances the reference after one policy update.

        Returns:
            ``True`` when the reference was copied (hard mode) or refreshed by evaluation.
        """
        self.num_steps += 1
        due = int(self.num_steps) % self.update_interval == 0
        latest = self._latest[: int(self._latest_count)]
        if self.mode == "hard":
            if due:
                self.module.load_state_dict(self.actor.state_dict())
                self.num_copies += 1
                if latest.numel() > 0:
                    self._set_reference_returns(latest)
        else:
            ref_params = [p for p in self.module.parameters()]
            online_params = [p.detach() for p in self.actor.parameters()]
            torch._foreach_lerp_(ref_params, online_params, 1.0 - self.beta)
            for ref_buf, buf in zip(self.module.buffers(), self.actor.buffers()):
                ref_buf.copy_(buf)
            if latest.numel() > 0 and self.initialized:
                self._j_ref.mul_(self.beta).add_((1 - self.beta) * latest.mean())
        if due and self.eval_env is not None and self.eval_episodes > 0:
            self._set_reference_returns(self.evaluate_returns())
        return due

    @torch.no_grad()
    def evaluate_returns(self) -> torch.Tensor:
        """Discounted returns of complete evaluation episodes of the reference in ``eval_env``."""
        env = self.eval_env
        if env is None:
            raise ValueError("ReferencePolicy.evaluate_returns: no eval_env was given.")
        envs_per_rollout = max(1, env.batch_size.numel())
        returns = []
        for _ in range(-(-self.eval_episodes // envs_per_rollout)):
            with set_exploration_type(ExplorationType.RANDOM):
                rollout = env.rollout(self.eval_max_steps, policy=self.module, break_when_any_done=False)
            segments = segment_batch(rollout)
            rewards = read_step_tensor(rollout, self.reward_key)
            episode_returns = segments.discounted_returns(rewards, self.gamma)
            returns.append(episode_returns[segments.ends_with_done])
        returns = torch.cat(returns).double()
        if returns.numel() == 0:
            raise RuntimeError(
                f"ReferencePolicy.evaluate_returns: no episode finished within eval_max_steps="
                f"{self.eval_max_steps}; raise it."
            )
        return returns

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Runs the reference policy."""
        return self.module(tensordict)

    def extra_repr(self) -> str:
        return (
            f"mode={self.mode!r}, update_interval={self.update_interval}, beta={self.beta}, "
            f"j_ref={float(self._j_ref):.4g}, sigma_j={float(self._sigma_j):.4g}"
        )
