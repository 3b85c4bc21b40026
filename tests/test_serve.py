"""The planner server on loopback with the tiny VLM, and its client."""

from __future__ import annotations

import contextlib
import time

import httpx
import numpy as np
import pytest
from tiny_support import rgb, stage1_request, stage2_request, tiny_card

from traj_vln_mj.errors import PlannerError, PlanParseError
from traj_vln_mj.grammar import parse_stage1, parse_trajectory
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig
from traj_vln_mj.serve import decode_image, encode_image, serve_in_thread


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from traj_vln_mj.planners.vlm import VlmPlanner

    planner = VlmPlanner(str(tiny_card(tmp_path_factory, "qwen3vl")))
    handle = serve_in_thread(planner, max_request_bytes=2 << 20, timeout_s=60)
    yield planner, handle.url
    handle.stop()
    planner.close()


def test_health_and_remote_planner(served):
    from traj_vln_mj.planners import make_planner

    planner, url = served
    health = httpx.get(url + "/health").json()
    assert health["planner"] == planner.name and health["images"]["patch_multiple"] == 32
    remote = make_planner(url)
    assert remote.images == planner.images and remote.coord_scale == planner.coord_scale
    req = stage1_request(remote.images)
    remote.reset(req.instruction)
    text = remote.stage1(req)
    parse_stage1(text)
    assert text == planner.stage1(req)  # same answer as in-process (PNG is lossless)
    traj = remote.stage2(stage2_request(remote.images, req))
    with contextlib.suppress(PlanParseError):  # allowed by the contract
        parse_trajectory(traj, scale=remote.coord_scale)
    remote.close()


