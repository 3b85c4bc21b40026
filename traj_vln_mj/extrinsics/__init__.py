"""Camera extrinsics of the G1: check a mount config, see what an error costs, fit it from RGB-D.

Modules (one concept each): :mod:`target` (the printed calibration mat: ArUco markers and a
ChArUco board at known base-frame positions), :mod:`calibration_scene` (the mat + the G1 in
MuJoCo), :mod:`detect` (OpenCV aruco detection), :mod:`frames_io` (colour PNG + 16-bit depth PNG
+ intrinsics JSON, RealSense capture), :mod:`check`, :mod:`fit` (floor plane -> height, roll,
pitch; board -> 6 DoF), :mod:`sensitivity`, :mod:`mount_edit` (perturb / write mounts),
:mod:`outputs` (atomic writes), :mod:`commands` (the CLI's work). The multi-pose calibration:
:mod:`joint_fit` (mount + mat placement from several waist poses, uncertainty, observability),
:mod:`views` (waist poses, a frame's evidence), :mod:`multi_pose` (frames of several poses from
recordings, frame folders or renders), :mod:`report` (report.md, overlays, fitted mounts),
:mod:`calibrate` (the guided procedure, coverage), :mod:`pdf` (the print-ready mat). Command
line: ``python -m traj_vln_mj.extrinsics check|fit|sensitivity|target|capture|calibrate`` (see
docs/extrinsics.md).
"""
