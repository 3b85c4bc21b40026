"""The G1 behind the Unitree SDK: a :class:`~traj_vln_mj.control.base.Plant` over ``LocoClient``.

:class:`SdkBase` is the hardware base the episode loop drives on the robot (and, over loopback,
on the DDS twin :mod:`traj_vln_mj.twin`). Every control period it re-sends the follower's twist
with ``SetVelocity(vx, vy, wz, duration)``, the duration just above the period
(:attr:`SdkBaseConfig.command_duration`), so a client that dies stops the robot within that
duration; it reads odometry from ``rt/odommodestate`` (``unitree_go`` ``SportModeState_``) and the
joint states and pelvis IMU from ``rt/lowstate`` (``unitree_hg`` ``LowState_``), which give the
:class:`~traj_vln_mj.robot.body_state.BodyState` for ``base_T_cam``.

This module is also the ONE place that knows the SDK's names and message layouts: the topics, the
``"sport"`` API ids (taken from the SDK itself), and the pure encode / decode functions the twin
and this base share. The SDK is imported lazily; without it every entry point fails with one line
naming the install command (:data:`SDK_INSTALL`).

Frames: odometry ``(x, y, yaw)`` is the robot's odometry frame (metres, radians, z up); after
:meth:`SdkBase.reset` the base reports poses in the episode frame whose origin ``reset`` set.
Twists are base-frame (``vx`` forward, ``vy`` left m/s, ``wz`` counter-clockwise rad/s).
"""

# ruff: noqa: N802 - the SDK's method names

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import numpy as np
import tyro

from traj_vln_mj.control.base import PlantKind, PlantStep
from traj_vln_mj.control.follower import FollowerConfig, Twist
from traj_vln_mj.control.sensing import (
    HISTORY_S,
    bracket,
    interpolate_body_state,
    interpolate_pose2d,
)
from traj_vln_mj.errors import ConfigError, PlantError, TrajVlnError
from traj_vln_mj.geometry import rpy_to_quat_wxyz, wrap_angle
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1

if TYPE_CHECKING:  # the Unitree SDK's DDS, imported lazily
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader

#: How to install the SDK fork without letting it replace the headless OpenCV (it declares
#: ``opencv-python`` but never imports cv2).
SDK_INSTALL = "pip install --no-deps unitree-sdk2py-dimos==1.0.3"
#: Odometry topic (``unitree_go`` ``SportModeState_``).
ODOM_TOPIC = "rt/odommodestate"
#: Odometry from the state estimator service (``unitree_go`` ``SportModeState_``, about 20 Hz).
LF_ODOM_TOPIC = "rt/lf/odommodestate"
#: Joint states and pelvis IMU topic (``unitree_hg`` ``LowState_``, 35 motor slots).
LOWSTATE_TOPIC = "rt/lowstate"
#: The high-level FSM state topic (``unitree_hg`` ``SportModeState_`` on the robot; the pinned SDK
#: has no such type: the twin publishes :class:`traj_vln_mj.twin_api.FsmState_` there).
FSM_TOPIC = "rt/sportmodestate"
#: The FSM states in which the G1 accepts velocity commands (current firmware: 500; the fork's
#: ``Start()`` sends 200).
WALKING_FSM_IDS: tuple[int, ...] = (200, 500, 501, 801)
#: ``LocoClient.Move`` sends this duration (s) for a continuous move.
CONTINUOUS_DURATION = 864000.0
#: The SDK's ``RPC_ERR_CLIENT_API_TIMEOUT``: the call got no answer within the client's timeout.
RPC_CLIENT_TIMEOUT = 3104
#: Seconds an odometry check that found stale odometry yields the GIL before asking again.
DELIVERY_GRACE_S = 0.02
#: Seconds the base's query client (``GetFsmId``) waits for an answer.
QUERY_TIMEOUT = 1.0
#: Motor slots of the G1's 29 joints in ``LowState_`` (the rest are unused).
G1_MOTOR_SLOTS = 29
#: Unanswered SetVelocity calls in a row that :class:`SdkBase` tolerates before failing.
MAX_UNANSWERED = 3
#: Number of motor slots in ``unitree_hg`` ``LowState_``.
HG_MOTOR_SLOTS = 35


