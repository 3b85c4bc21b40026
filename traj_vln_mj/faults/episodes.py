"""The fault suite's own episodes: doorways and sharp turns in the shipped scenes.

``python -m traj_vln_mj.faults.episodes`` regenerates ``assets/faults/episodes.json`` from
:data:`SPECS` (world m, deg): each becomes an episode whose reference path is the scene's
clearance-keeping geodesic (:func:`~traj_vln_mj.scene.episodes.make_episode`). They are shorter
than the scenes' own episodes (no 5 m minimum): each exercises one hard place.
"""

from __future__ import annotations

import math
from pathlib import Path

from traj_vln_mj.faults.scenarios import FAULT_EPISODES_PATH
from traj_vln_mj.scene import load_scene
from traj_vln_mj.scene.episodes import Episode, make_episode, save_episodes

#: (id, scene, instruction, start (x, y), start yaw (deg), goal (x, y)).
SPECS: tuple[tuple[str, str, str, tuple[float, float], float, tuple[float, float]], ...] = (
    (
        "doorway_0",
        "apartment_1",
        "Go up through the doorway by the armchair and turn right down the hallway.",
        (3.5, 3.4),
        90.0,
        (7.0, 5.75),
    ),
    (
        "doorway_1",
        "apartment_1",
        "Walk along the hallway and turn into the bedroom; stop on the rug.",
        (4.5, 5.75),
        180.0,
        (2.5, 7.8),
    ),
    (
        "doorway_2",
        "apartment_1",
        "Leave the living room through the kitchen doorway and stop by the fridge.",
        (4.8, 3.2),
        0.0,
        (8.8, 2.2),
    ),
    (
        "sharp_0",
        "plain_room",
        "Turn around and go behind the large box to the far wall.",
        (3.0, 3.2),
        -90.0,
        (3.0, 5.4),
    ),
    (
        "sharp_1",
        "plain_room",
        "Turn left, pass between the boxes and stop by the left wall.",
        (2.4, 0.6),
        0.0,
        (0.6, 2.6),
    ),
    (
        "sharp_2",
        "apartment_1",
        "Turn left out of the kitchen into the hallway and stop.",
        (8.0, 3.5),
        0.0,
        (8.0, 5.9),
    ),
)


def author_episodes() -> tuple[Episode, ...]:
    """The episodes of :data:`SPECS` (validated on their scenes' walkable grids)."""
    out = []
    scenes = {}
    for episode_id, scene_name, text, start, yaw_deg, goal in SPECS:
        if scene_name not in scenes:
            scenes[scene_name] = load_scene(scene_name, with_episodes=False)
        scene = scenes[scene_name]
        out.append(
            make_episode(
                scene.walkable,
                episode_id,
                scene_name,
                text,
                start,
                math.radians(yaw_deg),
                goal,
                scene.floor_z,
                trajectory_id=episode_id,
            )
        )
    return tuple(out)


def main() -> Path:
    """Write :data:`FAULT_EPISODES_PATH` (atomically); returns it."""
    FAULT_EPISODES_PATH.parent.mkdir(parents=True, exist_ok=True)
    save_episodes(FAULT_EPISODES_PATH, author_episodes(), up_axis="z")
    print(FAULT_EPISODES_PATH)
    return FAULT_EPISODES_PATH


if __name__ == "__main__":
    main()
