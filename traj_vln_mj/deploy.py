"""``python -m traj_vln_mj.deploy "INSTRUCTION" --planner URL --mounts MOUNTS --iface IFACE``.

The episode loop on the robot: the same conversation, parser, deprojection (with the robot's
calibrated mounts), follower and run folder as ``run``, over a
:class:`~traj_vln_mj.control.sdk_base.SdkBase` (the G1 through ``LocoClient``) and a frame source
(``--camera twin``: the DDS twin's frames; ``realsense`` where a RealSense source is installed).
The run folder (the recorder's, as ``run`` writes it) holds ``episode.json`` with every call,
every twist sent and every odometry pose with timestamps, and ``video.mp4``; deploy adds
``deploy.json``: every command the base actually sent (dry run: would have sent) with wall times
and the robot's codes, every watchdog event, and the error that ended the run if one did.

Before anything moves (:func:`prepare`; ``--preflight`` runs it all and sends nothing), each a
one-line error with exit 2 (:mod:`traj_vln_mj.preflight`): ``--camera`` given; the watchdog
bounds (``--command-duration`` <= 1 s, ``--odom-timeout`` <= 2 s, ``--planner-timeout`` <= 120 s);
the run and recording folders; the mounts (cameras, parent bodies through the robot model,
RealSense serials) and the caps, all before any DDS traffic; the mounts' plausibility for the
frame source (intrinsics within 5 %, camera height 0.3-1.8 m, no angle over pi; override
``--accept-mounts``), after which deploy deprojects with the device's own intrinsics; one
odometry writer on the domain; the twin's frames from the twin deploy commands; the planner; the
FSM state and odometry.

Safety (docs/deploy.md):

- ``--dry-run``: the whole loop runs and logs its twists; nothing is sent to the robot (not even
  ``StopMove``).
- Speed caps (``--max-vx``, ``--max-vy``, ``--max-wz``), at most the follower's limits; the
  follower runs with the caps as its limits and the base clips every twist again.
- Every twist is a ``SetVelocity`` valid for ``--command-duration`` s (0.25, just above the
  0.1 s control period): a dead deploy stops the robot within that time. A command the robot
  has not answered within one control period is followed by ``StopMove`` (never a stale one).
- A watchdog thread sends ``StopMove`` when the planner has not answered within
  ``--planner-timeout`` s (20; the remote planner's own timeout too, so the episode then ends as
  ``planner_error``) or no odometry arrived within ``--odom-timeout`` s (0.5) while the loop
  runs (stale odometry also ends the episode as ``robot_error``, exit 1, record kept); while the
  robot executes it asks the planner server's ``/health`` every second, and a server that does
  not answer halts the base
  (``StopMove``, no more twists; the next planner call then fails: ``planner_error``); every
  0.2 s an FSM state outside walking or a motor error on ``rt/lowstate`` halts it for good (the
  episode ends as ``robot_error``).
- The loop's stall detector (:mod:`traj_vln_mj.control.stall`): commanded motion the odometry
  does not show -> ``StopMove``, the call ends; three -> ``stalled`` (exit 8).
- Ctrl-C and SIGTERM send ``StopMove`` at once (and halt the base: no twist after it); the
  loop then ends as ``interrupted`` at its next control step, or at once while it waits for the
  planner, with its record kept and the signal in ``episode.json``'s ``signal`` (a second
  signal interrupts at once); any exception sends ``StopMove`` before exit.
- The robot must be in a walking FSM state (``--walking-fsm``, default 200 500 501 801) before
  anything is sent: otherwise a one-line error names the state (exit 2).

Exit codes: per termination (:data:`traj_vln_mj.outcomes.RUN_EXIT_CODES`: 0 stop, 3 max_calls, 4
stuck, 5 parse_failure, 6 planner_error, 7 fell, 8 stalled, 1 robot_error, 130 interrupted), 2
bad input or a robot not ready (nothing sent), 1 also for any other failure during the episode
(the robot was stopped; the message says what).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, NamedTuple, cast

import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.config_tree import ControllerBlock, EpisodeBlocks, TimingBlock, episode_config
from traj_vln_mj.control.follower import FollowerConfig
from traj_vln_mj.control.sdk_base import (
    ODOM_TOPIC,
    SdkBase,
    SdkBaseConfig,
    SdkError,
    import_sdk,
    topic_writers,
)
from traj_vln_mj.episode import (
    EpisodeConfig,
    EpisodeIO,
    EpisodeResult,
    PlanningMode,
    run_episode,
)
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.frame_sources import FRAME_SOURCES
from traj_vln_mj.frames import CameraSource
from traj_vln_mj.outcomes import INTERRUPTED_EXIT
from traj_vln_mj.planners import make_planner
from traj_vln_mj.planners.base import ExecutionMode, Planner, Stage1Request, Stage2Request
from traj_vln_mj.preflight import (
    camera_heights,
    check_frames_identity,
    check_mounts,
    check_one_robot,
    check_serials,
    check_watchdog_bounds,
    mount_problems,
)
from traj_vln_mj.recorder import planner_config
from traj_vln_mj.recording import (
    RecordingPlanner,
    RecordingWriter,
    check_recording_target,
    record_io,
)
from traj_vln_mj.robot import CameraMount, PinocchioCameras, load_mounts
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.viz.rerun_log import EpisodeRecording, require_rerun

#: Exit code of a failure during the episode (the robot was stopped first).
FAILURE_EXIT = 1
#: The twin's frame server by default (``python -m traj_vln_mj.twin --frames-port 8766``).
DEFAULT_FRAMES_URL = "http://127.0.0.1:8766"


#: The SDK base's settings as deploy's flags default them: the config's own defaults, but no
#: interface: ``--iface`` is required (deploy never guesses the robot's network; the config's
#: default ``lo`` is a local twin's).
BASE_FLAG_DEFAULTS = SdkBaseConfig(interface=cast(str, tyro.MISSING))


@dataclass(frozen=True, kw_only=True)
class DeployArgs:
    """Run the Traj-VLN episode loop on a G1 (or its DDS twin) through the Unitree SDK."""

    instruction: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="INSTRUCTION")]
    """The navigation instruction."""
    planner: str
    """Planner: http://GPU_HOST:PORT (python -m traj_vln_mj.serve), or a card / checkpoint."""
    planner_token_file: Path | None = None
    """File holding the token of a --planner http:// server that needs one (else the environment
    variable TRAJVLN_PLANNER_TOKEN); docs/deploy.md."""
    mounts: Path
    """The robot's calibrated camera mounts (e.g. fitted/mounts.toml from the extrinsics fit)."""
    base: Annotated[
        SdkBaseConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(default=BASE_FLAG_DEFAULTS)
    ]
    """How the SDK base reaches the robot and what it allows: --iface (required), --domain,
    --dry-run, the caps --max-vx --max-vy --max-wz, --command-duration, --odom-timeout,
    --walking-fsm."""
    camera: Annotated[CameraSource | None, tyro.conf.EnumChoicesFromValues] = None
    """Frame source (required): realsense (the robot's cameras) or twin (a DDS twin's frames;
    they must come from the twin deploy commands)."""
    frames_url: str = DEFAULT_FRAMES_URL
    """The twin's frame server (--camera twin); the twin prints it."""
    planner_timeout: float = 20.0
    """Seconds without a planner answer before StopMove (and the call fails); at most 120."""
    max_calls: int = 80
    """Most planner calls in the episode."""
    video: bool = True
    """Record the forward view and the down view with its trajectory (video.mp4)."""
    rerun: bool = False
    """Also write episode.rrd (a Rerun recording: cameras, pixels, waypoints, twists)."""
    max_steps_per_call: int = 200
    """Most control periods per planner call."""
    waypoints_per_call: int = 1
    """Waypoints executed per trajectory prediction (the paper's best: 1)."""
    planning: Annotated[PlanningMode, tyro.conf.EnumChoicesFromValues] = PlanningMode.SYNC
    """sync: stop, wait until settled, capture, think, act; async: keep following the current
    plan while the planner thinks (the call runs beside the control loop; docs/deploy.md)."""
    controller: Annotated[ControllerBlock, tyro.conf.OmitArgPrefixes] = ControllerBlock()
    out: Path | None = None
    """Run folder (default runs/<time>-deploy)."""
    realsense: tuple[str, ...] = ()
    """--camera realsense: CAMERA=SERIAL for head and neck (rs-enumerate-devices -s lists them)."""
    record: Path | None = None
    """Also record every frame and the robot's state into this new folder (python -m
    traj_vln_mj.replay and extrinsics fit read it; docs/deploy.md)."""
    accept_mounts: bool = False
    """Run although the mounts look implausible for the device (intrinsics more than 5 % off,
    a camera outside 0.3-1.8 m, an angle over pi); the problems are printed."""
    preflight: bool = False
    """Run every check (mounts, caps, watchdog bounds, one robot on the domain, the frames'
    identity, the FSM state, odometry, the planner), print the result and move nothing."""
    listen: float = 1.0
    """Seconds to listen on the domain for other robots before the first command."""


