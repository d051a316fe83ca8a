"""Top-down videos of highway episodes, drawn by highway-env's own renderer, off-screen.

Each frame is drawn by :func:`~torchrl_srpo.envs.highway.drawing.render_highway_scene`
(highway-env's ``WorldSurface``/``RoadGraphics`` on an off-screen surface).

At the paper's 1 Hz policy frequency one agent step spans 15 simulation frames. A video of
one frame per agent step (what TorchRL's ``PixelRenderTransform`` + ``VideoRecorder`` record)
would jump a car length and more between frames; :class:`HighwayFrameRecorder` hooks
highway-env's per-frame rendering call (``_automatic_rendering``, made inside ``_simulate``)
and draws every simulation frame, so a clip plays in real time at the simulation frequency.
TorchRL's ``VideoRecorder`` is not used for a second reason: its MP4 writer needs
``torchcodec`` and the system's FFmpeg libraries; MP4s are written by ``imageio-ffmpeg`` (its
ffmpeg binary ships in the wheel), GIFs by Pillow.

:func:`record_highway_episodes` runs a policy on the task for a few episodes, the same
episodes as :func:`~torchrl_srpo.eval.highway.evaluate_highway` with the same seed,
and writes one clip per episode, named by its return and Table I metrics.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_srpo.envs.highway.drawing import render_highway_scene

if TYPE_CHECKING:  # highway-env (and pygame) load only when something is rendered
    from highway_env.envs.common.abstract import AbstractEnv

    from torchrl_srpo.envs.highway.config import HighwayConfig

__all__ = [
    "VIDEO_FORMATS",
    "HighwayEpisodeVideo",
    "HighwayFrameRecorder",
    "check_video_writer",
    "count_video_frames",
    "highway_env_of",
    "record_highway_episodes",
    "write_video",
]

VIDEO_FORMATS: dict[str, str] = {"mp4": "imageio-ffmpeg", "gif": "Pillow"}
"""Video container -> the package that writes it."""

# Abbreviations of the Table I metrics in clip file names.
_METRIC_ABBREVIATIONS = {
    "velocity_violation": "vel",
    "time_headway_violation": "thw",
    "impulsivity": "imp",
    "distance_violation": "dist",
}


def highway_env_of(env: Any) -> AbstractEnv:
    """The highway-env environment inside a TorchRL env (``GymWrapper``, ``TransformedEnv``) or gymnasium wrapper.

    Examples:
        >>> from torchrl_srpo.envs.highway import HighwayConfig, make_highway_env
        >>> type(highway_env_of(make_highway_env(HighwayConfig(vehicles_count=2)))).__name__
        'SRPOHighwayEnv'
    """
    from highway_env.envs.common.abstract import AbstractEnv

    inner = getattr(env, "base_env", env)  # TransformedEnv -> its base env
    inner = getattr(inner, "_env", inner)  # TorchRL's GymWrapper keeps the gymnasium env in _env
    inner = getattr(inner, "unwrapped", inner)
    if not isinstance(inner, AbstractEnv):
        raise TypeError(f"highway_env_of: {type(env).__name__} does not wrap a highway-env environment")
    return inner


class HighwayFrameRecorder:
    """Draws every simulation frame of a highway-env environment while it runs.

    highway-env calls ``_automatic_rendering()`` after each simulation frame but the last of
    an agent step; the recorder takes that call over (on this one env instance, until
    :meth:`close`) and draws the frame with :func:`render_highway_scene`. The caller draws
    the frame after a reset and the last one of each step with :meth:`capture` (as
    :func:`record_highway_episodes` does), so an episode of ``n`` agent steps gives
    ``1 + n * simulation_frequency / policy_frequency`` frames. Nothing is drawn, and nothing
    costs, unless a recorder is attached.

    Args:
        env: a highway-env environment, or a TorchRL / gymnasium env wrapping one.
        label: text at the start of every frame's caption (e.g. ``"nominal"``).
        **scene_kwargs: sizes passed to :func:`render_highway_scene`; the default is the env's
            ``screen_width``, ``screen_height``, ``scaling`` and ``centering_position``.

    Attributes:
        frames: the frames drawn so far (``uint8 [H, W, 3]`` each).
        episode_return: shown in the caption; the caller keeps it up to date.

    Examples:
        >>> from torchrl_srpo.envs.highway import SRPOHighwayEnv
        >>> env = SRPOHighwayEnv({"vehicles_count": 2, "simulation_frequency": 5})
        >>> _ = env.reset(seed=0)
        >>> with HighwayFrameRecorder(env) as recorder:
        ...     recorder.capture()
        ...     _ = env.step(np.zeros(2))
        ...     recorder.capture()
        >>> len(recorder.frames)  # 1 after the reset + 5 frames of the 1 s step
        6
    """

    def __init__(self, env: Any, label: str = "", **scene_kwargs: Any) -> None:
        self.env = highway_env_of(env)
        config = self.env.config
        self.scene_kwargs = {
            "width": config["screen_width"],
            "height": config["screen_height"],
            "scaling": config["scaling"],
            "centering": config["centering_position"],
            **scene_kwargs,
        }
        self.label = label
        self.frames: list[np.ndarray] = []
        self.episode_return = 0.0
        self.env._automatic_rendering = self.capture  # shadows the method on this instance only

    def capture(self) -> None:
        """Draws the current simulation frame, with a caption: label, time, ego speed, return so far."""
        env = self.env
        seconds = env.steps / env.config["simulation_frequency"]
        speed = float(env.vehicle.speed)
        caption = f"{self.label}  t {seconds:4.1f} s   speed {speed:4.1f} m/s   return {self.episode_return:6.1f}"
        if env.vehicle.crashed:
            caption += "   CRASHED"
        elif not env.vehicle.on_road:
            caption += "   OFF THE ROAD"
        self.frames.append(render_highway_scene(env.road, env.vehicle.position, caption=caption.strip(),
                                                **self.scene_kwargs))

    def close(self) -> None:
        """Gives ``_automatic_rendering`` back to highway-env."""
        self.env.__dict__.pop("_automatic_rendering", None)

    def __enter__(self) -> HighwayFrameRecorder:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def check_video_writer(video_format: str) -> None:
    """Raises a one-line error, naming the package, if ``video_format`` cannot be written here.

    Raises:
        ValueError: an unknown format.
        ModuleNotFoundError: its writer's package is not installed.

    Examples:
        >>> check_video_writer("gif")
        >>> check_video_writer("avi")
        Traceback (most recent call last):
        ...
        ValueError: video format 'avi' is unknown; known: mp4 (imageio-ffmpeg), gif (Pillow)
    """
    if video_format not in VIDEO_FORMATS:
        known = ", ".join(f"{name} ({package})" for name, package in VIDEO_FORMATS.items())
        raise ValueError(f"video format {video_format!r} is unknown; known: {known}")
    module = {"mp4": "imageio_ffmpeg", "gif": "PIL"}[video_format]
    try:
        __import__(module)
    except ImportError:
        package = VIDEO_FORMATS[video_format]
        extra = " (pip install 'torchrl-srpo[video]')" if video_format == "mp4" else ""
        raise ModuleNotFoundError(
            f"writing {video_format.upper()} videos needs the package {package}: pip install {package}{extra}"
        ) from None


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float) -> Path:
    """Writes ``frames`` (``uint8 [H, W, 3]``, all the same size) as an MP4 or a GIF, by ``path``'s suffix.

    MP4 is H.264 (``yuv420p``, playable everywhere) by imageio-ffmpeg; GIF by Pillow, which
    stores identical consecutive frames as one frame shown as long (the timing is kept).

    Examples:
        >>> import tempfile
        >>> frames = [np.full((8, 8, 3), 40 * k, dtype=np.uint8) for k in range(3)]
        >>> path = write_video(frames, Path(tempfile.mkdtemp()) / "clip.gif", fps=10)
        >>> count_video_frames(path)
        3
    """
    path = Path(path)
    video_format = path.suffix.lstrip(".").lower()
    check_video_writer(video_format)
    if not frames:
        raise ValueError(f"write_video: no frames to write to {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if video_format == "gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
        return path
    import imageio_ffmpeg

    height, width = np.asarray(frames[0]).shape[:2]
    if height % 2 or width % 2:  # yuv420p needs even sizes: pad one black row/column
        frames = [np.pad(frame, ((0, height % 2), (0, width % 2), (0, 0))) for frame in frames]
        height, width = height + height % 2, width + width % 2
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, codec="libx264",
                                         pix_fmt_out="yuv420p", macro_block_size=1, quality=7)
    writer.send(None)  # start the ffmpeg process
    try:
        for frame in frames:
            writer.send(np.ascontiguousarray(frame, dtype=np.uint8))
    finally:
        writer.close()
    return path


def count_video_frames(path: str | Path) -> int:
    """Number of frames in an MP4 (decoded by imageio-ffmpeg) or a GIF (Pillow)."""
    path = Path(path)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        with Image.open(path) as image:
            return int(image.n_frames)
    import imageio_ffmpeg

    return int(imageio_ffmpeg.count_frames_and_secs(str(path))[0])


@dataclass
class HighwayEpisodeVideo:
    """One recorded highway episode.

    Attributes:
        path: the clip.
        episode_return: the episode's undiscounted return.
        steps: agent steps in the episode.
        crashed: whether it ended in a collision or off the road.
        metrics: the episode's Table I metrics (per-step means, lower is better).
        frames: frames drawn (one per simulation frame, and the reset's); an MP4 holds them
            all, a GIF may merge identical consecutive ones.
    """

    path: Path
    episode_return: float
    steps: int
    crashed: bool
    metrics: dict[str, float]
    frames: int


def record_highway_episodes(
    policy: Callable[[TensorDictBase], TensorDictBase],
    config: HighwayConfig | None = None,
    episodes: int = 1,
    *,
    adversarial: bool = False,
    seed: int | None = 0,
    out_dir: str | Path = "episodes",
    prefix: str = "",
    video_format: str = "mp4",
    max_steps: int | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
) -> list[HighwayEpisodeVideo]:
    """Runs ``policy`` for ``episodes`` highway episodes and writes one top-down clip per episode.

    The env is built and seeded as :func:`~torchrl_srpo.eval.highway.evaluate_highway`
    builds it, and drawing consumes no randomness, so with the same ``seed`` the clips show
    the first ``episodes`` evaluation episodes. A clip is named
    ``{prefix}{nominal|adversarial}-episode{k}_return{R}_vel{..}_thw{..}_imp{..}_dist{..}[_crashed]``
    (the Table I metrics: velocity, time-headway and distance violation, impulsivity) and plays
    in real time (``simulation_frequency`` frames per second).

    Args:
        policy: maps a TensorDict holding ``"observation"`` to one holding ``"action"``.
        config: the task; ``None`` gives the paper's.
        episodes: how many episodes to record.
        adversarial: record on the perturbed test env instead of the nominal one.
        seed: seeds the simulator once before the first episode.
        out_dir: the folder the clips go to (created).
        prefix: start of every file name (e.g. a method's name).
        video_format: ``"mp4"`` or ``"gif"``.
        max_steps: per-episode step cap; defaults to the episode duration in agent steps.
        exploration_type: exploration mode of the policy.

    Returns:
        One :class:`HighwayEpisodeVideo` per episode.

    Examples:
        >>> import tempfile
        >>> from torchrl_srpo.envs.highway import HighwayConfig
        >>> coast = lambda td: td.set("action", torch.zeros(2))
        >>> config = HighwayConfig(duration=2, vehicles_count=2, simulation_frequency=5)
        >>> [video] = record_highway_episodes(coast, config, out_dir=tempfile.mkdtemp(), video_format="gif")
        >>> video.frames  # 1 after the reset + 2 steps x 5 frames
        11
    """
    from torchrl_srpo.envs.highway import HighwayConfig, make_highway_env
    from torchrl_srpo.eval.highway import highway_episode_violations

    if episodes < 1:
        raise ValueError(f"record_highway_episodes: episodes must be >= 1, got {episodes}")
    check_video_writer(video_format)
    config = HighwayConfig() if config is None else config
    if max_steps is None:
        max_steps = config.duration * config.policy_frequency
    condition = "adversarial" if adversarial else "nominal"
    env = make_highway_env(config, adversarial=adversarial, seed=seed)
    recorder = HighwayFrameRecorder(env, label=condition)

    def after_step(_env: Any, tensordict: TensorDictBase) -> None:
        # rollout's callback gets the step's output moved to the root, without "reward": read
        # the step's reward (raw or normalised) from highway-env.
        recorder.episode_return += float(recorder.env.last_reward)
        recorder.capture()

    videos = []
    try:
        for episode in range(episodes):
            recorder.frames, recorder.episode_return = [], 0.0
            with torch.no_grad(), set_exploration_type(exploration_type):
                start = env.reset()
                recorder.capture()
                rollout = env.rollout(max_steps, policy, auto_reset=False, tensordict=start,
                                      break_when_any_done=True, callback=after_step)
            episode_return = float(rollout["next", "reward"].sum())
            recorder.episode_return = episode_return
            recorder.capture()  # rollout ends (done or max_steps) before its callback on the last step
            rollout["next", "done"][-1] = True  # an episode cut by max_steps is closed here
            per_episode = highway_episode_violations(rollout)
            metrics = {name: float(per_episode[name][0]) for name in _METRIC_ABBREVIATIONS}
            crashed = bool(per_episode["crashed"][0])
            name = f"{prefix}{condition}-episode{episode}_return{episode_return:.1f}" + "".join(
                f"_{_METRIC_ABBREVIATIONS[metric]}{value:.2f}" for metric, value in metrics.items()
            ) + ("_crashed" if crashed else "")
            fps = config.simulation_frequency
            path = write_video(recorder.frames, Path(out_dir) / f"{name}.{video_format}", fps=fps)
            videos.append(HighwayEpisodeVideo(path, episode_return, int(rollout.shape[0]), crashed, metrics,
                                              len(recorder.frames)))
    finally:
        recorder.close()
        env.close()
    return videos
