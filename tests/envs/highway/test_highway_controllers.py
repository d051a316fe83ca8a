"""Reference controllers: the behaviours that put the learned highway policies' returns in context."""
from __future__ import annotations

import pytest

from torchrl_srpo.envs.highway.config import HighwayConfig
from torchrl_srpo.envs.highway.controllers import REFERENCE_CONTROLLERS
from torchrl_srpo.eval.highway import highway_episodes


@pytest.fixture(scope="module")
def episodes():
    config = HighwayConfig()
    return {name: highway_episodes(make(config), config, episodes=48, adversarial=False, seed=3, backend="batched")
            for name, make in REFERENCE_CONTROLLERS.items()}


def test_idm_survives_where_lane_keeping_crashes(episodes):
    idm, lane_keeping = episodes["idm"], episodes["lane_keeping"]
    assert idm["crashed"].float().mean() < 0.1 < lane_keeping["crashed"].float().mean()
    assert idm["steps"].float().mean() > 38
    assert idm["return"].mean() > lane_keeping["return"].mean()


def test_road_exit_ends_every_episode_within_three_steps(episodes):
    exit_ = episodes["road_exit"]
    assert bool(exit_["crashed"].all()) and int(exit_["steps"].max()) <= 3
