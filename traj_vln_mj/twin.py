"""``python -m traj_vln_mj.twin SCENE``: the simulated G1 behind the robot's own DDS interface.

The twin is what a G1 looks like to a Unitree SDK program, with a simulated plant inside
(``--plant kinematic``; ``response``: the G1 controller's measured response on top; ``physics``:
the G1 walking on its locomotion policy in MuJoCo), as strict as the robot: it serves every API
the pinned SDK's ``LocoClient.Init`` registers (the list generated from the SDK, answered by the
FSM rules, codes, speed limits and dead band of :mod:`traj_vln_mj.twin_api`; API version
``"1.0.0.0"``), publishes ``rt/odommodestate`` and ``rt/lf/odommodestate`` (``unitree_go``
``SportModeState_``), ``rt/lowstate`` (``unitree_hg`` ``LowState_``: q, dq, tau_est,
mode_machine, motor error words) and the FSM state (``rt/sportmodestate``) from the plant, each
at its own rate (:data:`DEFAULT_RATES_HZ`), and serves head and neck RGB-D frames rendered at
the true pose over HTTP on 127.0.0.1 (:mod:`traj_vln_mj.twin_frames`), each carrying the twin's
domain and per-start identity. Any SDK client (``LocoClient``, Unitree's own G1 high-level
example, this project's :class:`~traj_vln_mj.control.sdk_base.SdkBase`) drives it unchanged.

Real time: one simulation thread steps the plant every control period (``--rate-hz``, default 50
Hz); a publishing thread writes each topic at its rate from the latest step. Between two steps
the commanded velocity is integrated piecewise in the twin's clock, so a command takes effect at
the instant it was received and lapses exactly ``duration`` seconds later, however late the
thread wakes. RPC handlers never sleep: they validate, log and queue; latency belongs in the
plant.

``SetVelocity`` semantics (as on the robot): ``{"velocity": [vx, vy, wz], "duration": s}``; a new
command replaces the previous one; a command lapses after its duration (``Move`` without the
continuous flag sends 1 s, with it 864000 s; ``StopMove`` is velocity 0). Outside a walking FSM
state (``--walking-fsm``, default 200 500 501 801) it is refused with :data:`CODE_NOT_WALKING`
(7301); malformed parameters get the SDK's ``RPC_ERR_SERVER_API_PARAMETER`` (3204). The twin
starts in ``--fsm`` (default 1, damping); ``SetFsmId`` follows the FSM rules (7302 otherwise), and
a non-walking state stops the robot.

Every request answered is a line of ``OUT/commands.jsonl`` (``wall``: epoch seconds, ``time``:
twin seconds since start, ``api``, ``name``, ``params``, ``code``, ``fsm``, ``note``); the twin
prints one JSON line ``{"ready": true, "frames_url": ..., "domain": ..., "participant": ...,
"instance": ...}`` on stdout once it serves.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.control.sdk_base import (
    FSM_TOPIC,
    LF_ODOM_TOPIC,
    LOWSTATE_TOPIC,
    ODOM_TOPIC,
    WALKING_FSM_IDS,
    Odometry,
    SdkError,
    encode_lowstate,
    encode_sport_state,
    import_sdk,
    init_channels,
    leave_domain,
    participant_guid,
)
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.geometry import wrap_angle
from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.robot import load_mounts
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.model import body_state_mujoco
from traj_vln_mj.scene import list_scenes, load_scene
from traj_vln_mj.twin_api import (
    ARM_TASKS,
    BALANCE_MODES,
    G1_MODE_MACHINE,
    G1_SPEED_LIMITS,
    RPC_ERR_SERVER_API_NOT_IMPL,
    RPC_ERR_SERVER_API_PARAMETER,
    STANDING_FSM,
    SWING_HEIGHT_RANGE_M,
    LocoCode,
    SpeedLimits,
    arm_task_offsets,
    fsm_mode,
    fsm_state_message,
    fsm_state_type,
    fsm_transition_allowed,
    loco_apis,
    stand_height_m,
)
from traj_vln_mj.twin_frames import FrameServer
from traj_vln_mj.world import build_world

#: ``SetVelocity`` (and every motion API) refused outside a state that allows it: the G1's
#: 7301 "LocoState not available" (``twin_api.LocoCode``; the twin used 7400 before, which is an
#: arm error on the robot).
CODE_NOT_WALKING = int(LocoCode.LOCO_STATE_NOT_AVAILABLE)
#: The SDK's ``RPC_ERR_SERVER_API_PARAMETER``: malformed parameters.
CODE_BAD_PARAMETER = RPC_ERR_SERVER_API_PARAMETER
#: FSM id the twin starts in by default (damping, as a robot on its stand).
DEFAULT_START_FSM = 1
API_VERSION = "1.0.0.0"
#: TCP port of the frame server on 127.0.0.1 by default (``deploy --frames-url`` default).
DEFAULT_FRAMES_PORT = 8766
SERVICE_NAME = "sport"
#: Default topic rates (Hz): ``rt/odommodestate`` 500 (the robot's, facts.md), ``rt/lf/
#: odommodestate`` 20 (the robot's), ``rt/lowstate`` 100 (the robot's is 500, assumed; lower here
#: for the CPU: one LowState_ costs about 1 ms of Python), the FSM state topic 20 (assumed).
DEFAULT_RATES_HZ = {"odom": 500.0, "lf_odom": 20.0, "lowstate": 100.0, "fsm": 20.0}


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
    """Settings of the twin (see the module docstring). ``rate_hz``: simulation steps per second;
    ``*_hz``: topic rates (:data:`DEFAULT_RATES_HZ`; a topic repeats the latest simulated state
    between steps); ``limits``: the controller's speed limits and dead band.

    Embedded by the twin's command line (:class:`TwinArgs`): the ``tyro.conf.arg`` names are
    its flags (``--iface``, ``--walking-fsm``, ``--fsm``); ``frames`` is the inverted
    ``--no-frames`` of :class:`TwinArgs`, ``limits`` no flag."""

    interface: Annotated[str, tyro.conf.arg(name="iface")] = "lo"
    """DDS network interface (lo: this machine only)."""
    domain: int = 0
    """DDS domain id (0..232); use a unique one per test."""
    rate_hz: float = 50.0
    """Simulation rate (Hz, >= 50)."""
    walking_fsm_ids: Annotated[tuple[int, ...], tyro.conf.arg(name="walking_fsm")] = WALKING_FSM_IDS
    """FSM ids in which SetVelocity is accepted."""
    start_fsm: Annotated[int, tyro.conf.arg(name="fsm")] = DEFAULT_START_FSM
    """FSM id at start (1: damping; 500: already walking)."""
    frames: tyro.conf.Suppress[bool] = True
    frames_port: int = DEFAULT_FRAMES_PORT
    """TCP port of the frame server on 127.0.0.1 (0: any free one; the URL is printed)."""
    start: tuple[float, float, float] | None = None
    """Start pose X Y YAW (world m, rad); default the scene's."""
    odom_hz: float = DEFAULT_RATES_HZ["odom"]
    """rt/odommodestate rate (Hz; the robot's: about 500)."""
    lf_odom_hz: float = DEFAULT_RATES_HZ["lf_odom"]
    """rt/lf/odommodestate rate (Hz; the robot's: about 20)."""
    lowstate_hz: float = DEFAULT_RATES_HZ["lowstate"]
    """rt/lowstate rate (Hz; the robot's: 500, lower here for the CPU)."""
    fsm_hz: float = DEFAULT_RATES_HZ["fsm"]
    """FSM state topic (rt/sportmodestate) rate (Hz; assumed)."""
    limits: tyro.conf.Suppress[SpeedLimits] = G1_SPEED_LIMITS

    def __post_init__(self) -> None:
        if not self.rate_hz >= 50.0:
            raise ConfigError(
                f"twin rate_hz must be >= 50 (the control rate the plants need), got {self.rate_hz}"
            )
        for name in ("odom_hz", "lf_odom_hz", "lowstate_hz", "fsm_hz"):
            if not 0 < getattr(self, name) <= 1000:
                raise ConfigError(f"twin {name} must be in (0, 1000] Hz, got {getattr(self, name)}")
        if not self.walking_fsm_ids:
            raise ConfigError("twin needs at least one walking FSM id (e.g. 500)")
        if not 0 <= self.frames_port <= 65535:
            raise ConfigError(f"frames port must be 0..65535 (0: any free), got {self.frames_port}")


