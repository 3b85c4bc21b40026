"""``python -m traj_vln_mj.replay RECORDING_OR_RUN --planner SPEC``: re-ask a planner on recorded
frames.

Checks a planner and a camera on real frames before the robot moves: for every call it builds the
requests the episode loop builds (the forward view, up to ``history_count`` earlier forward views
sampled uniformly, the stage-1 answer and the down view), asks the planner, parses its answers
with the loop's parser (retrying malformed ones as the loop does) and deprojects the pixel
trajectory with the recorded depth, the believed intrinsics and the ``base_T_cam`` of the robot's
recorded body state (the one :class:`~traj_vln_mj.robot.PinocchioCameras`).

Which frames a call is asked on: a recording made by ``deploy --record`` lists every planner
request (``calls.jsonl``); each call takes the newest forward frame before its stage-1 request
and the newest down frame before its stage-2 request, so replay asks exactly what the live run
asked (and reports whether each answer is the live one). A recording without requests (a
camera carried around) makes a call of every ``--every``-th forward frame with the down frame
nearest in time.

Outputs (``--out``, default ``runs/<time>-replay``, written whole or not at all): per call
``call_NNN.png`` (the forward view with the stage-1 answer; the down view with the pixel
trajectory and each deprojected waypoint's base-frame x, y in metres) and ``replay.json``: per
call the answers, the parsed action, the pixels (normalised and in pixels), the waypoints in the
base frame and in the odometry frame, the ``base_T_cam`` used, the live answers and whether they
match. Exit codes: 0 done (also when a call failed: see ``error``), 2 bad input.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_json, jsonable, temp_dir
from traj_vln_mj.conversation import (
    CallRecord,
    Conversation,
    ConversationIO,
    PlannerRaisedError,
    record_error,
)
from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.extrinsics.outputs import encode_png
from traj_vln_mj.planners import make_planner
from traj_vln_mj.planners.base import Planner
from traj_vln_mj.recorder import draw_trajectory
from traj_vln_mj.recording import Recording, RecordingError, is_recording
from traj_vln_mj.robot import PinocchioCameras, load_mounts
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import CameraMount
from traj_vln_mj.sensors import Frame
from traj_vln_mj.serve import check_servable

REPLAY_FILE = "replay.json"


@dataclass(kw_only=True)
class ReplayArgs:
    """Re-ask a planner on a recording's frames; draw each answer; write the numbers."""

    source: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RECORDING_OR_RUN")]
    """A recording folder (deploy --record) or a deploy run folder that recorded one."""
    planner: str
    """Planner spec (a policy card, a checkpoint, http://HOST:PORT, or a built-in name)."""
    planner_token_file: Path | None = None
    """File holding the token of a --planner http:// server that needs one (else the environment
    variable TRAJVLN_PLANNER_TOKEN); docs/deploy.md."""
    instruction: str | None = None
    """The instruction (default: the recording's)."""
    mounts: Path | None = None
    """Believed camera mounts (default: the recording's mounts.toml, else the shipped ones)."""
    forward_camera: str = G1.NECK_CAMERA
    """Camera of the stage-1 views."""
    down_camera: str = G1.HEAD_CAMERA
    """Camera of the stage-2 view (RGB-D)."""
    every: int = 1
    """Without recorded requests: a call every N forward frames."""
    max_calls: int | None = None
    """Replay at most this many calls."""
    max_parse_retries: int = 2
    """Re-asks of a malformed answer (the loop's default)."""
    out: Path | None = None
    """Output folder (default runs/<time>-replay); must be new or empty."""


@dataclass
class CallPlan:
    """The frames one call is asked on (``down``: None when none was recorded for it)."""

    index: int
    forward: Frame | None = None
    down: Frame | None = None
    live: dict[str, Any] = field(default_factory=dict)


