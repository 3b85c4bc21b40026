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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.recording import Recording, RecordingError, is_recording
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.sensors import Frame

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
class ReplayCall:
    """What the planner answered on one call and where its trajectory lands (JSON-ready)."""

    index: int
    forward_time: float | None
    down_time: float | None
    stage1_text: str | None = None
    stage1_parsed: str | None = None
    stage2_text: str | None = None
    pixels_norm: list[list[float]] | None = None
    pixels: list[list[float]] | None = None
    waypoints_base: list[list[float]] | None = None
    waypoints_odom: list[list[float]] | None = None
    skipped_pixels: int = 0
    pixel_ok: list[bool] | None = None
    base_T_cam: list[list[float]] | None = None
    state_gap_s: float | None = None
    attempts: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    live_stage1: str | None = None
    live_stage2: str | None = None
    matches_live: bool | None = None
    image: str | None = None


# -- inputs ---------------------------------------------------------------------------------------


def resolve_source(path: Path) -> tuple[Recording, Path | None]:
    """(the recording, the run folder or None) of a recording or a deploy run folder."""
    path = Path(path)
    if is_recording(path):
        return Recording.open(path), None
    episode = path / "episode.json"
    if episode.is_file():
        for candidate in _recordings_of_run(path, episode):
            if is_recording(candidate):
                return Recording.open(candidate), path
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
        from traj_vln_mj.errors import UnknownNameError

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


def _ask(ask, parse, retries: int):
    """(text, parsed or None, attempts, parse error or None) with the loop's retry rule."""
    from traj_vln_mj.errors import PlanParseError

    text, error = None, None
    for attempt in range(1, retries + 2):
        text = ask()
        if not isinstance(text, str):
            error, text = f"the planner answered {type(text).__name__}, not text", repr(text)
            continue
        try:
            return text, parse(text), attempt, None
        except PlanParseError as exc:
            error = str(exc)
    return text, None, retries + 1, error


def replay_calls(
    plans: list[CallPlan],
    planner,
    *,
    instruction: str,
    mounts: dict,
    states: Recording,
    args: ReplayArgs,
) -> list[tuple[ReplayCall, CallPlan]]:
    """Ask ``planner`` on every planned call, as the episode loop does (see module docstring)."""
    from traj_vln_mj.episode import resize_rgb, uniform_history
    from traj_vln_mj.geometry import (
        denormalize_pixels,
        deproject_pixels,
        transform_points,
        world_T_base_from_pose2d,
    )
    from traj_vln_mj.grammar import LookDown, Turn, parse_stage1, parse_trajectory
    from traj_vln_mj.planners.base import Stage1Request, Stage2Request
    from traj_vln_mj.robot import PinocchioCameras
    from traj_vln_mj.robot.mounts import believed_intrinsics

    cameras = PinocchioCameras(mounts=mounts)
    images = planner.images
    history: list[np.ndarray] = []
    out: list[tuple[ReplayCall, CallPlan]] = []
    planner.reset(instruction)
    for plan in plans:
        fwd, down = plan.forward, plan.down
        call = ReplayCall(
            index=plan.index,
            forward_time=fwd.time if fwd is not None else None,
            down_time=down.time if down is not None else None,
            live_stage1=plan.live.get("stage1"),
            live_stage2=plan.live.get("stage2"),
        )
        out.append((call, plan))
        hist = [
            resize_rgb(h, images.rounded(images.history_size))
            for h in uniform_history(history, images.history_count)
        ]
        history.append(fwd.rgb)
        req1 = Stage1Request(
            instruction=instruction,
            history=tuple(hist),
            current=resize_rgb(fwd.rgb, images.rounded(images.current_size)),
            call_index=plan.index,
        )
        try:
            text, action, n, err = _ask(
                lambda r=req1: planner.stage1(r), parse_stage1, args.max_parse_retries
            )
            call.stage1_text, call.attempts["stage1"] = text, n
            if action is None:
                call.error = f"PlanParseError: {err}"
                continue
            call.stage1_parsed = (
                f"Turn({action.steps})" if isinstance(action, Turn) else type(action).__name__
            )
            if not isinstance(action, LookDown):
                continue
            if down is None:
                call.error = f"no {args.down_camera} frame was recorded for this call"
                continue
            state, gap = states.state_at(down.time)
            body = state.body if state is not None else None
            call.state_gap_s = gap if state is not None else None
            base_T_cam = cameras.base_T_cam(args.down_camera, body)
            call.base_T_cam = base_T_cam.tolist()
            req2 = Stage2Request(
                stage1=req1,
                stage1_answer=text,
                down=resize_rgb(down.rgb, images.rounded(images.down_size)),
            )
            scale = float(planner.coord_scale)
            text2, uv_norm, n2, err2 = _ask(
                lambda r=req2: planner.stage2(r),
                lambda t, s=scale: parse_trajectory(t, scale=s),
                args.max_parse_retries,
            )
            call.stage2_text, call.attempts["stage2"] = text2, n2
            if uv_norm is None:
                call.error = f"PlanParseError: {err2}"
                continue
            uv = denormalize_pixels(uv_norm, down.intrinsics)
            k = believed_intrinsics(mounts, args.down_camera, down.intrinsics)
            pts = deproject_pixels(uv, down.depth, k, base_T_cam)
            ok = np.all(np.isfinite(pts), axis=1)
            call.pixels_norm, call.pixels = uv_norm.tolist(), uv.tolist()
            call.skipped_pixels = int((~ok).sum())
            call.pixel_ok = ok.tolist()
            call.waypoints_base = pts[ok].tolist()
            if state is not None and ok.any():
                odom_T_base = world_T_base_from_pose2d(*state.odometry)
                call.waypoints_odom = transform_points(odom_T_base, pts[ok]).tolist()
        except Exception as exc:  # the planner boundary: one failed call does not end the replay
            call.error = f"{type(exc).__name__}: {exc}"
        finally:
            if plan.live:
                call.matches_live = call.stage1_text == call.live_stage1 and (
                    call.stage2_text == call.live_stage2
                )
    return out


