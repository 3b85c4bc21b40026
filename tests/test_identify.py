"""Identification: a known response profile is recovered from a synthetic step-response log that
the response plant itself generated; the command line writes a loadable profile or refuses bad
input in one line, writing nothing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.identify import (
    fit_profile,
    load_log,
    log_from_dict,
    main,
    parse_fit,
    record_step_log,
    velocity_residuals,
)
from traj_vln_mj.control.response import (
    CommandResponse,
    FreeFloorBase,
    ResponsePlant,
    ResponseProfile,
    Sway,
    Tracking,
    load_response_profile,
)
from traj_vln_mj.errors import ConfigError

TRUE = ResponseProfile(
    command=CommandResponse(
        latency_s=0.2, dead_band_linear=0.1, dead_band_yaw=0.2, start_hold_s=0.3
    ),
    tracking=Tracking(
        gain_vx=0.7,
        gain_vy=0.6,
        gain_wz=0.9,
        tau_rise_s=0.4,
        tau_stop_s=0.2,
        accel_linear=0.5,  # binds: the first-order start slope is 0.7 * 0.5 / 0.4 = 0.875
        accel_yaw=3.0,  # never binds (slope 0.9 * 0.6 / 0.4 = 1.35): not identifiable
    ),
    sway=Sway(
        roll_amplitude_deg=3.0,
        roll_frequency_hz=0.9,
        pitch_amplitude_deg=1.2,
        pitch_frequency_hz=1.8,
        pitch_phase_deg=40.0,
    ),
    substep_s=0.02,
)

Z = (Twist(), 1.5)
#: Step responses: dead-band probes, forward, a speed change, lateral, yaw, short pulses.
SCHEDULE = [
    Z,
    (Twist(0.06), 1.5),
    Z,
    (Twist(0.14), 3.0),
    Z,
    (Twist(0.5), 4.0),
    (Twist(0.25), 2.0),
    Z,
    (Twist(0.0, 0.3), 3.0),
    Z,
    (Twist(0.0, 0.0, 0.15), 1.5),
    Z,
    (Twist(0.0, 0.0, 0.25), 2.0),
    Z,
    (Twist(0.0, 0.0, 0.6), 3.0),
    Z,
    (Twist(0.3), 0.2),
    Z,
    (Twist(0.3), 0.4),
    Z,
]


@pytest.fixture(scope="module")
def log():
    payload = record_step_log(ResponsePlant(FreeFloorBase(), TRUE), SCHEDULE)
    return log_from_dict(payload, "synthetic")


def test_the_true_profile_explains_its_own_log(log):
    assert np.abs(velocity_residuals(TRUE, [log])).max() < 1e-9
    assert np.abs(velocity_residuals(ResponseProfile(substep_s=0.02), [log])).max() > 0.05


def test_recovers_a_known_profile_from_a_synthetic_log(log):
    """Tolerances: delays within one substep (0.02 s; the model acts at substep ends), the
    start onset (latency + hold) within one substep, gains, time constants and the binding
    acceleration within 1 %, dead bands inside the bracket of the logged commands around them
    (0.06-0.14 m/s, 0.15-0.25 rad/s), the non-binding yaw acceleration at least the slope it
    never reached, sway amplitudes within 5 %, frequencies within 0.02 Hz, phase within 5 deg."""
    start = ResponseProfile(substep_s=0.02)
    fit = fit_profile([log], start, rounds=1)
    p = fit.profile
    assert fit.rms_after < 1e-4 < fit.rms_before
    assert p.command.latency_s == pytest.approx(0.2, abs=0.021)
    assert p.command.latency_s + p.command.start_hold_s == pytest.approx(0.5, abs=0.021)
    assert 0.06 < p.command.dead_band_linear < 0.14
    assert 0.15 < p.command.dead_band_yaw < 0.25
    for name in ("gain_vx", "gain_vy", "gain_wz", "tau_rise_s", "tau_stop_s", "accel_linear"):
        assert getattr(p.tracking, name) == pytest.approx(getattr(TRUE.tracking, name), rel=0.01)
    assert p.tracking.accel_yaw >= 0.9 * 0.6 / 0.4 * 0.95
    assert p.sway.roll_amplitude_deg == pytest.approx(3.0, rel=0.05)
    assert p.sway.pitch_amplitude_deg == pytest.approx(1.2, rel=0.05)
    assert p.sway.roll_frequency_hz == pytest.approx(0.9, abs=0.021)
    assert p.sway.pitch_frequency_hz == pytest.approx(1.8, abs=0.021)
    assert p.sway.pitch_phase_deg == pytest.approx(40.0, abs=5.0)
    assert p.odometry == start.odometry  # not identifiable from odometry: kept


def test_parse_fit_groups_and_names():
    assert parse_fit("sway") == {"sway"}
    assert parse_fit("tracking.gain_vx,command.latency_s") == {
        "tracking.gain_vx",
        "command.latency_s",
    }
    assert "command.dead_band_yaw" in parse_fit("command")
    with pytest.raises(ConfigError, match="tracking.gain_vz"):
        parse_fit("tracking.gain_vz")


def test_cli_writes_a_profile_the_plant_loads(tmp_path, log, capsys):
    run = tmp_path / "runs" / "a"
    run.mkdir(parents=True)
    payload = record_step_log(ResponsePlant(FreeFloorBase(), TRUE), SCHEDULE[:8])
    (run / "episode.json").write_text(json.dumps(payload))
    out = tmp_path / "fitted.toml"
    assert main([str(tmp_path / "runs"), "--out", str(out), "--fit", "tracking.gain_vx"]) == 0
    fitted = load_response_profile(out)
    assert fitted.tracking.gain_vx != load_response_profile().tracking.gain_vx
    assert math.isfinite(fitted.tracking.gain_vx)
    text = out.read_text()
    assert "gain_vx = " in text and "# identify: least squares" in text
    assert "kept from the shipped profile" in text
    assert "rms_after_m_per_s:" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda d: d / "missing", "does not exist"),
        (lambda d: (d / "x.json").write_text("{") and d / "x.json", "not JSON"),
        (lambda d: (d / "y.json").write_text('{"twists": []}') and d / "y.json", "no timed"),
        (
            lambda d: (
                (d / "z.json").write_text(
                    json.dumps(
                        {
                            "twists": [[0, 0, 0, 0], [0.1, 0, 0, 0]],
                            "odometry": [[0.2, 0, 0, 0], [0.1, 0, 0, 0], [0.3, 0, 0, 0]],
                        }
                    )
                )
                and d / "z.json"
            ),
            "backwards",
        ),
    ],
)
def test_cli_bad_logs_are_one_line_and_write_nothing(tmp_path, capsys, make, needle):
    path = make(tmp_path)
    out = tmp_path / "out.toml"
    assert main([str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err
    assert not out.exists()


def test_load_log_reads_the_recorders_columns(tmp_path):
    path = tmp_path / "episode.json"
    path.write_text(
        json.dumps(
            {
                "twists": {"columns": ["t", "vx", "vy", "wz"], "values": [[0, 0.2, 0, 0]] * 2},
                "odometry": {"columns": ["t", "x", "y", "yaw"], "values": [[0, 0, 0, 0]] * 3},
            }
        )
    )
    log = load_log(tmp_path)
    assert log.twists.shape == (2, 4) and log.odometry.shape == (3, 4) and log.body is None
    path.write_text(json.dumps({"twists": {"columns": ["t", "x"], "values": []}}))
    with pytest.raises(ConfigError, match="columns"):
        load_log(path)


@pytest.mark.parametrize("missing", ["twists", "odometry"])
def test_log_from_dict_without_a_series_is_a_config_error(missing):
    payload = {
        "twists": {"columns": ["t", "vx", "vy", "wz"], "values": [[0, 0.1, 0, 0], [1, 0.1, 0, 0]]},
        "odometry": {"columns": ["t", "x", "y", "yaw"], "values": [[0, 0, 0, 0], [1, 0.1, 0, 0]]},
    }
    del payload[missing]
    with pytest.raises(ConfigError, match="no 'twists' and 'odometry'"):
        log_from_dict(payload, "synthetic")
