"""The planner server's bearer tokens: 401 before the planner, refused open binds, token-aware
clients, no token in any log line or error, and deploy stopping before the robot moves."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import pytest
from tiny_support import stage1_request, stage2_request
from twin_support import wait_until

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.planners.auth import TOKEN_ENV, TokenError, client_token, server_tokens
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig
from traj_vln_mj.serve import ACCESS_LOG, serve_in_thread

# Fixed, unusual tokens (deterministic): every 6-character piece of them is checked for in logs.
ROBOT = "rB7x-Qk2vM9sT4wLzN8pJ3hY"
LAPTOP = "Lp5cW1eR6tU0yI9oA2sD7fGk"
WRONG = "rB7x-Qk2vM9sT4wLzN8pJ3hZ"  # the right length, one character off ROBOT


class _Counting:
    """A fake planner counting every call that reaches it."""

    name = "counting"
    images = ImageConfig(
        history_count=1, history_size=(32, 32), current_size=(32, 32), down_size=(32, 32)
    )
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def __init__(self) -> None:
        self.calls: list[str] = []
        self._lock = threading.Lock()

    def _count(self, what: str) -> None:
        with self._lock:
            self.calls.append(what)

    def reset(self, instruction):
        self._count("reset")

    def stage1(self, request):
        self._count("stage1")
        return "STOP"

    def stage2(self, request):
        self._count("stage2")
        return "[0.5,0.5]"

    def close(self):
        pass


def _token_file(tmp_path: Path, text: str, name: str = "tokens") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def guarded(tmp_path, monkeypatch):
    """A counting planner behind a server listing two named tokens (on 127.0.0.1)."""
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    tokens = server_tokens(
        _token_file(tmp_path, f"# lab tokens\nrobot:{ROBOT}\n\nlaptop: {LAPTOP}\n")
    )
    planner = _Counting()
    handle = serve_in_thread(planner, tokens=tokens, max_request_bytes=1 << 20)
    yield planner, handle.url
    handle.stop()


def _pieces(token: str, n: int = 6) -> list[str]:
    return [token[i : i + n] for i in range(len(token) - n + 1)]


# -- token files --------------------------------------------------------------------------------


def test_token_files_name_their_tokens_and_errors_never_quote_one(tmp_path, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    tokens = server_tokens(_token_file(tmp_path, f"robot:{ROBOT}\n# old\n{LAPTOP}\n"))
    assert tokens.names == ("robot", "token2")  # unnamed: by its place among the tokens
    assert tokens.client(ROBOT) == "robot" and tokens.client(LAPTOP.encode()) == "token2"
    assert tokens.client(WRONG) is None and tokens.client("") is None
    assert server_tokens() is None  # nothing configured
    monkeypatch.setenv(TOKEN_ENV, ROBOT)
    assert server_tokens().names == ("env",) and server_tokens().client(ROBOT) == "env"
    bad = {
        "short": "robot:abc123\n",
        "bad name": f"my robot:{ROBOT}\n",
        "spaces": f"robot:{ROBOT} {LAPTOP}\n",
        "twice": f"a:{ROBOT}\nb:{ROBOT}\n",
        "same name": f"a:{ROBOT}\na:{LAPTOP}\n",
        "empty": "# nothing\n\n",
    }
    for label, text in bad.items():
        with pytest.raises(TokenError) as err:
            server_tokens(_token_file(tmp_path, text, label.replace(" ", "_")))
        message = str(err.value)
        assert "\n" not in message and "token file" in message, label
        assert not any(p in message for p in [*_pieces(ROBOT), *_pieces(LAPTOP), "abc123"]), label
    with pytest.raises(TokenError, match="does not exist"):
        server_tokens(tmp_path / "missing")


def test_the_client_reads_one_token_from_its_file_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert client_token() is None
    copied = _token_file(tmp_path, f"robot:{ROBOT}\n")  # a line copied from the server's file
    assert client_token(copied).value == ROBOT
    assert ROBOT not in repr(client_token(copied))
    monkeypatch.setenv(TOKEN_ENV, LAPTOP)
    assert client_token().value == LAPTOP and client_token().source == TOKEN_ENV
    assert client_token(copied).value == ROBOT  # the file wins over the environment
    with pytest.raises(TokenError, match="holds 2 tokens; it must hold exactly one"):
        client_token(_token_file(tmp_path, f"{ROBOT}\n{LAPTOP}\n", "two"))
    from traj_vln_mj.planners import make_planner

    with pytest.raises(ConfigError, match="planner 'teacher' .* takes no token"):
        make_planner("teacher", token_file=copied)


# -- the server -----------------------------------------------------------------------------------


def test_no_or_a_wrong_token_gets_401_and_never_reaches_the_planner(guarded):
    planner, url = guarded
    images = planner.images
    req = stage1_request(images)
    from traj_vln_mj.planners import wire

    stage1 = wire.stage1_body(req).model_dump()
    stage2 = wire.stage2_body(stage2_request(images, req)).model_dump()
    requests = [
        ("POST", "/reset", {"instruction": "go"}),
        ("POST", "/stage1", stage1),
        ("POST", "/stage2", stage2),
        ("GET", "/whoami", None),
        ("GET", "/nowhere", None),
        ("POST", "/health", None),  # only GET /health is open
        ("POST", "/stage1", {"instruction": "x", "current": "A" * (2 << 20)}),  # over the limit
    ]
    headers = [
        {},
        {"Authorization": f"Bearer {WRONG}"},
        {"Authorization": f"bearer {ROBOT[:-1]}"},
        {"Authorization": f"Basic {ROBOT}"},
        {"Authorization": "Bearer"},
    ]
    with httpx.Client(base_url=url, timeout=10) as client:
        for header in headers:
            for method, path, body in requests:
                r = client.request(method, path, json=body, headers=header)
                assert r.status_code == 401, (header, path, r.text)
                assert r.json()["error"] and r.headers["www-authenticate"] == "Bearer"
        assert planner.calls == []  # not one request reached the planner
        health = client.get("/health")  # open: deploy polls it while the robot walks
        assert health.status_code == 200 and health.json()["planner"] == "counting"
        ok = {"Authorization": f"Bearer {ROBOT}"}
        assert client.post("/reset", json={"instruction": "go"}, headers=ok).status_code == 200
        assert client.post("/stage1", json=stage1, headers=ok).json()["text"] == "STOP"
        assert client.get("/whoami", headers=ok).json() == {
            "client": "robot",
            "token_required": True,
        }
        big = client.post("/stage1", json=requests[-1][2], headers=ok)
        assert big.status_code == 413 and "limit" in big.json()["error"]  # the limit stays
    assert planner.calls == ["reset", "stage1"]


def test_two_named_tokens_both_work_and_the_access_log_names_the_client(guarded, tmp_path, caplog):
    from traj_vln_mj.planners import make_planner

    planner, url = guarded
    caplog.set_level(logging.INFO, logger=ACCESS_LOG.name)
    for name, token in (("robot", ROBOT), ("laptop", LAPTOP)):
        remote = make_planner(url, token_file=_token_file(tmp_path, f"{token}\n", name))
        try:
            assert remote.client_name == name
            remote.reset("go")
            assert remote.stage1(stage1_request(remote.images)) == "STOP"
        finally:
            remote.close()
    assert planner.calls == ["reset", "stage1"] * 2
    lines = [r.getMessage() for r in caplog.records if r.name == ACCESS_LOG.name]
    for name in ("robot", "laptop"):
        for request in ('"GET /whoami" 200', '"POST /reset" 200', '"POST /stage1" 200'):
            assert sum(f" {name} {request}" in line for line in lines) == 1, (name, lines)


def test_the_token_never_appears_in_a_log_line_or_an_error(guarded, tmp_path, caplog, capfd):
    """Every logger at DEBUG (server, uvicorn, httpx, httpcore) and stdout/stderr, through right,
    wrong (of the right length) and missing tokens: no 6-character piece of a token shows."""
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.planners.remote import PlannerAuthError

    _, url = guarded
    caplog.set_level(logging.DEBUG)
    errors = []
    wrong = _token_file(tmp_path, f"robot:{WRONG}\n", "wrong")
    with pytest.raises(PlannerAuthError) as err:
        make_planner(url, token_file=wrong)
    errors.append(str(err.value))
    assert f"did not accept the token of --planner-token-file {wrong}" in errors[-1]
    assert "--planner-token-file FILE or set TRAJVLN_PLANNER_TOKEN" in errors[-1]
    with pytest.raises(PlannerAuthError) as err:
        make_planner(url)
    errors.append(str(err.value))
    assert "needs a token: give --planner-token-file FILE" in errors[-1]
    assert TOKEN_ENV in errors[-1]
    assert all("\n" not in e for e in errors)  # one line each
    remote = make_planner(url, token_file=_token_file(tmp_path, f"{ROBOT}\n", "right"))
    remote.reset("go")
    remote.close()
    out, err_text = capfd.readouterr()
    text = "\n".join([*errors, out, err_text, *(r.getMessage() for r in caplog.records)])
    assert "401" in text and "robot" in text  # the logs were captured
    leaked = [p for p in [*_pieces(ROBOT), *_pieces(LAPTOP), *_pieces(WRONG)] if p in text]
    assert leaked == []


def test_binding_a_non_loopback_address_without_a_token_exits_2(monkeypatch, capsys):
    from traj_vln_mj.serve import main

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    # refused before the planner is built (this spec would be an unknown planner otherwise)
    assert main(["--planner", "no-such-planner", "--host", "0.0.0.0", "--port", "8765"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --host 0.0.0.0 is not loopback")
    assert "--token-file FILE" in err[0] and TOKEN_ENV in err[0] and "--insecure" in err[0]
    with pytest.raises(ConfigError, match="not loopback"):
        serve_in_thread(_Counting(), host="0.0.0.0")  # refused before anything is bound


class _FakeUvicorn:
    """Stands in for ``uvicorn.run``: records where it was asked to serve (nothing is bound)."""

    def __init__(self) -> None:
        self.served: list[dict] = []

    def run(self, app, **kwargs):
        self.served.append(kwargs)
        ACCESS_LOG.info("probe")  # while serving, the access log goes to stderr


def _fake_serving(monkeypatch) -> _FakeUvicorn:
    import uvicorn

    import traj_vln_mj.serve as serve

    fake = _FakeUvicorn()
    monkeypatch.setattr(uvicorn, "run", fake.run)
    monkeypatch.setattr(serve, "make_planner", lambda spec, **options: _Counting())
    return fake


def test_insecure_serves_an_open_address_with_a_warning(monkeypatch, capsys):
    from traj_vln_mj.serve import main

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    fake = _fake_serving(monkeypatch)
    assert main(["--planner", "fake", "--host", "0.0.0.0", "--port", "8765", "--insecure"]) == 0
    assert [(s["host"], s["port"]) for s in fake.served] == [("0.0.0.0", 8765)]
    assert fake.served[0]["access_log"] is False  # ours names the client; uvicorn's does not
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("warning: --insecure: serving 0.0.0.0:8765")
    assert "WITHOUT a token" in err[0] and err[1].endswith(" access: probe")
    assert ACCESS_LOG.handlers == [] and ACCESS_LOG.propagate  # as before, once it stopped


def test_a_token_from_the_environment_lets_the_server_bind_the_network(monkeypatch, capsys):
    from traj_vln_mj.serve import main

    monkeypatch.setenv(TOKEN_ENV, f"robot:{ROBOT}")
    fake = _fake_serving(monkeypatch)
    assert main(["--planner", "fake", "--host", "0.0.0.0", "--port", "8765"]) == 0
    assert fake.served[0]["host"] == "0.0.0.0"
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert f"clients robot ({TOKEN_ENV})" in captured.out
    assert not any(p in captured.out + captured.err for p in _pieces(ROBOT))


def test_the_server_process_logs_each_client_by_name_and_never_a_token(tmp_path, monkeypatch):
    """``python -m traj_vln_mj.serve`` itself (uvicorn's logs at info level included), serving a
    relay of an open in-process fake server so that no model has to load."""
    import socket

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    planner = _Counting()
    upstream = serve_in_thread(planner)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tokens = _token_file(tmp_path, f"robot:{ROBOT}\nlaptop:{LAPTOP}\n")
    tokens.chmod(0o644)
    log = tmp_path / "server.log"
    with log.open("w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "traj_vln_mj.serve", "--planner", upstream.url,
             "--port", str(port), "--token-file", str(tokens)],
            stdout=stderr, stderr=stderr,  # TOKEN_ENV is unset above, for the child too
        )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:

        def healthy() -> bool:
            try:
                return httpx.get(url + "/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        if not wait_until(healthy, 60.0, interval=0.2):
            pytest.fail(f"the server did not start: {log.read_text()}")
        for token, status in ((ROBOT, 200), (LAPTOP, 200), (WRONG, 401), (None, 401)):
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            r = httpx.post(url + "/reset", json={"instruction": "go"}, headers=headers, timeout=10)
            assert r.status_code == status, r.text
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        upstream.stop()
    text = log.read_text()
    assert f"clients robot, laptop (token file {tokens})" in text
    assert f"warning: other users can read the token file {tokens}; chmod 600 it" in text
    for pattern in (
        r'access: 127\.0\.0\.1:\d+ robot "POST /reset" 200 \d+ ms\n',
        r'access: 127\.0\.0\.1:\d+ laptop "POST /reset" 200 \d+ ms\n',
        r'access: 127\.0\.0\.1:\d+ - "POST /reset" 401 \d+ ms \(wrong token\)\n',
        r'access: 127\.0\.0\.1:\d+ - "POST /reset" 401 \d+ ms \(no token\)\n',
    ):
        assert len(re.findall(pattern, text)) == 1, (pattern, text)
    assert planner.calls == ["reset", "reset"]  # the refused two never reached it
    assert not [p for p in [*_pieces(ROBOT), *_pieces(LAPTOP), *_pieces(WRONG)] if p in text]


# -- the entry points forward --planner-token-file ---------------------------------------------


def test_eval_workers_and_run_check_the_token_before_running(guarded, tmp_path, capsys):
    from traj_vln_mj.eval.worker import WorkerSettings
    from traj_vln_mj.run import main as run_main

    planner, url = guarded
    right = _token_file(tmp_path, f"robot:{ROBOT}\n", "right")
    remote = WorkerSettings(planner=url, planner_token_file=str(right)).make_planner()
    assert remote.client_name == "robot"
    remote.close()
    wrong = _token_file(tmp_path, f"{WRONG}\n", "wrong")
    argv = ["plain_room", "--episode", "plain_0", "--planner", url, "--out", str(tmp_path / "run")]
    assert run_main([*argv, "--planner-token-file", str(wrong)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: planner server {url} did not accept the token of")
    assert not (tmp_path / "run").exists() and planner.calls == []


# -- deploy against the twin -------------------------------------------------------------------


def test_deploy_with_a_wrong_token_stops_before_sending_any_set_velocity(tmp_path, monkeypatch):
    from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin

    require_sdk()
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    mounts = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"
    tokens = server_tokens(_token_file(tmp_path, f"robot:{ROBOT}\n"))
    planner = _Counting()
    server = serve_in_thread(planner, tokens=tokens)
    twin = start_twin(tmp_path / "twin", "plain_room", "--start", "2", "2", "0", "--fsm", "500")
    try:
        wrong = _token_file(tmp_path, f"robot:{WRONG}\n", "wrong")
        res = subprocess.run(
            [sys.executable, "-m", "traj_vln_mj.deploy", "walk to the door",
             "--planner", server.url, "--planner-token-file", str(wrong),
             "--mounts", str(mounts), "--iface", IFACE, "--domain", str(DOMAIN),
             "--camera", "twin", "--frames-url", twin.frames_url, "--out", str(tmp_path / "run"),
             "--odom-timeout", "2.0"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        commands = twin.commands()
    finally:
        twin.stop()
        server.stop()
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "did not accept the token of --planner-token-file" in err[0], err
    assert not any(p in res.stderr + res.stdout for p in _pieces(WRONG))
    assert [c for c in commands if c["name"] == "SetVelocity"] == []  # the robot never moved
    assert planner.calls == []
    assert not (tmp_path / "run").exists()
