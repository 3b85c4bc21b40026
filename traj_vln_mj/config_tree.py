"""The config tree the entry points share: small kw-only frozen blocks, nested once.

Each entry point's tyro dataclass embeds the blocks it needs with
``Annotated[Block, tyro.conf.OmitArgPrefixes]``, so a block's field ``max_calls`` is the flag
``--max-calls`` in every entry point that has it (no ``--episode.max-calls``):

- :class:`PlannerBlock`: ``--planner``, ``--planner-token-file`` (run, eval).
- :class:`EpisodeBlock`: ``--max-calls``, ``--waypoints-per-call``, ``--max-moves-per-call``,
  ``--execution`` (run, eval).
- :class:`TimingBlock`: ``--planner-latency``, ``--planning`` (run, eval, dataset).
- :class:`ControllerBlock`: ``--controller NAME|module:Class``, ``--controller-config FILE.toml``
  (run, eval, dataset, deploy): the :class:`~traj_vln_mj.control.registry.ControllerSpec`
  that :class:`~traj_vln_mj.episode.EpisodeConfig` carries as ``controller``.
- :class:`PlantBlock`: ``--plant`` (:class:`~traj_vln_mj.control.base.PlantKind`, the simulated
  ones), ``--guard`` (:class:`~traj_vln_mj.control.guard.Guard`) (run, eval, dataset).
- :class:`CameraBlock`: ``--mounts``, ``--believed-mounts``, ``--robot-xml``, ``--depth-noise``
  (run, eval).

:func:`episode_config` is the ONE place an :class:`~traj_vln_mj.episode.EpisodeConfig` is built
from command-line blocks (run, eval, dataset, deploy; eval's workers get the built config).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.control.registry import ControllerSpec
from traj_vln_mj.episode import EpisodeConfig, PlanningMode
from traj_vln_mj.planners.base import ExecutionMode

#: The plants a simulation entry point offers (``--plant``; ``sdk`` is deploy's real robot).
SimPlant = Literal[PlantKind.KINEMATIC, PlantKind.PHYSICS, PlantKind.RESPONSE]


@dataclass(frozen=True, kw_only=True)
class PlannerBlock:
    """Which planner answers the calls."""

    planner: str = "teacher"
    """teacher | pixel-goal | a checkpoint directory | a policy card | http://HOST:PORT."""
    planner_token_file: Path | None = None
    """File holding the token of a --planner http:// server that needs one (else the environment
    variable TRAJVLN_PLANNER_TOKEN); docs/deploy.md."""


@dataclass(frozen=True, kw_only=True)
class EpisodeBlock:
    """How many calls an episode makes and how their answers are executed."""

    max_calls: int = 80
    """Most planner calls per episode."""
    waypoints_per_call: int = 1
    """Waypoints executed per trajectory prediction (the paper's best: 1)."""
    max_moves_per_call: int = 8
    """Pixel-goal execution: most 0.25 m moves per conversation."""
    execution: Annotated[ExecutionMode, tyro.conf.EnumChoicesFromValues] = ExecutionMode.AUTO


@dataclass(frozen=True, kw_only=True)
class TimingBlock:
    """Time in the loop: how long the planner takes and whether the robot waits for it."""

    planner_latency: str = "0"
    """Seconds each planner attempt takes in simulated time (the robot keeps stepping
    meanwhile): 0 (none, the paper's protocol), SECONDS, lognormal:MEDIAN:SIGMA, measured (each
    call's wall time) or trace:RUN_DIR (an earlier run's, e.g. a deploy run's; docs/deploy.md)."""
    planning: Annotated[PlanningMode, tyro.conf.EnumChoicesFromValues] = PlanningMode.SYNC
    """sync: stop, wait until settled, capture, think, act (the paper's loop); async: follow the
    current plan while the next call is made (at most one in flight)."""


@dataclass(frozen=True, kw_only=True)
class ControllerBlock:
    """The controller that turns plans into twists (``ControllerSpec`` on the command line)."""

    controller: str = "follower"
    """A registered controller name or module:Class (control/registry.py)."""
    controller_config: Path | None = None
    """TOML file with the controller's settings (default: its defaults)."""

    def spec(self) -> ControllerSpec:
        """The :class:`ControllerSpec` these flags name."""
        return ControllerSpec(name=self.controller, config=self.controller_config)


@dataclass(frozen=True, kw_only=True)
class PlantBlock:
    """What realises the twists in simulation."""

    plant: Annotated[SimPlant, tyro.conf.EnumChoicesFromValues] = PlantKind.KINEMATIC
    """kinematic (mink, exact), physics (the G1 walking in MuJoCo on its pretrained locomotion
    policy; needs the physics extra, see README) or response (the kinematic base behind the G1
    controller's measured response, assets/g1/response.toml)."""
    guard: Annotated[Guard, tyro.conf.EnumChoicesFromValues] = Guard.ON
    """Simulation-only safety net: on keeps the robot off obstacles before contact (the walkable
    grid refuses or slides the move); off lets it touch them (kinematic/response: it stops at the
    bump; physics: it collides and may trip). Contacts: contact_times in episode.json."""


@dataclass(frozen=True, kw_only=True)
class CameraBlock:
    """The cameras: where they are mounted (true and believed) and their depth noise."""

    mounts: Path | None = None
    """Camera mounts TOML the simulator renders with (default assets/g1/mounts.toml)."""
    believed_mounts: Path | None = None
    """Mounts TOML the robot plans and deprojects with (calibration-error study)."""
    robot_xml: Path | None = None
    """Another G1 MJCF (e.g. MuJoCo Menagerie's) with the official body names."""
    depth_noise: bool = False
    """Add D435-like stereo depth noise."""


@dataclass(frozen=True, kw_only=True)
class EpisodeBlocks:
    """The blocks an :class:`EpisodeConfig` is built from (absent ones keep its defaults)."""

    episode: EpisodeBlock | None = None
    timing: TimingBlock = field(default_factory=TimingBlock)
    controller: ControllerBlock = field(default_factory=ControllerBlock)


def episode_config(blocks: EpisodeBlocks, *, seed: int = 0, **fixed: Any) -> EpisodeConfig:
    """The :class:`EpisodeConfig` of the command-line blocks; ``fixed``: fields the entry point
    sets itself (deploy's ``execution``, ``follower``, ``max_steps_per_call``)."""
    values: dict[str, Any] = {
        "seed": seed,
        "planner_latency": blocks.timing.planner_latency,
        "planning": blocks.timing.planning,
        "controller": blocks.controller.spec(),
    }
    if blocks.episode is not None:
        values.update(
            max_calls=blocks.episode.max_calls,
            waypoints_per_call=blocks.episode.waypoints_per_call,
            max_moves_per_call=blocks.episode.max_moves_per_call,
            execution=blocks.episode.execution,
        )
    return EpisodeConfig(**{**values, **fixed})


__all__ = [
    "CameraBlock",
    "ControllerBlock",
    "EpisodeBlock",
    "EpisodeBlocks",
    "PlannerBlock",
    "PlantBlock",
    "SimPlant",
    "TimingBlock",
    "episode_config",
]