# -- plant adapters (the Plant protocol; KinematicPlant before it implements it) ------------------


def _odometry(plant: Any) -> np.ndarray:  # any plant of Twin.plant
    return np.asarray(plant.odometry() if hasattr(plant, "odometry") else plant.pose2d)


def _true_pose(plant: Any) -> np.ndarray:
    return np.asarray(plant.true_pose2d() if hasattr(plant, "true_pose2d") else plant.pose2d)


def _json_params(parameter: str) -> Any:
    """The parameters as logged: parsed JSON when it is strict JSON (no NaN / Infinity: those
    would make ``commands.jsonl`` invalid), else the raw text."""
    try:
        params = json.loads(parameter) if parameter else None
        json.dumps(params, allow_nan=False)
    except ValueError:
        return parameter
    return params


def _data(parameter: str) -> Any:
    """``{"data": value}`` -> value; ValueError when malformed."""
    try:
        return json.loads(parameter)["data"]
    except (KeyError, TypeError) as exc:
        raise ValueError('expected {"data": ...}') from exc


def _finite(value: Any) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError("not a finite number")
    return v


class _CommandLog:
    """Append-only JSONL of every command received (flushed per line)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f = path.open("a", encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, entry: dict[str, Any]) -> None:
        with self._lock:
            self._f.write(json.dumps(entry, allow_nan=False) + "\n")
            self._f.flush()

    def close(self) -> None:
        with self._lock:
            self._f.close()


class Answer(NamedTuple):
    """An API's answer: the code, the data (JSON text) and what the twin did (for the log)."""

    code: int
    data: str = ""
    note: str | None = None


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
        self._apis = loco_apis()
        self._last_odom = _odometry(self.plant)
        self._frames: FrameServer | None = None
        #: Per-start identity (a fresh one every start): the frames carry it, deploy checks it.
        self.instance = uuid.uuid4().hex
        self.participant: str | None = None
        self.stand_height = stand_height_m(float(G1.STAND_PELVIS_HEIGHT))
        self.balance_mode = 0
        self.swing_height = 0.08
        self.arm_task: tuple[int, float] | None = None  # (task id, twin time it started)
        self.motor_errors: dict[int, int] = {}
        self._walking = frozenset(self.config.walking_fsm_ids)
        self._prev_q: dict[str, float] | None = None
        self._latest: tuple[Any, Any] | None = None  # (SportModeState_, LowState_) of the last step
        self._tau_dofs: dict[str, int] | None = None

    # -- clock -----------------------------------------------------------------------------------

    def now(self) -> float:
        """Twin seconds since start (monotonic)."""
        return time.monotonic() - self._t0

    # -- RPC handlers (never sleep) -----------------------------------------------------------

    def _record(self, api: int, name: str, parameter: str, answer: Answer, t: float) -> None:
        entry = {
            "wall": time.time(),
            "time": t,
            "api": api,
            "name": name,
            "params": _json_params(parameter),
            "code": int(answer.code),
            "fsm": self.fsm,
        }
        if answer.note is not None:
            entry["note"] = answer.note
        self._log.write(entry)

    def _serve(self, api: int, name: str, parameter: str) -> tuple[int, str]:
        """Answer one request (logged with its code, whatever it is)."""
        t = self.now()
        handler = getattr(self, f"_api_{name}", None)
        try:
            answer = handler(parameter, t) if handler else Answer(RPC_ERR_SERVER_API_NOT_IMPL)
        except (ValueError, KeyError, TypeError) as exc:
            answer = Answer(RPC_ERR_SERVER_API_PARAMETER, note=f"bad parameters: {exc}")
        self._record(api, name, parameter, answer, t)
        return int(answer.code), answer.data if answer.code == 0 else ""

    def handler(self, api: int, name: str) -> Callable[[str], tuple[int, str]]:
        """The SDK server handler of one API (``parameter`` -> ``(code, data)``)."""
        return lambda parameter: self._serve(api, name, parameter)

    @staticmethod
    def _value(value: Any) -> Answer:
        return Answer(0, json.dumps({"data": value}))

    def _api_GetFsmId(self, parameter: str, t: float) -> Answer:  # noqa: N802
        return self._value(int(self.fsm))

    def _api_GetFsmMode(self, parameter: str, t: float) -> Answer:  # noqa: N802
        with self._lock:
            twist = self._timeline.twist_at_now()
        return self._value(fsm_mode(self.fsm, twist, self._walking))

    def _api_GetBalanceMode(self, parameter: str, t: float) -> Answer:  # noqa: N802
        return self._value(self.balance_mode)

    def _api_GetSwingHeight(self, parameter: str, t: float) -> Answer:  # noqa: N802
        return self._value(self.swing_height)

    def _api_GetStandHeight(self, parameter: str, t: float) -> Answer:  # noqa: N802
        return self._value(self.stand_height)

    def _api_GetPhase(self, parameter: str, t: float) -> Answer:  # noqa: N802
        phase = getattr(self.plant, "gait_phase", None)
        value = [float(p) for p in phase()] if callable(phase) else [0.0, 0.0]
        return self._value(value)

    def _api_SetFsmId(self, parameter: str, t: float) -> Answer:  # noqa: N802
        target = int(_data(parameter))
        if not fsm_transition_allowed(self.fsm, target, self._walking):
            return Answer(
                int(LocoCode.INVALID_FSM_ID), note=f"no transition {self.fsm} -> {target}"
            )
        with self._lock:
            self.fsm = target
            if target not in self._walking:
                self._timeline.submit(VelocityCommand(Twist(), max(t, self._timeline.now), 0.0))
        return Answer(0)

    def _api_SetBalanceMode(self, parameter: str, t: float) -> Answer:  # noqa: N802
        mode = int(_data(parameter))
        if mode not in BALANCE_MODES:
            raise ValueError(f"balance mode must be one of {BALANCE_MODES}")
        self.balance_mode = mode
        return Answer(0)

    def _unsupported_by_policy(self, what: str) -> Answer | None:
        if self.plant.kind is PlantKind.PHYSICS:
            return Answer(
                int(LocoCode.LOCO_STATE_NOT_AVAILABLE),
                note=f"the physics plant's locomotion policy cannot {what}",
            )
        if self.fsm not in self._walking | STANDING_FSM:
            return Answer(int(LocoCode.LOCO_STATE_NOT_AVAILABLE), note=f"FSM {self.fsm}")
        return None

    def _api_SetSwingHeight(self, parameter: str, t: float) -> Answer:  # noqa: N802
        h = _finite(_data(parameter))
        lo, hi = SWING_HEIGHT_RANGE_M
        if not lo <= h <= hi:
            raise ValueError(f"swing height must be {lo}..{hi} m")
        refused = self._unsupported_by_policy("change its swing height")
        if refused:
            return refused
        self.swing_height = h
        return Answer(0)

    def _api_SetStandHeight(self, parameter: str, t: float) -> Answer:  # noqa: N802
        h = stand_height_m(_finite(_data(parameter)))
        refused = self._unsupported_by_policy("change its stand height")
        if refused:
            return refused
        self.stand_height = h
        return Answer(0, note=f"stand height {h:.3f} m")

    def _api_SetArmTask(self, parameter: str, t: float) -> Answer:  # noqa: N802
        task = int(_finite(_data(parameter)))
        if task not in ARM_TASKS:
            return Answer(int(LocoCode.INVALID_TASK_ID), note=f"tasks: {sorted(ARM_TASKS)}")
        refused = self._unsupported_by_policy("play an arm task")
        if refused:
            return refused
        self.arm_task = (task, t)
        return Answer(0, note=ARM_TASKS[task])

    def _api_SetVelocity(self, parameter: str, t: float) -> Answer:  # noqa: N802
        twist, duration = parse_velocity(parameter)
        if self.fsm not in self._walking:
            return Answer(CODE_NOT_WALKING, note=f"FSM {self.fsm} is not a walking state")
        walked = self.config.limits.apply(twist)
        with self._lock:
            # never before what the simulation has already integrated
            received = max(t, self._timeline.now)
            self._timeline.submit(VelocityCommand(walked, received, duration))
        note = None if walked == twist else f"walked {list(walked.as_tuple())}"
        return Answer(0, note=note)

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
            self._play_arm(until)
            odom_pose = _odometry(self.plant)
            body = self._body_state()
            tau = self._joint_torques()
        dt = sum(s.dt for s in segments)
        self._encode(odom_pose, body, tau, dt, until)

    def _play_arm(self, t: float) -> None:
        """Pose the right arm of the running arm task (kinematic and response plants: the body
        is posed per step, so the override lasts one step and the frames and lowstate show it)."""
        if self.arm_task is None or self.plant.kind is PlantKind.PHYSICS:
            return
        task, since = self.arm_task
        if t < since:  # asked after the time this step simulates up to: it starts next step
            return
        offsets = arm_task_offsets(task, t - since)
        if not offsets:
            self.arm_task = None
            return
        model, qpos = self.world.model, self.world.data.qpos
        for name, delta in offsets.items():
            lo, hi = G1.JOINT_LIMITS[name]
            q = G1.STAND_JOINT_POSITIONS.get(name, 0.0) + delta
            qpos[int(model.joint(name).qposadr[0])] = min(hi, max(lo, q))

    def _body_state(self) -> BodyState:
        if hasattr(self.plant, "body_state"):
            return self.plant.body_state()

        model, data = self.world.model, self.world.data
        if not hasattr(self, "_qadr"):
            import mujoco

            self._qadr = {n: int(model.jnt_qposadr[model.joint(n).id]) for n in G1.JOINT_NAMES}
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, G1.FREE_JOINT)
            self._free = int(model.jnt_qposadr[jid])
        return body_state_mujoco(data, self._free, self._qadr, float(self.plant.floor_z))

    def _joint_torques(self) -> dict[str, float]:
        """Actuator torques per joint (Nm) from the physics plant; empty for the others."""
        model, data = getattr(self.plant, "model", None), getattr(self.plant, "data", None)
        if self.plant.kind is not PlantKind.PHYSICS or model is None or data is None:
            return {}
        if self._tau_dofs is None:
            names = [model.joint(j).name for j in range(model.njnt)]
            self._tau_dofs = {
                g: int(model.jnt_dofadr[j])
                for g in G1.JOINT_NAMES
                for j, n in enumerate(names)
                if n == g or n.endswith("/" + g)
            }
        return {g: float(data.qfrc_actuator[a]) for g, a in self._tau_dofs.items()}

    def _encode(
        self, pose: np.ndarray, body: Any, tau: dict[str, float], dt: float, t: float
    ) -> None:
        prev = self._last_odom
        self._last_odom = pose
        if dt > 0:
            vel = np.array([(pose[0] - prev[0]) / dt, (pose[1] - prev[1]) / dt, 0.0])
            yaw_rate = wrap_angle(float(pose[2] - prev[2])) / dt
        else:
            vel, yaw_rate = np.zeros(3), 0.0
        q = dict(body.joint_positions)
        prev_q, self._prev_q = self._prev_q, q
        dq = {n: (v - prev_q.get(n, v)) / dt for n, v in q.items()} if prev_q and dt > 0 else {}
        odom = Odometry(
            pose2d=pose,
            velocity=vel,
            yaw_speed=yaw_rate,
            body_height=float(body.pelvis_height),  # the simulated body's (stand height: not yet)
            rpy=np.array([body.pelvis_roll, body.pelvis_pitch, pose[2]]),
            stamp=t,
        )
        low = encode_lowstate(
            body,
            yaw=float(pose[2]),
            yaw_speed=yaw_rate,
            tick=int(t * 1000),
            joint_velocities=dq,
            joint_torques=tau,
            mode_machine=G1_MODE_MACHINE,
            motor_errors=self.motor_errors,
        )
        self._latest = (encode_sport_state(odom), low)

    def _fsm_message(self) -> Any:  # an FSM state sample (twin_api.fsm_state_type)
        with self._lock:
            twist = self._timeline.twist_at_now()
        task, since = self.arm_task if self.arm_task is not None else (-1, self.now())
        return fsm_state_message(
            fsm_id=self.fsm,
            fsm_mode=fsm_mode(self.fsm, twist, self._walking),
            task_id=task,
            task_time=self.now() - since,
        )

    def _latest_state(self) -> tuple[Any, Any]:
        """(SportModeState_, LowState_) of the last step (the publish loop writes only once set)."""
        latest = self._latest
        if latest is None:
            raise RuntimeError("no simulated state yet")
        return latest

    def _publish_loop(self) -> None:
        """Every topic at its own rate, from the latest simulated state."""
        cfg = self.config
        topics = [
            (1.0 / cfg.odom_hz, lambda: self._odom_pub.Write(self._latest_state()[0])),
            (1.0 / cfg.lf_odom_hz, lambda: self._lf_pub.Write(self._latest_state()[0])),
            (1.0 / cfg.lowstate_hz, lambda: self._low_pub.Write(self._latest_state()[1])),
            (1.0 / cfg.fsm_hz, lambda: self._fsm_pub.Write(self._fsm_message())),
        ]
        due = [self.now()] * len(topics)
        while not self._stop.is_set():
            now = self.now()
            for i, (period, write) in enumerate(topics):
                if now >= due[i] and self._latest is not None:
                    try:
                        write()
                    except Exception as exc:  # keep publishing the others
                        self._log_event("publish_error", f"{type(exc).__name__}: {exc}")
                    self.published += i == 0
                    due[i] = max(due[i] + period, now - period)
            self._stop.wait(max(0.0, min(due) - self.now()))

    def _log_event(self, event: str, error: str) -> None:
        self._log.write({"wall": time.time(), "time": self.now(), "event": event, "error": error})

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
                self._log_event("step_error", f"{type(exc).__name__}: {exc}")
                self._stop.wait(period)

    # -- faults a person causes on the robot (rehearsal) ----------------------------------------

    def inject(self, *, fsm: int | None = None, motor: int | None = None, word: int = 1) -> None:
        """A takeover (the remote's damp button: ``fsm``, no RPC) or a motor error word on
        ``rt/lowstate`` (``motor`` slot 0..28, ``word`` 0 clears it); logged as an event."""
        with self._lock:
            if fsm is not None:
                self.fsm = int(fsm)
                if self.fsm not in self._walking:
                    self._timeline.clear()
            if motor is not None:
                if not 0 <= int(motor) < 29:
                    raise ValueError("motor slot must be 0..28")
                if word:
                    self.motor_errors[int(motor)] = int(word)
                else:
                    self.motor_errors.pop(int(motor), None)
        self._log.write(
            {"wall": time.time(), "time": self.now(), "event": "fault", "fsm": fsm,
             "motor": motor, "word": word}
        )  # fmt: skip

    # -- life cycle ------------------------------------------------------------------------------

    def identity(self) -> dict[str, Any]:
        """Who this twin is: its DDS domain, interface and participant GUID, and the per-start
        instance id (frames carry it; deploy checks it against the twin it commands)."""
        return {
            "domain": self.config.domain,
            "interface": self.config.interface,
            "participant": self.participant,
            "instance": self.instance,
        }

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
                for api in twin._apis:
                    self._RegistHandler(api.id, twin.handler(api.id, api.name), False)

        self.participant = participant_guid()
        self._odom_pub = ChannelPublisher(ODOM_TOPIC, SportModeState_)
        self._odom_pub.Init()
        self._lf_pub = ChannelPublisher(LF_ODOM_TOPIC, SportModeState_)
        self._lf_pub.Init()
        self._low_pub = ChannelPublisher(LOWSTATE_TOPIC, LowState_)
        self._low_pub.Init()
        self._fsm_pub = ChannelPublisher(FSM_TOPIC, fsm_state_type())
        self._fsm_pub.Init()
        self._server = SportServer()
        self._server.Init()
        self._server.Start(False)
        self._t0 = time.monotonic()
        self._step(0.0)  # the first state, before anything is published
        for target, name in ((self._sim_loop, "twin_sim"), (self._publish_loop, "twin_pub")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        if self.config.frames:
            frames = FrameServer(self, port=self.config.frames_port)
            self._frames = frames
            self.frames_url = frames.start()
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


class TwinPlant(StrEnum):
    """The plants the twin simulates with (``--plant``; not ``sdk``: that is the robot)."""

    KINEMATIC = "kinematic"
    RESPONSE = "response"
    PHYSICS = "physics"


@dataclass(frozen=True, kw_only=True)
class TwinArgs:
    """The simulated G1 behind the Unitree SDK's DDS interface (loopback by default)."""

    scene: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENE")]
    """Shipped scene name or scene folder / scene.toml."""
    plant: Annotated[TwinPlant, tyro.conf.EnumChoicesFromValues] = TwinPlant.KINEMATIC
    """The plant realising the commands: kinematic, response or physics (world.build_world's)."""
    guard: Annotated[Guard, tyro.conf.EnumChoicesFromValues] = Guard.ON
    """Simulation-only safety net: on keeps the robot off obstacles before contact; off lets it
    touch them (it stops at the bump; physics: collides and may trip)."""
    out: Path = Path("twin_out")
    """Folder for commands.jsonl (every command received)."""
    mounts: Path | None = None
    """Camera mounts TOML the twin renders with (the TRUE mounts; default assets/g1/mounts.toml)."""
    twin: Annotated[TwinConfig, tyro.conf.OmitArgPrefixes] = TwinConfig()
    """The twin's DDS, rates, FSM, frame server and start pose."""
    no_frames: bool = False
    """Do not serve camera frames."""

    def config(self) -> TwinConfig:
        """The twin's settings: :attr:`twin` with ``--no-frames`` (the inverted flag) applied."""
        return replace(self.twin, frames=not self.no_frames)


def _parse(argv: list[str] | None) -> TwinArgs:
    desc = f"{TwinArgs.__doc__}\n\nShipped scenes: {', '.join(list_scenes())}."
    return cli.parse(TwinArgs, argv, description=desc, prog="python -m traj_vln_mj.twin")


def start_twin(args: TwinArgs) -> Twin:
    """The twin of ``args`` built and serving (one-line errors: bad input, the SDK missing)."""
    import_sdk()
    twin = build_twin(
        args.scene,
        config=args.config(),
        out_dir=args.out,
        plant=PlantKind(args.plant.value),
        mounts=args.mounts,
        guard=args.guard,
    )
    twin.start()
    return twin


def ready_line(twin: Twin, args: TwinArgs) -> str:
    """The one JSON line printed on stdout once the twin serves (see the module docstring)."""
    config = twin.config
    return json.dumps(
        {
            "ready": True,
            "frames_url": twin.frames_url,
            "domain": config.domain,
            "interface": config.interface,
            "rate_hz": config.rate_hz,
            "fsm": twin.fsm,
            "commands": str(args.out / "commands.jsonl"),
            **twin.identity(),
        }
    )


def serve_until_signal(twin: Twin, ready: str) -> None:
    """Print ``ready`` (once the handlers are in: a signal right after it stops gracefully), serve
    until SIGINT / SIGTERM, then close the twin and leave the DDS domain."""
    done = threading.Event()

    def _stop(signum: int, frame: object) -> None:  # noqa: ARG001
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(ready, flush=True)
    try:
        while not done.wait(0.5):
            pass
    finally:
        twin.close()
        leave_domain()  # its writers vanish from the domain now, not after the lease


def main(argv: list[str] | None = None) -> int:
    """Entry point: serve until SIGINT / SIGTERM (the twin's own graceful stop,
    :data:`cli.Signals.OWN`); 0 on a clean stop, 2 on bad input."""
    try:
        args = _parse(argv)
        twin = start_twin(args)
    except (TrajVlnError, SdkError) as exc:
        print(f"error: {exc}", file=sys.stderr)  # SdkError is no TrajVlnError: same line
        return BAD_INPUT_EXIT
    serve_until_signal(twin, ready_line(twin, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
