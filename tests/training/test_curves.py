"""The learning curve from evaluation: when it is evaluated, what it holds, and that it is part of the run's state."""
from __future__ import annotations

import csv

import pytest
from recipe_helpers import TINY_COMMON, read_rows

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.config import ConfigError
from torchrl_srpo.training.curves import CURVE_SEED, LearningCurve
from torchrl_srpo.training.run import read_checkpoint

TINY = TINY_COMMON + ["ppo.minibatch_size=100", "ppo.epochs=2", "run.checkpoint_interval=1"]


def curve_rows(run_dir):
    with open(run_dir / "eval_curve.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_curve_is_evaluated_before_training_at_each_interval_and_at_the_end(tmp_path):
    ppo_srpo.main(TINY + ["collector.total_frames=1000", "eval.curve_interval=400",
                          "eval.curve_conditions=[nominal,env1_low_friction]", "eval.curve_episodes=8",
                          f"run.root={tmp_path}", "run.name=curve"])
    rows = curve_rows(tmp_path / "curve")
    # batches of 200 frames: before training, after 400 and 800 frames, and the final policy at 1000
    assert [int(r["frames"]) for r in rows] == [0, 0, 400, 400, 800, 800, 1000, 1000]
    assert {r["condition"] for r in rows} == {"nominal", "env1_low_friction"}
    assert all(int(r["eval_seed"]) == CURVE_SEED and int(r["episodes"]) == 8 for r in rows)
    assert all(float(r["return_mean"]) < 0 and 0 <= float(r["collision_rate"]) <= 1 for r in rows)
    checkpoint = read_checkpoint(tmp_path / "curve" / "checkpoint.pt")
    assert LearningCurve.parse(checkpoint["eval_curve_csv"]) == LearningCurve.parse(
        (tmp_path / "curve" / "eval_curve.csv").read_text())


def test_the_curve_does_not_change_what_is_trained(tmp_path):
    for name, interval in (("with", 200), ("without", 0)):
        ppo_srpo.main(TINY + ["collector.total_frames=600", f"eval.curve_interval={interval}",
                              f"run.root={tmp_path}", f"run.name={name}"])
    columns = ("episode_return", "loss_objective", "srpo_shaping_abs", "j_ref")
    assert [[r[c] for c in columns] for r in read_rows(tmp_path / "with")] == \
        [[r[c] for c in columns] for r in read_rows(tmp_path / "without")]
    assert not (tmp_path / "without" / "eval_curve.csv").exists()


def test_a_resumed_run_goes_on_from_its_checkpoints_curve(tmp_path):
    common = TINY + ["eval.curve_interval=200", f"run.root={tmp_path}"]
    ppo_srpo.main(common + ["collector.total_frames=800", "run.name=whole"])
    ppo_srpo.main(common + ["collector.total_frames=400", "run.name=split"])
    (tmp_path / "split" / "eval_curve.csv").unlink()  # lost: the checkpoint holds the rows
    ppo_srpo.main([f"resume={tmp_path / 'split'}", "collector.total_frames=800", "run.progress=false"])
    columns = ("frames", "condition", "return_mean", "collision_rate")
    assert [[r[c] for c in columns] for r in curve_rows(tmp_path / "split")] == \
        [[r[c] for c in columns] for r in curve_rows(tmp_path / "whole")]


def test_an_unknown_curve_condition_is_named_before_a_run_exists(tmp_path):
    with pytest.raises(ConfigError, match="eval.curve_conditions"):
        ppo_srpo.main(TINY + ["eval.curve_conditions=[snow]", f"run.root={tmp_path}"])
    assert not any(tmp_path.iterdir())
