"""The planner server's call queue: bounds (503), robot priority, turns, batches, disconnects,
stage-1 caches per session, /health, request ids, graceful shutdown.

Fake planners held by ``threading.Event`` gates make every ordering deterministic: a "hold" call
keeps the planner busy until the test releases it, and the test waits (bounded) until the queue
holds exactly the calls it submitted before it lets the planner go.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from tests.twin_support import wait_until
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.planners import wire
from traj_vln_mj.planners.auth import server_tokens
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig, Stage1Request, Stage2Request
from traj_vln_mj.planners.session_cache import SessionCache, SessionCacheConfig, Stage1Cache
from traj_vln_mj.serve import ACCESS_LOG, _AccessFormatter, serve_in_thread
from traj_vln_mj.serve_queue import QueueConfig, ShuttingDownError

SMALL = ImageConfig(
    history_count=1, history_size=(16, 16), current_size=(16, 16), down_size=(16, 16)
)


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (16, 16, 3), dtype=np.uint8)


def _request(instruction: str, seed: int = 0, call_index: int = 0) -> Stage1Request:
    return Stage1Request(
        instruction=instruction,
        history=(_image(seed + 1000),),
        current=_image(seed),
        call_index=call_index,
    )


def _text(request: Stage1Request) -> str:
    """The fakes' answer: depends on the pixels, so a mixed-up batch gives wrong answers."""
    return "←" * (1 + int(request.current.astype(np.int64).sum()) % 5)


class _Gated:
    """A cancellable fake planner: a stage-1 call whose instruction starts with ``hold`` waits
    for :attr:`release` (or its cancel event); every call is recorded in :attr:`order`."""

    name = "gated"
    images = SMALL
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def __init__(self) -> None:
        self.cancel: threading.Event | None = None
        self.order: list[str] = []
        self.holding = threading.Event()
        self.release = threading.Event()
        self.cancelled_holds = 0

    def reset(self, instruction: str) -> None:
        self.order.append(f"reset:{instruction}")

    def stage1(self, request: Stage1Request) -> str:
        self._see(request)
        return _text(request)

    def stage2(self, request: Stage2Request) -> str:
        self.order.append(f"2:{request.stage1.instruction}")
        return f"[0.{1 + len(request.stage1_answer)},0.5]"

    def _see(self, request: Stage1Request) -> None:
        self.order.append(request.instruction)
        if request.instruction.startswith("hold"):
            self.holding.set()
            while not self.release.wait(0.002):  # the VLM checks its event at every step too
                if self.cancel is not None and self.cancel.is_set():
                    self.cancelled_holds += 1
                    return

    def close(self) -> None:
        pass


class _GatedBatch(_Gated):
    """:class:`_Gated` with the batch form; :attr:`batches` records each batch's sessions."""

    def __init__(self) -> None:
        super().__init__()
        self.batches: list[list[str]] = []

    def stage1_batch(self, requests) -> list[str]:
        self.batches.append([r.session for r in requests])
        for r in requests:
            self._see(r.request)
        return [_text(r.request) for r in requests]

    def stage2_batch(self, requests) -> list[str]:
        self.batches.append([r.session for r in requests])
        return [self.stage2(r.request) for r in requests]


class _CacheKeeping(_GatedBatch):
    """:class:`_GatedBatch` with the stage-1 cache hook: each stage 1 leaves a cache of
    ``NBYTES``; :attr:`offered` records, per stage 2, the cache the server handed back."""

    NBYTES = 1000

    def __init__(self) -> None:
        super().__init__()
        self.left: dict[str, Stage1Cache] = {}
        self.given: dict[str, Stage1Cache] = {}
        self.offered: list[tuple[str, object]] = []

    def stage1_batch(self, requests) -> list[str]:
        texts = super().stage1_batch(requests)
        for r in requests:
            kv = ("kv", r.session, r.call_index)
            self.left[r.session] = Stage1Cache(r.call_index, kv, self.NBYTES)
        return texts

    def stage2_batch(self, requests) -> list[str]:
        for r in requests:
            cache = self.given.pop(r.session, None)
            self.offered.append((r.session, None if cache is None else cache.value))
        return super().stage2_batch(requests)

    def pop_stage1_cache(self, session: str) -> Stage1Cache | None:
        return self.left.pop(session, None)

    def put_stage1_cache(self, session: str, cache: Stage1Cache) -> None:
        self.given[session] = cache


