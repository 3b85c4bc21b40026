"""The fault suite's named scenarios: each a condition the real G1 imposes, with thresholds.

A :class:`Scenario` says what differs from the nominal run (the teacher planner on the shipped
response profile, sync planning, no planner latency): the planner latency and planning mode, the
SIMULATED response profile's values (``section.key``: the robot's, not what the controller
believes), the believed head-camera mount, the guard and unmapped boxes; and which shipped
episodes it runs (:data:`EPISODES`; the first ``--episodes-per-scenario`` of them). Every
scenario passes when its :class:`Thresholds` hold over its episodes. The values and why:

=====================  ============================================================
``nominal``            nothing changed (the reference a faulty controller passes)
``latency-0.5-sync``   every planner attempt takes 0.5 s (the robot stands, sync)
``latency-1.5-sync``   1.5 s
``latency-3-sync``     3 s
``latency-1.5-async``  1.5 s, async: the robot follows the last plan while it thinks
``deadband-low``       dead bands at the low ends of their ranges (0.12 m/s, 0.10 rad/s)
``deadband-high``      at the high ends (0.20 m/s, 0.20 rad/s)
``latency-split``      the same 0.5 s onset split 0.5 s latency / 0 s start hold
``lapse-1s``           a command lapses after 1 s (the non-continuous Move), 1 s calls
``blocked``            an unmapped box on the reference path, ``--guard off``
``odometry-drift``     three times the profile's drift rates and 0.02 rad/m yaw bias
``imu-60ms``           the IMU (attitude) sample is 60 ms old
``mount-error``        the believed head mount is 3 deg (pitch) and 5 cm (x) off
``doorway``            episodes through doorways, 4 waypoints a plan (a plan bends)
``sharp-turns``        episodes with sharp turns around furniture
=====================  ============================================================

Thresholds (per scenario, over its episodes): SR at least ``min_sr`` (1.0: every episode
succeeds), mean NE at most ``max_ne_m`` (0.6 m, the teacher's stop distance: it answers STOP
anywhere within it, so a controller is judged only when an episode ends farther off; VLN-CE's
success radius is 3 m, so SR alone hides a robot that stops metres short), every settled turn
within ``max(turn_abs_deg, turn_rel x commanded)`` = max(2 deg, 5 %), the mean
``waypoint_error_m`` at most ``max_waypoint_error_m``
(0.05 m; 0.10 m under async latency and a believed mount error), the mean tracking error at
most ``max_tracking_error_m`` (0.10 m: per plan, the robot's largest odometry distance from the
plan's polyline, capture position then waypoints, while it follows it; the shipped follower's is
0.02 m in sync planning and 0.07 m under 1.5 s async latency, a controller that re-places the
waypoints from its pose when the plan arrives 0.15 m), 0 falls and 0 stalls. Under
``odometry-drift`` NE may be 1.0 m: NE is measured on the TRUE pose, and the robot only knows its
drifting odometry (the shipped follower ends 0.54 m off on plain_0 there). Every scenario but
``blocked`` also allows 0 collisions (a control period whose move the guard refused or slid: the
real robot would have touched something). ``blocked``
instead passes when every episode ends ``stalled``, with 0 falls and no contact but the box's:
the robot may bump the box once per stall (3 stalls end the episode; on the kinematic and
response plants it stands clear of the box between them, so each push is a new contact onset; the
physics G1 stays against it, one onset), and no contact onset lies farther than
``BOX_CONTACT_MARGIN_M`` (0.5 m) beyond the box's edge (it hit nothing else on its way); SR, NE,
waypoint and tracking errors are not judged there (a robot pushing a box follows no plan: the
physics G1 sways 0.1 m against it). The box is real collision geometry on every plant
(:class:`~traj_vln_mj.robot.physics_model.WithUnmappedBoxes`; on the kinematic and response
plants the guard-off contact footprint) and unknown to the walkable grid the teacher and the
metrics read.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from traj_vln_mj.control.profile_ranges import load_profile_ranges, with_values
from traj_vln_mj.control.response import ResponseProfile, load_response_profile
from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.geometry import make_transform, rot_y
from traj_vln_mj.planners.teacher import STOP_DISTANCE_M
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import CameraMount, load_mounts

#: The fault suite's own episodes (doorway-*, sharp-*), in the shipped scenes.
FAULT_EPISODES_PATH = shipped_dir("assets") / "faults" / "episodes.json"

#: Episode sets: (episode source: a shipped scene name or FAULT_EPISODES_PATH, episode id).
EPISODES: dict[str, tuple[tuple[str, str], ...]] = {
    "plain": (("plain_room", "plain_0"), ("plain_room", "plain_2"), ("apartment_1", "a1_0")),
    "doorway": (("faults", "doorway_0"), ("faults", "doorway_1"), ("faults", "doorway_2")),
    "sharp": (("faults", "sharp_0"), ("faults", "sharp_1"), ("faults", "sharp_2")),
}


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """When a scenario passes (see the module doc; None: not checked)."""

    min_sr: float | None = 1.0
    max_ne_m: float | None = STOP_DISTANCE_M
    turn_abs_deg: float | None = 2.0
    turn_rel: float = 0.05
    max_waypoint_error_m: float | None = 0.05
    #: Mean over the plans of the robot's largest odometry distance from the plan's polyline.
    max_tracking_error_m: float | None = 0.10
    max_falls: int = 0
    #: Most control periods whose move the guard refused or slid (the robot would have touched).
    max_collisions: int | None = 0
    max_stalls: int | None = 0
    #: Every episode must end with this termination (``blocked``: ``stalled``).
    termination: str | None = None
    #: Most contact onsets per episode away from its unmapped box (``blocked``: 0).
    max_contacts_elsewhere: int | None = None

    def as_dict(self) -> dict[str, float | int | str | None]:
        """JSON-ready."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One named condition (see the module doc)."""

    name: str
    description: str
    episodes: str = "plain"
    planner_latency: str = "0"
    planning: Literal["sync", "async"] = "sync"
    #: Simulated response-profile values, ``section.key`` -> value.
    profile_values: tuple[tuple[str, float], ...] = ()
    #: Scale the simulated profile's odometry drift rates by this.
    drift_scale: float = 1.0
    #: Believed head mount off by (pitch deg, x m).
    mount_error: tuple[float, float] | None = None
    guard: Literal["on", "off"] = "on"
    #: An unmapped box (half sizes, m) at this fraction of the reference path's length.
    box_at: float | None = None
    box_half: tuple[float, float] = (0.35, 0.35)
    thresholds: Thresholds = field(default_factory=Thresholds)
    #: Waypoints executed per stage-2 answer (the doorway: 4, so a path bends inside a plan).
    waypoints_per_call: int = 1
    #: Plants it runs on (others: skipped, with the reason).
    plants: tuple[str, ...] = ("response", "physics", "kinematic")

    def simulated_profile(self, base: ResponseProfile | None = None) -> ResponseProfile | None:
        """The robot's profile under this scenario (None: the plant's own, unchanged)."""
        if not self.profile_values and self.drift_scale == 1.0:
            return None
        profile = base or load_response_profile()
        if self.profile_values:
            profile = with_values(profile, dict(self.profile_values))
        if self.drift_scale != 1.0:
            odo = profile.odometry
            profile = dataclasses.replace(
                profile,
                odometry=dataclasses.replace(
                    odo,
                    position_rw=odo.position_rw * self.drift_scale,
                    yaw_rw_per_m=odo.yaw_rw_per_m * self.drift_scale,
                    yaw_rw_per_s=odo.yaw_rw_per_s * self.drift_scale,
                ),
            )
        return profile