def test_malformed_requests_get_4xx_with_reason(served):
    _, url = served
    r = httpx.post(url + "/stage1", json={"history": []})
    assert r.status_code == 422 and "instruction" in r.json()["error"]
    r = httpx.post(
        url + "/stage1", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and r.json()["error"]
    r = httpx.post(url + "/stage1", json={"instruction": "x", "current": "%%%"})
    assert r.status_code == 400 and "current" in r.json()["error"]
    r = httpx.post(url + "/stage1", json={"instruction": "x", "current": "aGVsbG8="})
    assert r.status_code == 400 and "PNG or JPEG" in r.json()["error"]


def test_oversize_gets_413(served):
    _, url = served
    big = encode_image(rgb(1400, 1000, seed=3))  # random pixels: PNG barely compresses
    r = httpx.post(url + "/stage1", json={"instruction": "x", "current": big})
    assert r.status_code == 413 and "limit" in r.json()["error"]


class _Slow:
    name = "slow"
    images = ImageConfig()
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def reset(self, instruction):
        pass

    def stage1(self, request):
        time.sleep(1.5)
        return "STOP"

    def stage2(self, request):
        raise PlannerError("no down view today")

    def close(self):
        pass


def test_timeout_504_and_planner_error_500():
    from traj_vln_mj.planners.remote import RemotePlanner

    handle = serve_in_thread(_Slow(), timeout_s=0.3)
    url = handle.url
    try:
        remote = RemotePlanner(url)
        req = stage1_request(
            ImageConfig(
                history_count=1, history_size=(32, 32), current_size=(32, 32), down_size=(32, 32)
            )
        )
        with pytest.raises(PlannerError, match="504.*did not answer"):
            remote.stage1(req)
        time.sleep(1.4)  # the timed-out call still holds the planner until it returns
        with pytest.raises(PlannerError, match="500.*no down view today"):
            remote.stage2(stage2_request(remote.images, req))
    finally:
        handle.stop()
    with pytest.raises(PlannerError, match="cannot reach"):
        RemotePlanner(url, connect_timeout_s=1)


def test_image_codec_roundtrip():
    img = rgb(40, 30)
    assert np.array_equal(decode_image(encode_image(img), "x"), img)
    jpg = decode_image(encode_image(img, "jpeg"), "x")
    assert jpg.shape == img.shape and jpg.dtype == np.uint8


def test_episode_through_the_server(served):
    """A whole (short) episode of the tiny random VLM through the server on loopback."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.scene import load_scene

    _, url = served
    scene = load_scene("plain_room")
    remote = make_planner(url)
    seen = []
    result = run_episode(
        scene,
        remote,
        EpisodeConfig(max_calls=4, max_parse_retries=0),
        episode=scene.episodes[0],
        on_call=seen.append,
    )
    remote.close()
    assert 1 <= len(result.calls) <= 4 and len(seen) == len(result.calls)
    assert result.termination in ("stop", "max_calls", "parse_failure", "stuck")
    for record in result.calls:
        parse_stage1(record.stage1_text)  # constrained: stage 1 always parses
        assert record.stage1_request is not None
        if record.stage1_parsed == "LookDown":
            assert record.stage2_text is not None


class _Decoder:
    """A cancellable fake VLM: ``stage1`` 'decodes' up to 3000 steps of 10 ms, checking
    ``cancel`` at every step like the VLM's stopping criterion; ``reset`` can raise."""

    name = "decoder"
    images = ImageConfig(
        history_count=1, history_size=(32, 32), current_size=(32, 32), down_size=(32, 32)
    )
    coord_scale = 1.0

    def __init__(self) -> None:
        self.cancel = None
        self.steps: list[int] = []
        self.fail_reset = False

    def reset(self, instruction):
        if self.fail_reset:
            raise RuntimeError("reset exploded")

    def stage1(self, request):
        if request.instruction == "quick":
            return "STOP"
        for step in range(3000):
            if self.cancel is not None and self.cancel.is_set():
                self.steps.append(step)
                return "←"
            time.sleep(0.01)
        self.steps.append(3000)
        return "STOP"

    def stage2(self, request):
        return "[0.5,0.5]"

    def close(self):
        pass


def test_timed_out_call_is_cancelled_and_the_next_request_is_served():
    from traj_vln_mj.planners.remote import RemotePlanner

    planner = _Decoder()
    handle = serve_in_thread(planner, timeout_s=0.3)
    try:
        remote = RemotePlanner(handle.url, timeout_s=20)
        req = stage1_request(planner.images)
        with pytest.raises(PlannerError, match="504.*did not answer"):
            remote.stage1(req)
        # served at once: the slow call stopped at its next step and released the planner
        quick = stage1_request(planner.images, instruction="quick")
        assert remote.stage1(quick) == "STOP"
        assert len(planner.steps) == 1 and planner.steps[0] < 3000  # cancelled part-way
        assert planner.cancel is None  # the event is the call's own, removed after it
        remote.close()
    finally:
        handle.stop()


def test_every_error_path_answers_json():
    planner = _Decoder()
    handle = serve_in_thread(planner)
    try:
        planner.fail_reset = True
        r = httpx.post(handle.url + "/reset", json={"instruction": "x"})
        assert r.status_code == 500 and "RuntimeError: reset exploded" in r.json()["error"]
        r = httpx.post(handle.url + "/reset", json={"instruction": 3})
        assert r.status_code == 422 and "instruction" in r.json()["error"]
        r = httpx.get(handle.url + "/nowhere")
        assert r.status_code == 404 and r.json() == {"error": "Not Found"}
        r = httpx.get(handle.url + "/stage1")
        assert r.status_code == 405 and r.json()["error"]
        planner.fail_reset = False
        assert httpx.post(handle.url + "/reset", json={}).json() == {"status": "ok"}
    finally:
        handle.stop()


def test_privileged_planners_are_refused_at_start(capsys):
    from traj_vln_mj.errors import ConfigError
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.serve import create_app, main

    for spec in ("teacher", "pixel-goal"):
        with pytest.raises(ConfigError, match="privileged"):
            create_app(make_planner(spec))
    assert main(["--planner", "teacher", "--port", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'teacher' is privileged" in err[0]


def test_the_vlm_stops_decoding_when_cancelled(served):
    """The VLM's cancellation hook: a set event ends generate at its first step."""
    import threading

    planner, _ = served
    req = stage2_request(planner.images, stage1_request(planner.images))
    planner.stage2(req)
    free = planner.last_call["new_tokens"]
    planner.cancel = threading.Event()
    planner.cancel.set()
    try:
        planner.stage2(req)
    finally:
        planner.cancel = None
    assert planner.last_call["new_tokens"] == 1 < free
