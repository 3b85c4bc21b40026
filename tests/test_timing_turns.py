"""Turns and stops that settle (acceptance b): a turn that ignores the controller's latency and
coast overshoots by more than 5 degrees on the response plant; the shipped follower, predicting
them from the believed profile and correcting on odometry once settled, settles 15, 30, 45 and
90 degree turns within max(2 deg, 5 %) on the response and the physics plants."""

from __future__ import annotations

import pytest

from tests.timing_support import Scripted, plain_episode, plain_world
from traj_vln_mj.episode import EpisodeConfig, run_episode

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")

#: 15, 30, 45 and 90 degrees, alternating sides, then STOP.
TURNS = ["←", "→→", "←←←", "→→→→→→", "STOP"]
COMMANDED = [15.0, 30.0, 45.0, 90.0]


def _turns(world, **config) -> list[dict]:
    result = run_episode(
        world,
        Scripted(TURNS),
        EpisodeConfig(max_calls=len(TURNS), **config),
        episode=plain_episode(),
        video=False,
    )
    turns = [c.turn for c in result.calls if c.turn is not None]
    assert [round(abs(t["commanded_deg"])) for t in turns] == COMMANDED
    assert result.metrics.turn_error_deg["max"] == pytest.approx(max(t["error_deg"] for t in turns))
    return turns


def _within(turns) -> list[bool]:
    return [t["error_deg"] <= max(2.0, 0.05 * abs(t["commanded_deg"])) for t in turns]


@pytest.fixture(scope="module")
def response_world():
    w = plain_world("response")
    yield w
    w.close()


def test_an_uncompensated_turn_overshoots_on_the_response_plant(response_world):
    turns = _turns(response_world, coast_prediction=False)
    assert turns[0]["overshoot_deg"] > 5.0
    assert turns[0]["error_deg"] > 5.0


def test_the_shipped_follower_settles_every_turn_on_the_response_plant(response_world):
    turns = _turns(response_world)
    assert all(_within(turns)), turns


def test_the_shipped_follower_settles_every_turn_on_the_physics_plant():
    pytest.importorskip("onnxruntime")
    from traj_vln_mj.control.locomotion import require_policy

    try:
        require_policy()
    except Exception as exc:  # the physics extra is optional
        pytest.skip(str(exc))
    w = plain_world("physics")
    try:
        turns = _turns(w)
    finally:
        w.close()
    assert all(_within(turns)), turns