def _until(predicate, what: str, timeout_s: float = 10.0) -> None:
    """Wait (bounded) until ``predicate()`` holds."""
    if not wait_until(predicate, timeout_s, interval=0.002):
        pytest.fail(f"timed out waiting until {what}")


class _Post(threading.Thread):
    """One POST in a thread (its client blocks until the server answers): ``.response``."""

    def __init__(self, url: str, path: str, body: dict, headers: dict | None = None) -> None:
        super().__init__(daemon=True)
        self.args_ = (url + path, body, headers or {})
        self.response: httpx.Response | None = None
        self.start()

    def run(self) -> None:
        url, body, headers = self.args_
        self.response = httpx.post(url, json=body, headers=headers, timeout=30)

    def result(self) -> httpx.Response:
        self.join(30)
        assert self.response is not None, "the call did not return"
        return self.response


def _body1(instruction: str, seed: int = 0, call_index: int = 0) -> dict:
    return wire.stage1_body(_request(instruction, seed, call_index)).model_dump()


def _queued(handle, n: int, robots: int | None = None):
    stats = handle.app.queue.stats
    what = f"{n} calls wait" + (f", {robots} of robots" if robots is not None else "")
    _until(lambda: stats().queued == n and robots in (None, stats().robot_queued), what)


def _submit_in_order(handle, url: str, calls: list[tuple[str, dict]]) -> list[_Post]:
    """POST each ``(instruction, headers)`` stage-1 call, the next once the last one waits."""
    posts = []
    for i, (instruction, headers) in enumerate(calls):
        posts.append(_Post(url, "/stage1", _body1(instruction, seed=i), headers))
        _queued(handle, i + 1)
    return posts


@pytest.fixture
def gated():
    planner = _Gated()
    handle = serve_in_thread(planner, queue=QueueConfig(max_queued=3, max_robot_queued=1))
    yield planner, handle
    planner.release.set()
    handle.stop()


def test_a_full_queue_answers_503_with_retry_after(gated):
    planner, handle = gated
    hold = _Post(handle.url, "/stage1", _body1("hold"))
    _until(planner.holding.is_set, "the planner holds")
    waiting = _submit_in_order(handle, handle.url, [(f"e{i}", {}) for i in range(3)])
    full = httpx.post(handle.url + "/stage1", json=_body1("one too many"), timeout=10)
    assert full.status_code == 503 and "queue is full" in full.json()["error"]
    assert int(full.headers["retry-after"]) >= 1 and full.headers["x-request-id"]
    robot = {"X-TrajVLN-Role": "robot"}
    robots = [_Post(handle.url, "/stage1", _body1("r0"), robot)]  # robots have their own bound
    _queued(handle, 4, robots=1)
    full = httpx.post(handle.url + "/stage1", json=_body1("r1"), headers=robot, timeout=10)
    assert full.status_code == 503 and "1 robot calls waiting" in full.json()["error"]
    planner.release.set()
    assert all(p.result().status_code == 200 for p in [hold, *waiting, *robots])
    assert planner.order == ["hold", "r0", "e0", "e1", "e2"]  # the refused two never ran


def test_a_robot_call_overtakes_queued_evaluation_calls_and_clients_take_turns():
    from traj_vln_mj.planners.remote import RemotePlanner

    planner = _Gated()
    handle = serve_in_thread(planner)
    try:
        hold = _Post(handle.url, "/stage1", _body1("hold"))
        _until(planner.holding.is_set, "the planner holds")
        x, y = {"X-TrajVLN-Client": "x"}, {"X-TrajVLN-Client": "y"}
        calls = [("x1", x), ("x2", x), ("x3", x), ("y1", y), ("y2", y)]
        posts = _submit_in_order(handle, handle.url, calls)
        robot = RemotePlanner(handle.url, role="robot")  # what deploy builds
        answer: list[str] = []
        walker = threading.Thread(target=lambda: answer.append(robot.stage1(_request("r1"))))
        walker.start()
        _queued(handle, 6, robots=1)
        planner.release.set()
        walker.join(30)
        assert answer == [_text(_request("r1"))]
        assert all(p.result().status_code == 200 for p in [hold, *posts])
        robot.close()
    finally:
        planner.release.set()
        handle.stop()
    # the robot first, then the two evaluation clients in turn (x was first in the round)
    assert planner.order == ["hold", "r1", "x1", "y1", "x2", "y2", "x3"]


