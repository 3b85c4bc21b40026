"""Camera geometry: conventions, projection/deprojection round trips, the paper's supervision."""

import math

import mujoco
import numpy as np
import pytest

from traj_vln_mj import geometry as g
from traj_vln_mj.errors import ConfigError


def random_pose(rng: np.random.Generator) -> np.ndarray:
    rot = g.rpy_to_matrix(rng.uniform(-math.pi, math.pi, 3) * np.array([0.5, 0.45, 1.0]))
    return g.make_transform(rot, rng.uniform(-3, 3, 3))


def random_intrinsics(rng: np.random.Generator) -> g.Intrinsics:
    w, h = int(rng.integers(160, 800)), int(rng.integers(120, 600))
    return g.Intrinsics(
        fx=rng.uniform(200, 800),
        fy=rng.uniform(200, 800),
        cx=w / 2 + rng.uniform(-20, 20),
        cy=h / 2 + rng.uniform(-20, 20),
        width=w,
        height=h,
    )


def test_frame_conversions_are_proper_rotations_with_documented_axes():
    for t in (g.MJCAM_T_CAM, g.CAMLINK_T_CAM):
        r = t[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(r) == pytest.approx(1.0)
    # optical z (forward) is MuJoCo's -z and the ROS body's +x
    np.testing.assert_array_equal(g.MJCAM_T_CAM[:3, 2], [0, 0, -1])
    np.testing.assert_array_equal(g.CAMLINK_T_CAM[:3, 2], [1, 0, 0])
    # optical y (down) is the ROS body's -z
    np.testing.assert_array_equal(g.CAMLINK_T_CAM[:3, 1], [0, 0, -1])


def test_rpy_and_quaternion_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(200):
        rpy = rng.uniform(-1.5, 1.5, 3)
        r = g.rpy_to_matrix(rpy)
        np.testing.assert_allclose(g.matrix_to_rpy(r), rpy, atol=1e-12)
        np.testing.assert_allclose(g.quat_wxyz_to_matrix(g.matrix_to_quat_wxyz(r)), r, atol=1e-12)


def test_rpy_pitch_positive_tilts_forward_axis_down():
    r = g.rpy_to_matrix((0.0, 0.8307767239493009, 0.0))
    forward = r @ np.array([1.0, 0, 0])
    assert forward[2] == pytest.approx(-math.sin(0.8307767239493009))


def test_invert_transform_matches_numpy_inverse():
    rng = np.random.default_rng(1)
    for _ in range(50):
        t = random_pose(rng)
        np.testing.assert_allclose(g.invert_transform(t), np.linalg.inv(t), atol=1e-12)


def test_intrinsics_from_fovy_matches_mujoco_convention():
    k = g.Intrinsics.from_fovy(45.0, 640, 480)
    assert k.fy == pytest.approx(240 / math.tan(math.radians(22.5)))
    assert (k.cx, k.cy) == (319.5, 239.5)
    assert k.fovy_deg == pytest.approx(45.0)
    np.testing.assert_allclose(k.K4[:3, :3], k.K)


def test_intrinsics_reject_bad_values():
    with pytest.raises(ConfigError, match="fx"):
        g.Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=10, height=10)
    with pytest.raises(ConfigError, match="fovy"):
        g.Intrinsics.from_fovy(190, 10, 10)


def test_project_deproject_round_trip_on_synthetic_depth():
    """Random poses and intrinsics: points -> pixels + z-depth -> eq. 3 -> same points (1e-6 m)."""
    rng = np.random.default_rng(2)
    for _ in range(50):
        k = random_intrinsics(rng)
        base_T_cam = random_pose(rng)
        uv = np.stack([rng.uniform(0, k.width - 1, 40), rng.uniform(0, k.height - 1, 40)], axis=1)
        z = rng.uniform(0.3, 8.0, 40)
        points_base = g.deproject_pixels(uv, z, k, base_T_cam)
        cam_points = g.transform_points(g.invert_transform(base_T_cam), points_base)
        uv2, z2 = g.project_points(cam_points, k)
        np.testing.assert_allclose(uv2, uv, atol=1e-7)
        np.testing.assert_allclose(z2, z, atol=1e-9)
        # and the paper's matrix form of eq. 3 gives the same points
        hom = np.concatenate([uv, np.ones((40, 1)), 1 / z[:, None]], axis=1)
        paper = (z[:, None] * (base_T_cam @ np.linalg.inv(k.K4) @ hom.T).T)[:, :3]
        np.testing.assert_allclose(paper, points_base, atol=1e-6)


