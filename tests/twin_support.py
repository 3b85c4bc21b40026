"""Helpers for tests that talk to the DDS twin over loopback (real DDS, no mocks).

The SDK's ``ChannelFactory`` is one per process, so the whole pytest process uses ONE DDS domain
(:data:`DOMAIN`, unique per process) on ``lo``; every twin runs as a subprocess on it, one at a
time (a fixture stops its twin before the next starts).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

#: This test process's DDS domain (unique per process, 100..199).
DOMAIN = 100 + os.getpid() % 100
#: A second domain for a twin this process does NOT talk to (201..232).
OTHER_DOMAIN = 201 + os.getpid() % 32
IFACE = "lo"


def require_sdk() -> None:
    """Skip when the Unitree SDK fork is not installed (CI installs it)."""
    pytest.importorskip("cyclonedds")
    pytest.importorskip("unitree_sdk2py")


@dataclass
class TwinProcess:
    """A running ``python -m traj_vln_mj.twin`` subprocess."""

    proc: subprocess.Popen
    out_dir: Path
    ready: dict
    stderr: list[str] = field(default_factory=list)

    @property
    def frames_url(self) -> str:
        return self.ready["frames_url"]

    def fault(self, **query) -> None:
        """A rehearsal fault (``GET /fault``: ``fsm=ID`` or ``motor=SLOT, word=N``)."""
        import urllib.parse
        import urllib.request

        url = f"{self.frames_url}/fault?{urllib.parse.urlencode(query)}"
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200

    def commands(self, name: str | None = None) -> list[dict]:
        """Commands the twin logged so far (optionally only those called ``name``)."""
        path = self.out_dir / "commands.jsonl"
        if not path.exists():
            return []
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return [r for r in rows if name is None or r.get("name") == name]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def start_twin(
    out_dir: Path, *args: str, timeout: float = 90.0, domain: int = DOMAIN
) -> TwinProcess:
    """Start a twin on ``domain`` (default :data:`DOMAIN`) and wait for its ready line."""
    cmd = [
        sys.executable,
        "-m",
        "traj_vln_mj.twin",
        *(args or ("plain_room",)),
        "--iface",
        IFACE,
        "--domain",
        str(domain),
        "--out",
        str(out_dir),
        "--frames-port",
        "0",
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    errors: list[str] = []
    threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True).start()
    lines: list[str] = []
    result: dict = {}

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("{") and '"ready"' in line:
                result.update(json.loads(line))
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    if not result:
        proc.kill()
        raise RuntimeError(f"twin did not start: {''.join(lines)} {''.join(errors)}")
    return TwinProcess(proc=proc, out_dir=out_dir, ready=result, stderr=errors)


def wait_until(predicate, timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds passed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def wait_at_rest(pose, timeout: float, window_s: float = 0.1) -> bool:
    """Wait (bounded) until ``pose()`` (an array) stops changing over ``window_s``: the robot
    has come to rest, however long its last command or its queue took under load."""

    def still() -> bool:
        before = np.asarray(pose(), dtype=float)
        time.sleep(window_s)
        return bool(np.allclose(np.asarray(pose(), dtype=float), before, atol=1e-9))

    return wait_until(still, timeout)
