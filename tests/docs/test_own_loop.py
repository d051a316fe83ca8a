"""docs/own_loop.md's two loops run as written, and SRPO shapes measurably in them."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

PAGE = Path(__file__).resolve().parents[2] / "docs" / "own_loop.md"


@pytest.fixture(scope="module")
def namespace():
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(), re.S)
    assert len(blocks) == 2
    namespace: dict = {}
    exec(compile(blocks[0], "docs/own_loop.md (PPO)", "exec"), namespace)
    namespace["ppo_data"] = namespace["data"]
    namespace["ppo_srpo"] = namespace["srpo"]
    exec(compile(blocks[1], "docs/own_loop.md (SAC)", "exec"), namespace)
    return namespace


def test_the_ppo_loop_shapes_through_the_standalone_gae(namespace):
    srpo, data, gae = namespace["ppo_srpo"], namespace["ppo_data"], namespace["gae"]
    assert data["srpo_valid"].all()  # whole episodes: every step shaped
    assert int(srpo.num_batches) == 10 and int(srpo.reference.num_copies) == 5
    assert srpo.shaping_scale["reward"] > 0.01 and srpo.shaping_scale["advantage"] > 0  # measurable
    with torch.no_grad():  # the standalone GAE reads the shaped reward: the advantage moves with it
        unshaped = data.clone()
        unshaped["next", "shaped_reward"] = unshaped["next", "reward"].clone()
        assert (gae(data.clone())["advantage"] - gae(unshaped)["advantage"]).abs().max() > 1e-2


def test_the_sac_loop_shapes_when_writing(namespace):
    srpo, rb, sac = namespace["srpo"], namespace["rb"], namespace["sac"]
    assert len(rb) == 1_200 and int(srpo.num_batches) == 3
    stored = rb[:]
    assert stored["srpo_valid"].all()
    assert not torch.equal(stored["next", "shaped_reward"], stored["next", "reward"])
    sample = rb.sample()
    torch.testing.assert_close(sample["next", "shaped_reward"], stored["next", "shaped_reward"][sample["index"]])
    assert sac.tensor_keys.reward == "shaped_reward" and sac.value_estimator.tensor_keys.reward == "shaped_reward"