def test_with_tokens_only_a_robot_token_gives_priority(tmp_path):
    tokens_file = tmp_path / "tokens"
    tokens_file.write_text("robot-g1:rB7x-Qk2vM9sT4wLzN8pJ3hY\nlaptop:Lp5cW1eR6tU0yI9oA2sD7fGk\n")
    planner = _Gated()
    handle = serve_in_thread(planner, tokens=server_tokens(tokens_file))
    laptop = {"Authorization": "Bearer Lp5cW1eR6tU0yI9oA2sD7fGk", "X-TrajVLN-Role": "robot"}
    g1 = {"Authorization": "Bearer rB7x-Qk2vM9sT4wLzN8pJ3hY"}
    try:
        hold = _Post(handle.url, "/stage1", _body1("hold"), laptop)
        _until(planner.holding.is_set, "the planner holds")
        posts = [_Post(handle.url, "/stage1", _body1("laptop says robot"), laptop)]
        _queued(handle, 1, robots=0)  # the header does not promote a token that is no robot's
        posts.append(_Post(handle.url, "/stage1", _body1("g1"), g1))
        _queued(handle, 2, robots=1)
        planner.release.set()
        assert all(p.result().status_code == 200 for p in [hold, *posts])
    finally:
        planner.release.set()
        handle.stop()
    assert planner.order == ["hold", "g1", "laptop says robot"]


def _raw_post(url: str, path: str, body: dict) -> socket.socket:
    """A POST sent on a bare socket (so the test can hang up on it)."""
    host, port = url.removeprefix("http://").split(":")
    data = json.dumps(body).encode()
    sock = socket.create_connection((host, int(port)))
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(data)}\r\n\r\n"
    )
    sock.sendall(head.encode() + data)
    return sock


def _hang_up(sock: socket.socket) -> None:
    sock.shutdown(socket.SHUT_RDWR)
    sock.close()


def test_a_client_that_disconnects_leaves_nothing_locked(gated):
    planner, handle = gated
    running = _raw_post(handle.url, "/stage1", _body1("hold"))
    _until(planner.holding.is_set, "the planner holds")
    waiting = _raw_post(handle.url, "/stage1", _body1("never run"))
    _queued(handle, 1)
    _hang_up(waiting)
    _queued(handle, 0)  # a waiting call whose client went away leaves the queue
    _hang_up(running)
    _until(lambda: planner.cancelled_holds == 1, "the running call is cancelled")
    r = httpx.post(handle.url + "/stage1", json=_body1("next"), timeout=10)
    assert r.status_code == 200 and r.json()["text"] == _text(_request("next"))
    assert planner.order == ["hold", "next"] and planner.cancel is None
    assert handle.app.queue.stats().running == 0


def test_batched_answers_through_the_server_equal_unbatched():
    planner = _GatedBatch()
    handle = serve_in_thread(planner, queue=QueueConfig(max_batch=8, gather_s=0.0))
    try:
        hold = _Post(handle.url, "/stage1", _body1("hold"), {"X-TrajVLN-Session": "h"})
        _until(planner.holding.is_set, "the planner holds")
        requests = [_request(f"walk {i}", seed=10 + i) for i in range(5)]
        posts = []
        for i, req in enumerate(requests):
            body = wire.stage1_body(req).model_dump()
            headers = {"X-TrajVLN-Session": f"s{i}", "X-TrajVLN-Client": f"c{i}"}
            posts.append(_Post(handle.url, "/stage1", body, headers))
            _queued(handle, i + 1)
        planner.release.set()
        texts = [p.result().json()["text"] for p in posts]
        assert hold.result().status_code == 200
        unbatched = [_Gated().stage1(r) for r in requests]  # one at a time, in process
        assert texts == unbatched and len(set(texts)) > 1  # answers differ: none mixed up
        assert planner.batches == [["h"], ["s0", "s1", "s2", "s3", "s4"]]  # one batch of 5
        stats = httpx.get(handle.url + "/health").json()["queue"]
        assert (stats["calls"], stats["batches"], stats["max_batch"]) == (6, 2, 8)
    finally:
        planner.release.set()
        handle.stop()


