"""``python -m traj_vln_mj.twin SCENE``: the simulated G1 behind the robot's own DDS interface.

The twin is what a G1 looks like to a Unitree SDK program, with a simulated plant inside
(``--plant kinematic``; ``response``: the G1 controller's measured response on top; ``physics``:
the G1 walking on its locomotion policy in MuJoCo): it
serves the ``"sport"`` RPC API (``GetFsmId`` 7001, ``SetFsmId`` 7101, ``SetVelocity`` 7105, the API
version ``"1.0.0.0"``), publishes ``rt/odommodestate`` (``unitree_go`` ``SportModeState_``) and
``rt/lowstate`` (``unitree_hg`` ``LowState_``) from the plant, and serves head and neck RGB-D
frames rendered at the true pose over HTTP on 127.0.0.1 (:mod:`traj_vln_mj.twin_frames`). Any
SDK client (``LocoClient``, this project's :class:`~traj_vln_mj.control.sdk_base.SdkBase`) drives
it unchanged.

Real time: one simulation thread steps the plant every control period (``--rate-hz``, default 50
Hz) and publishes odometry and joint states after every step (both 50 Hz by default). Between two
steps the commanded velocity is integrated piecewise in the twin's clock, so a command takes
effect at the instant it was received and lapses exactly ``duration`` seconds later, however late
the thread wakes. RPC handlers never sleep: they validate, log and queue; latency belongs in the
plant.

``SetVelocity`` semantics (as on the robot): ``{"velocity": [vx, vy, wz], "duration": s}``; a new
command replaces the previous one; a command lapses after its duration (``Move`` without the
continuous flag sends 1 s, with it 864000 s; ``StopMove`` is velocity 0). Outside a walking FSM
state (``--walking-fsm``, default 200 500 501 801) it is refused with :data:`CODE_NOT_WALKING`;
malformed parameters get the SDK's ``RPC_ERR_SERVER_API_PARAMETER`` (3204). The twin starts in
``--fsm`` (default 1, damping); ``SetFsmId`` to a non-walking state also stops the robot.

Every command received is a line of ``OUT/commands.jsonl`` (``wall``: epoch seconds, ``time``:
twin seconds since start, ``api``, ``name``, ``params``, ``code``); the twin prints one JSON line
``{"ready": true, "frames_url": ..., "domain": ..., ...}`` on stdout once it serves.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.control.sdk_base import (
    LOWSTATE_TOPIC,
    ODOM_TOPIC,
    WALKING_FSM_IDS,
    Odometry,
    SdkError,
    api_ids,
    encode_lowstate,
    encode_sport_state,
    import_sdk,
    init_channels,
)
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.outcomes import BAD_INPUT_EXIT

#: ``SetVelocity`` refused because the robot is not in a walking FSM state (the twin's code; the
#: SDK fork publishes no G1 loco error codes).
CODE_NOT_WALKING = 7400
#: The SDK's ``RPC_ERR_SERVER_API_PARAMETER``: malformed parameters.
CODE_BAD_PARAMETER = 3204
#: FSM id the twin starts in by default (damping, as a robot on its stand).
DEFAULT_START_FSM = 1
API_VERSION = "1.0.0.0"
#: TCP port of the frame server on 127.0.0.1 by default (``deploy --frames-url`` default).
DEFAULT_FRAMES_PORT = 8766
SERVICE_NAME = "sport"


# -- the command timeline (pure) ------------------------------------------------------------------


class VelocityCommand(NamedTuple):
    """A ``SetVelocity`` as received: twist (base frame), receipt time and duration (s)."""

    twist: Twist
    received: float
    duration: float

    @property
    def expires(self) -> float:
        """Twin time (s) at which the command lapses."""
        return self.received + self.duration


class Segment(NamedTuple):
    """A stretch of constant commanded twist: ``dt`` seconds of ``twist``."""

    twist: Twist
    dt: float


class CommandTimeline:
    """Which twist is in force when: a new command replaces the previous one, a command lapses
    after its duration. Not thread-safe: the twin guards it with its lock."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        self._active: VelocityCommand | None = None
        self._pending: list[VelocityCommand] = []

    @property
    def now(self) -> float:
        """The time up to which :meth:`advance` has integrated."""
        return self._now

    def submit(self, command: VelocityCommand) -> None:
        """Queue a command (receipt times must not decrease)."""
        self._pending.append(command)

    def clear(self) -> None:
        """Drop the active and pending commands (the robot stops now)."""
        self._active = None
        self._pending.clear()

    def twist_at_now(self) -> Twist:
        """The twist in force at :attr:`now` (zero when none)."""
        a = self._active
        return a.twist if a is not None and self._now < a.expires else Twist()

    def advance(self, until: float) -> list[Segment]:
        """Segments of constant twist from :attr:`now` to ``until`` (commands received later
        stay queued)."""
        out: list[Segment] = []
        t = self._now
        while t < until:
            nxt = self._pending[0].received if self._pending else math.inf
            a = self._active
            expires = a.expires if a is not None and a.expires > t else math.inf
            t_next = min(until, max(nxt, t), expires)
            twist = a.twist if a is not None and t < a.expires else Twist()
            if t_next > t:
                out.append(Segment(twist, t_next - t))
            t = t_next
            while self._pending and self._pending[0].received <= t:
                self._active = self._pending.pop(0)
            if self._active is not None and t >= self._active.expires:
                self._active = None
        self._now = max(self._now, until)
        return out


