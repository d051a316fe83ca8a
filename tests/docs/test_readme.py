"""The examples of the README and of docs/training.md run as written."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
TRAINING = ROOT / "docs" / "training.md"  # the SRPO options' examples


def test_readme_ppo_example_runs():
    text = README.read_text()
    section = text.split("## SRPO in a stock TorchRL PPO loop", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    data, srpo = namespace["data"], namespace["srpo"]
    assert ("next", "shaped_reward") in data.keys(True) and data["srpo_valid"].float().mean() > 0.5
    assert srpo.reference.initialized and int(srpo.reference.num_steps) == 3
    assert namespace["loss"].value_estimator.tensor_keys.reward == "shaped_reward"
    assert srpo.shaping_scale["advantage"] > 0


def _block_after(marker: str) -> str:
    section = TRAINING.read_text().split(marker, 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _ppo_pieces():
    import torch
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, ExplorationType, InitTracker, TransformedEnv, set_exploration_type

    from torchrl_srpo import SRPO, ACCConfig, ACCEnv, RankCreditAssignment, ReferencePolicy, SelfReflectionScore
    from torchrl_srpo.training import builders
    from torchrl_srpo.training.config import PPOConfig

    torch.manual_seed(0)
    env = TransformedEnv(ACCEnv(ACCConfig(horizon=40), batch_size=4, seed=0), InitTracker())
    actor, critic = builders.make_ppo_actor_critic(env, PPOConfig(hidden_sizes=[16]))
    collector = Collector(env, actor, frames_per_batch=160, total_frames=320, reset_at_each_iter=True)
    return dict(torch=torch, env=env, actor=actor, critic=critic, collector=collector, Compose=Compose, SRPO=SRPO,
                RankCreditAssignment=RankCreditAssignment, SelfReflectionScore=SelfReflectionScore,
                ReferencePolicy=ReferencePolicy, reference=ReferencePolicy(actor), builders=builders,
                ExplorationType=ExplorationType, set_exploration_type=set_exploration_type,
                InitTracker=InitTracker, TransformedEnv=TransformedEnv, ACCEnv=ACCEnv, ACCConfig=ACCConfig)


def test_readme_advantage_relative_clip_example_runs():
    from torchrl_srpo.training.config import PPOConfig

    namespace = _ppo_pieces()
    namespace["loss"] = namespace["builders"].make_ppo_loss(namespace["actor"], namespace["critic"], PPOConfig())
    exec(compile(_block_after("**Advantage-relative clipping**"), "docs/training.md", "exec"), namespace)
    credit, data = namespace["srpo"].credit, namespace["data"]
    assert namespace["loss"].tensor_keys.reward == "shaped_reward"
    assert int(credit.advantage_scale_count) == 2 and "advantage" in data.keys()
    shaping = (data["next", "shaped_reward"] - data["next", "reward"]).abs()
    assert shaping.max() <= 0.5 * float(credit.advantage_scale) / 0.9 + 1e-6  # clipped to the batch-1 |A|


def test_readme_probe_example_runs():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    namespace = _ppo_pieces()
    env_kwargs = dict(batch_size=2, seed=1)
    namespace.update(
        probe_env=namespace["TransformedEnv"](namespace["ACCEnv"](namespace["ACCConfig"](horizon=200), **env_kwargs),
                                              namespace["InitTracker"]()),
        rb=TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=32),
        K=1,
    )
    exec(compile(_block_after("In a\nloop of one's own"), "docs/training.md", "exec"), namespace)
    shaping, rb = namespace["shaping"], namespace["rb"]
    assert namespace["probe_frames"] == 3 * 2 * 200  # the initial probe and one after each of 2 iterations
    assert int(shaping.num_probes) == 3 and namespace["reference"].initialized
    sample = rb.sample()
    weights = sample["srpo_weight_pos" if float(shaping.probe_score) > 0 else "srpo_weight_neg"]
    expected = sample["next", "reward"] + float(shaping.probe_score) * weights
    assert (sample["next", "shaped_reward"] - expected).abs().max() < 1e-5