def _range_ends(
    keys: tuple[str, ...], end: Literal["low", "high"]
) -> tuple[tuple[str, float], ...]:
    """``section.key`` -> the low or high end of its shipped range."""
    ranges = {r.name: r for r in load_profile_ranges()}
    return tuple((k, getattr(ranges[k], end)) for k in keys)


_DEAD_BANDS = ("command.dead_band_linear", "command.dead_band_yaw")
_LOOSE = Thresholds(max_waypoint_error_m=0.10)


def scenarios() -> tuple[Scenario, ...]:
    """Every scenario, in the suite's order."""
    return (
        Scenario(name="nominal", description="the shipped profile, no latency"),
        Scenario(name="latency-0.5-sync", description="0.5 s planner calls", planner_latency="0.5"),
        Scenario(name="latency-1.5-sync", description="1.5 s planner calls", planner_latency="1.5"),
        Scenario(name="latency-3-sync", description="3 s planner calls", planner_latency="3"),
        Scenario(
            name="latency-1.5-async",
            description="1.5 s calls, moving while planning",
            planner_latency="1.5",
            planning="async",
            thresholds=_LOOSE,
        ),
        Scenario(
            name="deadband-low",
            description="dead bands at the low end of their range",
            profile_values=_range_ends(_DEAD_BANDS, "low"),
            plants=("response", "physics"),
        ),
        Scenario(
            name="deadband-high",
            description="dead bands at the high end of their range",
            profile_values=_range_ends(_DEAD_BANDS, "high"),
            plants=("response", "physics"),
        ),
        Scenario(
            name="latency-split",
            description="0.5 s controller latency, 0 s start hold",
            profile_values=(("command.latency_s", 0.5), ("command.start_hold_s", 0.0)),
            plants=("response", "physics"),
        ),
        Scenario(
            name="lapse-1s",
            description="commands lapse after 1 s; 1 s planner calls",
            profile_values=(("command.command_duration_s", 1.0),),
            planner_latency="1",
            plants=("response", "physics"),
        ),
        Scenario(
            name="blocked",
            description="an unmapped box on the path, guard off",
            guard="off",
            box_at=0.35,
            thresholds=Thresholds(
                min_sr=None,
                max_ne_m=None,
                max_waypoint_error_m=None,
                max_tracking_error_m=None,
                max_stalls=None,
                max_collisions=None,
                termination="stalled",
                max_contacts_elsewhere=0,
            ),
        ),
        Scenario(
            name="odometry-drift",
            description="3x the profile's odometry drift, 0.02 rad/m yaw bias",
            profile_values=(("odometry.yaw_bias_per_m", 0.02),),
            drift_scale=3.0,
            thresholds=Thresholds(max_ne_m=1.0),
            plants=("response", "physics"),
        ),
        Scenario(
            name="imu-60ms",
            description="a 60 ms old IMU sample",
            profile_values=(("sensing.imu_latency_s", 0.06),),
            plants=("response", "physics"),
        ),
        Scenario(
            name="mount-error",
            description="believed head mount 3 deg / 5 cm off",
            mount_error=(3.0, 0.05),
            thresholds=_LOOSE,
        ),
        Scenario(
            name="doorway",
            description="through doorways, 4 waypoints a plan",
            episodes="doorway",
            waypoints_per_call=4,
        ),
        Scenario(name="sharp-turns", description="sharp turns", episodes="sharp"),
    )


