"""The RARL recipe: smoke run, alternation of the two players, the adversary's effect, resume, config errors."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import ExplorationType, set_exploration_type

from recipe_helpers import ROOT, RUN_FILES, TINY_COMMON, read_rows, train_straight_and_split

from torchrl_srpo.recipes import rarl
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import ConfigError, RARLTrainConfig, load_config
from torchrl_srpo.training.reporting import evaluate_against_adversary
from torchrl_srpo.training.run import read_checkpoint

TINY = TINY_COMMON + [
    "ppo.minibatch_size=100",
    "ppo.epochs=2",
    "ppo.hidden_sizes=[32,32]",
    "rarl.eval_episodes=8",
]


def test_rarl_smoke(tmp_path):
    summary = rarl.main(TINY + ["collector.total_frames=800", f"run.root={tmp_path}", "run.name=smoke"])
    run_dir = tmp_path / "smoke"
    for name in RUN_FILES:
        assert (run_dir / name).is_file(), name
    rows = read_rows(run_dir)
    assert [int(r["adversary_turn"]) for r in rows] == [0, 1, 0, 1]
    assert summary["method"] == "RARL" and "normalized" in summary["final_eval"]
    for condition in ("without_adversary", "with_adversary"):
        assert summary["adversarial_eval"][condition]["episodes"] == 8
    checkpoint = read_checkpoint(run_dir / "checkpoint.pt")
    assert set(checkpoint["state"]) == {"actor", "critic", "adversary", "adversary_critic", "optimizer",
                                        "adversary_optimizer"}


def _flat_parameters(*modules: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for m in modules for p in m.parameters()]).clone()


def test_players_alternate_and_only_the_player_on_turn_changes(tmp_path, monkeypatch):
    built = {}

    def capture(name, make):
        def wrapped(*args, **kwargs):
            built[name] = make(*args, **kwargs)
            return built[name]
        monkeypatch.setattr(builders, f"make_{name}_actor_critic", wrapped)

    capture("ppo", builders.make_ppo_actor_critic)
    capture("adversary", builders.make_adversary_actor_critic)
    real_update = updates.ppo_epochs
    turns = []

    def recording_update(loss, optimizer, data, ppo_cfg):
        before = {name: _flat_parameters(*built[name]) for name in built}
        stats = real_update(loss, optimizer, data, ppo_cfg)
        changed = {name: not torch.equal(before[name], _flat_parameters(*built[name])) for name in built}
        trained = "adversary" if loss.tensor_keys.action == builders.ADVERSARY_KEYS.action else "ppo"
        turns.append((trained, changed))
        return stats

    monkeypatch.setattr(updates, "ppo_epochs", recording_update)
    rarl.main(TINY + ["rarl.protagonist_iterations=2", "rarl.adversary_iterations=1", "collector.total_frames=800",
                      f"run.root={tmp_path}", "run.name=alternation"])
    assert [trained for trained, _ in turns] == ["ppo", "ppo", "adversary", "ppo"]
    for trained, changed in turns:  # the player on turn (actor and critic) moves, the other does not
        assert changed == {"ppo": trained == "ppo", "adversary": trained == "adversary"}
    assert [int(r["adversary_turn"]) for r in read_rows(tmp_path / "alternation")] == [0, 0, 1, 0]


def test_adversary_writes_its_own_keys_and_disturbs_the_lead():
    cfg = load_config(RARLTrainConfig, CONFIGS_DIR / "rarl.yaml", TINY)
    env = builders.make_adversary_env(builders.make_env(cfg.env, seed=0), cfg.env, cfg.rarl)
    actor, _ = builders.make_ppo_actor_critic(env, cfg.ppo)
    adversary, adversary_critic = builders.make_adversary_actor_critic(env, cfg.ppo, cfg.rarl)
    with torch.no_grad():
        td = env.rollout(5, TensorDictSequential(actor, adversary, adversary_critic))
    keys = builders.ADVERSARY_KEYS
    for key in (keys.action, keys.log_prob, keys.value, ("next", *keys.reward)):
        assert key in td.keys(True), key
    torch.testing.assert_close(td["next", *keys.reward], -td["next", "reward"])

    with torch.no_grad():  # an adversary that always brakes the lead as hard as it may
        adversary.module[0].module[0][-1].bias.fill_(-10.0)
    lead_speeds = []
    for policy in (actor, TensorDictSequential(actor, adversary)):
        env.set_seed(0)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            lead_speeds.append(env.rollout(20, policy)["next", "state"][..., 2])
    disturbed = lead_speeds[1] - lead_speeds[0]
    steps = torch.arange(1, 21) * cfg.env.acc.dt
    # at most (and, before the lead's own controller saturates, exactly) 1 m/s^2 less acceleration
    assert (disturbed <= 1e-5).all() and (disturbed >= -cfg.rarl.disturbance_scale * steps - 1e-4).all()
    assert (disturbed[:, -1] < -0.5).all()

    results = evaluate_against_adversary(actor, adversary, cfg)
    assert results["with_adversary"]["return_mean"] != results["without_adversary"]["return_mean"]


def test_resume_is_deterministic(tmp_path):
    a, b = train_straight_and_split(rarl.main, TINY, tmp_path, frames=800)
    assert len(a) == len(b) == 4 and a == b


@pytest.mark.parametrize(
    "override, key",
    [
        ("rarl.disturbance_scale=0", "rarl.disturbance_scale"),
        ("rarl.protagonist_iterations=0", "rarl.protagonist_iterations"),
        ("rarl.adversary_iterations=-1", "rarl.adversary_iterations"),
        ("rarl.eval_episodes=0", "rarl.eval_episodes"),
        ("rarl.disturbance=1.0", "rarl.disturbance"),
        ("rarl.disturbance_scale=strong", "rarl.disturbance_scale"),
        ("num_threads=-2", "num_threads"),
    ],
)
def test_config_errors_name_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        rarl.main([override, f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())  # nothing was created