def parse_velocity(parameter: str) -> tuple[Twist, float]:
    """``{"velocity": [vx, vy, wz], "duration": s}`` -> (twist, duration); ValueError if bad."""
    p = json.loads(parameter)
    vel = p["velocity"]
    if len(vel) != 3:
        raise ValueError("velocity needs 3 numbers")
    vx, vy, wz = (float(v) for v in vel)
    duration = float(p.get("duration", 1.0))
    if not all(math.isfinite(v) for v in (vx, vy, wz, duration)) or duration < 0:
        raise ValueError("velocity and duration must be finite, duration >= 0")
    return Twist(vx, vy, wz), duration


# -- configuration ---------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class TwinConfig:
    """Settings of the twin (see the module docstring)."""

    interface: str = "lo"
    domain: int = 0
    rate_hz: float = 50.0
    walking_fsm_ids: tuple[int, ...] = WALKING_FSM_IDS
    start_fsm: int = DEFAULT_START_FSM
    frames: bool = True
    frames_port: int = DEFAULT_FRAMES_PORT
    start: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if not self.rate_hz >= 50.0:
            raise ConfigError(
                f"twin rate_hz must be >= 50 (the robot's topics), got {self.rate_hz}"
            )
        if not self.walking_fsm_ids:
            raise ConfigError("twin needs at least one walking FSM id (e.g. 500)")
        if not 0 <= self.frames_port <= 65535:
            raise ConfigError(f"frames port must be 0..65535 (0: any free), got {self.frames_port}")


# -- plant adapters (the Plant protocol; KinematicPlant before it implements it) ------------------


def _odometry(plant) -> np.ndarray:
    return np.asarray(plant.odometry() if hasattr(plant, "odometry") else plant.pose2d)


def _true_pose(plant) -> np.ndarray:
    return np.asarray(plant.true_pose2d() if hasattr(plant, "true_pose2d") else plant.pose2d)