# -- drawing --------------------------------------------------------------------------------------


def draw_call(call: ReplayCall, plan: CallPlan) -> np.ndarray:
    """The forward view with the stage-1 answer beside the down view with the trajectory and the
    waypoints' base-frame (x, y) in metres; RGB uint8."""
    import cv2

    from traj_vln_mj.recorder import draw_trajectory

    def caption(img: np.ndarray, text: str) -> np.ndarray:
        band = np.full((28, img.shape[1], 3), 255, np.uint8)
        cv2.putText(band, text[:90], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, 16)
        return np.concatenate([band, img], axis=0)

    fwd = plan.forward.rgb
    panels = [caption(fwd, f"call {call.index}: {call.stage1_text!r} -> {call.stage1_parsed}")]
    if plan.down is not None:
        down = plan.down.rgb
        if call.pixels is not None:
            uv = np.asarray(call.pixels)
            down = draw_trajectory(down, uv)
            ok_uv = uv[np.asarray(call.pixel_ok, dtype=bool)] if call.pixel_ok else uv[:0]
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
    from traj_vln_mj.atomic import atomic_write_json, jsonable, temp_dir
    from traj_vln_mj.errors import ConfigError
    from traj_vln_mj.extrinsics.outputs import encode_png
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.robot import load_mounts
    from traj_vln_mj.serve import check_servable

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
            from traj_vln_mj.errors import UnknownNameError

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
        for call, plan in results:
            call.image = f"call_{call.index:03d}.png"
            (tmp / call.image).write_bytes(encode_png(draw_call(call, plan)))
        matches = [c.matches_live for c, _ in results if c.matches_live is not None]
        atomic_write_json(
            tmp / REPLAY_FILE,
            jsonable(
                {
                    "recording": str(rec.folder),
                    "run": str(run) if run else None,
                    "planner": getattr(planner, "name", args.planner),
                    "instruction": instruction,
                    "mounts": str(mounts_path) if mounts_path else "shipped",
                    "calls": [asdict(c) for c, _ in results],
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