class WatchedPlanner:
    """A planner whose calls the watchdog can see (everything else passes through)."""

    def __init__(self, planner: Any) -> None:
        self._planner = planner
        self._lock = threading.Lock()
        self.busy_since: float | None = None
        #: Set by deploy's signal handler: the next call (or the answer) raises KeyboardInterrupt.
        self.interrupt_requested = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._planner, name)

    def _watched(self, fn: Callable, *args: Any) -> Any:
        if self.interrupt_requested:
            raise KeyboardInterrupt
        with self._lock:
            self.busy_since = time.monotonic()
        try:
            answer = fn(*args)
        finally:
            with self._lock:
                self.busy_since = None
        if self.interrupt_requested:
            raise KeyboardInterrupt
        return answer

    def busy_for(self) -> float:
        """Seconds the current call has been running (0 when idle)."""
        with self._lock:
            return 0.0 if self.busy_since is None else time.monotonic() - self.busy_since

    def reset(self, instruction: str) -> None:
        self._watched(self._planner.reset, instruction)

    def stage1(self, request: Stage1Request) -> str:
        return self._watched(self._planner.stage1, request)

    def stage2(self, request: Stage2Request) -> str:
        return self._watched(self._planner.stage2, request)

    def close(self) -> None:
        self._planner.close()