@dataclass
class ReplayedCall:
    """One replayed call: the conversation's :class:`~traj_vln_mj.conversation.CallRecord` (the
    episode loop's record), the frames it was asked on, which deprojected pixels had valid depth,
    the gap (s) between the down frame and the recorded state it was deprojected with, whether
    the answers are the live run's (None: nothing recorded to compare) and its image's name."""

    record: CallRecord
    plan: CallPlan
    pixel_ok: list[bool] | None = None
    state_gap_s: float | None = None
    matches_live: bool | None = None
    image: str | None = None

    def to_json(self) -> dict[str, Any]:
        """The call as ``replay.json`` lists it (times on the recording's clock, waypoints in
        the base frame at capture and in the odometry frame)."""
        r = self.record
        return {
            "index": r.index,
            "forward_time": r.capture_time_s,
            "down_time": r.down_capture_time_s,
            "stage1_text": r.stage1_text,
            "stage1_parsed": r.stage1_parsed,
            "stage2_text": r.stage2_text,
            "pixels_norm": r.pixels_norm,
            "pixels": r.pixels,
            "waypoints_base": r.waypoints_base,
            "waypoints_odom": r.waypoints_world or None,
            "skipped_pixels": r.skipped_pixels,
            "pixel_ok": self.pixel_ok,
            "base_T_cam": r.base_T_cam,
            "state_gap_s": self.state_gap_s,
            "attempts": r.stage_attempts(),
            "error": r.error,
            "live_stage1": self.plan.live.get("stage1"),
            "live_stage2": self.plan.live.get("stage2"),
            "matches_live": self.matches_live,
            "image": self.image,
        }


# -- inputs ---------------------------------------------------------------------------------------


class ReplaySource(NamedTuple):
    """What a replay reads: the ``recording`` and the deploy ``run`` folder it belongs to (None
    when a recording folder was given)."""

    recording: Recording
    run: Path | None


def resolve_source(path: Path) -> ReplaySource:
    """The recording (and run folder) of a recording or a deploy run folder."""
    path = Path(path)
    if is_recording(path):
        return ReplaySource(Recording.open(path), None)
    episode = path / "episode.json"
    if episode.is_file():
        for candidate in _recordings_of_run(path, episode):
            if is_recording(candidate):
                return ReplaySource(Recording.open(candidate), path)
        raise RecordingError(
            f"run {path} recorded no frames (deploy without --record); replay reads a recording"
        )
    raise RecordingError(
        f"{path} is neither a recording (recording.json) nor a run folder (episode.json)"
    )


def _recordings_of_run(run: Path, episode: Path) -> list[Path]:
    out = [run / "recording"]
    try:
        config = json.loads(episode.read_text(encoding="utf-8")).get("config", {})
    except json.JSONDecodeError:
        return out
    record = (config.get("deploy") or {}).get("record") or (config.get("run") or {}).get("record")
    if record:
        out.insert(0, Path(record))
    return out


def _live_calls(rec: Recording) -> dict[int, dict[str, Any]]:
    """Per call index: the first stage-1 / stage-2 request times and the final answers."""
    calls: dict[int, dict[str, Any]] = {}
    for line in rec.calls:
        c = calls.setdefault(int(line["call"]), {})
        key = f"stage{line['stage']}"
        c.setdefault(f"{key}_wall", line["wall"])
        c[key] = line.get("answer")
        if line.get("error"):
            c["error"] = line["error"]
    return calls


def plan_calls(rec: Recording, args: ReplayArgs) -> list[CallPlan]:
    """The frames of every call (see the module docstring), in call order."""
    if args.forward_camera not in rec.cameras:
        raise UnknownNameError("recorded camera", args.forward_camera, rec.cameras)
    # the down camera may be absent (no call looked down): such calls then have no down frame
    cams = tuple(
        c for c in dict.fromkeys((args.forward_camera, args.down_camera)) if c in rec.cameras
    )
    live = _live_calls(rec)
    if live:
        plans = [CallPlan(index=i, live=live[i]) for i in sorted(live)]
        if args.max_calls is not None:
            plans = plans[: args.max_calls]
        wants: list[tuple[float, str, CallPlan]] = []
        for p in plans:
            if "stage1_wall" in p.live:
                wants.append((p.live["stage1_wall"], args.forward_camera, p))
            if "stage2_wall" in p.live:
                wants.append((p.live["stage2_wall"], args.down_camera, p))
        wants.sort(key=lambda w: w[0])
        last: dict[str, Frame] = {}

        def settle(until: float) -> None:
            while wants and wants[0][0] < until:
                _, cam, p = wants.pop(0)
                if cam == args.forward_camera and p.forward is None:
                    p.forward = last.get(cam)
                else:
                    p.down = last.get(cam)

        for r in rec.frames(cams):
            settle(r.frame.time)
            last[r.frame.camera] = r.frame
            if not wants:
                break
        settle(float("inf"))
        return [p for p in plans if p.forward is not None]
    # no recorded requests: every N-th forward frame, the down frame nearest in time
    forwards: list[Frame] = []
    downs: list[Frame] = []
    n_forward = 0
    for r in rec.frames(cams):
        if r.frame.camera == args.forward_camera:
            if n_forward % args.every == 0:
                forwards.append(r.frame)
            n_forward += 1
        if r.frame.camera == args.down_camera:
            downs.append(r.frame)
    if args.max_calls is not None:
        forwards = forwards[: args.max_calls]
    plans = []
    for i, f in enumerate(forwards):
        down = min(downs, key=lambda d: abs(d.time - f.time)) if downs else None
        plans.append(CallPlan(index=i, forward=f, down=down))
    return plans