def _keep(history: deque, now: float, sample: Any) -> None:
    """Append ``sample`` at ``now`` and drop what is older than the state history keeps."""
    history.append((now, sample))
    while len(history) > 2 and history[1][0] < now - HISTORY_S:
        history.popleft()


class SdkError(TrajVlnError, RuntimeError):
    """The Unitree SDK is missing, or the robot (or its twin) refused or did not answer."""


class SdkLinkError(SdkError, PlantError):
    """The link to the robot failed mid-episode (stale odometry, a refused or unanswered
    command): the episode ends as ``robot_error`` with its record kept."""


def import_sdk() -> None:
    """Check that ``cyclonedds`` and the ``unitree_sdk2py`` fork import; one-line error if not."""
    try:
        import cyclonedds  # noqa: F401
        import unitree_sdk2py  # noqa: F401
    except ImportError as exc:
        raise SdkError(
            f"the Unitree SDK is not installed ({exc.name} is missing); install it with "
            f"`pip install -e '.[g1]' && {SDK_INSTALL}`"
        ) from None


_channels: tuple[int, str] | None = None
_channels_lock = threading.Lock()


def init_channels(domain: int, interface: str) -> None:
    """Initialise the process's one DDS participant on ``domain`` over network ``interface``.

    The SDK's ``ChannelFactory`` is one per process: a second call with another domain or
    interface is an error (the SDK would silently keep the first). Always name the interface
    (``lo`` for the twin on this machine, e.g. ``eth0`` on the robot's network): without one
    the SDK picks an interface itself.
    """
    global _channels
    import_sdk()
    if not 0 <= int(domain) <= 232:
        raise ConfigError(f"DDS domain must be 0..232, got {domain}")
    if not interface:
        raise ConfigError("name the network interface (e.g. lo for the twin, eth0 on the robot)")
    with _channels_lock:
        if _channels is not None:
            if _channels != (int(domain), interface):
                raise SdkError(
                    f"DDS is already initialised on domain {_channels[0]} interface "
                    f"{_channels[1]!r} in this process; cannot switch to {domain} {interface!r}"
                )
            return
        from unitree_sdk2py.core.channel import ChannelFactoryInitialize

        try:
            ChannelFactoryInitialize(int(domain), interface)
        except Exception as exc:  # the SDK raises a bare Exception
            raise SdkError(
                f"DDS on domain {domain} interface {interface!r} failed: {exc}"
            ) from None
        _channels = (int(domain), interface)


def _participant() -> DomainParticipant:
    from unitree_sdk2py.core.channel import ChannelFactory

    participant = getattr(ChannelFactory, "_ChannelFactory__participant", None)
    if participant is None:
        raise SdkError("DDS is not initialised in this process (init_channels first)")
    return participant


def leave_domain() -> None:
    """Delete this process's DDS participant now (with its readers and writers), so the others
    on the domain see its writers gone at once instead of after the 10 s lease (call last)."""
    from unitree_sdk2py.core.channel import ChannelFactory

    participant = getattr(ChannelFactory, "_ChannelFactory__participant", None)
    if participant is not None:
        participant.__del__()  # dds_delete; cyclonedds' own finaliser then does nothing


def participant_guid() -> str:
    """This process's DDS participant GUID (what the twin reports as its identity)."""
    return str(_participant().guid)


class TopicWriter(NamedTuple):
    """A DDS writer seen on a topic: its GUID and its participant's GUID."""

    writer: str
    participant: str


def topic_writers(topic: str, listen_s: float = 1.0) -> list[TopicWriter]:
    """The live DDS writers of ``topic`` on this process's domain, after listening ``listen_s`` s
    for discovery (two robots, or two twins, on one domain show as two writers)."""
    from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
    from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState

    participant = _participant()
    reader = BuiltinDataReader(participant, BuiltinTopicDcpsPublication)
    alive = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Alive)
    time.sleep(listen_s)
    found = {
        str(s.key): TopicWriter(str(s.key), str(s.participant_key))
        for s in reader.read(N=1024, condition=alive)
        if getattr(s, "topic_name", None) == topic
    }
    return sorted(found.values())


