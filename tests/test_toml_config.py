"""The one TOML loading mechanism: files into kw-only dataclasses, unknown keys rejected with the
valid ones listed, one-line errors naming the file and the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.toml_config import check_keys, config_from_table, load_toml_config, read_toml


@dataclass(frozen=True, kw_only=True)
class _Gains:
    kp: float = 1.0
    steps: int = 3

    def __post_init__(self) -> None:
        if self.kp <= 0:
            raise ConfigError(f"kp must be > 0, got {self.kp}")


@dataclass(frozen=True, kw_only=True)
class _Controller:
    name: str
    mode: Literal["sync", "async"] = "sync"
    enabled: bool = True
    weights: tuple[float, ...] = ()
    log: Path | None = None
    gains: _Gains = field(default_factory=_Gains)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_file_loads_into_nested_dataclasses_with_converted_values(tmp_path):
    path = _write(
        tmp_path,
        'name = "mpc"\nmode = "async"\nweights = [1, 2.5]\nlog = "out/x.log"\n'
        "[gains]\nkp = 2\nsteps = 4.0\n",
    )
    got = load_toml_config(path, _Controller, what="controller config")
    assert got == _Controller(
        name="mpc",
        mode="async",
        weights=(1.0, 2.5),
        log=Path("out/x.log"),
        gains=_Gains(kp=2.0, steps=4),
    )
    assert isinstance(got.gains.kp, float) and isinstance(got.gains.steps, int)
    assert load_toml_config(_write(tmp_path, 'name = "a"\n'), _Controller, what="c") == (
        _Controller(name="a")
    )


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ('name = "a"\nnmae = "b"\n', ["unknown key nmae", "valid keys: name, mode, enabled"]),
        ('name = "a"\n[gains]\nki = 1\n', ["gains: unknown key ki", "valid keys: kp, steps"]),
        ('name = "a"\nmode = "later"\n', ["mode must be one of 'sync', 'async'"]),
        ('name = "a"\n[gains]\nsteps = 1.5\n', ["gains.steps must be an integer"]),
        ('name = "a"\n[gains]\nkp = "fast"\n', ["gains.kp must be a number"]),
        ('name = "a"\n[gains]\nkp = -1\n', ["gains: kp must be > 0"]),
        ('name = "a"\ngains = 3\n', ["[gains] must be a table with keys kp, steps"]),
        ('name = "a"\nenabled = 1\n', ["enabled must be true or false"]),
        ('name = "a"\nweights = [1, "x"]\n', ["weights[1] must be a number"]),
        ('mode = "sync"\n', ["missing key name"]),
        ("name = \n", ["is not valid TOML"]),
    ],
)
def test_a_bad_file_is_one_line_naming_the_file_and_the_key(tmp_path, text, fragments):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_toml_config(path, _Controller, what="controller config")
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_a_missing_file_says_so(tmp_path):
    with pytest.raises(ConfigError, match="controller config .*none.toml does not exist"):
        read_toml(tmp_path / "none.toml", what="controller config")


def test_check_keys_lists_the_valid_keys_in_their_order():
    check_keys({"b": 1}, ["b", "a"], "f.toml")
    with pytest.raises(ConfigError, match=r"^f.toml: unknown keys x, y; valid keys: b, a$"):
        check_keys({"x": 1, "b": 2, "y": 3}, ["b", "a"], "f.toml")


def test_config_from_table_reports_the_source_given():
    with pytest.raises(ConfigError, match="^<cli>: unknown key z"):
        config_from_table(_Gains, {"z": 1}, source="<cli>")
