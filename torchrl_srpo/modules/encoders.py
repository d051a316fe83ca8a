"""Fixed observation encoders that the policy and value networks apply to the env's observation.

The encoder lives inside the networks (not in the env), so a policy trained on one highway
backend reads the observation of the other, and of highway-env itself, unchanged.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["ENCODERS", "EgoRelativeKinematics", "make_observation_encoder"]

ENCODERS = ("auto", "none", "ego_relative")
"""Values of ``env.observation_encoder``: ``auto`` is ``ego_relative`` on highway, ``none`` on ACC."""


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


def make_observation_encoder(env_cfg) -> EgoRelativeKinematics | None:
    """The encoder ``env.observation_encoder`` names for the configured task (``None``: raw observation).

    Args:
        env_cfg: the ``env`` config node (``name``, ``observation_encoder``, ``highway``).
    """
    choice = env_cfg.observation_encoder
    if choice not in ENCODERS:
        raise ValueError(f"'env.observation_encoder' = {choice!r}: must be one of {list(ENCODERS)}")
    if choice == "auto":
        choice = "ego_relative" if env_cfg.name == "highway" else "none"
    if choice == "none":
        return None
    if env_cfg.name != "highway":
        raise ValueError(f"'env.observation_encoder' = {choice!r}: reads highway's Kinematics observation: "
                         f"it needs env.name=highway")
    return EgoRelativeKinematics(int(env_cfg.highway.observed_vehicles))
