"""The entry points' shape: short functions, and deploy and twin embedding their configs (one
config tree) with every flag, the flat record of deploy's flags and one-line config errors kept."""

from __future__ import annotations

import ast
import dataclasses
import signal
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from traj_vln_mj import cli, deploy, twin
from traj_vln_mj.control.sdk_base import SdkBaseConfig
from traj_vln_mj.errors import ConfigError

PACKAGE = Path(__file__).resolve().parents[1] / "traj_vln_mj"
#: The entry points whose functions must stay short (issue 22).
ENTRY_POINT_FILES = (
    "deploy.py",
    "twin.py",
    "eval/worker.py",
    "dataset.py",
    "replay.py",
    "run.py",
    "eval/__main__.py",
)
MAX_FUNCTION_LINES = 60
#: The fields of deploy's flat argument dataclass before it embedded SdkBaseConfig: the keys of
#: episode.json's ``config.deploy``.
DEPLOY_FLAT_KEYS = {
    "instruction", "planner", "planner_token_file", "mounts", "iface", "domain", "camera",
    "frames_url", "dry_run", "planner_timeout", "odom_timeout", "max_vx", "max_vy", "max_wz",
    "command_duration", "walking_fsm", "max_calls", "video", "rerun", "max_steps_per_call",
    "waypoints_per_call", "planning", "controller", "controller_config", "out", "realsense",
    "record", "accept_mounts", "preflight", "listen",
}  # fmt: skip
DEPLOY_ARGV = ["go", "--planner", "http://h:1", "--mounts", "m.toml", "--iface", "eth0"]


def _long_functions(source: str) -> list[str]:
    tree = ast.parse(source)
    return [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno is not None
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]


@pytest.mark.parametrize("name", ENTRY_POINT_FILES)
def test_no_entry_point_function_is_over_60_lines(name: str) -> None:
    """Every function (methods and nested ones too) of the entry point is at most 60 lines."""
    assert _long_functions((PACKAGE / name).read_text(encoding="utf-8")) == []


def test_the_line_count_sees_a_long_function() -> None:
    """The check can fail: a 61-line function is named, a 60-line one is not."""
    body = "".join(f"    x{i} = {i}\n" for i in range(59))
    assert _long_functions(f"def ok():\n{body}") == []
    assert _long_functions(f"def long():\n{body}    y = 0\n") == ["long (61 lines, line 1)"]


def _fields_of_type(cls: type, of: type) -> list[str]:
    hints = typing.get_type_hints(cls)  # Annotated stripped: the field's own type
    return [f.name for f in dataclasses.fields(cls) if hints[f.name] is of]


def test_deploy_and_twin_embed_their_configs() -> None:
    """DeployArgs holds the SdkBaseConfig and TwinArgs the TwinConfig as one field each; none of
    the config's fields is copied beside it."""
    assert _fields_of_type(deploy.DeployArgs, SdkBaseConfig) == ["base"]
    assert _fields_of_type(twin.TwinArgs, twin.TwinConfig) == ["twin"]
    deploy_fields = {f.name for f in dataclasses.fields(deploy.DeployArgs)}
    assert not deploy_fields & {"iface", "domain", "max_vx", "walking_fsm", "odom_timeout"}
    twin_fields = {f.name for f in dataclasses.fields(twin.TwinArgs)}
    assert not twin_fields & {"iface", "domain", "rate_hz", "fsm", "walking_fsm", "start"}


def test_deploy_flags_reach_the_sdk_base_config_and_iface_is_required() -> None:
    """--iface, --walking-fsm and the caps land in the embedded config; rpc_timeout is no flag
    (the config's default until check_configuration sets the control period); no --iface is a
    usage error although the config's own default is lo."""
    args = deploy.parse_args([*DEPLOY_ARGV, "--walking-fsm", "500", "--max-vx", "0.3"])
    assert args.base == SdkBaseConfig(interface="eth0", walking_fsm_ids=(500,), max_vx=0.3)
    with pytest.raises(SystemExit) as exc:
        deploy.parse_args(DEPLOY_ARGV[:-2])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        deploy.parse_args([*DEPLOY_ARGV, "--rpc-timeout", "0.05"])


def test_deploy_records_its_flags_flat_under_their_old_names() -> None:
    """episode.json's ``config.deploy`` keeps its keys: flag names (iface, walking_fsm), the
    suppressed rpc_timeout left out."""
    flat = cli.flat_dict(deploy.parse_args(DEPLOY_ARGV))
    assert set(flat) == DEPLOY_FLAT_KEYS
    assert flat["iface"] == "eth0" and flat["walking_fsm"] == (200, 500, 501, 801)


def test_twin_no_frames_keeps_its_meaning() -> None:
    """--no-frames turns the frame server off; without it the twin serves frames; the twin's
    flags land in the embedded TwinConfig."""
    argv = ["plain_room", "--iface", "eth1", "--fsm", "500", "--start", "1", "2", "0.5"]
    config = twin._parse(argv).config()
    assert config.frames is True
    assert (config.interface, config.start_fsm, config.start) == ("eth1", 500, (1.0, 2.0, 0.5))
    assert twin._parse([*argv, "--no-frames"]).config().frames is False


@pytest.mark.parametrize(
    "parse, argv, message",
    [
        (deploy.parse_args, [*DEPLOY_ARGV, "--max-vx", "0"], "sdk base max_vx must be > 0"),
        (twin._parse, ["plain_room", "--rate-hz", "10"], "twin rate_hz must be >= 50"),
    ],
)
def test_an_embedded_configs_own_check_is_one_config_error(
    parse: Callable[[list[str]], Any], argv: list[str], message: str
) -> None:
    """A value the embedded config refuses comes out of the parse as its ConfigError (the entry
    point prints it as one line), not as tyro's boxed usage error."""
    with pytest.raises(ConfigError, match=message) as exc:
        parse(argv)
    assert "\n" not in str(exc.value)


def test_deploy_and_twin_refuse_a_bad_config_value_in_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The entry points themselves: one ``error:`` line on stderr and exit 2."""
    assert twin.main(["plain_room", "--odom-hz", "0"]) == 2
    sigterm = signal.getsignal(signal.SIGTERM)  # deploy's main installs its own
    try:
        assert deploy.main([*DEPLOY_ARGV, "--command-duration", "-1"]) == 2
    finally:
        signal.signal(signal.SIGTERM, sigterm)
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "error: twin odom_hz must be in (0, 1000] Hz, got 0.0",
        "error: sdk base command_duration must be > 0, got -1.0",
    ]
