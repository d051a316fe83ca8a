"""Seeing what a policy does: highway clips (eval/render.py), ACC episode figures (eval/episode_plots.py),
and ``render_episodes=N`` of recipes/evaluate.py. Every file written is read back."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from PIL import Image

from recipe_helpers import ROOT, TINY_COMMON

from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.registry import CONFIGS_DIR
from torchrl_srpo.studies import evaluation as evaluate
from torchrl_srpo.envs.acc.dynamics import ACCConfig
from torchrl_srpo.envs.highway import HighwayConfig, SRPOHighwayEnv
from torchrl_srpo.envs.acc.oracle import oracle_return, policy_return, sample_scenarios
from torchrl_srpo.eval.episode_plots import PANELS, plot_acc_episodes, scenario_episodes, write_acc_episode_figure
from torchrl_srpo.eval.highway import evaluate_highway
from torchrl_srpo.envs.highway.drawing import highway_road, render_highway_scene
from torchrl_srpo.eval.render import (
    HighwayFrameRecorder,
    check_video_writer,
    count_video_frames,
    record_highway_episodes,
)
from torchrl_srpo.modules.encoders import make_observation_encoder
from torchrl_srpo.training import builders
from torchrl_srpo.training.config import ConfigError, PPOTrainConfig, load_config
from torchrl_srpo.training.run import RunDirectory

# 3 agent steps of 5 simulation frames: clips of 16 frames at most.
TINY_HIGHWAY = HighwayConfig(duration=3, vehicles_count=3, simulation_frequency=5)
EGO_YELLOW = np.array([200, 200, 0])  # highway-env's colour of the ego (a plain kinematic Vehicle)


def speed_up(td):
    return td.set("action", torch.tensor([0.3, 0.0]))


def first_frame(path):
    if path.suffix == ".gif":
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    width, height = next(reader)["size"]
    frame = np.frombuffer(next(reader), dtype=np.uint8).reshape(height, width, 3)
    reader.close()
    return frame


@pytest.mark.parametrize("video_format", ["mp4", "gif"])
def test_highway_clip_has_every_simulation_frame_and_names_the_episode(tmp_path, video_format):
    videos = record_highway_episodes(speed_up, TINY_HIGHWAY, episodes=2, adversarial=True, seed=7,
                                     out_dir=tmp_path, prefix="ppo-", video_format=video_format)
    assert [v.path.name.split("_")[0] for v in videos] == ["ppo-adversarial-episode0", "ppo-adversarial-episode1"]
    for video in videos:
        assert 1 <= video.steps <= 3
        assert video.frames == 1 + 5 * video.steps  # the reset + 5 simulation frames per agent step
        assert count_video_frames(video.path) == video.frames
        name = video.path.name
        assert f"_return{video.episode_return:.1f}_" in name
        assert all(f"_{abbreviation}" in name for abbreviation in ("vel", "thw", "imp", "dist"))
        assert name.endswith(f"_crashed.{video_format}") == video.crashed
    # drawn, not black (highway-env's own viewer returns black frames under the dummy video driver)
    frame = first_frame(videos[0].path)
    assert frame.shape[:2] == (150 + 18, 600)
    assert (np.abs(frame.astype(int) - EGO_YELLOW).max(-1) < 40).sum() > 50
    # the same episodes as the evaluation with the same seed: drawing consumes no randomness
    metrics = evaluate_highway(speed_up, TINY_HIGHWAY, episodes=1, adversarial=True, seed=7)
    for metric, value in videos[0].metrics.items():
        assert value == pytest.approx(metrics[f"{metric}_mean"], rel=1e-6)


def test_frame_recorder_hands_rendering_back():
    env = SRPOHighwayEnv({"vehicles_count": 2, "simulation_frequency": 5})
    env.reset(seed=0)
    with HighwayFrameRecorder(env) as recorder:
        env.step(np.zeros(2))
    assert len(recorder.frames) == 4  # the intermediate frames: the caller draws the last one
    assert "_automatic_rendering" not in vars(env)
    env.step(np.zeros(2))
    assert len(recorder.frames) == 4


def test_a_state_given_as_numbers_is_drawn_as_highway_env_draws_it():
    """The seam for other simulators: the same state gives the same pixels."""
    env = SRPOHighwayEnv({"vehicles_count": 5, "simulation_frequency": 5})
    env.reset(seed=3)
    for _ in range(2):
        env.step(np.array([0.5, 0.6]))  # the ego steers: its tyres are drawn turned
    vehicles = env.road.vehicles
    states = torch.tensor([[*v.position, v.heading, v.speed, v.action["steering"]] for v in vehicles])
    crashed = [v.crashed for v in vehicles]
    zoom = {"scaling": 20.0, "caption": "same"}  # 20 px/m: the tyres' angle shows
    ours = render_highway_scene(highway_road(states, crashed=crashed), states[0, :2].tolist(), **zoom)
    theirs = render_highway_scene(env.road, env.vehicle.position, **zoom)
    assert np.array_equal(ours, theirs)
    straight = render_highway_scene(highway_road(states[:, :4], crashed=crashed), states[0, :2].tolist(), **zoom)
    assert not np.array_equal(straight, theirs)  # the comparison sees the tyres


def test_missing_encoder_is_one_line_naming_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    with pytest.raises(ModuleNotFoundError, match="imageio-ffmpeg") as error:
        check_video_writer("mp4")
    assert "\n" not in str(error.value)
    check_video_writer("gif")  # Pillow still writes GIFs


def test_acc_figure_shows_policy_beside_oracle_on_the_same_scenario(tmp_path):
    config = ACCConfig(horizon=60, lead_noise_variance=1.0, perception=0.5)
    scenario = scenario_episodes(sample_scenarios(config, 3, seed=1), [1])

    def policy(observation):  # a feedback law on the normalised observation
        return (0.3 * observation[:, :1] + 0.5 * (observation[:, 2:3] - observation[:, 1:2])).clamp(-1, 1)

    figure = write_acc_episode_figure(policy, scenario, tmp_path / "nested" / "episode.png", config=config,
                                      label="feedback", oracle_iterations=10)
    with Image.open(figure.path) as image:
        assert image.format == "PNG"
    # the traces replay the evaluation's episode: same return, same length
    reference = policy_return(scenario, policy)
    assert figure.policy.episode_return == pytest.approx(float(reference.returns[0]), abs=1e-4)
    assert figure.policy.steps == int(reference.lengths[0])
    oracle = oracle_return(scenario, iterations=10)
    assert figure.oracle.episode_return == pytest.approx(float(oracle.returns[0]), abs=1e-3)
    assert figure.oracle.episode_return > figure.policy.episode_return

    fig = plot_acc_episodes([figure.policy, figure.oracle], ["feedback", "oracle"], config)
    assert len(fig.axes) == len(PANELS) * 2 == 8
    gap_policy, gap_oracle = fig.axes[0], fig.axes[1]  # row-major: the gap row first
    assert gap_policy.get_title().startswith(f"feedback: return {figure.policy.episode_return:.2f}")
    assert gap_oracle.get_title().startswith("oracle: return")
    # d_safe and the gap in both columns; the noisy measured gap only where a policy saw it
    assert len(gap_policy.lines) == 3 and len(gap_oracle.lines) == 2


# ---------------------------------------------------------------------------------------- evaluate.py
@pytest.fixture(scope="module")
def acc_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    ppo_srpo.main(TINY_COMMON + ["ppo.minibatch_size=100", "ppo.epochs=1", "eval.oracle_episodes=0",
                                 "collector.total_frames=200", f"run.root={root}", "run.name=srpo"])
    return root / "srpo"


def highway_run(path, seed=0):
    cfg = load_config(PPOTrainConfig, CONFIGS_DIR / "ppo_srpo.yaml",
                      ["env.name=highway", "env.num_envs=1", "env.highway.duration=2",
                       "env.highway.simulation_frequency=5", "env.highway.vehicles_count=3", f"seed={seed}"])
    env = builders.make_env(cfg.env, seed=seed, num_envs=1)
    actor, _ = builders.make_ppo_actor_critic(env, cfg.ppo, encoder=make_observation_encoder(cfg.env))
    env.close()
    run = RunDirectory.create(path)
    run.save_config(cfg)
    run.save_checkpoint({"state": {"actor": actor.state_dict()}, "run_state": {"iteration": 0, "frames": 0}})
    run.close()
    return run.path


def test_evaluate_draws_acc_figures_only_when_asked(acc_run, tmp_path):
    fast = ["conditions=ood", "episodes=2", "oracle_episodes=0", "oracle_iterations=3", "progress=false",
            f"out={tmp_path / 'eval.csv'}"]
    evaluate.main([str(acc_run), *fast])
    assert not (acc_run / "episodes").exists()  # rendering costs nothing unless asked
    evaluate.main([str(acc_run), *fast, "render_episodes=2"])
    assert sorted(p.name for p in (acc_run / "episodes").iterdir()) == sorted(
        f"acc-{condition}-episode{k}.png"
        for condition in ("env1_low_friction", "env2_low_perception", "env3_high_friction") for k in (0, 1)
    )


def test_evaluate_writes_a_clip_per_highway_env(tmp_path, monkeypatch):
    import torchrl_srpo.eval.render as render

    seeds, real = [], render.record_highway_episodes
    monkeypatch.setattr(render, "record_highway_episodes", lambda *a, seed, **k: seeds.append(seed) or real(
        *a, seed=seed, **k))
    run_dir = highway_run(tmp_path / "highway-run", seed=3)
    rows = evaluate.main([str(run_dir), "highway_episodes=1", "render_episodes=1", "video_format=gif",
                          "planner_episodes=0", "progress=false", f"out={tmp_path / 'hw.csv'}"])
    assert seeds == [10003, 10003]  # the run's own evaluation seed, as it was judged
    clips = sorted((run_dir / "episodes").iterdir())
    assert [clip.name.split("_")[0] for clip in clips] == ["adversarial-episode0", "nominal-episode0"]
    for clip in clips:
        assert count_video_frames(clip) in (1 + 5, 1 + 2 * 5)  # 1 or 2 agent steps (a crash ends it early)
    # each clip is the episode its row scored
    returns = {row["condition"]: row["return_mean"] for row in rows}
    for clip in clips:
        condition, rest = clip.name.split("-episode0_return")
        assert float(rest.split("_")[0]) == pytest.approx(returns[condition], abs=0.05)


@pytest.mark.parametrize("option, match", [
    ("render_episodes=-1", "option 'render_episodes' = -1: must be >= 0"),
    ("render_episodes=65", "option 'render_episodes' = 65.*'episodes' = 64"),
    ("video_format=avi", "option 'video_format' = 'avi'"),
])
def test_bad_render_options_stop_before_any_work(tmp_path, option, match):
    with pytest.raises(ConfigError, match=match):
        evaluate.main([str(tmp_path / "not-loaded-yet"), option])


def test_highway_render_errors_stop_evaluate_before_any_work(tmp_path, monkeypatch):
    run_dir = highway_run(tmp_path / "highway-run")
    out = tmp_path / "never.csv"
    with pytest.raises(ConfigError, match="'render_episodes' = 3: .* at most 'highway_episodes' = 2 on highway"):
        evaluate.main([str(run_dir), "render_episodes=3", "highway_episodes=2", f"out={out}"])
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ConfigError, match="option 'video_format' = 'mp4': .*needs the package imageio-ffmpeg"):
        evaluate.main([str(run_dir), "render_episodes=1", f"out={out}"])
    assert not out.exists()
