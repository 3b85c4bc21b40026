"""RealSense frame source: a synthetic recording written by the test (``rs.software_device`` +
``rs.recorder``) plays back as the simulated sensors' Frame, with the recording's intrinsics and
depth in metres; the project's writer round-trips frames exactly (mm depth)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.sensors import Frame, FrameSource

rs = pytest.importorskip("pyrealsense2", exc_type=ImportError)

W, H = 64, 48


def _rs_intrinsics(fx, fy, ppx, ppy):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fy, ppx, ppy
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


def _write_raw_recording(path, n, *, depth_units=0.00025, depth_k=(40.0, 41.0, 30.5, 22.5)):
    """A recording made directly with pyrealsense2: depth z16 in ``depth_units`` with its own
    intrinsics (not aligned: colour has others) and colour rgb8; frame i's depth is constant
    (1000 + 100 i) units with a zero (no depth) corner."""
    dev = rs.software_device()
    ds, cs = dev.add_sensor("Depth"), dev.add_sensor("Color")
    profiles = []
    for sensor, kind, fmt, bpp, k, uid in (
        (ds, rs.stream.depth, rs.format.z16, 2, depth_k, 0),
        (cs, rs.stream.color, rs.format.rgb8, 3, (50.0, 51.0, 31.25, 23.75), 1),
    ):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height = kind, 0, uid, W, H
        vs.fps, vs.bpp, vs.fmt, vs.intrinsics = 30, bpp, fmt, _rs_intrinsics(*k)
        profiles.append(sensor.add_video_stream(vs))
    ds.add_read_only_option(rs.option.depth_units, depth_units)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    profiles[0].register_extrinsics_to(profiles[1], ext)
    rec = rs.recorder(str(path), dev)
    sink = rs.frame_queue(1)
    for s, p in zip((ds, cs), profiles, strict=True):
        s.open(p)
        s.start(sink)
    for i in range(n):
        depth = np.full((H, W), 1000 + 100 * i, np.uint16)
        depth[:8, :8] = 0
        colour = np.zeros((H, W, 3), np.uint8)
        colour[..., 0] = 10 * i
        for s, p, px, bpp in ((ds, profiles[0], depth, 2), (cs, profiles[1], colour, 3)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = px, W * bpp, bpp
            f.timestamp, f.domain = 1.0e12 + 50.0 * i, rs.timestamp_domain.system_time
            f.frame_number, f.profile = i, p.as_video_stream_profile()
            s.on_video_frame(f)
    for s in (ds, cs):
        s.stop()
        s.close()
    del rec


def _close_intrinsics(a: Intrinsics, b: Intrinsics) -> None:
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=1e-6)


def test_a_synthetic_recording_plays_back_with_its_intrinsics_and_depth_in_metres(tmp_path):
    from traj_vln_mj.realsense import RealsenseFrames, RecordingEndedError

    path = tmp_path / "cam.db3"
    _write_raw_recording(path, 6)
    with RealsenseFrames.from_recordings({"head": path}) as source:
        assert isinstance(source, FrameSource)
        assert source.cameras == ("head",)
        k = source.intrinsics("head")
        assert k == Intrinsics(fx=50.0, fy=51.0, cx=31.25, cy=23.75, width=W, height=H)
        assert source.depth_scale("head") == pytest.approx(0.00025)
        frames = [source.frame("head") for _ in range(6)]
        with pytest.raises(RecordingEndedError, match="no more frames"):
            source.frame("head")
    for i, f in enumerate(frames):  # every frame, in order, none dropped
        assert isinstance(f, Frame) and f.intrinsics == k
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
        assert np.all(f.rgb[..., 0] == 10 * i)
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        assert f.time == pytest.approx(1.0e9 + 0.05 * i)
        # aligned to colour (other intrinsics): the centre keeps its depth, in metres
        z = f.depth[H // 2 - 4 : H // 2 + 4, W // 2 - 4 : W // 2 + 4]
        np.testing.assert_allclose(z, (1000 + 100 * i) * 0.00025, rtol=1e-5)
        assert np.isnan(f.depth[0, 0])  # no depth -> NaN, as the simulated sensors give
        assert f.world_T_cam is None and f.base_T_cam is None


def test_the_writer_round_trips_rendered_frames_exactly(tmp_path):
    from traj_vln_mj.realsense import RealsenseFrames, RealsenseWriter

    k = Intrinsics(fx=60.0, fy=61.0, cx=31.7, cy=24.2, width=W, height=H)
    rng = np.random.default_rng(3)
    frames = []
    for i in range(25):
        depth = rng.uniform(0.3, 6.0, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.1] = np.nan
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        frames.append(Frame(camera="head", rgb=rgb, depth=depth, intrinsics=k, time=0.1 * i))
    writer = RealsenseWriter(tmp_path / "head.db3")
    for i, f in enumerate(frames):
        writer.write(f, wall=1.7e9 + 0.1 * i)
    assert not (tmp_path / "head.db3").exists()  # partial until closed
    assert writer.close() == tmp_path / "head.db3"
    assert [p.name for p in tmp_path.iterdir()] == ["head.db3"]
    with RealsenseFrames.from_recordings({"head": tmp_path / "head.db3"}) as source:
        _close_intrinsics(source.intrinsics("head"), k)  # stored as float32
        got = [source.frame("head") for _ in frames]
    for i, (a, b) in enumerate(zip(frames, got, strict=True)):
        np.testing.assert_array_equal(b.rgb, a.rgb)
        assert np.array_equal(np.isnan(b.depth), np.isnan(a.depth))  # aligned already: unchanged
        ok = ~np.isnan(a.depth)
        assert np.max(np.abs(b.depth[ok] - a.depth[ok])) <= 0.0005 + 1e-6  # millimetres
        assert b.time == pytest.approx(1.7e9 + 0.1 * i, abs=1e-6)


def test_writer_refuses_other_suffixes_and_changing_intrinsics(tmp_path):
    from traj_vln_mj.realsense import RealsenseError, RealsenseWriter

    with pytest.raises(RealsenseError, match=r"\*\.db3"):
        RealsenseWriter(tmp_path / "head.bag")
    k = Intrinsics(fx=60.0, fy=61.0, cx=31.7, cy=24.2, width=W, height=H)
    f = Frame(camera="head", rgb=np.zeros((H, W, 3), np.uint8), depth=np.ones((H, W)), intrinsics=k)
    writer = RealsenseWriter(tmp_path / "head.db3")
    writer.write(f)
    other = Frame(
        camera="head",
        rgb=f.rgb,
        depth=f.depth,
        intrinsics=Intrinsics(fx=70.0, fy=61.0, cx=31.7, cy=24.2, width=W, height=H),
    )
    with pytest.raises(RealsenseError, match="differ"):
        writer.write(other)
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_missing_recording_is_one_line_naming_it(tmp_path):
    from traj_vln_mj.realsense import RealsenseError, RealsenseFrames

    with pytest.raises(RealsenseError, match="does not exist"):
        RealsenseFrames.from_recordings({"head": tmp_path / "nope.db3"})
    with pytest.raises(RealsenseError, match="not a RealSense recording"):
        RealsenseFrames.from_recordings({"head": tmp_path / "frames.npz"})


def test_without_pyrealsense2_the_error_names_the_install_command():
    code = (
        "import sys; sys.modules['pyrealsense2'] = None\n"
        "from traj_vln_mj.realsense import RealsenseFrames\n"
        "try:\n    RealsenseFrames.from_recordings({'head': 'x.db3'})\n"
        "except Exception as e:\n    print(type(e).__name__, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    line = out.stdout.strip()
    assert line.startswith("RealsenseError") and "pip install pyrealsense2" in line
    assert "libusb-1.0-0" in line and len(line.splitlines()) == 1


def test_a_slow_reader_gets_every_frame_and_can_stop_early(tmp_path):
    """Playback waits for its reader (not in real time): a reader that takes its time still gets
    every frame in order; closing before the end does not wait for the rest."""
    import time

    from traj_vln_mj.realsense import RealsenseFrames, RealsenseWriter

    k = Intrinsics(fx=60.0, fy=61.0, cx=31.7, cy=24.2, width=W, height=H)
    writer = RealsenseWriter(tmp_path / "head.db3")
    for i in range(30):
        rgb = np.full((H, W, 3), i, np.uint8)
        writer.write(Frame(camera="head", rgb=rgb, depth=np.ones((H, W)), intrinsics=k), wall=i)
    writer.close()
    with RealsenseFrames.from_recordings({"head": tmp_path / "head.db3"}) as source:
        seen = []
        for _ in range(30):
            seen.append(int(source.frame("head").rgb[0, 0, 0]))
            time.sleep(0.01)
    assert seen == list(range(30))
    source = RealsenseFrames.from_recordings({"head": tmp_path / "head.db3"})
    assert int(source.frame("head").rgb[0, 0, 0]) == 0
    source.close()  # 29 frames unread