def test_deproject_from_depth_image_uses_nearest_pixel_and_skips_nan():
    k = g.Intrinsics.from_fovy(60, 64, 48)
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[10, 20] = np.nan
    pts = g.deproject_pixels(np.array([[20.2, 9.8], [32, 24]]), depth, k, np.eye(4))
    assert np.isnan(pts[0]).all()
    np.testing.assert_allclose(pts[1, 2], 2.0)


def test_project_base_path_reports_why_points_are_dropped():
    k = g.Intrinsics.from_fovy(60, 64, 48)
    world_T_cam = g.make_transform(g.rot_x(0.0), (0, 0, 0))  # optical frame = world axes
    pts = np.array(
        [
            [0.0, 0.0, 2.0],  # kept (image centre)
            [0.0, 0.0, 2.001],  # same rounded pixel -> duplicate
            [0.0, 0.0, -1.0],  # behind
            [50.0, 0.0, 1.0],  # outside
            [0.3, 0.0, 3.0],  # occluded by the depth image below
            [0.0, 0.3, 2.0],  # kept
        ]
    )
    depth = np.full((48, 64), 10.0)
    uv_occ, _ = g.project_points(pts[4:5], k)
    c, r = np.rint(uv_occ[0]).astype(int)
    depth[r, c] = 1.0
    res = g.project_base_path(pts, world_T_cam, k, depth=depth, depth_tolerance=0.1)
    assert res.reasons == ("kept", "duplicate", "behind", "outside", "occluded", "kept")
    np.testing.assert_array_equal(res.kept, [0, 5])
    np.testing.assert_allclose(res.pixels[0], [k.cx, k.cy])


def test_project_base_path_min_pixel_gap_and_height():
    k = g.Intrinsics.from_fovy(60, 64, 48)
    pts = np.array([[0.0, 0.0, 3.0], [0.01, 0.0, 3.0], [0.5, 0.0, 3.0]])
    res = g.project_base_path(pts, np.eye(4), k, min_pixel_gap=3.0)
    assert res.reasons == ("kept", "duplicate", "kept")
    lifted = pts + np.array([0, 0, 1.0])
    res2 = g.project_base_path(lifted, np.eye(4), k, height=1.0, min_pixel_gap=3.0)
    np.testing.assert_allclose(res2.pixels, res.pixels)


def test_normalize_round_trip_and_patch_rounding():
    k = g.Intrinsics.from_fovy(60, 640, 480)
    uv = np.array([[-0.5, -0.5], [639.5, 479.5], [319.5, 239.5]])
    n = g.normalize_pixels(uv, k)
    np.testing.assert_allclose(n, [[0, 0], [1, 1], [0.5, 0.5]])
    np.testing.assert_allclose(g.denormalize_pixels(n, k), uv)
    assert g.round_to_multiple(392, 28) == 392
    assert g.round_to_multiple(392, 32) == 384
    assert g.round_to_multiple(10, 32) == 32


def test_scaled_intrinsics_preserve_rays():
    k = g.Intrinsics(fx=613.8, fy=613.9, cx=317.1, cy=248.8, width=640, height=480)
    k2 = k.scaled(320, 240)
    ray = g.pixel_rays(np.array([[100.0, 50.0]]), k)
    uv2 = (np.array([100.0, 50.0]) + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(g.pixel_rays(uv2[None], k2), ray, atol=1e-12)


def test_base_frame_from_body_keeps_yaw_only():
    body = g.make_transform(g.rpy_to_matrix((0.1, -0.2, 0.7)), (1.0, 2.0, 0.79))
    base = g.world_T_base_from_body(body)
    np.testing.assert_allclose(base[:3, 3], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(base[:3, :3], g.rot_z(g.yaw_of(body[:3, :3])))


def test_sample_depth_covers_the_whole_image_area_including_its_edges():
    depth = np.arange(12, dtype=float).reshape(3, 4) + 1
    uv = np.array([[-0.5, -0.5], [3.5, 2.5], [0.49, 0.51], [3.6, 0.0], [0.0, -0.6]])
    np.testing.assert_array_equal(g.sample_depth(depth, uv)[:3], [1.0, 12.0, 5.0])
    assert np.isnan(g.sample_depth(depth, uv)[3:]).all()
    # the plan text's bottom centre [0.5, 1.0] has depth
    k = g.Intrinsics.from_fovy(60, 4, 3)
    assert np.isfinite(g.sample_depth(depth, g.denormalize_pixels([[0.5, 1.0]], k))).all()


# --- rotations against MuJoCo's own functions -----------------------------------------------------


def _mj_quat_from_axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=np.float64), float(angle))
    return quat


