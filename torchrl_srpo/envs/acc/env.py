"""Adaptive cruise control (ACC): a batched, differentiable TorchRL environment.

Our stand-in for the CARLA ACC study of the SRPO paper (Section VI-B). ``N`` sub-envs are
stepped in one tensor operation; all equations live in :mod:`torchrl_srpo.envs.acc.dynamics`
and are shared with the gymnasium twin and the oracle.

**State** ``s = [d, v, v_lead, a_lead]``: gap to the lead (m), ego speed (m/s), lead speed
(m/s), lead acceleration over the last step (m/s^2).

**Ego longitudinal model.** The action ``a in [-1, 1]`` is a pedal: throttle for ``a > 0``,
brake for ``a < 0``. The tyre force (as an acceleration) is ``a * A_drive`` or ``a * A_brake``
with ``A_drive = min(max_drive_acceleration, mu g s_drive)`` and
``A_brake = min(max_brake_deceleration, mu g s_brake)``: the friction circle ``|a| <= mu g``
applied to the load on the axles that transmit the force (``s_drive = 0.6``: a front-wheel
drive car carries about 60 % of its weight on the driven axle; ``s_brake = 1.0``: all four
wheels brake). ``3 m/s^2`` (about 0-100 km/h in 9 s) and ``8 m/s^2`` (about 0.8 g, a good
service brake) are typical passenger-car actuator limits. With the nominal ``mu = 0.5`` the
car can accelerate at 2.94 and brake at 4.91 m/s^2; on ice (0.2) at 1.18 / 1.96; on dry
asphalt (1.0) at 3.0 / 8.0. Rolling resistance ``c_rr g`` (``c_rr = 0.015``) and drag
``k v^2`` (``k = 3e-4 1/m``) decelerate a moving car; speeds are clamped at 0 (brakes do not
reverse the car). Integration is semi-implicit Euler on speeds, trapezoidal on positions.

**Lead vehicle.** ``a_lead = clip(K_v (v_des - v_lead), -1, 1) + sigma * eps`` with
``K_v = 0.5``, ``v_des = 5 m/s``, ``eps ~ N(0, 1)`` i.i.d. per step and ``sigma^2`` the
configured ``lead_noise_variance`` (paper: 0, 1, 2, 4). The lead shares the road, so its
acceleration is limited by the same tyre grip (irrelevant at nominal noise levels).

**Perception** ``E2`` (nominal 1.0). The agent observes the gap and the lead speed through
noisy sensors: ``std_gap = k (g0 + g1 d)`` and ``std_v_lead = k s0`` with degradation
``k = max(1/E2 - 1, 0)`` (0 at E2 >= 1, 4 at E2 = 0.2: e.g. 3 m on a 20 m gap and 1 m/s),
``g0 = 0.25 m``, ``g1 = 0.025``, ``s0 = 0.25 m/s``. Ego speed (wheel odometry) and the
lead acceleration are observed exactly. The reward always uses the true state.

**Reward** (the paper's, on the post-step state):
``R = R_safety + alpha R_eff + beta R_comfort``, ``R_safety = -(d_safe - d) 1{d < d_safe}``,
``R_eff = -(v_min - v) 1{v < v_min} - (v - v_max) 1{v > v_max}``, ``R_comfort = -|a|``, with
``alpha = 0.5``, ``beta = 0.3``, ``d_safe = 10 m``, ``v_min = 5 m/s``, ``v_max = 10 m/s``.
A collision (``d <= 0``) terminates the sub-env; ``horizon`` steps truncate it.

**Lateral control.** The paper's heading P-controller keeps the CARLA car in its lane; a
1-D longitudinal model has nothing to steer, so it is omitted.

**Defaults.** ``dt = 0.1 s`` and ``horizon = 200`` (20 s): enough to settle any initial
condition (gap 10-40 m, ego 2-12 m/s, lead 2-8 m/s), short enough that PPO sees thousands of
episodes per minute. Observations are normalised (``(measured - center) / scale``, roughly
unit scale); the true physical state is written under ``"state"``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_srpo.envs.acc.dynamics import (
    STATE_SIZE,
    ACCConfig,
    ACCParameters,
    ParameterOverride,
    initial_state_from_uniform,
    observe,
    sample_initial_state,
    step_dynamics,
)
from torchrl_srpo.envs.action_checks import check_batched_action

__all__ = ["ACCConfig", "ACCEnv"]

# TorchRL derives its "_reset" machinery from these root names, so they are not configurable.
_DONE_KEYS = ("done", "terminated", "truncated")


class ACCEnv(EnvBase):
    """Batched adaptive-cruise-control environment (see the module docstring for the model).

    The env is stateful (the true state lives in the env, as in a simulator); it writes the
    true state under ``state_key`` for evaluation. Sub-envs that are done are reset alone
    through TorchRL's ``"_reset"`` mask. ``reset(initial_state=states)`` (``[N, 4]``, also
    through a ``TransformedEnv``) or ``reset(td, set_state=True)`` with ``td[state_key]`` start
    the sub-envs from given true states (e.g. the oracle's scenarios) instead of sampling.

    Args:
        config: Task parameters; defaults to the nominal :class:`ACCConfig`.
        batch_size: Number of sub-envs, as an int or a 1-element shape.
        overrides: Per-sub-env values for any float/int config field: a scalar, a sequence of
            ``N`` values or a tensor ``[N]`` (e.g. ``{"friction": [0.2, 0.5, 1.0, 0.5]}``).
        device: Device of all tensors.
        seed: Seed of the env's own ``torch.Generator``; ``None`` draws a random seed.
        observation_key: Key of the (noisy, normalised) observation ``[*B, 4]``.
        state_key: Key of the true physical state ``[*B, 4]``.
        action_key: Key of the pedal action ``[*B, 1]``.
        reward_key: Key of the reward ``[*B, 1]``.
        lead_disturbance_key: Optional input key; if present in the step input, its value
            (m/s^2, ``[*B, 1]``) is added to the lead's acceleration (used by
            :class:`~torchrl_srpo.transforms.adversarial.AdversarialPerturbation`).
        reward_terms_keys: Keys of ``(R_safety, R_eff, R_comfort)`` ``[*B, 1]``, or ``None``
            to not write them.
        collision_key: Key of the collision flag ``[*B, 1]``, or ``None`` to not write it.

    Examples:
        >>> env = ACCEnv(batch_size=8, seed=0, overrides={"friction": [0.2] * 4 + [1.0] * 4})
        >>> td = env.rollout(5)
        >>> td["next", "reward"].shape
        torch.Size([8, 5, 1])
        >>> td["next", "state"].shape
        torch.Size([8, 5, 4])
    """

    _supports_set_state = True

    def __init__(
        self,
        config: ACCConfig | None = None,
        *,
        batch_size: int | Sequence[int] | torch.Size = 1,
        overrides: Mapping[str, ParameterOverride] | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
        observation_key: NestedKey = "observation",
        state_key: NestedKey = "state",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        lead_disturbance_key: NestedKey = "lead_disturbance",
        reward_terms_keys: tuple[NestedKey, NestedKey, NestedKey] | None = (
            "reward_safety",
            "reward_efficiency",
            "reward_comfort",
        ),
        collision_key: NestedKey | None = "collision",
    ) -> None:
        batch_size = torch.Size([batch_size]) if isinstance(batch_size, int) else torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"ACCEnv needs a 1-D batch_size [N] with N >= 1, got {list(batch_size)}")
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(device=device, batch_size=batch_size)
        self.config = config if config is not None else ACCConfig()
        self.params = ACCParameters.build(self.config, batch_size[0], overrides, device=device)
        self.observation_key = observation_key
        self.state_key = state_key
        self.action_key_name = action_key
        self.reward_key_name = reward_key
        self.lead_disturbance_key = lead_disturbance_key
        if reward_terms_keys is not None and len(reward_terms_keys) != 3:
            raise ValueError(f"reward_terms_keys needs 3 keys (safety, efficiency, comfort), got {reward_terms_keys!r}")
        self.reward_terms_keys = tuple(reward_terms_keys) if reward_terms_keys is not None else ()
        self.collision_key = collision_key
        self._generator = torch.Generator(device=device)
        self._state = torch.zeros(*batch_size, STATE_SIZE, device=device)
        self._step_count = torch.zeros(batch_size, dtype=torch.int64, device=device)
        self._make_specs()
        self.set_seed(seed)

    def _make_specs(self) -> None:
        shape = self.batch_size
        device = self.device
        observations = {
            self.observation_key: Unbounded((*shape, STATE_SIZE), device=device),
            self.state_key: Unbounded((*shape, STATE_SIZE), device=device),
        }
        for key in self.reward_terms_keys:
            observations[key] = Unbounded((*shape, 1), device=device)
        if self.collision_key is not None:
            observations[self.collision_key] = Binary(n=1, shape=(*shape, 1), dtype=torch.bool, device=device)
        self.observation_spec = Composite(observations, shape=shape, device=device)
        self.action_spec = Composite(
            {self.action_key_name: Bounded(-1.0, 1.0, (*shape, 1), device=device)}, shape=shape, device=device
        )
        self.done_spec = Composite(
            {key: Binary(n=1, shape=(*shape, 1), dtype=torch.bool, device=device) for key in _DONE_KEYS},
            shape=shape,
            device=device,
        )
        self.reward_spec = Composite(
            {self.reward_key_name: Unbounded((*shape, 1), device=device)}, shape=shape, device=device
        )

    @property
    def true_state(self) -> torch.Tensor:
        """The current true state ``[N, 4]`` (a copy)."""
        return self._state.clone()

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def _false_column(self) -> torch.Tensor:
        return torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Resets the sub-envs that are done, in place; same result as :meth:`EnvBase.maybe_reset`.

        TorchRL's generic partial reset (select, reset, checks, a ``where`` over the whole
        tensordict) costs several times our ``_reset`` at large batch, and with any imperfect
        policy some sub-env finishes almost every step. Here the env's own entries are merged
        directly: new observation/state where reset, done flags all cleared (only done
        sub-envs are reset), every other entry zeroed where reset, as TorchRL pads it.
        """
        done = tensordict.get("done", None)
        if done is None:
            return super().maybe_reset(tensordict)
        if not bool(done.any()):
            return tensordict
        reset_output = self._reset(TensorDict._new_unsafe({"_reset": done}, batch_size=self.batch_size))
        reset_mask = done.reshape(self.batch_size)
        reset_index = reset_mask.nonzero().squeeze(-1)
        fresh_keys = (self.observation_key, self.state_key)
        for key, value in list(tensordict.items(True, True)):
            if not isinstance(value, torch.Tensor):
                continue  # non-tensor data (e.g. strings) has nothing to reset
            if key in fresh_keys:
                # Copy: the old value may be stored in a rollout already.
                value = value.clone()
                value[reset_index] = reset_output.get(key)[reset_index]
            elif key in _DONE_KEYS:
                value = torch.zeros_like(value)
            else:
                value = value.masked_fill(reset_mask.reshape(*reset_mask.shape, *(1,) * (value.ndim - 1)), 0)
            tensordict.set(key, value)
        return tensordict

    def _draw_noise(self, lead: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Standard-normal draws for this step: lead noise ``[N]`` and perception noise ``[N, 2]``.

        Only what the parameters need is drawn (one ``randn`` call), so the nominal task
        pays nothing for noise it does not have.
        """
        lead = lead and self.params.has_lead_noise
        perception = not self.params.perfect_perception
        count = int(lead) + 2 * int(perception)
        if count == 0:
            return None, None
        draws = torch.randn((*self.batch_size, count), generator=self._generator, device=self.device)
        lead_noise = draws[:, 0] if lead else None
        perception_noise = draws[:, int(lead) :] if perception else None
        return lead_noise, perception_noise

    def _output(self, state: torch.Tensor, perception_noise: torch.Tensor | None, fields: dict) -> TensorDictBase:
        fields[self.observation_key] = observe(state, perception_noise, self.params)
        fields[self.state_key] = state
        # The values are built here with the right shapes/devices: skip TensorDict's checks.
        return TensorDict._new_unsafe(fields, batch_size=self.batch_size, device=self.device)

    def _reset(
        self,
        tensordict: TensorDictBase | None = None,
        set_state: bool = False,
        initial_state: torch.Tensor | None = None,
        **kwargs,
    ) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"ACCEnv.reset() got unexpected keyword argument(s) {sorted(kwargs)}")
        reset_mask = None
        if tensordict is not None:
            reset_mask = tensordict.get("_reset", None)
        given_state = initial_state
        # TorchRL also passes set_state=True implicitly whenever the input carries any
        # state-spec entry (e.g. an adversary's action), so a missing state samples as usual.
        if given_state is None and set_state and tensordict is not None:
            given_state = tensordict.get(self.state_key, None)
        if given_state is not None:
            given_state = torch.as_tensor(given_state, dtype=self._state.dtype, device=self.device)
            given_state = given_state.reshape(self._state.shape)
        fields = {key: self._false_column() for key in _DONE_KEYS}
        if reset_mask is None:
            self._state = given_state if given_state is not None else sample_initial_state(self.params, self._generator)
            self._step_count = torch.zeros_like(self._step_count)
            # Info entries exist from the first reset on; on partial resets TorchRL pads the
            # missing ones with zeros, which is exactly their reset value.
            for key in self.reward_terms_keys:
                fields[key] = torch.zeros(*self.batch_size, 1, device=self.device)
            if self.collision_key is not None:
                fields[self.collision_key] = self._false_column()
        else:
            reset_mask = reset_mask.reshape(self.batch_size)
            reset_index = reset_mask.nonzero().squeeze(-1)
            if given_state is not None:
                initial = given_state
            else:
                # Draw only for the sub-envs that reset: usually a handful out of thousands.
                uniform = torch.zeros_like(self.params.init_low)
                uniform[reset_index] = torch.rand(
                    (reset_index.numel(), uniform.shape[-1]), generator=self._generator, device=self.device
                )
                initial = initial_state_from_uniform(uniform, self.params)
            state = self._state.clone()
            state[reset_index] = initial[reset_index]
            self._state = state
            self._step_count = self._step_count.masked_fill(reset_mask, 0)
        _, perception_noise = self._draw_noise(lead=False)
        return self._output(self._state, perception_noise, fields)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key_name, None)  # missing: a KeyError naming it, below
        # one isfinite().all() reduction per step (its cost: benchmarks/bench_acc.py): a NaN
        # action would make the sub-env's state NaN from here on
        check_batched_action(action, (*self.batch_size, 1), "ACCEnv", self.action_key_name)
        action = action.reshape(self.batch_size)
        disturbance = tensordict.get(self.lead_disturbance_key, None)
        if disturbance is not None:
            disturbance = disturbance.reshape(self.batch_size)
        lead_noise, perception_noise = self._draw_noise(lead=True)
        result = step_dynamics(self._state, action, lead_noise, self.params, disturbance)
        self._state = result.next_state.detach()
        self._step_count = self._step_count + 1
        terminated = result.collision.unsqueeze(-1)
        truncated = (self._step_count >= self.params.horizon).unsqueeze(-1)
        fields = {
            self.reward_key_name: result.reward.unsqueeze(-1),
            "done": terminated | truncated,
            "terminated": terminated,
            "truncated": truncated,
        }
        if self.reward_terms_keys:
            safety_key, efficiency_key, comfort_key = self.reward_terms_keys
            fields[safety_key] = result.safety_reward.unsqueeze(-1)
            fields[efficiency_key] = result.efficiency_reward.unsqueeze(-1)
            fields[comfort_key] = result.comfort_reward.unsqueeze(-1)
        if self.collision_key is not None:
            fields[self.collision_key] = terminated
        return self._output(result.next_state, perception_noise, fields)
