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

import dataclasses
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from traj_vln_mj.errors import ConfigError, TrajVlnError, UnknownNameError
from traj_vln_mj.interrupts import (
    SignalEvent,
    SignalInterrupt,
    checkpoint,
    exit_with,
    received,
    signal_flags,
)
from traj_vln_mj.interrupts import signal_name as name_of_signal
from traj_vln_mj.outcomes import BAD_INPUT_EXIT, Termination, signal_exit_code

DEFAULT_SCENE = "apartment_1"


@dataclass(kw_only=True)
class RunArgs:
    """Run one Traj-VLN episode in a MuJoCo scene with the G1 and write a run folder."""

    scene: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENE")] = DEFAULT_SCENE
    """Shipped scene name, scene folder / scene.toml, or a mesh file (.glb .gltf .obj .ply .stl)."""
    instruction: Annotated[
        str | None, tyro.conf.Positional, tyro.conf.arg(metavar="INSTRUCTION")
    ] = None
    """The navigation instruction (default: the episode's, with --episode)."""
    planner: str = "teacher"
    """teacher | pixel-goal | a checkpoint directory | a policy card | http://HOST:PORT."""
    planner_token_file: Path | None = None
    """File holding the token of a --planner http:// server that needs one (else the environment
    variable TRAJVLN_PLANNER_TOKEN); docs/deploy.md."""
    episode: str | None = None
    """Episode id from the scene's episodes (start, goal, instruction, reference path)."""
    start: tuple[float, float, float] | None = None
    """Start pose X Y YAW (world metres, radians)."""
    goal: tuple[float, float] | None = None
    """Goal X Y (world metres); otherwise the episode's or the instruction's objects."""
    out: Path | None = None
    """Run folder (default runs/<time>-<scene>)."""
    seed: int = 0
    max_calls: int = 80
    """Most planner calls in the episode."""
    waypoints_per_call: int = 1
    """Waypoints executed per trajectory prediction (the paper's best: 1)."""
    max_moves_per_call: int = 8
    """Pixel-goal execution: most 0.25 m moves per conversation."""
    execution: Literal["auto", "trajectory", "pixel-goal"] = "auto"
    mounts: Path | None = None
    """Camera mounts TOML the simulator renders with (default assets/g1/mounts.toml)."""
    believed_mounts: Path | None = None
    """Mounts TOML the robot plans and deprojects with (calibration-error study)."""
    robot_xml: Path | None = None
    """Another G1 MJCF (e.g. MuJoCo Menagerie's) with the official body names."""
    depth_noise: bool = False
    """Add D435-like stereo depth noise."""
    plant: Literal["kinematic", "physics", "response"] = "kinematic"
    """What realises the twists: kinematic (mink, exact), physics (the G1 walking in MuJoCo on
    its pretrained locomotion policy; needs the physics extra, see README) or response (the
    kinematic base behind the G1 controller's measured response, assets/g1/response.toml)."""
    guard: Literal["on", "off"] = "on"
    """Simulation-only safety net: on keeps the robot off obstacles before contact (the walkable
    grid refuses or slides the move); off lets it touch them (kinematic/response: it stops at the
    bump; physics: it collides and may trip). Contacts: contact_times in episode.json."""
    planner_latency: str = "0"
    """Seconds each planner attempt takes in simulated time (the robot keeps stepping
    meanwhile): 0 (none, the paper's protocol), SECONDS, lognormal:MEDIAN:SIGMA, measured (each
    call's wall time) or trace:RUN_DIR (an earlier run's, e.g. a deploy run's; docs/deploy.md)."""
    planning: Literal["sync", "async"] = "sync"
    """sync: stop, wait until settled, capture, think, act (the paper's loop); async: follow the
    current plan while the next call is made (at most one in flight)."""
    video: bool = True
    rerun: bool = False
    """Also write episode.rrd, a Rerun recording (needs the viz extra: pip install -e ".[viz]")."""
    config: Path | None = None
    """TOML file with any of these options."""
    up_axis: Literal["auto", "x", "-x", "y", "-y", "z", "-z"] | None = None
    """Up axis of a mesh file (default auto: detected from the geometry; write --up-axis=-z)."""
    scale: float | None = None
    """Scale of a bare mesh file."""


def _load_config_file(path: Path) -> dict:
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    valid = {f.name for f in dataclasses.fields(RunArgs)}
    unknown = sorted(set(raw) - valid)
    if unknown:
        raise ConfigError(
            f"{path}: unknown option(s) {', '.join(unknown)}; valid: {', '.join(sorted(valid))}"
        )
    return raw


