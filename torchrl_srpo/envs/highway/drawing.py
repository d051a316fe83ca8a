"""Drawing a highway scene as highway-env draws it, off-screen: the env's own ``render``.

highway-env draws its scenes with pygame through ``EnvViewer``; under
``SDL_VIDEODRIVER=dummy`` (which :mod:`torchrl_srpo.envs.highway.task` sets so that nothing
ever needs a display) that viewer disables itself and ``render()`` returns black frames.
:func:`render_highway_scene` calls what the viewer wraps (``WorldSurface``, ``RoadGraphics``)
on an off-screen surface instead, so the frames look like highway-env's; :func:`highway_road`
builds a highway-env ``Road`` from plain vehicle states, so the batched simulator's scenes are
drawn the same way. highway-env and pygame are imported only when something is drawn.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from highway_env.road.road import Road

__all__ = ["CAPTION_HEIGHT", "highway_road", "render_highway_scene"]

CAPTION_HEIGHT = 18
"""Height [px] of the caption strip above each frame."""

def render_highway_scene(
    road: Road,
    center: Sequence[float],
    *,
    width: int = 600,
    height: int = 150,
    scaling: float = 5.5,
    centering: Sequence[float] = (0.3, 0.5),
    caption: str | None = None,
) -> np.ndarray:
    """One top-down frame of a highway-env ``road`` and its vehicles, drawn off-screen.

    The drawing is highway-env's (lanes, vehicles coloured by type: the ego yellow, IDM/MOBIL
    traffic blue, crashed vehicles red), so a scene built from any state (e.g. another
    simulator's vehicles placed on a highway-env ``Road``) can be compared with the real one.

    Args:
        road: the road to draw, with its vehicles.
        center: the world position [m] the view follows (usually the ego's).
        width: frame width [px] (highway-env's ``screen_width``).
        height: height [px] of the scene (highway-env's ``screen_height``).
        scaling: pixels per metre (highway-env's ``scaling``).
        centering: where ``center`` sits in the frame, as fractions of width and height.
        caption: text written on a strip of :data:`CAPTION_HEIGHT` px above the scene.

    Returns:
        The frame, ``uint8`` of shape ``[height (+ CAPTION_HEIGHT), width, 3]``.

    Examples:
        >>> from torchrl_srpo.envs.highway import SRPOHighwayEnv
        >>> env = SRPOHighwayEnv({"vehicles_count": 3})
        >>> _ = env.reset(seed=0)
        >>> frame = render_highway_scene(env.road, env.vehicle.position, caption="t 0.0 s")
        >>> frame.shape, frame.dtype.name
        ((168, 600, 3), 'uint8')
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # never a window, whoever imported pygame first
    import pygame
    from highway_env.road.graphics import RoadGraphics, WorldSurface

    size = (int(width), int(height))
    surface = WorldSurface(size, 0, pygame.Surface(size))
    surface.scaling = float(scaling)
    surface.centering_position = list(centering)
    surface.move_display_window_to(np.asarray(center, dtype=float))
    RoadGraphics.display(road, surface)
    RoadGraphics.display_road_objects(road, surface, offscreen=True)
    RoadGraphics.display_traffic(road, surface, offscreen=True)
    scene = np.moveaxis(pygame.surfarray.array3d(surface), 0, 1)  # pygame is [W, H, C]
    if caption is None:
        return np.ascontiguousarray(scene)
    return np.concatenate([_caption_strip(caption, size[0]), scene], 0)


def highway_road(
    vehicles: np.ndarray | torch.Tensor | Sequence[Sequence[float]],
    lanes_count: int = 4,
    crashed: Sequence[bool] | None = None,
) -> Road:
    """A highway-env ``Road`` (``highway-v0``'s straight lanes) holding vehicles given as plain numbers.

    For drawing a state that does not come from highway-env, e.g. a batched simulator's, with
    :func:`render_highway_scene`: the frame is drawn exactly as highway-env draws its own
    state (the ego yellow with its tyres, the others blue, crashed vehicles red), so two
    simulators' frames of the same state can be put side by side.

    Args:
        vehicles: one row per vehicle, the ego first: ``x, y`` [m], ``heading`` [rad],
            ``speed`` [m/s] and optionally the front-wheel ``steering`` angle [rad] (the ego's
            tyres are drawn turned by it).
        lanes_count: lanes of the road (4 m wide, the first centred on ``y = 0``).
        crashed: per vehicle, whether it is drawn as crashed.

    Examples:
        >>> from torchrl_srpo.envs.highway import SRPOHighwayEnv
        >>> env = SRPOHighwayEnv({"vehicles_count": 3})
        >>> _ = env.reset(seed=0)
        >>> states = [[*v.position, v.heading, v.speed] for v in env.road.vehicles]
        >>> rebuilt = render_highway_scene(highway_road(states), states[0][:2])
        >>> bool((rebuilt == render_highway_scene(env.road, env.vehicle.position)).all())
        True
    """
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    rows = np.atleast_2d(np.asarray(vehicles.cpu() if isinstance(vehicles, torch.Tensor) else vehicles, dtype=float))
    if rows.ndim != 2 or rows.shape[-1] not in (4, 5) or len(rows) == 0:
        raise ValueError("highway_road: vehicles must be rows of x, y, heading, speed[, steering], the ego first; "
                         f"got shape {list(rows.shape)}")
    road = Road(network=RoadNetwork.straight_road_network(lanes_count, speed_limit=30))
    for index, row in enumerate(rows):
        # the classes highway-v0 uses, which highway-env draws differently (colour, tyres)
        kind = Vehicle if index == 0 else IDMVehicle
        vehicle = kind(road, row[:2], heading=float(row[2]), speed=float(row[3]))
        if rows.shape[-1] == 5:
            vehicle.action["steering"] = float(row[4])
        vehicle.crashed = bool(crashed[index]) if crashed is not None else False
        road.vehicles.append(vehicle)
    return road


def _caption_strip(text: str, width: int) -> np.ndarray:
    import pygame

    strip = pygame.Surface((width, CAPTION_HEIGHT))
    strip.fill((255, 255, 255))
    strip.blit(_caption_font().render(text, True, (0, 0, 0)), (4, 2))
    return np.moveaxis(pygame.surfarray.array3d(strip), 0, 1)


@functools.lru_cache(maxsize=1)
def _caption_font():
    import pygame

    pygame.font.init()
    return pygame.font.Font(None, CAPTION_HEIGHT)  # the font that ships with pygame
