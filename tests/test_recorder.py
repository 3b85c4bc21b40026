"""The captioned video: a fixed simulated-time frame rate, captions drawn by the one caption
function, and the down panel's placeholder before the first look-down."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.episode import CallRecord, EpisodeConfig, run_episode
from traj_vln_mj.planners import ImageConfig
from traj_vln_mj.recorder import RunRecorder
from traj_vln_mj.scene import load_scene
from traj_vln_mj.viz.caption import (
    CAPTION_HEIGHT,
    ascii_answer,
    caption_for,
    draw_caption,
    draw_placeholder,
    label_panel,
)
from traj_vln_mj.world import build_world

H, W = 96, 128  # small synthetic frames


def _decode(path) -> list[np.ndarray]:
    reader = imageio.get_reader(path)
    frames = [np.asarray(f) for f in reader]
    reader.close()
    return frames


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(a.astype(np.float32) - b.astype(np.float32))))


def _caption_region(frame: np.ndarray) -> np.ndarray:
    return frame[-CAPTION_HEIGHT:]


#: Mean absolute difference over the text pixels a decoded caption may have (H.264 blurs glyph
#: edges: a matching caption measures about 10, another call's caption 50 to 90).
TEXT_TOLERANCE = 25.0


def _text_diff(decoded: np.ndarray, expected: np.ndarray) -> float:
    """Mean absolute difference over the pixels where either caption has text (bright)."""
    a, b = decoded.astype(np.float32), expected.astype(np.float32)
    mask = (a.max(-1) > 80) | (b.max(-1) > 80)
    return float(np.abs(a - b)[mask].mean())


def test_ascii_answer_spells_out_the_arrows():
    assert ascii_answer("←←") == "<<"
    assert ascii_answer("→") == ">"
    assert ascii_answer(" ↓\n") == "DOWN"
    assert ascii_answer("STOP") == "STOP"
    assert ascii_answer(None) == ""


def test_frames_follow_a_fixed_simulated_time_grid(tmp_path):
    """Offers at 0, 0.1, 0.4, 0.8, 1.6 s give grid frames 0, 0.4, 0.8, (1.2 held), 1.6."""
    rec = RunRecorder(tmp_path / "run")
    calls: list[CallRecord] = []
    shades = {}
    for k, t in enumerate([0.0, 0.1, 0.4, 0.8, 1.6]):
        img = np.full((H, W, 3), 20 + 40 * k, np.uint8)
        shades[t] = 20 + 40 * k
        rec.add_video_frame(img, None, time_s=t, calls=calls)
        calls.append(CallRecord(index=k, pose_before=[0, 0, 0], stage1_text="←", executed="turn"))
    rec.finish_video(calls)
    frames = _decode(rec.tmp / "video.mp4")
    assert len(frames) == 5  # 0.1 s dropped (same period), 1.2 s holds the 0.8 s view
    observed = [float(np.median(f[:H, :W])) for f in frames]
    expected = [shades[0.0], shades[0.4], shades[0.8], shades[0.8], shades[1.6]]
    assert np.allclose(observed, expected, atol=6), observed
    rec.abort()


def test_the_last_view_is_shown_even_within_a_period(tmp_path):
    """A STOP answered 0.1 s after the last grid frame still gets a frame at the end."""
    rec = RunRecorder(tmp_path / "run")
    calls: list[CallRecord] = []
    rec.add_video_frame(np.zeros((H, W, 3), np.uint8), None, time_s=0.0, calls=calls)
    calls.append(CallRecord(index=0, pose_before=[0, 0, 0], stage1_text="←", executed="turn"))
    rec.add_video_frame(np.full((H, W, 3), 200, np.uint8), None, time_s=0.1, calls=calls)
    calls.append(CallRecord(index=1, pose_before=[0, 0, 0], stage1_text="STOP", executed="stop"))
    rec.finish_video(calls)
    frames = _decode(rec.tmp / "video.mp4")
    assert len(frames) == 2 and np.median(frames[-1][:H, :W]) > 190
    want = draw_caption(caption_for(calls[1], 0.1), 2 * W)
    assert _text_diff(_caption_region(frames[-1]), want) < TEXT_TOLERANCE
    rec.abort()


@pytest.fixture(scope="module")
def episode_video(tmp_path_factory):
    world = build_world(load_scene("plain_room"))
    out = tmp_path_factory.mktemp("video") / "run"
    try:
        result = run_episode(
            world,
            ScriptedPlanner(
                ["←", "↓", "STOP"], ["[0.5,0.85] [0.5,0.7]"], images=ImageConfig(history_count=2)
            ),
            EpisodeConfig(max_calls=3),
            instruction="walk to the small box",
            start=(3.0, 1.0, 1.5708),
            out_dir=out,
        )
    finally:
        world.close()
    return result, _decode(out / "video.mp4")


def test_video_frames_carry_the_caption_of_their_call(episode_video):
    """The first and last decoded frames show their own call's caption (drawn by the same
    function), and clearly not any other call's."""
    result, frames = episode_video
    assert [c.stage1_text for c in result.calls] == ["←", "↓", "STOP"]
    width = frames[0].shape[1]
    t_end = float(result.poses[-1, 0])
    for frame, own, t in ((frames[0], 0, 0.0), (frames[-1], 2, t_end)):
        region = _caption_region(frame)
        for call in result.calls:
            d = _text_diff(region, draw_caption(caption_for(call, t), width))
            if call.index == own:
                assert d < TEXT_TOLERANCE, (own, d)
            else:
                assert d > 2 * TEXT_TOLERANCE, (own, call.index, d)


def test_down_panel_says_no_view_yet_until_the_first_look_down(episode_video):
    result, frames = episode_video
    h = frames[0].shape[0] - CAPTION_HEIGHT
    w = frames[0].shape[1] // 2
    placeholder = draw_placeholder(h, w)
    assert _diff(frames[0][:h, w:], placeholder) < 6
    # after the look-down the panel shows the down view instead, labelled with its call (1)
    assert _diff(frames[-1][:h, w:], placeholder) > 20
    own = label_panel(np.zeros((h, w, 3), np.uint8), "down view of call 1")
    rows, cols = np.nonzero(own.max(-1))  # the label's box (drawn over black here)
    box = (slice(0, rows.max() + 1), slice(0, cols.max() + 1))
    own = own[box]
    other = label_panel(np.zeros((h, w, 3), np.uint8), "down view of call 0")[box]
    decoded = frames[-1][:h, w:][box]
    d_own, d_other = _text_diff(decoded, own), _text_diff(decoded, other)
    assert d_own < TEXT_TOLERANCE and d_own < 0.6 * d_other, (d_own, d_other)