def test_a_robot_call_is_batched_only_with_robot_calls():
    planner = _GatedBatch()
    handle = serve_in_thread(planner, queue=QueueConfig(max_batch=8, gather_s=0.0))
    try:
        hold = _Post(handle.url, "/stage1", _body1("hold"), {"X-TrajVLN-Session": "h"})
        _until(planner.holding.is_set, "the planner holds")
        calls = [(f"e{i}", {"X-TrajVLN-Session": f"e{i}"}) for i in range(3)]
        calls.append(("r", {"X-TrajVLN-Session": "r", "X-TrajVLN-Role": "robot"}))
        posts = _submit_in_order(handle, handle.url, calls)
        planner.release.set()
        assert all(p.result().status_code == 200 for p in [hold, *posts])
    finally:
        planner.release.set()
        handle.stop()
    # the robot's call costs one call, not a batch of four
    assert planner.batches == [["h"], ["r"], ["e0", "e1", "e2"]]


def test_stage1_caches_reach_their_stage2_and_are_evicted_within_their_bound():
    from traj_vln_mj.planners.remote import RemotePlanner

    planner = _CacheKeeping()
    bound = SessionCacheConfig(max_entries=2, max_bytes=10 * _CacheKeeping.NBYTES)
    handle = serve_in_thread(planner, caches=bound)
    caches = handle.app.queue.caches
    clients = [RemotePlanner(handle.url, session=f"ep{i}") for i in range(4)]
    try:
        stage1 = [_request(f"go {i}", seed=i, call_index=3) for i in range(4)]
        answers = [c.stage1(r) for c, r in zip(clients, stage1, strict=True)]
        assert caches.stats().entries == 2  # ep0 and ep1 dropped: 2 entries at most
        clients[3].reset("next episode")  # ep3's reset drops its cache
        assert caches.stats().entries == 1
        for c, r, a in zip(clients, stage1, answers, strict=True):
            c.stage2(Stage2Request(stage1=r, stage1_answer=a, down=_image(7)))
    finally:
        for c in clients:
            c.close()
        handle.stop()
    assert planner.offered == [
        ("ep0", None),
        ("ep1", None),
        ("ep2", ("kv", "ep2", 3)),  # the one kept: handed back for its own stage 2
        ("ep3", None),
    ]
    assert caches.stats().entries == 0 and planner.left == {}  # nothing held after stage 2


def test_the_session_cache_keeps_its_entry_byte_and_age_bounds():
    now = [0.0]
    cache = SessionCache(
        SessionCacheConfig(max_entries=3, max_bytes=250, max_age_s=10.0), clock=lambda: now[0]
    )
    for i in range(3):
        cache.put("a", Stage1Cache(i, f"kv{i}", 100))  # the third goes past 250 bytes
    assert cache.stats()[:2] == (2, 200)
    assert cache.take("a", 0) is None and cache.take("a", 2).value == "kv2"
    cache.put("b", Stage1Cache(0, "big", 251))  # larger than the bound on its own: not kept
    assert cache.stats()[:2] == (1, 100)
    now[0] = 9.0
    cache.put("c", Stage1Cache(0, "young", 100))
    now[0] = 10.5  # a1 (stored at 0) is past 10 s now, c0 (stored at 9) is not
    assert cache.take("a", 1) is None and cache.stats()[:2] == (1, 100)
    cache.put("c", Stage1Cache(1, "young too", 100))
    assert cache.evict_session("c") == 2 and cache.stats()[:2] == (0, 0)
    with pytest.raises(ConfigError, match="must be > 0"):
        SessionCacheConfig(max_entries=0)