# -- asking ---------------------------------------------------------------------------------------


class RecordedIO(ConversationIO):
    """A replay's side of the conversation: the current call's recorded frames, the down frame
    carrying the recorded robot state nearest its time (body state and odometry pose), so it is
    deprojected with the ``base_T_cam`` and placed from the pose the robot had then."""

    def __init__(self, states: Recording) -> None:
        self.states = states
        self.plan: CallPlan | None = None
        self.state_gap_s: float | None = None

    def capture(self, camera: str, *, depth: bool) -> Frame | None:
        plan = self.plan
        if plan is None:
            return None
        if not depth:
            return plan.forward
        down = plan.down
        if down is None:
            return None
        state, gap = self.states.state_at(down.time)
        self.state_gap_s = gap if state is not None else None
        return replace(
            down,
            body_state=state.body if state is not None else None,
            odometry_pose2d=np.asarray(state.odometry) if state is not None else None,
        )


def replay_calls(
    plans: list[CallPlan],
    planner: Planner,
    *,
    instruction: str,
    mounts: dict[str, CameraMount],
    states: Recording,
    args: ReplayArgs,
) -> list[ReplayedCall]:
    """Ask ``planner`` on every planned call with the episode loop's conversation (see the
    module docstring); one failed call does not end the replay."""
    io = RecordedIO(states)
    conversation = Conversation(
        planner,
        io,
        instruction=instruction,
        cameras=PinocchioCameras(mounts=mounts),
        intrinsics_mounts=mounts,
        forward_camera=args.forward_camera,
        down_camera=args.down_camera,
        max_parse_retries=args.max_parse_retries,
    )
    planner.reset(instruction)
    return [replay_call(conversation, io, plan) for plan in plans]


def replay_call(conversation: Conversation, io: RecordedIO, plan: CallPlan) -> ReplayedCall:
    """One call of ``plan`` through ``conversation``; errors are recorded, never raised."""
    io.plan, io.state_gap_s = plan, None
    record = CallRecord(index=plan.index, pose_before=[])
    out = ReplayedCall(record=record, plan=plan)
    try:
        answer = conversation.call(record)
        if answer.waypoints is not None:
            out.pixel_ok = answer.waypoints.ok.tolist()
    except PlannerRaisedError as exc:  # the planner boundary: the replay goes on
        record_error(record, exc.original)
    except Exception as exc:  # a broken frame or mount: this call fails, the replay goes on
        record_error(record, exc)
    out.state_gap_s = io.state_gap_s if record.down_capture_time_s is not None else None
    if plan.live:
        out.matches_live = record.stage1_text == plan.live.get("stage1") and (
            record.stage2_text == plan.live.get("stage2")
        )
    return out


# -- drawing --------------------------------------------------------------------------------------