class Watchdog:
    """Stops the robot when the planner is silent or gone, or odometry goes stale.

    Every ``period`` s: a planner call running longer than ``planner_timeout`` -> ``StopMove``;
    odometry older than ``odom_timeout`` -> ``StopMove``; each once per occurrence (again only
    after it cleared). Every ``health_period`` s while the planner is idle (the robot executing),
    ``health()`` (e.g. the planner server's ``/health``) false -> the base is halted
    (``StopMove``, no more twists: the call ends and the next planner call fails as
    ``planner_error``). Every ``robot_period`` s, ``robot_check()`` (the robot's FSM state and
    motor errors, :func:`robot_state_problem`) naming a problem -> the base is halted for good
    (``StopMove``; the next control step ends the episode as ``robot_error``). Events are kept
    in :attr:`events` (wall time, kind, detail, StopMove's code).
    """

    def __init__(
        self,
        base: SdkBase,
        planner: WatchedPlanner,
        *,
        planner_timeout: float,
        odom_timeout: float,
        health: Callable[[], bool] | None = None,
        period: float = 0.05,
        health_period: float = 1.0,
        report: Callable[[str], None] | None = None,
        robot_check: Callable[[], str | None] | None = None,
        robot_period: float = 0.2,
    ) -> None:
        self.base = base
        self.planner = planner
        self.planner_timeout = planner_timeout
        self.odom_timeout = odom_timeout
        self.health = health
        self.period = period
        self.health_period = health_period
        self.report = report
        self.robot_check = robot_check
        self.robot_period = robot_period
        self.events: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._halt_reason: str | None = None
        self._halt = threading.Event()
        self._events_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="deploy_watchdog", daemon=True)
        # the robot check asks the robot (an RPC that may wait its timeout): a thread of its own,
        # so it never delays the odometry and planner checks
        self._robot_thread = threading.Thread(
            target=self._run_robot, name="deploy_robot_watch", daemon=True
        )

    def start(self) -> Watchdog:
        self._thread.start()
        if self.robot_check is not None:
            self._robot_thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        for thread in (self._thread, self._robot_thread):
            if thread.is_alive():  # never started (a failure before the loop): nothing to join
                thread.join(timeout=5.0)

    def _fire(self, kind: str, detail: str, *, halt: bool = False, fatal: bool = False) -> None:
        if fatal:
            code = self.base.halt(detail, fatal=True)
        else:
            code = self.base.halt(detail) if halt else self.base.stop()
        event = {"wall": time.time(), "kind": kind, "detail": detail, "stop_code": code}
        with self._events_lock:
            self.events.append(event)
        if self.report is not None:
            self.report(f"watchdog: {detail}: StopMove sent (code {code})")

    def halt_soon(self, reason: str) -> None:
        """Ask the watchdog thread to halt the base now (safe from a signal handler)."""
        self._halt_reason = reason
        self._halt.set()

    def _run_robot(self) -> None:
        """Every ``robot_period`` s: the robot check; its first problem halts the base for good."""
        check = self.robot_check
        if check is None:  # the thread starts only with a check
            return
        while not self._stop.wait(self.robot_period):
            problem = check()
            if problem is not None:
                self._fire("robot_state", problem, fatal=True)
                return

    def _run(self) -> None:
        planner_fired = odom_fired = health_fired = False
        next_health = time.monotonic() + self.health_period
        while not self._stop.is_set():
            self._halt.wait(self.period)
            if self._halt.is_set():
                self._halt.clear()
                self._fire("halt", self._halt_reason or "halt requested", halt=True)
                continue
            busy = self.planner.busy_for()
            if busy > self.planner_timeout and not planner_fired:
                planner_fired = True
                self._fire("planner_timeout", f"no planner answer for {busy:.1f} s")
            elif busy == 0.0:
                planner_fired = False
            age = self.base.odometry_age()
            if age > self.odom_timeout and not odom_fired:
                odom_fired = True
                self._fire("odom_timeout", f"no odometry for {age:.2f} s")
            elif age <= self.odom_timeout:
                odom_fired = False
            now = time.monotonic()
            if self.health is not None and busy == 0.0 and not health_fired and now >= next_health:
                next_health = now + self.health_period
                if not self.health():
                    health_fired = True
                    self._fire("planner_lost", "the planner server does not answer", halt=True)


