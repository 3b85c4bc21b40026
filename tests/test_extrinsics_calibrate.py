"""`extrinsics calibrate` and `extrinsics fit --poses`: the guided procedure records the waist
poses, reports coverage, fits jointly; the report and the fitted mounts say what the issue asks."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.__main__ import main
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.frames_io import write_frame
from traj_vln_mj.extrinsics.joint_fit import mount_params
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.extrinsics.views import WAIST_POSES_29DOF, render_pose_frames
from traj_vln_mj.recording import Recording
from traj_vln_mj.robot import load_mounts

DEG = math.pi / 180


@pytest.fixture(scope="module")
def wrong_path(tmp_path_factory):
    wrong = perturbed_mounts(
        load_mounts(), "head", pitch=3 * DEG, z=0.05, roll=1 * DEG, x=0.02, yaw=2 * DEG, fx=6.0
    )
    path = tmp_path_factory.mktemp("mounts") / "wrong.toml"
    path.write_text(mounts_toml(wrong, "pitch +3, z +5 cm, roll +1, x +2 cm, yaw +2, fx +6 px"))
    return path


@pytest.fixture(scope="module")
def calibrated(wrong_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "run"
    argv = ["calibrate", "--mounts", str(wrong_path), "--out", str(out)]
    argv += ["--mat-offset", "0.04", "-0.03", "4", "--depth-noise", "--image-noise", "1.5"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = main(argv)
    return out, rc, printed.getvalue()


def test_calibrate_records_the_poses_reports_coverage_and_fits(calibrated):
    out, rc, printed = calibrated
    assert rc == 0
    lines = [ln for ln in printed.splitlines() if ln.startswith("pose ")]
    assert len(lines) == len(WAIST_POSES_29DOF)
    assert "all 1 frames are from one waist pose" in lines[0]
    assert "cannot determine yaw" in lines[2]  # three yaw-only poses
    assert lines[-1].endswith("enough")
    # the recording holds every pose's frame with its joint states
    rec = Recording.open(out / "recording")
    states = [s for s in rec.states if s.event == "frame"]
    assert [round(s.body.joint_positions["waist_yaw_joint"] / DEG) for s in states] == [
        round(p.yaw / DEG) for p in WAIST_POSES_29DOF
    ]
    rep = json.loads((out / "fit" / "report.json").read_text())
    assert rep["good"] and rep["update_needed"]
    for row in rep["parameters"]:
        assert abs(row["error"]) < row["tolerance"], row
        assert row["ci95"] < row["tolerance"]
    assert rep["parameters"][6]["after"] == pytest.approx(40.0, abs=3.0)  # layout_x, mm


def test_fitted_mounts_take_the_device_intrinsics_and_record_serial_date_residuals(calibrated):
    out, _, _ = calibrated
    rep = json.loads((out / "fit" / "report.json").read_text())
    fx = rep["intrinsics"]["fx"]
    assert fx["differs"] and fx["difference"] == pytest.approx(-6.0, abs=1e-3)
    assert not rep["intrinsics"]["cx"]["differs"]
    text = (out / "fit" / "mounts.toml").read_text()
    assert "calibration.head.serial" in text and "calibration.head.date" in text
    assert "calibration.head.rms_px" in text and "calibration.head.frame_rms_px" in text
    fitted = load_mounts(out / "fit" / "mounts.toml")["head"]
    true = load_mounts()["head"]
    assert fitted.intrinsics.fx == pytest.approx(true.intrinsics.fx, abs=1e-3)
    d = mount_params(fitted.parent_T_camlink) - mount_params(true.parent_T_camlink)
    assert np.all(np.abs(d[:3]) < 0.005) and np.all(np.abs(d[3:]) < 0.2 * DEG)
    md = (out / "fit" / "report.md").read_text()
    for words in ("Verdict", "Per-frame residuals", "95 %", "fx (px)", "**differs**"):
        assert words in md
    assert (out / "fit" / "overlay_before.png").stat().st_size > 1000
    assert (out / "fit" / "overlay_after.png").stat().st_size > 1000


def test_fit_poses_from_the_recording_and_from_frame_folders(calibrated, wrong_path, tmp_path):
    out, _, _ = calibrated
    assert main(["fit", "--poses", str(out / "recording"), "--mounts", str(wrong_path),
                 "--out", str(tmp_path / "a")]) == 0  # fmt: skip
    a = json.loads((tmp_path / "a" / "report.json").read_text())
    b = json.loads((out / "fit" / "report.json").read_text())
    assert [r["after"] for r in a["parameters"]] == pytest.approx(
        [r["after"] for r in b["parameters"]], abs=1e-6
    )
    # frame folders (joints.json + pelvis.json beside each frame) work the same way
    target = CalibrationTarget()
    rig = build_rig(load_mounts(), target)
    try:
        frames = render_pose_frames(rig, "head", WAIST_POSES_29DOF[:5])
    finally:
        rig.close()
    folders = [str(write_frame(tmp_path / f"f{i}", f)) for i, f in enumerate(frames)]
    argv = ["fit", "--poses", *folders, "--mounts", str(wrong_path), "--out", str(tmp_path / "c")]
    assert main(argv) == 0
    c = json.loads((tmp_path / "c" / "report.json").read_text())
    assert c["poses"] == 5 and c["rms_px"] < 0.5


def test_single_folder_frames_input_still_fits(wrong_path, tmp_path):
    argv = ["fit", "--mounts", str(wrong_path), "--save-frames", "--out", str(tmp_path / "one")]
    assert main(argv) == 0
    argv = ["fit", "--frames", str(tmp_path / "one" / "frame"), "--mounts", str(wrong_path)]
    assert main([*argv, "--out", str(tmp_path / "two")]) == 0
    assert json.loads((tmp_path / "two" / "report.json").read_text())["mode"] == "6dof"


def test_degenerate_and_bad_requests_are_refused_with_the_reason(wrong_path, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["calibrate", "--variant", "23dof", "--out", str(out)]) == 2
    assert "--prior-sigma-mm" in capsys.readouterr().err and not out.exists()
    assert main(["fit", "--joint", "--prior-sigma-mm", "5", "--out", str(out)]) == 2
    assert "both --prior-sigma-mm and --prior-sigma-deg" in capsys.readouterr().err
    # one frame folder given as several poses: all from one waist pose
    rig = build_rig(load_mounts(), CalibrationTarget())
    try:
        (frame,) = render_pose_frames(rig, "head", WAIST_POSES_29DOF[:1])
    finally:
        rig.close()
    folder = str(write_frame(tmp_path / "f", frame))
    argv = [
        "fit",
        "--poses",
        folder,
        folder,
        folder,
        "--mounts",
        str(wrong_path),
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    assert "all 3 frames are from one waist pose" in capsys.readouterr().err
    assert not out.exists()


def test_guided_procedure_prompts_each_pose_and_records_what_the_robot_reports(tmp_path):
    """The real-robot path with stand-ins: a 'person' sets the waist when prompted, the camera
    and the state come from objects with the RealSense / SDK base interface."""
    from traj_vln_mj.extrinsics.calibrate import GuidedRobot, record_poses
    from traj_vln_mj.extrinsics.joint_fit import JointFitConfig
    from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH

    target = CalibrationTarget()
    rig = build_rig(load_mounts(), target)
    poses = iter(WAIST_POSES_29DOF)
    prompts: list[str] = []

    def person(prompt: str) -> str:
        prompts.append(prompt)
        rig.set_joints(next(poses).joints())
        return ""

    class Camera:
        def frame(self, camera, depth=True):
            return rig.render(camera)

    class Plant:
        def body_state(self):
            return rig.body_state()

    robot = GuidedRobot(frames=Camera(), plant=Plant(), camera="head", ask=person)
    lines: list[str] = []
    try:
        cov = record_poses(
            robot,
            WAIST_POSES_29DOF,
            tmp_path / "rec",
            target,
            DEFAULT_MOUNTS_PATH,
            JointFitConfig(),
            stop_when_enough=True,
            report=lines.append,
        )
    finally:
        rig.close()
    assert cov[-1].enough and len(cov) < len(WAIST_POSES_29DOF)  # stopped once enough
    assert len(prompts) == len(cov) and "yaw +18" in prompts[1] and "press Enter" in prompts[0]
    states = [s for s in Recording.open(tmp_path / "rec").states if s.event == "frame"]
    assert [s.body.joint_positions["waist_pitch_joint"] for s in states] == pytest.approx(
        [p.pitch for p in WAIST_POSES_29DOF[: len(cov)]]
    )


def test_fit_serial_option_names_the_camera_in_the_report_and_mounts(
    calibrated, wrong_path, tmp_path
):
    out, _, _ = calibrated
    argv = ["fit", "--poses", str(out / "recording"), "--mounts", str(wrong_path)]
    assert main([*argv, "--serial", "213622070142", "--out", str(tmp_path / "s")]) == 0
    assert json.loads((tmp_path / "s" / "report.json").read_text())["serial"] == "213622070142"
    assert "serial = '213622070142'" in (tmp_path / "s" / "mounts.toml").read_text()
    from traj_vln_mj.robot import load_mounts

    fitted = load_mounts(tmp_path / "s" / "mounts.toml")  # the field deploy checks
    assert fitted["head"].serial == "213622070142"
