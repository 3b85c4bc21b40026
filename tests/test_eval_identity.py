"""An eval run's identity (the settings a resume must match) names how results are measured."""

from __future__ import annotations

import json
from pathlib import Path

from traj_vln_mj.config_tree import CameraBlock
from traj_vln_mj.eval.__main__ import EvalArgs, identity
from traj_vln_mj.metrics import MetricsConfig
from traj_vln_mj.sensors import DepthNoise


def _args(**kw) -> EvalArgs:
    cameras = CameraBlock(**kw)
    return EvalArgs(episodes=("plain_room",), out=Path("unused"), cameras=cameras)


def test_identity_names_plant_depth_noise_and_metrics():
    ident = identity(_args())
    assert ident["plant"] == "kinematic"
    assert ident["depth_noise"] == "none"
    assert (ident["dtw"], ident["path_sampling_m"], ident["success_distance"]) == (
        MetricsConfig().dtw.value,
        MetricsConfig().path_sampling_m,
        MetricsConfig().success_distance,
    )
    noisy = identity(_args(depth_noise=True))
    assert noisy["depth_noise"]["baseline_m"] == DepthNoise().baseline_m
    assert noisy["depth_noise"]["subpixel"] == 0.08
    assert noisy["depth_noise"]["focal_px"] == 382.6  # the D435 depth imager's


def test_identity_survives_a_json_round_trip_and_tells_settings_apart():
    """run.json stores the identity as JSON; a resume compares the stored fields for equality."""
    plain, noisy = identity(_args()), identity(_args(depth_noise=True))
    assert json.loads(json.dumps(noisy)) == noisy
    assert {k for k in plain if plain[k] != noisy[k]} == {"depth_noise"}