def robot_state_problem(base: SdkBase, walking: tuple[int, ...]) -> str | None:
    """Why the robot is no longer in deploy's hands, or None: a motor error word on
    ``rt/lowstate``, or an FSM state outside ``walking`` (the remote's damp button, another
    program's takeover). An unanswered ``GetFsmId`` is not a problem here (the odometry
    watchdog and the sender see a lost link)."""

    errors = base.motor_errors()
    if errors:
        slots = ", ".join(f"slot {i} motorstate {w:#x}" for i, w in errors)
        return f"motor error on rt/lowstate ({slots})"
    try:
        fsm = base.fsm_id()
    except SdkError:
        return None
    if fsm not in walking:
        return f"the robot left walking: FSM state {fsm}"
    return None


def http_health(url: str, timeout: float = 1.0) -> Callable[[], bool]:
    """A check that ``GET url/health`` answers 200 within ``timeout`` s."""
    import urllib.request

    def check() -> bool:
        try:
            with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout) as r:
                return r.status == 200
        except OSError:
            return False

    return check


def _is_http(spec: str) -> bool:
    return spec.startswith(("http://", "https://"))


def _make_planner(args: DeployArgs) -> Planner:
    token_file = args.planner_token_file
    if _is_http(args.planner):
        return make_planner(
            args.planner, timeout_s=args.planner_timeout, token_file=token_file, role="robot"
        )
    return make_planner(args.planner, token_file=token_file)


def _interrupt(signum: int, frame: object) -> None:  # noqa: ARG001
    raise KeyboardInterrupt


