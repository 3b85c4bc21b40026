"""``python -m traj_vln_mj.run SCENE "INSTRUCTION"``: run one navigation episode headless.

SCENE is a shipped scene name (``python -m traj_vln_mj.run --help`` lists them), a scene folder or
``scene.toml``, or a path to a mesh file (then give ``--start X Y YAW`` and ``--goal X Y``, world
metres, z up). The run folder (``episode.json``, ``metrics.json``, ``video.mp4``, ``map.png``;
``episode.rrd`` with ``--rerun``, see :mod:`traj_vln_mj.viz.rerun_log`) is printed last. Options
may also come from a TOML file (``--config FILE``, keys as the options with underscores);
command-line options win. The resolved configuration is saved in ``episode.json``.

Exit codes (:mod:`traj_vln_mj.outcomes`, one table for every entry point): 0 ``stop``, 2 bad input
(one line, nothing run), 3 ``max_calls``, 4 ``stuck``, 5 ``parse_failure``, 6 ``planner_error``,
7 ``fell``, 130 / 143 ``interrupted`` by SIGINT (Ctrl-C) / SIGTERM: the signal only sets a flag,
the episode ends at its next safe point and its record is kept, ``episode.json``'s ``signal`` naming
the signal (:mod:`traj_vln_mj.interrupts`).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import tyro

from traj_vln_mj import cli
from traj_vln_mj.config_tree import (
    CameraBlock,
    ControllerBlock,
    EpisodeBlock,
    EpisodeBlocks,
    PlannerBlock,
    PlantBlock,
    TimingBlock,
    episode_config,
)
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.interrupts import (
    SignalEvent,
    SignalInterrupt,
    checkpoint,
    exit_with,
    received,
    signal_flags,
)
from traj_vln_mj.interrupts import signal_name as name_of_signal
from traj_vln_mj.outcomes import Termination, signal_exit_code
from traj_vln_mj.planners import make_planner
from traj_vln_mj.planners.cancel import Cancellable
from traj_vln_mj.robot import load_mounts
from traj_vln_mj.robot.model import check_believed_mounts
from traj_vln_mj.scene import list_scenes, load_scene
from traj_vln_mj.scene.up_axis import UpAxisChoice
from traj_vln_mj.toml_config import check_keys, read_toml
from traj_vln_mj.viz.rerun_log import EpisodeRecording, require_rerun
from traj_vln_mj.world import build_world

DEFAULT_SCENE = "apartment_1"


@dataclass(frozen=True, kw_only=True)
class RunArgs:
    """Run one Traj-VLN episode in a MuJoCo scene with the G1 and write a run folder."""

    scene: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENE")] = DEFAULT_SCENE
    """Shipped scene name, scene folder / scene.toml, or a mesh file (.glb .gltf .obj .ply .stl)."""
    instruction: Annotated[
        str | None, tyro.conf.Positional, tyro.conf.arg(metavar="INSTRUCTION")
    ] = None
    """The navigation instruction (default: the episode's, with --episode)."""
    planner: Annotated[PlannerBlock, tyro.conf.OmitArgPrefixes] = PlannerBlock()
    episode: str | None = None
    """Episode id from the scene's episodes (start, goal, instruction, reference path)."""
    start: tuple[float, float, float] | None = None
    """Start pose X Y YAW (world metres, radians)."""
    goal: tuple[float, float] | None = None
    """Goal X Y (world metres); otherwise the episode's or the instruction's objects."""
    out: Path | None = None
    """Run folder (default runs/<time>-<scene>)."""
    seed: int = 0
    loop: Annotated[EpisodeBlock, tyro.conf.OmitArgPrefixes] = EpisodeBlock()
    timing: Annotated[TimingBlock, tyro.conf.OmitArgPrefixes] = TimingBlock()
    controller: Annotated[ControllerBlock, tyro.conf.OmitArgPrefixes] = ControllerBlock()
    plant: Annotated[PlantBlock, tyro.conf.OmitArgPrefixes] = PlantBlock()
    cameras: Annotated[CameraBlock, tyro.conf.OmitArgPrefixes] = CameraBlock()
    video: bool = True
    rerun: bool = False
    """Also write episode.rrd, a Rerun recording (needs the viz extra: pip install -e ".[viz]")."""
    config: Path | None = None
    """TOML file with any of these options."""
    up_axis: UpAxisChoice | None = None
    """Up axis of a mesh file (default auto: detected from the geometry; write --up-axis=-z)."""
    scale: float | None = None
    """Scale of a bare mesh file."""

    def episode_config(self) -> EpisodeConfig:
        """The episode's :class:`EpisodeConfig` (:func:`config_tree.episode_config`)."""
        blocks = EpisodeBlocks(episode=self.loop, timing=self.timing, controller=self.controller)
        return episode_config(blocks, seed=self.seed)


#: Options of a --config TOML whose values are tuples or paths (TOML has neither).
_TUPLE_KEYS = ("start", "goal")
_PATH_KEYS = (
    "out",
    "mounts",
    "believed_mounts",
    "robot_xml",
    "planner_token_file",
    "controller_config",
)


def _load_config_file(path: Path) -> dict[str, Any]:
    raw = read_toml(path, what="config file")
    check_keys(raw, sorted(cli.leaf_names(RunArgs)), str(path))
    for key in _TUPLE_KEYS:
        if key in raw:
            raw[key] = tuple(raw[key])
    for key in _PATH_KEYS:
        if key in raw:
            raw[key] = Path(raw[key])
    return raw


def parse_args(argv: list[str] | None) -> RunArgs:
    """Command line (and an optional --config TOML underneath it) -> :class:`RunArgs`."""
    argv = cli.argv_or_sys(argv)
    defaults = RunArgs()
    if "--config" in argv:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise ConfigError("--config needs a TOML file path")
        defaults = cli.replace_flat(defaults, _load_config_file(Path(argv[i + 1])))
    description = f"{RunArgs.__doc__}\n\nShipped scenes: {', '.join(list_scenes())}."
    return cli.parse(
        RunArgs, argv, prog="python -m traj_vln_mj.run", description=description, default=defaults
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (see the module doc and :mod:`outcomes`)."""
    with signal_flags():
        try:
            args = parse_args(argv)
            result = execute(args)
        except TrajVlnError as exc:
            if received() is None:
                return cli.bad_input(exc)
            return _interrupted(None, received())
        except KeyboardInterrupt as exc:
            out = exc.out_dir if isinstance(exc, RunInterruptedError) else None
            return _interrupted(out, getattr(exc, "signum", None) or received())
        except Exception:
            if received() is None:
                raise
            # a second signal raised inside a C call (ctypes wraps it): still an interruption
            return _interrupted(None, received())
        if result.out_dir is not None:
            print(result.out_dir)
        signum = received()
        if signum is not None:  # interrupted, or a signal while the run folder was written
            return signal_exit_code(signum)
        return Termination(result.termination).exit_code


def _interrupted(out: Path | None, signum: int | None) -> int:
    """The one line of an interrupted run; its exit code (128 + the signal)."""
    signum = int(signum or 2)
    kept = out is not None and (Path(out) / "episode.json").is_file()
    where = f"the partial record is in {out}" if kept else "nothing was recorded"
    print(f"interrupted ({name_of_signal(signum)}): {where}", file=sys.stderr)
    return signal_exit_code(signum)


class RunInterruptedError(KeyboardInterrupt):
    """A signal during the episode; ``out_dir`` is the run folder (holding the partial record)
    and ``signum`` the signal's number."""

    def __init__(self, out_dir: Path, signum: int | None = None) -> None:
        super().__init__(str(out_dir))
        self.out_dir = out_dir
        self.signum = signum


class RunPlan(NamedTuple):
    """What :func:`plan_run` resolved from the arguments (nothing built yet): the scene on the
    storey the episode starts on, the episode (or None), the EpisodeConfig, the true and
    believed mounts (None: the shipped ones / the true ones) and the run folder."""

    scene: Any
    episode: Any
    config: EpisodeConfig
    mounts: dict[str, Any] | None
    believed: dict[str, Any] | None
    out: Path


def plan_run(args: RunArgs) -> RunPlan:
    """Every check that needs no world: the scene, the episode, the mounts. Bad input raises."""
    if args.rerun:
        require_rerun()  # a missing viz extra is bad input, before anything runs
    # an unset (or 0) override is load_scene's default, None
    scene = load_scene(args.scene, up_axis=args.up_axis or None, scale=args.scale or None)
    episode = scene.episode(args.episode)
    scene = scene.for_start(episode=episode, pose=args.start)  # the storey it starts on
    print(scene.describe(), file=sys.stderr)
    if args.instruction is None and episode is None:
        raise ConfigError("give an INSTRUCTION, or --episode ID to take the episode's")
    config = args.episode_config()
    cams = args.cameras
    mounts = load_mounts(cams.mounts) if cams.mounts else None
    believed = load_mounts(cams.believed_mounts) if cams.believed_mounts else None
    if believed is not None:
        check_believed_mounts(
            believed,
            mounts or load_mounts(),
            cameras=(config.down_camera,),
            robot_xml=cams.robot_xml,
        )
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{scene.name}"
    return RunPlan(scene, episode, config, mounts, believed, out)


def execute(args: RunArgs) -> Any:
    """Run the episode the arguments describe; returns its
    :class:`~traj_vln_mj.episode.EpisodeResult` (``out_dir`` is the run folder)."""

    plan = plan_run(args)
    planner = make_planner(args.planner.planner, token_file=args.planner.planner_token_file)
    if isinstance(planner, Cancellable) and planner.cancel is None:
        planner.cancel = SignalEvent()  # a signal stops a VLM's decoding at its next token
    cams = args.cameras
    world = build_world(
        plan.scene,
        mounts=plan.mounts,
        robot_xml=cams.robot_xml,
        depth_noise=cams.depth_noise,
        seed=args.seed,
        plant=args.plant.plant,
        guard=args.plant.guard,
    )
    try:
        checkpoint()  # a signal while the world was built: nothing was recorded
        print(
            f"scene {plan.scene.name}: planner {planner.name}, {world.model.ngeom} geoms",
            file=sys.stderr,
        )
        result = run_in_world(args, plan, world, planner)
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, SignalInterrupt) else None
        raise RunInterruptedError(plan.out, signum) from None
    finally:
        world.close()
        planner.close()
    report(result)
    return result


def run_in_world(args: RunArgs, plan: RunPlan, world: Any, planner: Any) -> Any:
    """The episode in the built world (with its Rerun recording under --rerun)."""

    recording = None
    if args.rerun:
        recording = EpisodeRecording(plan.out / "episode.rrd", world, believed_mounts=plan.believed)
    result = run_episode(
        world.episode_io(plan.believed),
        planner,
        plan.config,
        episode=plan.episode,
        instruction=args.instruction,
        start=args.start,
        goal=args.goal,
        out_dir=plan.out,
        on_call=recording.on_call if recording is not None else None,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
        run_config={
            "run": cli.flat_dict(args),
            "config_tree": cli.config_tree(run=args, episode=plan.config),
        },
        video=args.video,
    )
    if recording is not None and result.out_dir is not None:
        recording.finish(result, path=Path(result.out_dir) / "episode.rrd")
    return result


def report(result: Any) -> None:
    """The episode's closing lines on stderr: termination and measures, an interruption."""
    if result.metrics is not None:
        m = result.metrics
        print(
            f"{result.termination}: NE={m.ne:.2f} SR={m.sr:.0f} OS={m.os:.0f} SPL={m.spl:.2f} "
            f"nDTW={m.ndtw:.2f} collisions={m.collisions} calls={m.planner_calls} "
            f"falls={result.falls}",
            file=sys.stderr,
        )
    else:
        print(f"{result.termination}", file=sys.stderr)
    signum = received()
    if result.termination == Termination.INTERRUPTED or signum is not None:
        name = result.signal or name_of_signal(signum or 2)
        print(f"interrupted ({name}): the record is in {result.out_dir}", file=sys.stderr)


if __name__ == "__main__":
    exit_with(main)