def test_health_request_ids_and_the_structured_access_log(caplog):
    planner = _Gated()
    handle = serve_in_thread(planner)
    caplog.set_level(logging.INFO, logger=ACCESS_LOG.name)
    try:
        health = httpx.get(handle.url + "/health").json()
        assert health["queue"]["queued"] == 0 and health["queue"]["max_queued"] == 64
        assert health["uptime_s"] >= 0 and health["planner"] == "gated"
        mine = httpx.post(
            handle.url + "/stage1",
            json=_body1("go"),
            headers={"X-Request-Id": "lab-42", "X-TrajVLN-Session": "ep1"},
        )
        assert mine.headers["x-request-id"] == "lab-42"
        made = httpx.post(handle.url + "/reset", json={}, headers={"X-Request-Id": "bad id!"})
        assert made.status_code == 200 and len(made.headers["x-request-id"]) == 16
        bad = httpx.post(handle.url + "/stage1", json=_body1("go"), headers={"X-TrajVLN-Role": "x"})
        assert bad.status_code == 400 and "valid: robot, eval" in bad.json()["error"]
        assert bad.headers["x-request-id"]
    finally:
        handle.stop()
    records = [r for r in caplog.records if r.name == ACCESS_LOG.name]
    call = next(r for r in records if r.request_id == "lab-42")
    line = json.loads(_AccessFormatter("json").format(call))
    assert line["request_id"] == "lab-42" and line["path"] == "/stage1"
    assert (line["status"], line["priority"], line["session"], line["batch"]) == (
        200,
        "eval",
        "ep1",
        1,
    )
    assert line["queued_ms"] >= 0 and line["planner_ms"] >= 0
    text = _AccessFormatter("text").format(call)
    assert " lab-42 access: 127.0.0.1:" in text and '"POST /stage1" 200' in text
    body_piece = _body1("go")["current"][:12]
    assert not any(body_piece in _AccessFormatter("json").format(r) for r in records)


def test_graceful_shutdown_finishes_the_call_in_progress():
    planner = _Gated()
    handle = serve_in_thread(planner, shutdown_grace_s=20)
    hold = _Post(handle.url, "/stage1", _body1("hold"))
    _until(planner.holding.is_set, "the planner holds")
    stopper = threading.Thread(target=handle.stop, kwargs={"timeout_s": 30})
    stopper.start()

    def refused() -> bool:
        try:
            socket.create_connection(("127.0.0.1", int(handle.url.rsplit(":", 1)[1])), 1).close()
        except OSError:
            return True
        return False

    _until(refused, "the server stops taking connections")
    planner.release.set()
    response = hold.result()
    stopper.join(30)
    assert response.status_code == 200 and response.json()["text"] == _text(_request("hold"))
    assert not stopper.is_alive() and not handle.thread.is_alive()
    with pytest.raises(ShuttingDownError):
        from traj_vln_mj.serve_queue import Call, Stage

        handle.app.queue.submit(Call(Stage.RESET, "late"))


def test_remote_options_role_session_and_a_busy_server():
    from traj_vln_mj.deploy import _make_planner
    from traj_vln_mj.planners.remote import RemotePlanner, _busy_wait

    handle = serve_in_thread(_Gated())
    try:
        remote = _make_planner(
            SimpleNamespace(planner=handle.url, planner_token_file=None, planner_timeout=5.0)
        )
        headers = remote._client.headers
        assert headers["X-TrajVLN-Role"] == "robot" and len(headers["X-TrajVLN-Session"]) == 16
        remote.close()
        for bad in ({"role": "pilot"}, {"session": "has space"}, {"client_id": ""}):
            with pytest.raises(ConfigError, match="valid"):
                RemotePlanner(handle.url, **bad)
    finally:
        handle.stop()
    busy = SimpleNamespace(status_code=503, headers={"retry-after": "2"})
    assert _busy_wait(busy, time.monotonic() + 5) == 2.0
    assert _busy_wait(busy, time.monotonic() + 1) is None  # past its own deadline: the 503 stands
    assert _busy_wait(SimpleNamespace(status_code=503, headers={}), time.monotonic() + 5) is None
    assert _busy_wait(SimpleNamespace(status_code=200, headers={}), time.monotonic() + 5) is None


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--max-batch", "0", "queue bounds must be >= 1"),
        ("--gather-ms", "5000", "gather window must be 0..1 s"),
        ("--session-max-age-s", "0", "session cache bounds must be > 0"),
    ],
)
def test_bad_queue_options_are_one_line_exit_2_before_the_planner_loads(
    capsys, option, value, message
):
    from traj_vln_mj.serve import main

    assert main(["--planner", "no-such-planner", option, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
