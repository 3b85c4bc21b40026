"""Response profiles as ranges: every shipped range has a source and holds the shipped value; the
dead band and the follower's minimum speed; seeded, uniform, independent draws; bad files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from traj_vln_mj.control.follower import FollowerConfig
from traj_vln_mj.control.profile_ranges import (
    draw_profile,
    draw_values,
    load_profile_ranges,
    ranges_from_dict,
)
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError


def test_every_shipped_range_has_a_source_and_holds_the_shipped_value():
    profile = load_response_profile()
    ranges = load_profile_ranges()
    assert len(ranges) >= 8
    for r in ranges:
        value = getattr(getattr(profile, r.section), r.key)
        assert r.low <= value <= r.high, r.name
        assert r.low < r.high and r.source.strip(), r.name


def test_the_dead_band_sits_just_under_the_speed_that_moved_the_robot():
    """Field report: 0.12 m/s did not move the G1, 0.20 m/s did; the follower's slowest command
    clears the whole range."""
    profile = load_response_profile()
    (band,) = [r for r in load_profile_ranges() if r.name == "command.dead_band_linear"]
    assert profile.command.dead_band_linear == pytest.approx(0.19)
    assert (band.low, band.high) == (0.12, 0.20)
    assert FollowerConfig().min_speed >= 0.25 > band.high


def test_draws_are_seeded_uniform_and_independent():
    ranges = load_profile_ranges()
    assert draw_values(ranges, 0, 3) == draw_values(ranges, 0, 3)
    assert draw_values(ranges, 0, 3) != draw_values(ranges, 0, 4)
    assert draw_values(ranges, 1, 3) != draw_values(ranges, 0, 3)
    samples = np.array([list(draw_values(ranges, 7, i).values()) for i in range(2000)])
    lows = np.array([r.low for r in ranges])
    highs = np.array([r.high for r in ranges])
    unit = (samples - lows) / (highs - lows)
    assert unit.min() >= 0 and unit.max() <= 1
    # uniform: mean 1/2, variance 1/12 (2000 draws: standard errors 0.0065 and 0.0019)
    np.testing.assert_allclose(unit.mean(0), 0.5, atol=0.03)
    np.testing.assert_allclose(unit.var(0), 1 / 12, atol=0.01)
    corr = np.corrcoef(unit.T) - np.eye(len(ranges))
    assert np.abs(corr).max() < 0.1  # independent


def test_a_draw_changes_the_ranged_values_only():
    base = load_response_profile()
    draw = draw_profile(2, seed=5)
    for name, value in draw.values.items():
        section, key = name.split(".")
        assert getattr(getattr(draw.profile, section), key) == value
    assert draw.profile.odometry == base.odometry
    assert draw.profile.command.command_duration_s == base.command.command_duration_s
    assert dataclasses.replace(draw.profile, command=base.command).tracking != base.tracking


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ({"wheels": {}}, r"\[wheels\] is not a profile section"),
        ({"command": {"speed": {"low": 0, "high": 1, "source": "x"}}}, "command.speed is not"),
        ({"command": {"latency_s": {"low": 0, "high": 1}}}, "must be"),
        ({"command": {"latency_s": {"low": 1, "high": 0, "source": "x"}}}, "low <= high"),
    ],
)
def test_a_bad_ranges_entry_is_one_line_naming_it(raw, match):
    with pytest.raises(ConfigError, match=match) as err:
        ranges_from_dict(raw)
    assert "\n" not in str(err.value)
