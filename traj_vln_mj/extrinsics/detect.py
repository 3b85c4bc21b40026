"""Detect the calibration target in a colour image (OpenCV aruco) and pair pixels with base points.

Floor markers give their four outer corners (ArUco order TL, TR, BR, BL); the ChArUco board gives
its chessboard corners (sub-pixel, the most precise points). Pixels are undistorted to the ideal
pinhole model of the frame's intrinsics when the frame carries distortion coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from traj_vln_mj.extrinsics.frames_io import RgbdFrame, undistort_pixels
from traj_vln_mj.extrinsics.target import CalibrationTarget


@dataclass(frozen=True)
class Detections:
    """What was found in one image (pixels: OpenCV convention, undistorted).

    ``markers``: floor marker id -> (4, 2) corner pixels (TL, TR, BR, BL).
    ``board_ids`` / ``board_corners``: (M,) ChArUco corner ids and (M, 2) pixels.
    """

    markers: dict[int, np.ndarray]
    board_ids: np.ndarray
    board_corners: np.ndarray

    @property
    def n_points(self) -> int:
        """Number of detected 2D points (4 per marker plus board corners)."""
        return 4 * len(self.markers) + len(self.board_ids)


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def detect_target(frame: RgbdFrame, target: CalibrationTarget) -> Detections:
    """Detect floor markers and ChArUco corners of ``target`` in ``frame.rgb``."""
    gray = _gray(frame.rgb)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(target.cv_dictionary(), params)
    corners, ids, _ = detector.detectMarkers(gray)
    known = {m.id for m in target.markers}
    markers: dict[int, np.ndarray] = {}
    if ids is not None:
        for c, i in zip(corners, ids.ravel(), strict=True):
            if int(i) in known:
                markers[int(i)] = undistort_pixels(frame, c.reshape(4, 2))
    board_ids = np.zeros(0, dtype=int)
    board_corners = np.zeros((0, 2))
    if target.board is not None:
        charuco = cv2.aruco.CharucoDetector(target.cv_board())
        charuco.setDetectorParameters(params)
        cc, ci, _, _ = charuco.detectBoard(gray)
        if ci is not None and len(ci):
            board_ids = ci.ravel().astype(int)
            board_corners = undistort_pixels(frame, cc.reshape(-1, 2))
    return Detections(markers=markers, board_ids=board_ids, board_corners=board_corners)


def correspondences(
    det: Detections, target: CalibrationTarget
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(uv (N, 2) pixels, base points (N, 3) metres, labels) of every detected target point."""
    uv, pts, labels = [], [], []
    known = target.marker_corners_base()
    for mid in sorted(det.markers):
        uv.append(det.markers[mid])
        pts.append(known[mid])
        labels += [f"marker{mid}.{c}" for c in ("tl", "tr", "br", "bl")]
    if len(det.board_ids):
        board = target.board_corners_base()
        uv.append(det.board_corners)
        pts.append(board[det.board_ids])
        labels += [f"board.{i}" for i in det.board_ids]
    if not uv:
        return np.zeros((0, 2)), np.zeros((0, 3)), []
    return np.concatenate(uv), np.concatenate(pts), labels