def parse_args(argv: list[str] | None) -> DeployArgs:
    """Command line -> :class:`DeployArgs`."""
    return cli.parse(DeployArgs, argv, prog="python -m traj_vln_mj.deploy")


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring). Signals are deploy's own
    (:data:`cli.Signals.OWN`): before the robot is commanded SIGTERM interrupts at once, during
    the episode the StopMove-first handler of :func:`execute` takes both."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        args = parse_args(argv)
        prepared = prepare(args)
    except TrajVlnError as exc:
        return cli.bad_input(exc)
    except KeyboardInterrupt:
        return INTERRUPTED_EXIT
    if args.preflight:
        prepared.planner.close()
        _say("preflight: every check passed; nothing was sent (run without --preflight to walk)")
        return 0
    return execute(args, prepared)


class Configuration(NamedTuple):
    """What :func:`check_configuration` found: the mounts, their cameras and heights (m), the
    SDK base's config, the follower with deploy's caps, the run folder and the frame source."""

    mounts: dict[str, Any]
    cameras: Any
    heights: dict[str, float]
    base_config: SdkBaseConfig
    follower: Any
    out: Path
    camera: CameraSource


class Prepared(NamedTuple):
    """Everything :func:`prepare` checked and opened: the SDK base (nothing sent yet), the
    follower, the mounts with the device's intrinsics, the frame source, the planner and the
    run folder."""

    base: Any
    follower: Any
    mounts: dict[str, Any]
    frames: Any
    planner: Any
    out: Path


def _device_serials(args: DeployArgs) -> dict[str, str]:
    serials = {}
    for word in args.realsense:
        name, sep, serial = word.partition("=")
        if not sep or not name or not serial:
            raise ConfigError(
                f"--realsense {word!r}: expected CAMERA=SERIAL, e.g. head=123456789012"
            )
        serials[name] = serial
    return serials


def check_configuration(args: DeployArgs) -> Configuration:
    """Every check that needs neither the robot nor the frame source: the flags, the watchdog
    bounds, the run and recording folders, the mounts (cameras, parent bodies, through the
    robot model), the caps. Mutates nothing."""

    camera = args.camera
    if camera is None:
        raise ConfigError(
            "--camera is required: realsense (the robot's cameras) or twin (the frames of the "
            "DDS twin deploy commands)"
        )
    check_watchdog_bounds(
        command_duration=args.base.command_duration,
        odom_timeout=args.base.odom_timeout,
        planner_timeout=args.planner_timeout,
    )
    if not 0 < args.listen <= 10:
        raise ConfigError(f"--listen must be in (0, 10] s, got {args.listen}")
    if args.rerun:
        require_rerun()  # a missing viz extra is bad input, before the robot is commanded
    out = run_dir(args)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"run folder {out} exists and is not empty; give a new --out")
    if args.record is not None:
        check_recording_target(args.record)
    mounts = load_mounts(args.mounts)
    for cam in (G1.HEAD_CAMERA, G1.NECK_CAMERA):
        if cam not in mounts:
            raise ConfigError(
                f"{args.mounts}: no [cameras.{cam}] table; deploy needs the {G1.HEAD_CAMERA} and "
                f"{G1.NECK_CAMERA} cameras (cameras in the file: {', '.join(mounts) or '-'})"
            )
    cameras = PinocchioCameras(mounts=mounts)  # every parent body, through the robot model
    heights = camera_heights(cameras, (G1.HEAD_CAMERA, G1.NECK_CAMERA))
    if args.camera is CameraSource.REALSENSE:
        check_serials(mounts, _device_serials(args), str(args.mounts))
    defaults = FollowerConfig()
    # never a command older than one control period
    base_config = replace(args.base, rpc_timeout=defaults.dt)
    base_config.check_caps(defaults)
    caps = base_config  # the follower runs with the caps as its limits
    follower = dataclasses.replace(
        defaults, max_vx=caps.max_vx, max_vy=caps.max_vy, max_wz=caps.max_wz
    )
    return Configuration(mounts, cameras, heights, base_config, follower, out, camera)


