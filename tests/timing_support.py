"""Shared pieces of the timing tests: a scripted planner and small worlds on plain_room."""

from __future__ import annotations

from traj_vln_mj.planners.base import ExecutionMode, ImageConfig
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world


class Scripted:
    """A planner answering from fixed lists (cycling the last answer); counts its calls."""

    name = "scripted"
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def __init__(self, stage1, stage2=("[0.5,0.9]",)):
        self.images = ImageConfig(history_count=2)
        self._s1, self._s2 = list(stage1), list(stage2)
        self.calls1 = self.calls2 = 0

    def reset(self, instruction):
        self.calls1 = self.calls2 = 0

    def stage1(self, request):
        self.calls1 += 1
        return self._s1[min(self.calls1 - 1, len(self._s1) - 1)]

    def stage2(self, request):
        self.calls2 += 1
        return self._s2[min(self.calls2 - 1, len(self._s2) - 1)]

    def close(self):
        pass


def plain_world(plant: str = "kinematic", **kwargs):
    """plain_room with the G1 on ``plant``."""
    return build_world(load_scene("plain_room"), plant=plant, **kwargs)


def plain_episode(episode_id: str = "plain_0"):
    """A shipped plain_room episode."""
    return {e.episode_id: e for e in load_scene("plain_room").episodes}[episode_id]