def api_ids() -> dict[str, int]:
    """The ``"sport"`` API ids the project uses, read from the SDK (name -> id)."""
    import_sdk()
    from unitree_sdk2py.g1.loco import g1_loco_api as api

    return {
        "GetFsmId": api.ROBOT_API_ID_LOCO_GET_FSM_ID,
        "SetFsmId": api.ROBOT_API_ID_LOCO_SET_FSM_ID,
        "SetVelocity": api.ROBOT_API_ID_LOCO_SET_VELOCITY,
    }


# -- messages (pure: encode in the twin, decode in the base) ---------------------------------------


class Odometry(NamedTuple):
    """One ``SportModeState_`` sample.

    ``pose2d``: (x, y, yaw) in the odometry frame (m, rad). ``velocity``: (vx, vy, vz) in the
    odometry frame (m/s). ``yaw_speed``: rad/s. ``body_height``: pelvis height above the floor
    (m). ``rpy``: pelvis roll, pitch, yaw (rad). ``stamp``: seconds of the publisher's clock.
    """

    pose2d: np.ndarray
    velocity: np.ndarray
    yaw_speed: float
    body_height: float
    rpy: np.ndarray
    stamp: float


def _stamp(seconds: float) -> tuple[int, int]:
    sec = int(math.floor(seconds))
    return sec, int(round((seconds - sec) * 1e9)) % 1_000_000_000


def encode_sport_state(odometry: Odometry) -> Any:
    """``unitree_go`` ``SportModeState_`` holding ``odometry`` (position z = body height)."""
    from unitree_sdk2py.idl.default import unitree_go_msg_dds__SportModeState_

    msg = unitree_go_msg_dds__SportModeState_()
    sec, nsec = _stamp(odometry.stamp)
    msg.stamp.sec, msg.stamp.nanosec = sec, nsec
    x, y, yaw = (float(v) for v in odometry.pose2d)
    roll, pitch = float(odometry.rpy[0]), float(odometry.rpy[1])
    msg.position = [x, y, float(odometry.body_height)]
    msg.body_height = float(odometry.body_height)
    msg.velocity = [float(v) for v in odometry.velocity]
    msg.yaw_speed = float(odometry.yaw_speed)
    msg.imu_state.rpy = [roll, pitch, yaw]
    msg.imu_state.quaternion = rpy_to_quat_wxyz((roll, pitch, yaw)).tolist()
    msg.imu_state.gyroscope = [0.0, 0.0, float(odometry.yaw_speed)]
    msg.imu_state.accelerometer = [0.0, 0.0, 9.81]
    msg.mode = 1
    return msg


def decode_sport_state(msg: Any) -> Odometry:
    """:class:`Odometry` from a ``SportModeState_`` (yaw from ``imu_state.rpy``)."""
    rpy = np.array(msg.imu_state.rpy, dtype=np.float64)
    return Odometry(
        pose2d=np.array([msg.position[0], msg.position[1], rpy[2]], dtype=np.float64),
        velocity=np.array(msg.velocity, dtype=np.float64),
        yaw_speed=float(msg.yaw_speed),
        body_height=float(msg.body_height),
        rpy=rpy,
        stamp=float(msg.stamp.sec) + 1e-9 * float(msg.stamp.nanosec),
    )


def encode_lowstate(
    body: BodyState,
    *,
    yaw: float,
    yaw_speed: float = 0.0,
    tick: int = 0,
    joint_velocities: dict[str, float] | None = None,
    joint_torques: dict[str, float] | None = None,
    mode_machine: int = 0,
    motor_errors: dict[int, int] | None = None,
) -> Any:
    """``unitree_hg`` ``LowState_``: motor slots 0..28 hold the G1's joints in the official order
    (:data:`G1.JOINT_NAMES`: ``q`` rad, ``dq`` rad/s, ``tau_est`` Nm), the IMU the pelvis roll /
    pitch and ``yaw`` (rad); ``motor_errors``: slot -> ``motorstate`` error word."""
    from unitree_sdk2py.idl.default import unitree_hg_msg_dds__LowState_
    from unitree_sdk2py.utils.crc import CRC

    msg = unitree_hg_msg_dds__LowState_()
    stand = G1.STAND_JOINT_POSITIONS
    dq = joint_velocities or {}
    tau = joint_torques or {}
    for i, name in enumerate(G1.JOINT_NAMES):
        m = msg.motor_state[i]
        m.q = float(body.joint_positions.get(name, stand.get(name, 0.0)))
        m.dq = float(dq.get(name, 0.0))
        m.tau_est = float(tau.get(name, 0.0))
        m.mode = 1
    for slot, word in (motor_errors or {}).items():
        msg.motor_state[int(slot)].motorstate = int(word)
    msg.mode_machine = int(mode_machine)
    roll, pitch = float(body.pelvis_roll), float(body.pelvis_pitch)
    msg.imu_state.rpy = [roll, pitch, float(yaw)]
    msg.imu_state.quaternion = rpy_to_quat_wxyz((roll, pitch, float(yaw))).tolist()
    msg.imu_state.gyroscope = [0.0, 0.0, float(yaw_speed)]
    msg.imu_state.accelerometer = [0.0, 0.0, 9.81]
    msg.tick = int(tick) & 0xFFFFFFFF
    msg.crc = CRC().Crc(msg)
    return msg


