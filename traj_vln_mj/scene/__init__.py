"""Indoor scenes: mesh import into MuJoCo, procedural apartments, walkable grid, episodes.

World frame: z up, metres, radians. See ``docs/scenes.md`` for the scene format.
"""

from traj_vln_mj.scene.episodes import Episode, load_episodes, save_episodes
from traj_vln_mj.scene.loader import Scene, list_scenes, load_scene, scenes_dir
from traj_vln_mj.scene.mesh_import import SUPPORTED_FORMATS, ImportOptions, import_mesh
from traj_vln_mj.scene.objects import Room, SemanticObject
from traj_vln_mj.scene.walkable import DistanceField, WalkableGrid, WalkableParams

__all__ = [
    "SUPPORTED_FORMATS",
    "DistanceField",
    "Episode",
    "ImportOptions",
    "Room",
    "Scene",
    "SemanticObject",
    "WalkableGrid",
    "WalkableParams",
    "import_mesh",
    "list_scenes",
    "load_episodes",
    "load_scene",
    "save_episodes",
    "scenes_dir",
]
