"""The plan grammar: accepted and rejected answers, round trips, fuzzing."""

import contextlib

import numpy as np
import pytest

from traj_vln_mj.errors import PlanParseError
from traj_vln_mj.grammar import (
    LookDown,
    Stop,
    Turn,
    format_stage1,
    format_trajectory,
    parse_stage1,
    parse_trajectory,
)


@pytest.mark.parametrize(
    ("text", "action"),
    [
        ("STOP", Stop()),
        (" STOP\n", Stop()),
        ("↓", LookDown()),
        ("←", Turn(1)),
        ("→→→", Turn(-3)),
        ("← ← ←", Turn(3)),
    ],
)
def test_stage1_accepts(text, action):
    assert parse_stage1(text) == action


@pytest.mark.parametrize(
    "text", ["", "   ", "stop", "STOP.", "↓↓", "←→", "go left", "STOP ↓", "←" * 37, "↑"]
)
def test_stage1_rejects_with_specific_error(text):
    with pytest.raises(PlanParseError):
        parse_stage1(text)


def test_stage1_round_trip():
    for action in (Stop(), LookDown(), Turn(4), Turn(-2)):
        assert parse_stage1(format_stage1(action)) == action
    assert Turn(2).angle_rad == pytest.approx(np.radians(30))


def test_trajectory_accepts_whitespace_and_scales():
    pts = parse_trajectory(" [0.5,1.0]  [ 0.45 , 0.8 ]\n[0.4,0.600] ")
    np.testing.assert_allclose(pts, [[0.5, 1.0], [0.45, 0.8], [0.4, 0.6]])
    ints = parse_trajectory("[500,1000] [450,800]", scale=1000)
    np.testing.assert_allclose(ints, [[0.5, 1.0], [0.45, 0.8]])


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("", "empty"),
        ("[0.5,0.5", "unbalanced"),
        ("[0.5,0.5]]", "unbalanced"),
        ("[nan,0.5]", "not a point"),
        ("[0.5,1.5]", "outside"),
        ("[-0.1,0.5]", "outside"),
        ("[0.5,0.5] and then", "not a point"),
        ("[0.5;0.5]", "not a point"),
        ("[0.5,0.5][0.4,0.4]", "separated"),
        ("[1e400,0.5]", "outside"),
        ("[0.5]", "not a point"),
    ],
)
def test_trajectory_rejects(text, why):
    with pytest.raises(PlanParseError, match=why):
        parse_trajectory(text)


def test_trajectory_format_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (7, 2))
    np.testing.assert_allclose(parse_trajectory(format_trajectory(pts)), pts, atol=5e-4)
    text = format_trajectory(pts, scale=1000, decimals=0)
    assert "." not in text
    np.testing.assert_allclose(parse_trajectory(text, scale=1000), pts, atol=5e-4)


def test_fuzzed_strings_raise_only_parse_errors():
    rng = np.random.default_rng(1)
    alphabet = list("[],. 0123456789-+eE\nnaSTOP↓←→x")
    for _ in range(3000):
        text = "".join(rng.choice(alphabet, size=int(rng.integers(0, 30))))
        for parse in (parse_stage1, parse_trajectory):
            with contextlib.suppress(PlanParseError):
                parse(text)
    # mutate valid answers too
    valid = format_trajectory(rng.uniform(0, 1, (5, 2)))
    for _ in range(2000):
        chars = list(valid)
        i = int(rng.integers(0, len(chars)))
        chars[i] = str(rng.choice(alphabet))
        try:
            out = parse_trajectory("".join(chars))
            assert out.shape[1] == 2 and np.all((out >= 0) & (out <= 1))
        except PlanParseError:
            pass
