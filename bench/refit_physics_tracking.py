"""Refit the response profile's tracking to the physics plant with its command front end.

    python bench/refit_physics_tracking.py [--out fitted.toml]

Records :data:`~traj_vln_mj.control.identify.STEP_SCHEDULE` from the physics plant (flat floor,
no odometry drift, Unitree's command front end in front of the policy: what a real G1's
controller would be if the policy were its gait) with ``record_step_log(..., dt=0.02)`` and fits
``command.latency_s``, ``command.start_hold_s`` and ``tracking`` with
:func:`~traj_vln_mj.control.identify.fit_profile` from the shipped profile. Prints ``name:
value`` lines: the residual RMS before and after (m/s) and every fitted value next to the shipped
one. The shipped ``[command]`` keeps the field report (the fitted latency and hold describe the
policy); the tracking values are what ``response.toml`` takes from such a fit.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    import mujoco

    from traj_vln_mj.control.identify import (
        STEP_SCHEDULE,
        fit_profile,
        log_from_dict,
        parse_fit,
        record_step_log,
    )
    from traj_vln_mj.control.odometry import OdometryDriftConfig
    from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
    from traj_vln_mj.control.response import load_response_profile, profile_to_toml
    from traj_vln_mj.robot import attach_robot
    from traj_vln_mj.robot.physics_model import make_physics_ready

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[60, 60, 0.1])
    attach_robot(spec, {})
    make_physics_ready(spec)
    model = spec.compile()
    config = PhysicsPlantConfig(odometry=OdometryDriftConfig())
    plant = PhysicsPlant(model, mujoco.MjData(model), None, config=config)
    logs = [
        log_from_dict(record_step_log(plant, schedule, dt=0.02), f"step log {k}")
        for k, schedule in enumerate(STEP_SCHEDULE)
    ]
    shipped = load_response_profile()
    fit = fit_profile(
        logs, shipped, fit=parse_fit("command.latency_s,command.start_hold_s,tracking")
    )
    print(f"rms_before_mps: {fit.rms_before:.4f}")
    print(f"rms_after_mps: {fit.rms_after:.4f}")
    for section in ("command", "tracking"):
        for f in dataclasses.fields(getattr(fit.profile, section)):
            new = getattr(getattr(fit.profile, section), f.name)
            old = getattr(getattr(shipped, section), f.name)
            if new != old:
                print(f"{section}.{f.name}: {new:.4f} (shipped {old:.4f})")
    if args.out is not None:
        args.out.write_text(profile_to_toml(fit.profile, fit.notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