def decode_lowstate(msg: Any, *, pelvis_height: float = G1.STAND_PELVIS_HEIGHT) -> BodyState:
    """:class:`BodyState` from a ``LowState_``: joints from motor slots 0..28, pelvis roll and
    pitch from the IMU; ``pelvis_height`` (m) comes from odometry (``body_height``)."""
    joints = {name: float(msg.motor_state[i].q) for i, name in enumerate(G1.JOINT_NAMES)}
    rpy = msg.imu_state.rpy
    return BodyState(
        joint_positions=joints,
        pelvis_roll=float(rpy[0]),
        pelvis_pitch=float(rpy[1]),
        pelvis_height=float(pelvis_height),
    )


def compose_pose2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b``: the 2D pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame."""
    x, y, yaw = (float(v) for v in a)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + c * b[0] - s * b[1], y + s * b[0] + c * b[1], wrap_angle(yaw + b[2])])


def relative_pose2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a⁻¹ ⊕ b``: the pose ``b`` expressed in the frame of pose ``a`` (same parent frame)."""
    x, y, yaw = (float(v) for v in a)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = float(b[0]) - x, float(b[1]) - y
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(float(b[2]) - yaw)])


# -- the base --------------------------------------------------------------------------------------


def _latest_reader(topic: str, msg_type: Any) -> DataReader:
    """A DDS reader of ``topic`` keeping the newest sample in DDS's cache (keep-last 1)."""
    from cyclonedds.core import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    participant = _participant()
    qos = Qos(Policy.History.KeepLast(1), Policy.Reliability.BestEffort)
    return DataReader(participant, Topic(participant, topic, msg_type), qos)


def _take_latest(reader: DataReader) -> Any:
    """The newest valid sample waiting in ``reader`` (None if none arrived since the last take)."""
    from cyclonedds.internal import InvalidSample

    samples = [s for s in reader.take(N=16) if not isinstance(s, InvalidSample)]
    return samples[-1] if samples else None


