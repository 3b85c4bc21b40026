"""A stall during a turn is recorded like one during a plan: the call's ``executed`` says so, and
three of them end the episode ``stalled`` (the fault suite counts stalls from ``executed``)."""

from __future__ import annotations

from fakes import ScriptedPlanner

from traj_vln_mj.control.profile_ranges import with_values
from traj_vln_mj.control.response import ResponsePlant, load_response_profile
from traj_vln_mj.control.stall import MAX_STALLS
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world


def test_a_turn_the_robot_does_not_make_is_recorded_as_stalled() -> None:
    scene = load_scene("plain_room")
    episode = {e.episode_id: e for e in scene.episodes}["plain_0"]
    world = build_world(scene, plant="response")
    try:
        # the robot ignores every yaw rate the controller may send (its dead band is the cap);
        # the controller believes the shipped profile and turns as usual
        deaf = with_values(load_response_profile(), {"command.dead_band_yaw": 1.0})
        world.plant = ResponsePlant(world.plant.base, deaf)
        planner = ScriptedPlanner(["←←"] * 6)
        result = run_episode(
            world.episode_io(), planner, EpisodeConfig(max_calls=6), episode=episode, video=False
        )
    finally:
        world.close()
    assert result.termination is Termination.STALLED
    assert len(result.calls) == MAX_STALLS
    for call in result.calls:
        assert call.executed.startswith("turn +30 deg")
        assert "stalled: the robot did not move" in call.executed