def draw_call(replayed: ReplayedCall) -> np.ndarray:
    """The forward view with the stage-1 answer beside the down view with the trajectory and the
    waypoints' base-frame (x, y) in metres; RGB uint8."""
    import cv2

    call, plan, pixel_ok = replayed.record, replayed.plan, replayed.pixel_ok

    def caption(img: np.ndarray, text: str) -> np.ndarray:
        band = np.full((28, img.shape[1], 3), 255, np.uint8)
        cv2.putText(band, text[:90], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, 16)
        return np.concatenate([band, img], axis=0)

    if plan.forward is None:  # plan_calls keeps only calls with a forward frame
        raise RecordingError(f"call {call.index} has no forward frame to draw")
    fwd = plan.forward.rgb
    panels = [caption(fwd, f"call {call.index}: {call.stage1_text!r} -> {call.stage1_parsed}")]
    if plan.down is not None:
        down = plan.down.rgb
        if call.pixels is not None:
            uv = np.asarray(call.pixels)
            down = draw_trajectory(down, uv)
            ok_uv = uv[np.asarray(pixel_ok, dtype=bool)] if pixel_ok else uv[:0]
            for (u, v), p in zip(ok_uv, call.waypoints_base or [], strict=True):
                cv2.putText(
                    down,
                    f"({p[0]:.2f}, {p[1]:.2f}) m",
                    (int(round(u)) + 7, int(round(v)) - 7),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.45,
                    (255, 255, 255),
                    1,
                    16,
                )
        text = call.error or (f"{len(call.waypoints_base or [])} waypoints (base frame x, y)")
        panels.append(caption(down, f"{call.stage2_text!r}: {text}"))
    h = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0))) for p in panels]
    return np.concatenate(panels, axis=1)


# -- command line ---------------------------------------------------------------------------------


def run_replay(args: ReplayArgs) -> Path:
    """Replay and write the output folder (see the module docstring); returns it."""

    if args.every < 1:
        raise ConfigError(f"--every must be >= 1, got {args.every}")
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-replay"
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"output folder {out} exists and is not empty; give a new --out")
    rec, run = resolve_source(args.source)
    instruction = args.instruction or rec.instruction
    if not instruction:
        raise ConfigError("the recording has no instruction; give one with --instruction")
    mounts_path = args.mounts or rec.mounts_path
    mounts = load_mounts(mounts_path) if mounts_path else load_mounts()
    for cam in (args.forward_camera, args.down_camera):
        if cam not in mounts:
            raise UnknownNameError("camera in the mounts", cam, mounts)
    plans = plan_calls(rec, args)
    if not plans:
        raise RecordingError(f"{rec.folder} has no {args.forward_camera} frame to replay")
    planner = make_planner(args.planner, token_file=args.planner_token_file)
    try:
        check_servable(planner)  # privileged planners need the simulator's truth
        results = replay_calls(
            plans, planner, instruction=instruction, mounts=mounts, states=rec, args=args
        )
    finally:
        planner.close()
    tmp = temp_dir(out.parent, f".{out.name}.tmp-")
    try:
        for call in results:
            call.image = f"call_{call.record.index:03d}.png"
            (tmp / call.image).write_bytes(encode_png(draw_call(call)))
        matches = [c.matches_live for c in results if c.matches_live is not None]
        atomic_write_json(
            tmp / REPLAY_FILE,
            jsonable(
                {
                    "recording": str(rec.folder),
                    "run": str(run) if run else None,
                    "planner": getattr(planner, "name", args.planner),
                    "instruction": instruction,
                    "mounts": str(mounts_path) if mounts_path else "shipped",
                    "calls": [c.to_json() for c in results],
                    "matches_live": all(matches) if matches else None,
                    "args": asdict(args),
                }
            ),
        )
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 replayed (failed calls are in replay.json), 2 bad input."""
    return cli.run(
        ReplayArgs, execute, argv, prog="python -m traj_vln_mj.replay", signals=cli.Signals.RAISE
    )


def execute(args: ReplayArgs) -> int:
    """Replay the calls; print each call's answers (stderr) and the replay folder."""
    out = run_replay(args)
    summary = json.loads((out / REPLAY_FILE).read_text(encoding="utf-8"))
    for c in summary["calls"]:
        same = c["matches_live"]
        live = "" if same is None else (" (= live)" if same else " (differs from live)")
        print(
            f"call {c['index']:3d}: {c['stage1_text']!r} {c['stage2_text'] or ''!s}"
            f"{live}{' error: ' + c['error'] if c['error'] else ''}",
            file=sys.stderr,
        )
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