def check_frames(
    args: DeployArgs, frames: Any, mounts: dict[str, CameraMount], heights: dict[str, float]
) -> dict[str, CameraMount]:
    """The frame source's cameras and intrinsics against the mounts (plausibility, overridden
    by ``--accept-mounts``); returns the mounts with the DEVICE's own intrinsics (what deploy
    deprojects with)."""

    names = (G1.HEAD_CAMERA, G1.NECK_CAMERA)
    device = {cam: frames.intrinsics(cam) for cam in names}  # reachable, and it has the camera
    problems = check_mounts(mount_problems(mounts, device, heights), accept=args.accept_mounts)
    for problem in problems:
        _say(f"warning (--accept-mounts): {problem}")
    return {
        name: dataclasses.replace(m, intrinsics=device[name]) if name in device else m
        for name, m in mounts.items()
    }


def prepare(args: DeployArgs) -> Prepared:
    """Everything checked before the robot is commanded: the configuration (before any RPC),
    one robot on the domain, the frames' identity and intrinsics, the robot's FSM state and
    odometry, the planner. Raises a one-line error; sends no command; mutates nothing."""

    import_sdk()
    checked = check_configuration(args)
    frames = FRAME_SOURCES[checked.camera](args)
    mounts = check_frames(args, frames, checked.mounts, checked.heights)
    base = SdkBase(checked.base_config)  # DDS joined; nothing sent yet
    domain = args.base.domain
    writers = check_one_robot(topic_writers(ODOM_TOPIC, args.listen), ODOM_TOPIC, domain)
    if args.camera is CameraSource.TWIN:
        identity = frames.identity()
        check_frames_identity(identity, domain=domain, writers=writers)
        frames.bind(domain, identity["instance"])
    planner = _make_planner(args)  # a remote planner: its server must answer /health

    planner_config(planner)  # imports the VLM processor now (seconds), not on the way out
    fsm = base.require_walking()  # the first RPC (a query)
    base.wait_odometry(max(2.0, args.base.odom_timeout))
    _say(f"robot in FSM state {fsm}; planner {planner.name}; frames {args.camera}")
    return Prepared(base, checked.follower, mounts, frames, planner, checked.out)


def episode_config_of(args: DeployArgs, follower: Any) -> EpisodeConfig:
    """Deploy's EpisodeConfig: trajectory execution with the capped follower."""
    blocks = EpisodeBlocks(timing=TimingBlock(planning=args.planning), controller=args.controller)
    return episode_config(
        blocks,
        max_calls=args.max_calls,
        max_steps_per_call=args.max_steps_per_call,
        waypoints_per_call=args.waypoints_per_call,
        execution=ExecutionMode.TRAJECTORY,
        follower=follower,
    )


def make_watchdog(args: DeployArgs, base: Any, watched: WatchedPlanner) -> Watchdog:
    """The watchdog over the planner (its timeout, a remote one's /health), the odometry and
    the robot's state (motor errors, FSM outside walking)."""
    return Watchdog(
        base,
        watched,
        planner_timeout=args.planner_timeout,
        odom_timeout=args.base.odom_timeout,
        health=http_health(args.planner) if _is_http(args.planner) else None,
        report=_say,
        robot_check=lambda: robot_state_problem(base, args.base.walking_fsm_ids),
    )


def install_stop_first_handler(watchdog: Watchdog, base: Any) -> list[int]:
    """SIGINT/SIGTERM -> StopMove first (deploy's own handler, :data:`cli.Signals.OWN`); returns
    the list the received signals are appended to."""
    signals: list[int] = []

    def stop_then_interrupt(signum: int, frame: object) -> None:  # noqa: ARG001
        # The watchdog thread sends StopMove at once and halts the base (no twist after it); no
        # RPC here: the main thread may be inside the SDK holding its locks. The loop is then
        # interrupted at its next control step (at most one period away) or at once when it
        # waits for the planner (the answer is abandoned: waiting for it took seconds); never
        # inside a video write. A second signal interrupts at once.
        signals.append(signum)
        watchdog.halt_soon(f"signal {signal.Signals(signum).name}")
        base.interrupt_requested = True
        watchdog.planner.interrupt_requested = True  # the WatchedPlanner (wrappers may add)
        if len(signals) > 1 or watchdog.planner.busy_for() > 0.0:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop_then_interrupt)
    signal.signal(signal.SIGTERM, stop_then_interrupt)
    return signals