def _mj_mat_of_quat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _same_rotation(q_a: np.ndarray, q_b: np.ndarray) -> None:
    """q and -q are the same rotation: compare up to sign."""
    sign = 1.0 if float(np.dot(q_a, q_b)) >= 0 else -1.0
    np.testing.assert_allclose(q_a, sign * q_b, atol=1e-12)


def test_yaw_quaternions_match_mujoco_axis_angle_about_z():
    yaws = np.array([-3.1, -math.pi / 2, -0.3, 0.0, 0.7, math.pi / 2, 3.0, 7.5])
    wxyz = g.yaw_to_quat_wxyz(yaws)
    xyzw = g.yaw_to_quat_xyzw(yaws)
    assert wxyz.shape == xyzw.shape == (len(yaws), 4)
    for yaw, q_wxyz, q_xyzw in zip(yaws, wxyz, xyzw, strict=True):
        _same_rotation(q_wxyz, _mj_quat_from_axis_angle((0.0, 0.0, 1.0), yaw))
        np.testing.assert_allclose(q_xyzw, np.roll(q_wxyz, -1), atol=1e-15)
        # the rotated x axis points along the heading
        np.testing.assert_allclose(
            _mj_mat_of_quat(q_wxyz)[:, 0], [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12
        )
        assert g.wrap_angle(g.quat_xyzw_to_yaw(q_xyzw) - yaw) == pytest.approx(0.0, abs=1e-12)
    assert g.yaw_to_quat_wxyz(0.4).shape == (4,)


def test_rpy_quaternion_matches_mujoco_composition_and_rpy_to_matrix():
    rng = np.random.default_rng(3)
    for _ in range(50):
        roll, pitch, yaw = rng.uniform(-math.pi, math.pi, 3)
        qx = _mj_quat_from_axis_angle((1.0, 0.0, 0.0), roll)
        qy = _mj_quat_from_axis_angle((0.0, 1.0, 0.0), pitch)
        qz = _mj_quat_from_axis_angle((0.0, 0.0, 1.0), yaw)
        qzy, expected = np.zeros(4), np.zeros(4)
        mujoco.mju_mulQuat(qzy, qz, qy)
        mujoco.mju_mulQuat(expected, qzy, qx)  # fixed axes x, then y, then z: qz * qy * qx
        q = g.rpy_to_quat_wxyz((roll, pitch, yaw))
        _same_rotation(q, expected)
        np.testing.assert_allclose(
            _mj_mat_of_quat(q), g.rpy_to_matrix((roll, pitch, yaw)), atol=1e-12
        )


def test_quaternion_matrix_conversions_match_mujoco():
    rng = np.random.default_rng(4)
    for _ in range(100):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(g.quat_wxyz_to_matrix(q), _mj_mat_of_quat(q), atol=1e-12)
        back = np.zeros(4)
        mujoco.mju_mat2Quat(back, g.quat_wxyz_to_matrix(q).reshape(-1))
        got = g.matrix_to_quat_wxyz(g.quat_wxyz_to_matrix(q))
        assert got[0] >= 0
        _same_rotation(got, back)
    with pytest.raises(ConfigError, match="no direction"):
        g.quat_wxyz_to_matrix((0.0, 0.0, 0.0, 0.0))


def test_wrap_angle_stays_in_half_open_range_and_keeps_the_direction():
    for angle in (-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 3 * math.pi + 0.2, 20.0):
        w = g.wrap_angle(angle)
        assert -math.pi <= w < math.pi
        assert math.cos(w) == pytest.approx(math.cos(angle), abs=1e-12)
        assert math.sin(w) == pytest.approx(math.sin(angle), abs=1e-12)


def test_resample_keeping_vertices_cuts_each_segment_into_equal_pieces():
    poly = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5]])
    pts = g.resample_path(poly, 0.3, keep_vertices=True)
    # 1 m -> 4 pieces of 0.25 m, 0.5 m -> 2 pieces of 0.25 m; every vertex kept
    np.testing.assert_allclose(
        pts,
        [[0, 0], [0.25, 0], [0.5, 0], [0.75, 0], [1, 0], [1, 0.25], [1, 0.5]],
        atol=1e-12,
    )
    assert np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)) <= 0.3
    np.testing.assert_array_equal(g.resample_path(poly[:1], 0.3, keep_vertices=True), poly[:1])
    with pytest.raises(ConfigError, match="step"):
        g.resample_path(poly, 0.0, keep_vertices=True)