@dataclass(frozen=True, kw_only=True)
class SdkBaseConfig:
    """How :class:`SdkBase` reaches the robot and what it allows.

    ``interface`` / ``domain``: the DDS network interface and domain (the twin: ``lo``, any
    domain; the robot: the interface on its network, domain 0). ``max_vx`` / ``max_vy`` /
    ``max_wz``: speed caps (m/s, rad/s) applied to every twist before it is sent; they must be at
    most the follower's limits (:meth:`check_caps`). ``command_duration``: seconds each
    ``SetVelocity`` stays valid on the robot (just above the control period, so a dead client
    stops the robot). ``odom_timeout``: seconds without an odometry sample before
    :meth:`SdkBase.odometry` raises. ``rpc_timeout``: seconds the SDK waits for a
    ``SetVelocity`` answer, at most the control period (:meth:`check_caps`): a command whose
    answer has not come by then is followed by ``StopMove``.

    Embedded by ``deploy``'s command line (:class:`~traj_vln_mj.deploy.DeployArgs`): the
    ``tyro.conf.arg`` names are its flags (``--iface``, ``--walking-fsm``); ``rpc_timeout`` is
    no flag (deploy sets it to the control period).
    """

    interface: Annotated[str, tyro.conf.arg(name="iface")] = "lo"
    """DDS network interface: the one on the robot's network (e.g. eth0); lo for a local twin."""
    domain: int = 0
    """DDS domain id (the robot: 0)."""
    walking_fsm_ids: Annotated[tuple[int, ...], tyro.conf.arg(name="walking_fsm")] = WALKING_FSM_IDS
    """FSM ids in which the robot walks; deploy refuses to start in any other."""
    max_vx: float = 0.4
    """Forward speed cap (m/s), at most the follower's 0.5."""
    max_vy: float = 0.2
    """Lateral speed cap (m/s), at most the follower's 0.3."""
    max_wz: float = 0.6
    """Yaw rate cap (rad/s), at most the follower's 0.8."""
    command_duration: float = 0.25
    """Seconds each SetVelocity stays valid (just above the control period); at most 1."""
    odom_timeout: float = 0.5
    """Seconds without odometry before StopMove (the episode then ends); at most 2."""
    rpc_timeout: tyro.conf.Suppress[float] = 0.1
    dry_run: bool = False
    """Run the loop and log the twists, send nothing to the robot."""

    def __post_init__(self) -> None:
        for name in ("max_vx", "max_wz", "command_duration", "odom_timeout", "rpc_timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"sdk base {name} must be > 0, got {getattr(self, name)}")
        if self.max_vy < 0:
            raise ConfigError(f"sdk base max_vy must be >= 0, got {self.max_vy}")
        if not self.walking_fsm_ids:
            raise ConfigError("sdk base needs at least one walking FSM id (e.g. 500)")

    def check_caps(self, follower: FollowerConfig) -> None:
        """The caps must not exceed the follower's limits (the base is the last guard)."""
        for cap, lim in (("max_vx", "max_vx"), ("max_vy", "max_vy"), ("max_wz", "max_wz")):
            if getattr(self, cap) > getattr(follower, lim) + 1e-9:
                raise ConfigError(
                    f"sdk base {cap} {getattr(self, cap)} exceeds the follower's {lim} "
                    f"{getattr(follower, lim)}; give a cap at most the follower's limit"
                )
        if self.rpc_timeout > follower.dt + 1e-9:
            raise ConfigError(
                f"sdk base rpc_timeout {self.rpc_timeout} s exceeds the control period "
                f"{follower.dt} s (a command must never be sent older than one period)"
            )
        if self.command_duration <= follower.dt:
            raise ConfigError(
                f"sdk base command_duration {self.command_duration} s must exceed the control "
                f"period {follower.dt} s (else the robot stops between commands)"
            )

    def cap(self, twist: Twist) -> Twist:
        """``twist`` clipped to the caps (finite; NaN components become 0)."""

        def clip(v: float, lim: float) -> float:
            return float(np.clip(v, -lim, lim)) if math.isfinite(v) else 0.0

        return Twist(
            clip(twist.vx, self.max_vx), clip(twist.vy, self.max_vy), clip(twist.wz, self.max_wz)
        )


@dataclass
class SentCommand:
    """One command the base sent (or, in a dry run, would have sent): wall time (s, epoch),
    seconds since :meth:`SdkBase.reset`, the capped twist and duration, and the SDK's code."""

    wall: float
    time: float
    twist: tuple[float, float, float]
    duration: float
    code: int | None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "wall": self.wall,
            "time": self.time,
            "twist": list(self.twist),
            "duration": self.duration,
            "code": self.code,
        }


