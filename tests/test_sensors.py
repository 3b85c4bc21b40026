"""Off-screen RGB-D against analytic truth: a flat floor's depth and a floor marker's pixel."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from traj_vln_mj.geometry import (
    invert_transform,
    pixel_rays,
    project_base_path,
    transform_points,
)
from traj_vln_mj.robot import RobotState, attach_robot, load_mounts
from traj_vln_mj.sensors import CameraSpec, DepthNoise, RgbdSensors

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")

MARKER_BASE = np.array([1.1, 0.12, 0.0])  # floor point in front of the robot (base frame, m)


def _floor_world(marker_world: np.ndarray | None = None):
    mounts = load_mounts()
    spec = mujoco.MjSpec()
    spec.worldbody.add_light(
        pos=[0, 0, 5], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    )
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 0.1], rgba=[0.6, 0.6, 0.6, 1]
    )
    if marker_world is not None:
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.02, 0.02, 0.0005],
            pos=[marker_world[0], marker_world[1], 0.0005],
            rgba=[1, 0, 0, 1],
        )
    attach_robot(spec, mounts)
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    model = spec.compile()
    model.vis.map.znear = 0.02 / model.stat.extent
    data = mujoco.MjData(model)
    robot = RobotState(model, data)
    robot.set_base_pose2d(0.3, -0.2, 0.4)
    cams = {
        n: CameraSpec(name=n, intrinsics=m.intrinsics, depth_min=0.05, depth_max=50.0)
        for n, m in mounts.items()
    }
    return model, data, robot, RgbdSensors(model, cams)


def _plane_depth(world_T_cam: np.ndarray, k) -> np.ndarray:
    """Analytic z-depth of the plane z = 0 at every pixel centre (NaN where the ray misses it)."""
    vv, uu = np.mgrid[0 : k.height, 0 : k.width]
    rays = pixel_rays(np.stack([uu.ravel(), vv.ravel()], 1).astype(float), k)  # z = 1
    dirs = rays @ world_T_cam[:3, :3].T
    t = -world_T_cam[2, 3] / dirs[:, 2]
    t[(dirs[:, 2] >= 0)] = np.nan
    return t.reshape(k.height, k.width)


@pytest.mark.parametrize("camera", ["head", "neck"])
def test_floor_depth_matches_the_analytic_plane(camera):
    model, data, robot, sensors = _floor_world()
    frame = sensors.render(data, camera)
    truth = _plane_depth(frame.world_T_cam, frame.intrinsics)
    ok = np.isfinite(truth) & np.isfinite(frame.depth) & (truth < 3.0)
    assert ok.sum() > 10_000, "the camera should see plenty of floor"
    err = np.abs(frame.depth[ok] - truth[ok])
    # 1 mm at 2 m; depth-buffer quantisation grows with z^2
    tol = 1e-3 * np.maximum(1.0, (truth[ok] / 2.0) ** 2)
    assert np.all(err <= tol), f"max error {err.max() * 1000:.3f} mm"
    near2 = ok & (np.abs(truth - 2.0) < 0.1)
    if near2.any():
        assert np.abs(frame.depth[near2] - truth[near2]).max() < 1e-3
    # the camera pose the frame carries is the robot's (MuJoCo camera -> optical frame)
    np.testing.assert_allclose(frame.world_T_cam, robot.world_T_cam(camera), atol=1e-9)
    sensors.close()


def test_floor_marker_appears_where_project_base_path_predicts():
    _, data0, robot0, s0 = _floor_world()
    world_T_base = robot0.world_T_base()
    s0.close()
    marker_world = transform_points(world_T_base, MARKER_BASE[None])[0]
    _, data, robot, sensors = _floor_world(marker_world)
    frame = sensors.render(data, "head")
    red = (frame.rgb[..., 0] > 150) & (frame.rgb[..., 1] < 60) & (frame.rgb[..., 2] < 60)
    assert red.sum() > 20
    rows, cols = np.nonzero(red)
    seen = np.array([cols.mean(), rows.mean()])
    pred = project_base_path(marker_world[None], frame.world_T_cam, frame.intrinsics)
    assert pred.reasons == ("kept",)
    assert np.linalg.norm(pred.pixels[0] - seen) < 1.0
    # and the round trip back through the rendered depth lands on the marker (base frame)
    from traj_vln_mj.geometry import deproject_pixels

    base_T_cam = invert_transform(robot.world_T_base()) @ frame.world_T_cam
    back = deproject_pixels(seen[None], frame.depth, frame.intrinsics, base_T_cam)[0]
    assert np.linalg.norm(back[:2] - MARKER_BASE[:2]) < 0.01
    sensors.close()


def test_out_of_range_depth_is_nan_and_renderers_are_reused():
    model, data, robot, _ = _floor_world()
    k = load_mounts()["neck"].intrinsics
    sensors = RgbdSensors(
        model, {"neck": CameraSpec(name="neck", intrinsics=k, depth_min=0.3, depth_max=4.0)}
    )
    a = sensors.render(data, "neck")
    assert np.isnan(a.depth[:100]).all(), "the sky (no geometry) and far floor must be NaN"
    finite = a.depth[np.isfinite(a.depth)]
    assert finite.size and finite.max() <= 4.0
    renderer = sensors._renderers[(k.width, k.height)]
    sensors.render(data, "neck")
    assert sensors._renderers[(k.width, k.height)] is renderer and len(sensors._renderers) == 1
    sensors.close()


def test_depth_noise_follows_the_stereo_model():
    model, data, robot, _ = _floor_world()
    k = load_mounts()["head"].intrinsics
    noise = DepthNoise()
    clean = RgbdSensors(model, {"head": CameraSpec(name="head", intrinsics=k, depth_max=50)})
    noisy = RgbdSensors(
        model, {"head": CameraSpec(name="head", intrinsics=k, depth_max=50, noise=noise)}, seed=3
    )
    z0 = clean.render(data, "head").depth
    z1 = noisy.render(data, "head").depth
    ok = np.isfinite(z0) & np.isfinite(z1)
    # the depth imager's focal length (not the colour camera's k.fx) at this width
    ratio = (z1[ok] - z0[ok]) / noise.std(z0[ok], noise.focal_for_width(k.width))
    assert abs(ratio.mean()) < 0.05 and abs(ratio.std() - 1.0) < 0.05
    clean.close()
    noisy.close()