class _CommandLog:
    """Append-only JSONL of every command received (flushed per line)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f = path.open("a", encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, entry: dict[str, Any]) -> None:
        with self._lock:
            self._f.write(json.dumps(entry) + "\n")
            self._f.flush()

    def close(self) -> None:
        with self._lock:
            self._f.close()


@dataclass
class Twin:
    """The simulated G1 served over DDS: build with :meth:`start`, end with :meth:`close`."""

    world: Any
    plant: Any
    config: TwinConfig
    out_dir: Path
    fsm: int = DEFAULT_START_FSM
    frames_url: str | None = None
    published: int = 0
    _threads: list[threading.Thread] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self.fsm = self.config.start_fsm
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._timeline = CommandTimeline(0.0)
        self._log = _CommandLog(self.out_dir / "commands.jsonl")
        self._ids = api_ids()
        self._last_odom = _odometry(self.plant)
        self._frames = None

    # -- clock -----------------------------------------------------------------------------------

    def now(self) -> float:
        """Twin seconds since start (monotonic)."""
        return time.monotonic() - self._t0

    # -- RPC handlers (never sleep) -----------------------------------------------------------

    def _record(self, api: int, name: str, parameter: str, code: int, t: float) -> None:
        try:
            params: Any = json.loads(parameter) if parameter else None
        except ValueError:
            params = parameter
        self._log.write(
            {
                "wall": time.time(),
                "time": t,
                "api": api,
                "name": name,
                "params": params,
                "code": code,
                "fsm": self.fsm,
            }
        )

    def handle_get_fsm(self, parameter: str) -> tuple[int, str]:
        """GetFsmId (7001): ``{"data": fsm}``."""
        t = self.now()
        self._record(self._ids["GetFsmId"], "GetFsmId", parameter, 0, t)
        return 0, json.dumps({"data": int(self.fsm)})

    def handle_set_fsm(self, parameter: str) -> tuple[int, str]:
        """SetFsmId (7101) ``{"data": id}``; a non-walking state stops the robot."""
        t = self.now()
        try:
            fsm = int(json.loads(parameter)["data"])
        except (ValueError, KeyError, TypeError):
            self._record(self._ids["SetFsmId"], "SetFsmId", parameter, CODE_BAD_PARAMETER, t)
            return CODE_BAD_PARAMETER, ""
        with self._lock:
            self.fsm = fsm
            if fsm not in self.config.walking_fsm_ids:
                self._timeline.submit(VelocityCommand(Twist(), max(t, self._timeline.now), 0.0))
        self._record(self._ids["SetFsmId"], "SetFsmId", parameter, 0, t)
        return 0, ""

    def handle_set_velocity(self, parameter: str) -> tuple[int, str]:
        """SetVelocity (7105): queue the command at its receipt time (see module docstring)."""
        t = self.now()
        api = self._ids["SetVelocity"]
        try:
            twist, duration = parse_velocity(parameter)
        except (ValueError, KeyError, TypeError):
            self._record(api, "SetVelocity", parameter, CODE_BAD_PARAMETER, t)
            return CODE_BAD_PARAMETER, ""
        if self.fsm not in self.config.walking_fsm_ids:
            self._record(api, "SetVelocity", parameter, CODE_NOT_WALKING, t)
            return CODE_NOT_WALKING, ""
        with self._lock:
            # never before what the simulation has already integrated
            received = max(t, self._timeline.now)
            self._timeline.submit(VelocityCommand(twist, received, duration))
        self._record(api, "SetVelocity", parameter, 0, received)
        return 0, ""

    # -- simulation ------------------------------------------------------------------------------

    def _step(self, until: float) -> None:
        with self._lock:
            segments = self._timeline.advance(until)
            for seg in segments:
                step = self.plant.apply(seg.twist, seg.dt)
                if getattr(step, "fell", False):
                    self.fsm = 1
                    self._timeline.clear()
                    self._log.write({"wall": time.time(), "time": until, "event": "fell"})
                    break
            odom_pose = _odometry(self.plant)
            body = self._body_state()
            twist = self._timeline.twist_at_now()
        dt = sum(s.dt for s in segments)
        self._publish(odom_pose, body, twist, dt, until)

    def _body_state(self):
        if hasattr(self.plant, "body_state"):
            return self.plant.body_state()
        from traj_vln_mj.robot.model import body_state_mujoco

        model, data = self.world.model, self.world.data
        if not hasattr(self, "_qadr"):
            import mujoco

            from traj_vln_mj.robot.constants import G1

            self._qadr = {n: int(model.jnt_qposadr[model.joint(n).id]) for n in G1.JOINT_NAMES}
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, G1.FREE_JOINT)
            self._free = int(model.jnt_qposadr[jid])
        return body_state_mujoco(data, self._free, self._qadr, float(self.plant.floor_z))

    def _publish(self, pose: np.ndarray, body, twist: Twist, dt: float, t: float) -> None:
        prev = self._last_odom
        self._last_odom = pose
        if dt > 0:
            vel = np.array([(pose[0] - prev[0]) / dt, (pose[1] - prev[1]) / dt, 0.0])
            yaw_rate = math.remainder(float(pose[2] - prev[2]), 2 * math.pi) / dt
        else:
            vel, yaw_rate = np.zeros(3), 0.0
        odom = Odometry(
            pose2d=pose,
            velocity=vel,
            yaw_speed=yaw_rate,
            body_height=float(body.pelvis_height),
            rpy=np.array([body.pelvis_roll, body.pelvis_pitch, pose[2]]),
            stamp=t,
        )
        self._odom_pub.Write(encode_sport_state(odom))
        self._low_pub.Write(
            encode_lowstate(body, yaw=float(pose[2]), yaw_speed=yaw_rate, tick=int(t * 1000))
        )
        self.published += 1

    def _sim_loop(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_tick = self.now()
        while not self._stop.is_set():
            next_tick += period
            delay = next_tick - self.now()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -5 * period:  # far behind (a stall): do not try to catch up ticks
                next_tick = self.now()
            try:
                self._step(self.now())
            except Exception as exc:  # keep serving; a broken step is logged
                self._log.write(
                    {
                        "wall": time.time(),
                        "time": self.now(),
                        "event": "step_error",
                        "error": f"{type(exc).__name__}: {exc}",
                    }
                )
                self._stop.wait(period)

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> Twin:
        """Start DDS (server and publishers), the simulation thread and the frame server."""
        init_channels(self.config.domain, self.config.interface)
        from unitree_sdk2py.core.channel import ChannelPublisher
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
        from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_
        from unitree_sdk2py.rpc.server import Server

        twin = self

        class SportServer(Server):
            def __init__(self) -> None:
                super().__init__(SERVICE_NAME)

            def Init(self) -> None:  # noqa: N802 - the SDK's name
                self._SetApiVersion(API_VERSION)
                self._RegistHandler(twin._ids["GetFsmId"], twin.handle_get_fsm, False)
                self._RegistHandler(twin._ids["SetFsmId"], twin.handle_set_fsm, False)
                self._RegistHandler(twin._ids["SetVelocity"], twin.handle_set_velocity, False)

        self._odom_pub = ChannelPublisher(ODOM_TOPIC, SportModeState_)
        self._odom_pub.Init()
        self._low_pub = ChannelPublisher(LOWSTATE_TOPIC, LowState_)
        self._low_pub.Init()
        self._server = SportServer()
        self._server.Init()
        self._server.Start(False)
        self._t0 = time.monotonic()
        sim = threading.Thread(target=self._sim_loop, name="twin_sim", daemon=True)
        sim.start()
        self._threads.append(sim)
        if self.config.frames:
            from traj_vln_mj.twin_frames import FrameServer

            self._frames = FrameServer(self, port=self.config.frames_port)
            self.frames_url = self._frames.start()
        return self

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(qpos copy, true base pose (x, y, yaw), twin time) under the simulation lock."""
        with self._lock:
            return self.world.data.qpos.copy(), _true_pose(self.plant).copy(), self.now()

    def close(self) -> None:
        """Stop the threads and close the log (DDS lives until the process ends)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._frames is not None:
            self._frames.close()
        self._log.close()


def build_twin(
    scene_name: str,
    *,
    config: TwinConfig,
    out_dir: Path,
    plant: PlantKind = PlantKind.KINEMATIC,
    mounts: Path | None = None,
    guard: Guard | str = Guard.ON,
) -> Twin:
    """Load the scene, build the world and the plant, reset at the start; not yet serving."""
    from traj_vln_mj.robot import load_mounts
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    if PlantKind(plant) is PlantKind.SDK:
        raise ConfigError("the twin simulates the robot: --plant kinematic, physics or response")
    scene = load_scene(scene_name)
    world = build_world(
        scene, mounts=load_mounts(mounts) if mounts else None, plant=plant, guard=guard
    )
    the_plant = world.plant
    start = np.asarray(config.start if config.start is not None else scene.default_start, float)
    if not bool(scene.walkable.is_free(start[:2])):
        raise ConfigError(f"twin start ({start[0]:.2f}, {start[1]:.2f}) is not on free floor")
    the_plant.reset(start)
    out_dir.mkdir(parents=True, exist_ok=True)
    return Twin(world=world, plant=the_plant, config=config, out_dir=out_dir)


# -- command line ----------------------------------------------------------------------------------


@dataclass(kw_only=True)
class TwinArgs:
    """The simulated G1 behind the Unitree SDK's DDS interface (loopback by default)."""

    scene: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENE")]
    """Shipped scene name or scene folder / scene.toml."""
    plant: Annotated[PlantKind, tyro.conf.EnumChoicesFromValues] = PlantKind.KINEMATIC
    """The plant realising the commands: kinematic, response or physics (world.build_world's)."""
    guard: Annotated[Guard, tyro.conf.EnumChoicesFromValues] = Guard.ON
    """Simulation-only safety net: on keeps the robot off obstacles before contact; off lets it
    touch them (it stops at the bump; physics: collides and may trip)."""
    iface: str = "lo"
    """DDS network interface (lo: this machine only)."""
    domain: int = 0
    """DDS domain id (0..232); use a unique one per test."""
    out: Path = Path("twin_out")
    """Folder for commands.jsonl (every command received)."""
    rate_hz: float = 50.0
    """Simulation and publishing rate (Hz, >= 50)."""
    fsm: int = DEFAULT_START_FSM
    """FSM id at start (1: damping; 500: already walking)."""
    walking_fsm: tuple[int, ...] = WALKING_FSM_IDS
    """FSM ids in which SetVelocity is accepted."""
    start: tuple[float, float, float] | None = None
    """Start pose X Y YAW (world m, rad); default the scene's."""
    mounts: Path | None = None
    """Camera mounts TOML the twin renders with (the TRUE mounts; default assets/g1/mounts.toml)."""
    frames_port: int = DEFAULT_FRAMES_PORT
    """TCP port of the frame server on 127.0.0.1 (0: any free one; the URL is printed)."""
    no_frames: bool = False
    """Do not serve camera frames."""