def scenario_names() -> list[str]:
    """The scenario names, in order."""
    return [s.name for s in scenarios()]


def select(names: str | None) -> tuple[Scenario, ...]:
    """The scenarios of a comma-separated ``--scenarios`` value (None: all), in suite order;
    an unknown name is an :class:`UnknownNameError` listing the valid ones."""
    every = scenarios()
    if names is None:
        return every
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {s.name for s in every}
    for name in wanted:
        if name not in known:
            raise UnknownNameError("scenario", name, known)
    return tuple(s for s in every if s.name in wanted)


def believed_mounts(error: tuple[float, float]) -> dict[str, CameraMount]:
    """The shipped mounts with the head (down) camera pitched by ``error[0]`` deg (about its
    parent's y axis, in place) and moved ``error[1]`` m along its parent's x: what a robot with a
    bad calibration believes."""
    mounts = dict(load_mounts())
    head = mounts[G1.HEAD_CAMERA]
    true = np.asarray(head.parent_T_camlink, dtype=np.float64)
    moved = make_transform(
        rot_y(math.radians(error[0])) @ true[:3, :3], true[:3, 3] + (error[1], 0.0, 0.0)
    )
    mounts[G1.HEAD_CAMERA] = dataclasses.replace(head, parent_T_camlink=moved, rpy=None)
    return mounts


__all__ = [
    "EPISODES",
    "FAULT_EPISODES_PATH",
    "Scenario",
    "Thresholds",
    "believed_mounts",
    "scenario_names",
    "scenarios",
    "select",
]