def parse_args(argv: list[str] | None) -> RunArgs:
    """Command line (and an optional --config TOML underneath it) -> :class:`RunArgs`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    defaults = RunArgs()
    if "--config" in argv:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise ConfigError("--config needs a TOML file path")
        raw = _load_config_file(Path(argv[i + 1]))
        for key in ("start", "goal"):
            if key in raw:
                raw[key] = tuple(raw[key])
        for key in ("out", "mounts", "believed_mounts", "robot_xml"):
            if key in raw:
                raw[key] = Path(raw[key])
        defaults = dataclasses.replace(defaults, **raw)
    from traj_vln_mj.scene import list_scenes

    description = f"{RunArgs.__doc__}\n\nShipped scenes: {', '.join(list_scenes())}."
    return tyro.cli(
        RunArgs,
        args=argv,
        default=defaults,
        description=description,
        prog="python -m traj_vln_mj.run",
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (see the module doc and :mod:`outcomes`)."""
    with signal_flags():
        try:
            args = parse_args(argv)
            result = execute(args)
        except TrajVlnError as exc:
            if received() is None:
                print(f"error: {exc}", file=sys.stderr)
                return BAD_INPUT_EXIT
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


def execute(args: RunArgs):
    """Run the episode the arguments describe; returns its
    :class:`~traj_vln_mj.episode.EpisodeResult` (``out_dir`` is the run folder)."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.planners.cancel import Cancellable
    from traj_vln_mj.robot import load_mounts
    from traj_vln_mj.robot.mounts import check_believed_mounts
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    if args.rerun:
        from traj_vln_mj.viz.rerun_log import EpisodeRecording, require_rerun

        require_rerun()  # a missing viz extra is bad input, before anything runs
    overrides = {k: v for k, v in (("up_axis", args.up_axis), ("scale", args.scale)) if v}
    scene = load_scene(args.scene, **overrides)
    episode = None
    if args.episode is not None:
        by_id = {e.episode_id: e for e in scene.episodes}
        if args.episode not in by_id:
            raise UnknownNameError("episode", args.episode, by_id)
        episode = by_id[args.episode]
    scene = scene.for_start(episode=episode, pose=args.start)  # the storey it starts on
    print(scene.describe(), file=sys.stderr)
    if args.instruction is None and episode is None:
        raise ConfigError("give an INSTRUCTION, or --episode ID to take the episode's")
    config = EpisodeConfig(
        max_calls=args.max_calls,
        waypoints_per_call=args.waypoints_per_call,
        max_moves_per_call=args.max_moves_per_call,
        execution=args.execution,
        seed=args.seed,
        planner_latency=args.planner_latency,
        planning=args.planning,
    )
    mounts = load_mounts(args.mounts) if args.mounts else None
    believed = load_mounts(args.believed_mounts) if args.believed_mounts else None
    if believed is not None:
        check_believed_mounts(
            believed,
            mounts or load_mounts(),
            cameras=(config.down_camera,),
            robot_xml=args.robot_xml,
        )
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{scene.name}"
    planner = make_planner(args.planner, token_file=args.planner_token_file)
    if isinstance(planner, Cancellable) and planner.cancel is None:
        planner.cancel = SignalEvent()  # a signal stops a VLM's decoding at its next token
    world = build_world(
        scene,
        mounts=mounts,
        robot_xml=args.robot_xml,
        depth_noise=args.depth_noise,
        seed=args.seed,
        plant=args.plant,
        guard=args.guard,
    )
    try:
        checkpoint()  # a signal while the world was built: nothing was recorded
        print(
            f"scene {scene.name}: planner {planner.name}, {world.model.ngeom} geoms",
            file=sys.stderr,
        )
        recording = (
            EpisodeRecording(out / "episode.rrd", world, believed_mounts=believed)
            if args.rerun
            else None
        )
        result = run_episode(
            world.episode_io(believed),
            planner,
            config,
            episode=episode,
            instruction=args.instruction,
            start=args.start,
            goal=args.goal,
            out_dir=out,
            on_call=recording.on_call if recording is not None else None,
            progress=lambda line: print(line, file=sys.stderr, flush=True),
            run_config={"run": dataclasses.asdict(args)},
            video=args.video,
        )
        if recording is not None and result.out_dir is not None:
            recording.finish(result, path=Path(result.out_dir) / "episode.rrd")
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, SignalInterrupt) else None
        raise RunInterruptedError(out, signum) from None
    finally:
        world.close()
        planner.close()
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
    return result


if __name__ == "__main__":
    exit_with(main)
