"""A scene preview before running: what was loaded, a labelled top-down map, the robot's views.

:func:`make_preview` summarises a scene (placement, storey, objects with their attributes and
positions, episodes, floor and free areas) and draws the top-down map with the run's map drawing
(:func:`traj_vln_mj.viz.topdown.draw_topdown`: object labels, scale bar, legend, start, goal and
success circle, reference path) and the neck and head camera views of the G1 standing at the
start pose. :func:`write_preview` writes the three PNGs. ``python -m traj_vln_mj.scene show``
is the command line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from traj_vln_mj.atomic import atomic_write_bytes
from traj_vln_mj.image_io import encode_png
from traj_vln_mj.scene.episodes import Episode
from traj_vln_mj.scene.loader import Scene
from traj_vln_mj.viz.topdown import draw_topdown
from traj_vln_mj.world import build_world

#: The cameras whose start-pose views a preview renders (names in assets/g1/mounts.toml).
PREVIEW_CAMERAS = ("neck", "head")


@dataclass(frozen=True, eq=False)
class Preview:
    """What a preview shows: ``lines`` of text, the ``map`` and ``views`` (camera -> RGB uint8).

    floor_area_m2: floor cells of the storey; free_area_m2: cells the robot's centre may occupy;
    reachable_area_m2: free cells connected to the start (all in m^2).
    """

    scene: Scene
    episode: Episode | None
    start: np.ndarray
    lines: tuple[str, ...]
    floor_area_m2: float
    free_area_m2: float
    reachable_area_m2: float
    map: np.ndarray = field(repr=False)
    views: dict[str, np.ndarray] = field(repr=False)


def _fmt(v) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")"


def describe_lines(scene: Scene, start: np.ndarray, episode: Episode | None) -> list[str]:
    """The text part of a preview (areas in m^2, positions world m)."""
    g = scene.walkable
    cell = g.resolution**2
    floor = float(g.floor.sum()) * cell if g.floor is not None else float("nan")
    free = float(g.free.sum()) * cell
    reach = float(g.reachable_from(start[:2]).sum()) * cell
    lines = [scene.describe()]
    if scene.placement is not None:
        lines += [f"warning: {w}" for w in scene.placement.warnings]
    lines.append(
        f"floor area {floor:.1f} m^2; free area {free:.1f} m^2 (robot radius "
        f"{g.robot_radius} m), {reach:.1f} m^2 of it reachable from the start {_fmt(start[:2])}"
    )
    lines.append(f"objects ({len(scene.objects)}):")
    for o in scene.objects:
        room = f", room {o.room}" if o.room else ""
        size = " x ".join(f"{e:.2f}" for e in o.extent)
        lines.append(f"  {o.label:<18} at {_fmt(o.position)}, size {size} m{room}")
    lines.append(f"episodes ({len(scene.episodes)}):")
    for e in scene.episodes:
        mark = "*" if episode is not None and e.episode_id == episode.episode_id else " "
        text = e.instruction if len(e.instruction) <= 70 else e.instruction[:67] + "..."
        lines.append(
            f" {mark}{e.episode_id:<12} start {_fmt(e.start[:2])} yaw "
            f"{math.degrees(e.start_yaw):.0f} deg -> goal {_fmt(e.goal[:2])}, geodesic "
            f"{e.geodesic_distance:.1f} m: {text!r}"
        )
    return lines


def render_start_views(
    scene: Scene, start: np.ndarray, cameras: tuple[str, ...] = PREVIEW_CAMERAS
) -> dict[str, np.ndarray]:
    """RGB views (camera -> uint8 (H, W, 3)) of the G1 standing at ``start`` (x, y, yaw)."""

    world = build_world(scene)
    try:
        world.plant.reset(np.asarray(start, np.float64))
        return {c: world.sensors.render(world.data, c, depth=False).rgb for c in cameras}
    finally:
        world.close()


def make_preview(scene: Scene, episode: Episode | None = None) -> Preview:
    """Preview ``scene`` (on the storey ``episode`` starts on, from its start; else the scene's
    default start)."""

    if episode is not None:
        scene = scene.for_start(episode=episode)
        start = np.array([episode.start[0], episode.start[1], episode.start_yaw], np.float64)
    else:
        start = np.asarray(scene.default_start, np.float64)
    g = scene.walkable
    cell = g.resolution**2
    reference = None
    if episode is not None and len(episode.reference_path) > 1:
        reference = np.asarray(episode.reference_path)[:, :2]
    img = draw_topdown(
        g,
        objects=scene.objects,
        reference_xy=reference,
        start=start[:2],
        goal=None if episode is None else episode.goal[:2],
        success_radius=episode.goal_radius if episode is not None else 3.0,
    )
    return Preview(
        scene=scene,
        episode=episode,
        start=start,
        lines=tuple(describe_lines(scene, start, episode)),
        floor_area_m2=float(g.floor.sum()) * cell if g.floor is not None else float("nan"),
        free_area_m2=float(g.free.sum()) * cell,
        reachable_area_m2=float(g.reachable_from(start[:2]).sum()) * cell,
        map=img,
        views=render_start_views(scene, start),
    )


def write_preview(preview: Preview, out_dir: str | Path) -> dict[str, Path]:
    """Write ``<scene>[-<episode>]-map.png`` and ``-<camera>.png`` into ``out_dir`` (atomic).

    Returns name ("map" or the camera) -> path. Images are encoded before anything is written.
    """
    out = Path(out_dir)
    stem = preview.scene.name
    if preview.episode is not None:
        stem += f"-{preview.episode.episode_id}"
    images = {"map": preview.map, **preview.views}
    encoded = {name: encode_png(rgb) for name, rgb in images.items()}
    out.mkdir(parents=True, exist_ok=True)
    return {
        name: atomic_write_bytes(out / f"{stem}-{name}.png", data) for name, data in encoded.items()
    }