@dataclass
class _EpisodeState:
    """How far :func:`execute`'s episode got (filled in as it goes, read however it ended):
    the recording opened, the result, the exit code and the error that ended the run."""

    recording: RecordingWriter | None = None
    result: EpisodeResult | None = None
    code: int = FAILURE_EXIT
    error: str | None = None


class AskedIO(NamedTuple):
    """What the episode drives (``io``: the robot, perhaps recorded) and asks (``planner``:
    the watched planner, perhaps recorded; the watchdog keeps watching it)."""

    io: EpisodeIO
    planner: Planner


def execute(args: DeployArgs, prepared: Prepared) -> int:
    """Run the episode; StopMove on every way out; write the run folder. Returns the exit code."""

    watched = WatchedPlanner(prepared.planner)
    watchdog = make_watchdog(args, prepared.base, watched)
    state = _EpisodeState()
    signals = install_stop_first_handler(watchdog, prepared.base)
    try:
        run_watched(args, prepared, watched, watchdog, state)
    except KeyboardInterrupt:
        state.code = INTERRUPTED_EXIT
        state.error = f"interrupted ({_signal_name(signals) or 'KeyboardInterrupt'})"
        _say("interrupted: StopMove sent")
    except Exception as exc:  # any failure: stop the robot, one line, exit 1
        state.error = f"{type(exc).__name__}: {exc}"
        _say(f"error: {state.error}; StopMove sent")
    finally:
        stop_code = shut_down(args, prepared, watchdog, state.recording)
    write_records(prepared, watchdog, state, stop_code=stop_code, signal_name=_signal_name(signals))
    return state.code


def asked_io(
    args: DeployArgs, prepared: Prepared, watched: WatchedPlanner, state: _EpisodeState
) -> AskedIO:
    """The robot's plant and frames, and the planner; with ``--record`` both recorded (the
    recording is kept in ``state``, closed on the way out)."""
    io = EpisodeIO(
        plant=prepared.base,
        frames=prepared.frames,
        cameras=PinocchioCameras(mounts=prepared.mounts),
        mounts=prepared.mounts,
        believed=True,
        scene=None,
    )
    if args.record is None:
        return AskedIO(io, watched)
    state.recording = RecordingWriter(
        args.record, instruction=args.instruction, source="deploy", mounts=args.mounts
    )
    return AskedIO(record_io(io, state.recording), RecordingPlanner(watched, state.recording))


def run_config_of(args: DeployArgs, prepared: Prepared, config: EpisodeConfig) -> dict[str, Any]:
    """episode.json's ``config``: deploy's flags (``deploy``, flat, by flag name) and the
    resolved config tree (the SDK base's config as it ran, ``rpc_timeout`` included)."""
    resolved = replace(args, out=prepared.out, base=prepared.base.config)
    return {
        "deploy": {**cli.flat_dict(args), "out": prepared.out},
        "config_tree": cli.config_tree(deploy=resolved, episode=config),
    }


def run_watched(
    args: DeployArgs,
    prepared: Prepared,
    watched: WatchedPlanner,
    watchdog: Watchdog,
    state: _EpisodeState,
) -> None:
    """The episode with the watchdog running; its result, code and error go into ``state``."""
    asked = asked_io(args, prepared, watched, state)
    config = episode_config_of(args, prepared.follower)
    rrd = EpisodeRecording(prepared.out / "episode.rrd", asked.io) if args.rerun else None
    watchdog.start()
    state.result = result = run_episode(
        asked.io,
        asked.planner,
        config,
        instruction=args.instruction,
        out_dir=prepared.out,
        on_call=rrd.on_call if rrd is not None else None,
        progress=_say,
        run_config=run_config_of(args, prepared, config),
        video=args.video,
    )
    if rrd is not None and result.out_dir is not None:
        rrd.finish(result, path=Path(result.out_dir) / "episode.rrd")
    state.code = result.termination.exit_code
    if result.calls and result.calls[-1].error and state.code != 0:
        state.error = result.calls[-1].error  # e.g. robot_error: the robot link failed
    _say(f"{result.termination}" + (f": {state.error}" if state.error else ""))