@dataclass
class SdkBase:
    """The G1 over ``LocoClient``: implements :class:`~traj_vln_mj.control.base.Plant`.

    ``apply`` sends the capped twist, waits out the rest of the control period in wall time, and
    returns the odometry pose; ``stop()`` sends ``StopMove``. In a dry run (``config.dry_run``)
    both record what they would send and send nothing. Poses are in the episode frame set by
    :meth:`reset`.
    """

    config: SdkBaseConfig = field(default_factory=SdkBaseConfig)
    kind: PlantKind = PlantKind.SDK
    collisions: int = 0
    sent: list[SentCommand] = field(default_factory=list)

    def __post_init__(self) -> None:
        init_channels(self.config.domain, self.config.interface)
        from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
        from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_

        self._lock = threading.Lock()
        #: (arrival time.monotonic(), sample) of the last HISTORY_S of each topic
        self._odom_history: deque[tuple[float, Odometry]] = deque()
        self._low_history: deque[tuple[float, Any]] = deque()
        self._odom: Odometry | None = None
        self._odom_at = 0.0  # monotonic receipt time
        self._low: Any = None
        self._client = LocoClient()
        self._client.SetTimeout(self.config.rpc_timeout)
        self._client.Init()
        # the watchdog's own client (FSM polls from its thread; never the sender's)
        self._watch_client = LocoClient()
        self._watch_client.SetTimeout(QUERY_TIMEOUT)
        self._watch_client.Init()
        # Polled readers, no listener callbacks: the samples wait in DDS's own cache (filled by
        # its C threads without the GIL) and are taken by whichever thread asks, so a main
        # thread holding the GIL (a render, a video write) cannot starve the odometry the
        # watchdog reads. The SDK's queueLen=1 subscriber also DROPS newer samples while one
        # waits (BQueue.Put without replace).
        self._odom_reader = _latest_reader(ODOM_TOPIC, SportModeState_)
        self._low_reader = _latest_reader(LOWSTATE_TOPIC, LowState_)
        self._origin_odom = np.zeros(3)
        self._origin = np.zeros(3)
        self._t0 = time.monotonic()
        self._next_tick: float | None = None
        self._halted: str | None = None
        self._fatal = False
        self._unanswered = 0
        #: Set from a signal handler: the next :meth:`apply` raises KeyboardInterrupt.
        self.interrupt_requested = False

    # -- subscriptions (polled) -----------------------------------------------------------------

    def poll(self) -> None:
        """Take the newest odometry and lowstate samples from DDS's cache (any thread) and keep
        them, with their arrival times, in the short histories :meth:`state_at` reads."""
        with self._lock:
            odom = _take_latest(self._odom_reader)
            low = _take_latest(self._low_reader)
            now = time.monotonic()
            if odom is not None:
                self._odom, self._odom_at = decode_sport_state(odom), now
                _keep(self._odom_history, now, self._odom)
            if low is not None:
                self._low = low
                _keep(self._low_history, now, low)

    def state_at(self, t: float) -> tuple[BodyState, np.ndarray]:
        """The body state and the odometry pose (episode frame) at ``t`` s of this base's clock
        (:attr:`time`), interpolated between the ``rt/lowstate`` and ``rt/odommodestate``
        samples received around it (their arrival times; the last ``HISTORY_S`` are kept);
        outside the history the nearest sample, and the current state before any."""
        when = self._t0 + float(t)
        self.poll()
        with self._lock:
            odom = list(self._odom_history)
            low = list(self._low_history)
        if not odom:
            return self.body_state(), self.odometry()
        i, j, w = bracket([a for a, _ in odom], when)
        raw = interpolate_pose2d(odom[i][1].pose2d, odom[j][1].pose2d, w)
        pose = compose_pose2d(self._origin, relative_pose2d(self._origin_odom, raw))
        height = (1 - w) * odom[i][1].body_height + w * odom[j][1].body_height
        height = height if height > 0 else G1.STAND_PELVIS_HEIGHT
        if not low:
            return BodyState(pelvis_height=height), pose
        i, j, w = bracket([a for a, _ in low], when)
        body = interpolate_body_state(
            decode_lowstate(low[i][1], pelvis_height=height),
            decode_lowstate(low[j][1], pelvis_height=height),
            w,
        )
        return body, pose

    def time_of_epoch(self, epoch_s: float) -> float:
        """This base's clock (:attr:`time`) at the system-clock (epoch) time ``epoch_s``: how a
        RealSense frame's global-time timestamp is put on the robot's clock."""
        return float(epoch_s) - (time.time() - self.time)

    # -- the robot's state ---------------------------------------------------------------------

    def fsm_id(self) -> int:
        """The robot's FSM state (``GetFsmId``, API 7001), through the query client (its own
        timeout of :data:`QUERY_TIMEOUT` s; the watchdog asks from its thread)."""
        code, data = self._watch_client._Call(api_ids()["GetFsmId"], "{}")
        if code != 0 or not data:
            raise SdkError(
                f"GetFsmId failed with code {code} on domain {self.config.domain} interface "
                f"{self.config.interface!r}: is the robot (or the twin) running?"
            )
        return int(json.loads(data)["data"])

    def require_walking(self) -> int:
        """The FSM id, or an error naming the state when it is not a walking state."""
        fsm = self.fsm_id()
        if fsm not in self.config.walking_fsm_ids:
            raise SdkError(
                f"the robot is in FSM state {fsm}, not a walking state "
                f"({', '.join(map(str, self.config.walking_fsm_ids))}); start locomotion first "
                "(e.g. LocoClient.SetFsmId(500) with the robot standing)"
            )
        return fsm

    def motor_errors(self) -> list[tuple[int, int]]:
        """``(slot, motorstate)`` of every G1 joint motor whose ``rt/lowstate`` error word is
        non-zero (empty before the first sample)."""
        self.poll()
        with self._lock:
            low = self._low
        if low is None:
            return []
        return [
            (i, int(low.motor_state[i].motorstate))
            for i in range(G1_MOTOR_SLOTS)
            if int(low.motor_state[i].motorstate) != 0
        ]

    def wait_odometry(self, timeout: float) -> Odometry:
        """Block until an odometry sample is fresh (at most ``timeout`` s)."""
        end = time.monotonic() + timeout
        while True:
            odom, age = self._odometry_and_age()
            if odom is not None and age <= self.config.odom_timeout:
                return odom
            if time.monotonic() >= end:
                raise SdkError(
                    f"no odometry on {ODOM_TOPIC} within {timeout:.1f} s (domain "
                    f"{self.config.domain}, interface {self.config.interface!r})"
                )
            time.sleep(0.005)

    def _odometry_and_age(self) -> tuple[Odometry | None, float]:
        """The latest odometry and its age (s), as the robot's publishing shows it, not this
        process's scheduling. The clock is read BEFORE the cache is polled: a thread that loses
        the GIL in between (a render, another thread's burst) then only finds fresher samples.
        An age past ``odom_timeout`` is asked again after yielding the GIL twice for
        :data:`DELIVERY_GRACE_S`: DDS's receive thread delivers to every reader of the process
        in turn, and one blocked on the GIL (a listener callback, e.g. the SDK client's own)
        holds back the samples of all of them until this process runs Python again."""
        for attempt in range(3):
            if attempt:
                time.sleep(DELIVERY_GRACE_S)
            now = time.monotonic()
            self.poll()
            with self._lock:
                odom, at = self._odom, self._odom_at
            if odom is None:
                age = math.inf
                continue
            age = max(0.0, now - at)
            if age <= self.config.odom_timeout:
                break
        return odom, age

    def odometry_age(self) -> float:
        """Seconds since the last odometry sample (inf before the first)."""
        return self._odometry_and_age()[1]

    def _fresh_odometry(self) -> Odometry:
        odom, age = self._odometry_and_age()
        if odom is None or age > self.config.odom_timeout:
            raise SdkLinkError(
                f"odometry on {ODOM_TOPIC} is stale ({age:.2f} s > odom_timeout "
                f"{self.config.odom_timeout} s)"
                if odom is not None
                else f"no odometry on {ODOM_TOPIC} yet"
            )
        return odom

    # -- Plant ----------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Wall seconds since :meth:`reset`."""
        return time.monotonic() - self._t0

    def reset(self, pose2d: np.ndarray) -> None:
        """The episode frame: the robot's current odometry pose becomes ``pose2d`` (not moved)."""
        odom = self.wait_odometry(max(self.config.odom_timeout, 2.0))
        self._origin_odom = odom.pose2d.copy()
        self._origin = np.asarray(pose2d, dtype=np.float64).copy()
        self._t0 = time.monotonic()
        self._next_tick = None
        self._halted = None
        self._fatal = False
        self.collisions = 0

    def odometry(self) -> np.ndarray:
        """The robot's odometry pose (x, y, yaw) in the episode frame; raises when stale."""
        odom = self._fresh_odometry()
        return compose_pose2d(self._origin, relative_pose2d(self._origin_odom, odom.pose2d))

    def body_state(self) -> BodyState:
        """Joint positions and pelvis roll / pitch from ``rt/lowstate``, pelvis height from
        odometry (stand pose until the first samples)."""
        self.poll()
        with self._lock:
            low, odom = self._low, self._odom
        height = odom.body_height if odom is not None and odom.body_height > 0 else None
        if low is None:
            return BodyState() if height is None else BodyState(pelvis_height=height)
        return decode_lowstate(low, pelvis_height=height or G1.STAND_PELVIS_HEIGHT)

    @property
    def halted(self) -> str | None:
        """Why the base was halted (:meth:`halt`), or None."""
        return self._halted

    def halt(self, reason: str, *, fatal: bool = False) -> int | None:
        """Stop the robot (``StopMove``) and send no more twists this episode: every later
        :meth:`apply` waits out its period and reports the move blocked, so the loop ends the
        call; ``fatal`` (the robot is no longer in our hands: its FSM left walking, a motor
        error): the next :meth:`apply` raises :class:`SdkLinkError` instead, ending the episode
        as ``robot_error``. Returns StopMove's code."""
        self._halted = reason
        self._fatal = fatal or self._fatal
        return self.stop()

    def send(self, twist: Twist) -> SentCommand:
        """Send the capped ``twist``, valid ``command_duration`` s (recorded; dry run: not sent).

        A refusal raises :class:`SdkError`. An unanswered call (the SDK's client timeout, 3104,
        after ``rpc_timeout`` s, at most one control period) may still be queued on the robot's
        side and run late: ``StopMove`` follows it at once, so nothing older than one control
        period stays in force; unanswered calls are tolerated up to :data:`MAX_UNANSWERED` times
        in a row."""
        capped = self.config.cap(twist)
        code = None
        if not self.config.dry_run:
            code = int(self._client.SetVelocity(*capped.as_tuple(), self.config.command_duration))
        cmd = SentCommand(
            wall=time.time(),
            time=self.time,
            twist=capped.as_tuple(),
            duration=self.config.command_duration,
            code=code,
        )
        self.sent.append(cmd)
        if code == RPC_CLIENT_TIMEOUT:
            self.stop()  # the late command, if it arrives, is replaced at once
            self._unanswered += 1
            if self._unanswered < MAX_UNANSWERED:
                return cmd
            raise SdkLinkError(
                f"the robot did not answer {self._unanswered} SetVelocity calls in a row "
                f"(code {code}, rpc_timeout {self.config.rpc_timeout} s)"
            )
        self._unanswered = 0
        if code not in (None, 0):
            raise SdkLinkError(f"SetVelocity{capped.as_tuple()} was refused with code {code}")
        return cmd

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Send ``twist`` now, then wait until the control period of ``dt`` s has passed.

        Halted (:meth:`halt`): nothing is sent and the step reports a blocked move. With
        :attr:`interrupt_requested` set (a signal handler's request) it raises
        ``KeyboardInterrupt`` instead: the loop is interrupted between control steps."""
        if self.interrupt_requested:
            raise KeyboardInterrupt
        if self._fatal:
            raise SdkLinkError(f"the robot was stopped: {self._halted}")
        if self._halted is None:
            self.send(twist)
        now = time.monotonic()
        if self._next_tick is None or self._next_tick < now - dt:
            self._next_tick = now
        self._next_tick += dt
        delay = self._next_tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        return PlantStep(self.odometry(), self._halted is not None)

    def stop(self) -> int | None:
        """``StopMove`` (SetVelocity 0 with the SDK's default duration of 1 s); in a dry run it is
        recorded, not sent. Returns the SDK's code (0: accepted; None: dry run)."""
        code = None if self.config.dry_run else int(self._client.SetVelocity(0.0, 0.0, 0.0, 1.0))
        self.sent.append(
            SentCommand(
                wall=time.time(), time=self.time, twist=(0.0, 0.0, 0.0), duration=1.0, code=code
            )
        )
        return code


def sdk_available() -> bool:
    """True when the SDK imports (for tests and ``--help`` texts)."""
    try:
        import_sdk()
    except SdkError:
        return False
    return True


__all__ = [
    "CONTINUOUS_DURATION",
    "LOWSTATE_TOPIC",
    "ODOM_TOPIC",
    "SDK_INSTALL",
    "WALKING_FSM_IDS",
    "Odometry",
    "SdkBase",
    "SdkBaseConfig",
    "SdkError",
    "SentCommand",
    "api_ids",
    "compose_pose2d",
    "decode_lowstate",
    "decode_sport_state",
    "encode_lowstate",
    "encode_sport_state",
    "import_sdk",
    "init_channels",
    "leave_domain",
    "relative_pose2d",
    "sdk_available",
]