def _parse(argv: list[str] | None) -> TwinArgs:
    from traj_vln_mj.scene import list_scenes

    desc = f"{TwinArgs.__doc__}\n\nShipped scenes: {', '.join(list_scenes())}."
    return tyro.cli(TwinArgs, args=argv, description=desc, prog="python -m traj_vln_mj.twin")


def main(argv: list[str] | None = None) -> int:
    """Entry point: serve until SIGINT / SIGTERM; 0 on a clean stop, 2 on bad input."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parse(argv)
        import_sdk()
        config = TwinConfig(
            interface=args.iface,
            domain=args.domain,
            rate_hz=args.rate_hz,
            walking_fsm_ids=tuple(args.walking_fsm),
            start_fsm=args.fsm,
            frames=not args.no_frames,
            frames_port=args.frames_port,
            start=args.start,
        )
        twin = build_twin(
            args.scene,
            config=config,
            out_dir=args.out,
            plant=args.plant,
            mounts=args.mounts,
            guard=args.guard,
        )
        twin.start()
    except (TrajVlnError, SdkError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return BAD_INPUT_EXIT
    done = threading.Event()

    def _stop(signum, frame) -> None:  # noqa: ARG001
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(
        json.dumps(
            {
                "ready": True,
                "frames_url": twin.frames_url,
                "domain": config.domain,
                "interface": config.interface,
                "rate_hz": config.rate_hz,
                "fsm": twin.fsm,
                "commands": str(args.out / "commands.jsonl"),
            }
        ),
        flush=True,
    )
    try:
        while not done.wait(0.5):
            pass
    finally:
        twin.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