def shut_down(
    args: DeployArgs, prepared: Prepared, watchdog: Watchdog, recording: RecordingWriter | None
) -> int | None:
    """The way out, however the episode ended: the watchdog stopped, StopMove sent, the planner
    closed, the recording finished (a failure there is reported, never raised). Returns the
    final StopMove's code."""
    watchdog.close()
    stop_code = _stop_safely(prepared.base)
    prepared.planner.close()
    if recording is not None:
        try:
            recording.close()
        except Exception as exc:  # noqa: BLE001 - the run folder is still written
            _say(f"error: the recording {args.record} could not be finished: {exc}")
    return stop_code


def write_records(
    prepared: Prepared,
    watchdog: Watchdog,
    state: _EpisodeState,
    *,
    stop_code: int | None,
    signal_name: str | None,
) -> None:
    """``deploy.json`` and episode.json's ``signal`` in the run folder (the episode's, else
    ``--out``); prints the folder."""
    result = state.result
    folder = Path(result.out_dir if result is not None and result.out_dir else prepared.out)
    error = state.error
    if signal_name is not None and error is None:
        error = f"interrupted ({signal_name})"
    write_deploy_log(
        folder,
        base=prepared.base,
        watchdog=watchdog,
        error=error,
        stop_code=stop_code,
        signal_name=signal_name,
    )
    record_signal(folder / "episode.json", signal_name)
    print(folder)


def _signal_name(signals: list[int]) -> str | None:
    """The first signal that ended the run (``SIGINT`` / ``SIGTERM``), or None."""
    return signal.Signals(signals[0]).name if signals else None


def record_signal(path: Path, name: str | None) -> None:
    """``episode.json``'s ``signal`` field: the signal that ended the episode (``"SIGINT"``,
    ``"SIGTERM"``) or null; the interrupted call's error says it too."""
    import json

    if not path.exists():
        return
    payload = json.loads(path.read_text(encoding="utf-8"))
    payload["signal"] = name
    if name is not None:
        for call in payload.get("calls", []):
            if call.get("error_type") == "KeyboardInterrupt":
                call["error"] = f"interrupted ({name})"
    atomic_write_json(path, payload)


def run_dir(args: DeployArgs) -> Path:
    """The run folder: ``--out`` or ``runs/<time>-deploy``."""
    return args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-deploy"


def _stop_safely(base: SdkBase) -> int | None:
    """StopMove until the robot accepts it (3 tries); never raises (the exit path must not
    fail). Returns the last code (None: dry run, or the call itself failed)."""
    code = None
    for _ in range(3):
        try:
            code = base.stop()
        except Exception:  # noqa: BLE001 - try again, then give up quietly
            code = None
        else:
            if code == 0 or base.config.dry_run:
                return code
        time.sleep(0.05)
    return code


def write_deploy_log(
    folder: Path,
    *,
    base: SdkBase,
    watchdog: Watchdog,
    error: str | None,
    stop_code: int | None,
    signal_name: str | None = None,
) -> Path:
    """``deploy.json`` in the run folder (made if the episode failed before writing one): every
    command the base sent (dry run: would have sent) with wall times and the robot's codes, the
    watchdog's events, the error that ended the run (or None) and the final StopMove's code."""
    folder.mkdir(parents=True, exist_ok=True)
    return atomic_write_json(
        folder / "deploy.json",
        {
            "dry_run": base.config.dry_run,
            "error": error,
            "sent": [c.to_json() for c in base.sent],
            "watchdog": watchdog.events,
            "final_stop_code": stop_code,
            "signal": signal_name,
        },
    )


def _exit_now(code: int) -> None:
    """Exit without the interpreter's teardown: everything is written (atomically) and the robot
    stopped; an abandoned planner request or the SDK's threads must not hold the exit for
    seconds after a Ctrl-C."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    _exit_now(main())
