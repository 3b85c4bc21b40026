"""Camera extrinsics of the G1: check a mount config, see what an error costs, fit it from RGB-D.

Modules (one concept each): :mod:`target` (the printed calibration mat: ArUco markers and a
ChArUco board at known base-frame positions), :mod:`calibration_scene` (the mat + the G1 in
MuJoCo), :mod:`detect` (OpenCV aruco detection), :mod:`frames_io` (colour PNG + 16-bit depth PNG
+ intrinsics JSON, RealSense capture), :mod:`check`, :mod:`fit` (floor plane -> height, roll,
pitch; board -> 6 DoF), :mod:`sensitivity`, :mod:`mount_edit` (perturb / write mounts),
:mod:`outputs` (atomic writes), :mod:`commands` (the CLI's work). Command line:
``python -m traj_vln_mj.extrinsics check|fit|sensitivity|target|capture`` (see docs/extrinsics.md).
"""
