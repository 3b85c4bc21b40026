"""D435-like depth against the formula and the rendered geometry: the depth imager's noise at a
flat wall, its spatial correlation, and the invalid band beside a box edge."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.sensors import CameraSpec, DepthNoise, RgbdSensors, occlusion_band

W, H = 640, 480
FOVY = math.degrees(2 * math.atan(H / 2 / 613.9))  # the D435 colour camera's fy at 640x480
WALL_Z, BOX_Z = 2.0, 1.0


def _sensors(*, box: bool, noise: DepthNoise | None, seed: int = 0):
    """A camera at the origin looking down -z at a wall 2 m away; optionally a box face 1 m
    away covering the right half of the image (its left edge on the optical axis)."""
    spec = mujoco.MjSpec()
    spec.worldbody.add_light(pos=[0, 0, 1], dir=[0, 0, -1])
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[20, 20, 0.01], pos=[0, 0, -WALL_Z - 0.01]
    )
    if box:
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX, size=[5, 5, 0.01], pos=[5, 0, -BOX_Z - 0.01]
        )
    spec.worldbody.add_camera(name="cam", pos=[0, 0, 0], fovy=FOVY)
    spec.visual.global_.offwidth, spec.visual.global_.offheight = W, H
    model = spec.compile()
    model.vis.map.znear = 0.05 / model.stat.extent
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    k = Intrinsics.from_fovy(FOVY, W, H)
    cams = {"cam": CameraSpec(name="cam", intrinsics=k, depth_min=0.1, depth_max=10, noise=noise)}
    return RgbdSensors(model, cams, seed=seed), data, k


def test_std_at_a_flat_wall_is_the_depth_imagers_formula():
    noise = DepthNoise()
    sensors, data, k = _sensors(box=False, noise=noise)
    z = sensors.render(data, "cam").depth
    sensors.close()
    err = z[np.isfinite(z)] - WALL_Z
    expected = WALL_Z**2 * 0.08 / (382.6 * 0.05)  # 16.7 mm: the depth imager's f, 640 px
    assert err.size > 0.99 * W * H  # a flat wall has no invalid pixels
    assert abs(err.mean()) < 0.1 * expected
    assert err.std() == pytest.approx(expected, rel=0.10)
    # the colour camera's focal length (613.9 px here) would give 1.6 times less
    assert err.std() > 1.3 * WALL_Z**2 * 0.08 / (k.fy * 0.05)


def test_noise_is_spatially_correlated_over_more_than_a_pixel():
    sensors, data, _ = _sensors(box=False, noise=DepthNoise())
    err = sensors.render(data, "cam").depth - WALL_Z
    sensors.close()
    err = err - np.nanmean(err)

    def corr(lag: int) -> float:
        a, b = err[:, :-lag].ravel(), err[:, lag:].ravel()
        return float(np.mean(a * b) / np.var(err))

    # correlation length (autocorrelation down to 1/e) above one pixel
    assert corr(1) > math.exp(-1)
    assert corr(8) < 0.1
    # the white-noise setting is not correlated (the check can fail)
    sensors, data, _ = _sensors(box=False, noise=DepthNoise(correlation_px=0.0))
    white = sensors.render(data, "cam").depth - WALL_Z
    sensors.close()
    white = white - np.nanmean(white)
    assert abs(np.mean(white[:, :-1] * white[:, 1:]) / np.var(white)) < 0.05


def test_invalid_band_beside_a_box_edge_matches_the_stereo_geometry():
    sensors, data, k = _sensors(box=True, noise=DepthNoise(edge_relative=0.0))
    clean, _, _ = _sensors(box=True, noise=None)
    z = sensors.render(data, "cam").depth
    z0 = clean.render(data, "cam").depth
    sensors.close()
    clean.close()
    band = k.fx * 0.05 * (1 / BOX_Z - 1 / WALL_Z)  # 15.3 px left of the foreground edge
    for row in (60, H // 2, H - 60):
        fg = np.flatnonzero(np.abs(z0[row] - BOX_Z) < 1e-3)
        edge = int(fg.min())  # first column of the box face
        assert abs(edge - k.cx) <= 1.0
        left = np.isnan(z[row, :edge])[::-1]  # from the edge leftward
        width = int(np.argmin(left)) if not left.all() else edge
        assert band - 1.0 <= width <= band + 1.0
        assert not np.isnan(z[row, : edge - int(band) - 2]).any()  # the wall further left
        assert not np.isnan(z[row, edge:]).any()  # the box face itself is seen by both
    # the discontinuity filter also drops the pixels on the edge itself
    sensors, data, _ = _sensors(box=True, noise=DepthNoise())
    z = sensors.render(data, "cam").depth
    sensors.close()
    assert np.isnan(z[H // 2, edge]) and not np.isnan(z[H // 2, edge + 3 :]).any()


def test_occlusion_band_closed_form():
    """A step from 2 m to 1 m at column 50: f*B*(1/1 - 1/2) pixels to its left are hidden."""
    z = np.full((3, 100), 2.0)
    z[:, 50:] = 1.0
    mask = occlusion_band(z, 40.0 * 1.0)  # f*B = 40 px*m: band 20 px
    assert mask[:, 30:50].all() and not mask[:, :29].any() and not mask[:, 50:].any()
    # a step down (near to far) hides nothing
    assert not occlusion_band(z[:, ::-1].copy(), 40.0).any()
