"""Observation encoders that the policy and value networks apply to the env's observation.

The encoder lives inside the networks (not in the env), so a policy trained on one highway
backend reads the observation of the other, and of highway-env itself, unchanged; and the
running observation statistics of a gymnasium task travel with the policy's checkpoint, so
every evaluation env is the plain task.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["ENCODERS", "EgoRelativeKinematics", "RunningObservationNorm", "make_observation_encoder"]

ENCODERS = ("auto", "none", "ego_relative", "running_norm")
"""Values of ``env.observation_encoder``: ``auto`` is ``ego_relative`` on highway, ``running_norm`` on
gymnasium tasks, ``none`` on ACC."""


class RunningObservationNorm(nn.Module):
    """``clip((obs - mean) / sqrt(var + eps), -clip, clip)`` with running statistics of the observations seen.

    The MuJoCo PPO observation normalisation (gymnasium's ``NormalizeObservation`` then a clip at
    10, as CleanRL's ``ppo_continuous_action.py``; torchrl's ``VecNorm`` then ``ClipTransform`` in its
    sota PPO), kept in the networks: its statistics are buffers, so they are saved and restored
    with the actor and the critic, and the policy normalises the same way wherever it runs. They
    change only when :meth:`update` is called: the recipes update them from each collected batch
    after its PPO epochs, so the observations a batch was collected with are normalised by the
    same statistics in its update (the importance ratios start at 1).

    Before the first update the statistics are ``mean = 0``, ``var = 1`` (the identity, clipped).

    Args:
        in_features: size of the observation.
        clip: bound of the normalised observation.
        eps: added to the variance.

    Examples:
        >>> norm = RunningObservationNorm(2)
        >>> norm.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> norm.mean, norm.var
        (tensor([ 1., 20.]), tensor([  1., 100.]))
        >>> norm(torch.tensor([3.0, 20.0]))
        tensor([2., 0.])
    """

    def __init__(self, in_features: int, *, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        if in_features < 1:
            raise ValueError(f"in_features must be >= 1, got {in_features}")
        self.in_features = self.out_features = int(in_features)
        self.clip, self.eps = float(clip), float(eps)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(in_features))
        self.register_buffer("var", torch.ones(in_features))

    @torch.no_grad()
    def update(self, observations: torch.Tensor) -> None:
        """Merges the statistics of ``observations`` (``[..., in_features]``) into the running ones (Chan et al.)."""
        x = observations.reshape(-1, self.in_features).to(self.mean.dtype)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        seen = self.count.to(self.mean.dtype)
        m2 = self.var * seen + batch_var * n + delta.square() * seen * n / total.to(self.mean.dtype)
        self.mean.add_(delta * n / total.to(self.mean.dtype))
        self.var.copy_(m2 / total.to(self.mean.dtype))
        self.count.copy_(total)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return ((observation - self.mean) * torch.rsqrt(self.var + self.eps)).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, clip={self.clip:g}, count={int(self.count)}"


class EgoRelativeKinematics(nn.Module):
    """Highway's absolute Kinematics observation as ego-relative, unit-scale features.

    highway-v0's observation (our config, docs/highway.md) holds rows ``[x, y, vx, vy]`` for
    the ego and its nearest vehicles in absolute road coordinates, missing vehicles as zero
    rows. Absolute ``x`` grows by about 25 m every second of an episode, so an MLP that reads
    it sees inputs of hundreds, never twice the same: it cannot learn a driving policy from
    them. This encoder keeps what a driver needs, at unit scale:

    * ego: lateral position ``(y - y_center) / y_scale``, ``vx / speed_scale``, ``vy / lateral_speed_scale``
      (its absolute ``x`` is dropped: the road is straight and endless);
    * each other row: presence (1, or 0 for a missing vehicle), then ``dx / distance_scale``,
      ``dy / y_scale``, ``dvx / relative_speed_scale``, ``dvy / lateral_speed_scale`` relative
      to the ego, all zero for a missing vehicle.

    It has no parameters: it only fixes the input scale.

    Args:
        observed_vehicles: rows of the observation, ego included.
        features: columns per row (4: ``x, y, vx, vy``).
        y_center: lateral centre of the road [m] (4 lanes of 4 m: lanes at 0, 4, 8, 12).
        y_scale: lateral scale [m].
        speed_scale: ego speed scale [m/s].
        distance_scale: longitudinal gap scale [m].
        relative_speed_scale: relative longitudinal speed scale [m/s].
        lateral_speed_scale: lateral speed scale [m/s].

    Examples:
        >>> encoder = EgoRelativeKinematics(observed_vehicles=5)
        >>> ego = [100.0, 4.0, 25.0, 0.0]
        >>> lead = [130.0, 4.0, 20.0, 0.0]
        >>> obs = torch.tensor(ego + lead + [0.0] * 12)
        >>> encoder(obs).shape, encoder.out_features
        (torch.Size([23]), 23)
        >>> encoder(obs)[3:8]  # the lead: present, 30 m ahead, same lane, 5 m/s slower
        tensor([ 1.0000,  0.6000,  0.0000, -0.5000,  0.0000])
    """

    def __init__(
        self,
        observed_vehicles: int,
        features: int = 4,
        *,
        y_center: float = 6.0,
        y_scale: float = 4.0,
        speed_scale: float = 25.0,
        distance_scale: float = 50.0,
        relative_speed_scale: float = 10.0,
        lateral_speed_scale: float = 5.0,
    ) -> None:
        super().__init__()
        if features != 4:
            raise ValueError(f"EgoRelativeKinematics reads rows [x, y, vx, vy] (features=4), got features={features}")
        if observed_vehicles < 1:
            raise ValueError(f"observed_vehicles must be >= 1, got {observed_vehicles}")
        self.observed_vehicles = int(observed_vehicles)
        self.features = int(features)
        self.y_center = float(y_center)
        self.ego_scale = (y_scale, speed_scale, lateral_speed_scale)
        self.other_scale = (distance_scale, y_scale, relative_speed_scale, lateral_speed_scale)

    @property
    def in_features(self) -> int:
        return self.observed_vehicles * self.features

    @property
    def out_features(self) -> int:
        return 3 + 5 * (self.observed_vehicles - 1)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        rows = observation.reshape(*observation.shape[:-1], self.observed_vehicles, self.features) \
            if observation.shape[-1] == self.in_features else observation
        if rows.shape[-2:] != (self.observed_vehicles, self.features):
            raise ValueError(f"expected an observation [..., {self.in_features}] or [..., {self.observed_vehicles}, "
                             f"{self.features}], got {tuple(observation.shape)}")
        ego, others = rows[..., 0, :], rows[..., 1:, :]
        ego_features = torch.stack((ego[..., 1] - self.y_center, ego[..., 2], ego[..., 3]), -1) \
            / ego.new_tensor(self.ego_scale)
        present = (others != 0).any(-1, keepdim=True).to(others.dtype)
        relative = (others - ego.unsqueeze(-2)) / others.new_tensor(self.other_scale) * present
        return torch.cat((ego_features, torch.cat((present, relative), -1).flatten(-2)), -1)

    def extra_repr(self) -> str:
        return f"observed_vehicles={self.observed_vehicles}, out_features={self.out_features}"


def make_observation_encoder(env_cfg, observation_size: int | None = None) -> nn.Module | None:
    """The encoder ``env.observation_encoder`` names for the configured task (``None``: raw observation).

    Args:
        env_cfg: the ``env`` config node (``name``, ``observation_encoder``, ``highway``).
        observation_size: the observation's size; ``running_norm`` needs it (``None`` there: 1, for a
            check of the key only).
    """
    choice = env_cfg.observation_encoder
    if choice not in ENCODERS:
        raise ValueError(f"'env.observation_encoder' = {choice!r}: must be one of {list(ENCODERS)}")
    if choice == "auto":
        choice = {"highway": "ego_relative", "gym": "running_norm"}.get(env_cfg.name, "none")
    if choice == "none":
        return None
    if choice == "running_norm":
        return RunningObservationNorm(int(observation_size or 1))
    if env_cfg.name != "highway":
        raise ValueError(f"'env.observation_encoder' = {choice!r}: reads highway's Kinematics observation: "
                         f"it needs env.name=highway")
    return EgoRelativeKinematics(int(env_cfg.highway.observed_vehicles))
