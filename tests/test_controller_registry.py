"""The controller registry: names, module:Class, plugins, --controller-config TOML, resolved()."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.controllers_support import StandConfig, StandController
from traj_vln_mj.control.controller import Controller
from traj_vln_mj.control.registry import (
    ControllerSpec,
    class_path,
    controller_names,
    load_settings,
    make_controller,
    register_controller,
    resolved,
)
from traj_vln_mj.control.response import DEFAULT_PROFILE_PATH, ResponseProfile
from traj_vln_mj.errors import ConfigError, UnknownNameError


def test_shipped_names_are_listed() -> None:
    assert {"follower", "pure-pursuit", "mpc"} <= set(controller_names())


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(UnknownNameError, match="pure-pursuit") as err:
        load_settings(ControllerSpec(name="nope"))
    assert "module:Class" in str(err.value)


def test_module_class_builds_with_the_believed_profile_off_kinematic() -> None:
    """module:Class is imported; the believed profile goes to it except on the kinematic plant."""
    spec = ControllerSpec(name="tests.controllers_support:StandController")
    built = make_controller(spec, kinematic=False)
    assert isinstance(built, StandController) and isinstance(built, Controller)
    assert isinstance(built.profile, ResponseProfile)
    assert make_controller(spec, kinematic=True).profile is None


def test_bad_module_or_class_is_one_line_config_error() -> None:
    with pytest.raises(ConfigError, match="cannot import module"):
        load_settings(ControllerSpec(name="no_such_module_xyz:Thing"))
    with pytest.raises(ConfigError, match="has no class"):
        load_settings(ControllerSpec(name="tests.controllers_support:Missing"))
    with pytest.raises(ConfigError, match="Config"):
        load_settings(ControllerSpec(name="tests.controllers_support:StandConfig"))


def test_register_controller_by_class_and_path() -> None:
    register_controller("stand", StandController)
    assert "stand" in controller_names()
    assert class_path("stand") == "tests.controllers_support:StandController"
    register_controller("stand-path", "tests.controllers_support:StandController")
    assert isinstance(
        make_controller(ControllerSpec(name="stand-path"), kinematic=True), StandController
    )
    with pytest.raises(ConfigError, match="shipped"):
        register_controller("mpc", StandController)


def test_config_toml_sets_every_setting_and_refuses_unknown_keys(tmp_path: Path) -> None:
    spec_name = "tests.controllers_support:StandController"
    good = tmp_path / "c.toml"
    good.write_text('dt = 0.05\nlabel = "y"\nhold = true\n')
    settings = load_settings(ControllerSpec(name=spec_name, config=good))
    assert settings.config == StandConfig(dt=0.05, label="y", hold=True)
    assert settings.profile_path == DEFAULT_PROFILE_PATH
    bad = tmp_path / "bad.toml"
    bad.write_text("speed = 1.0\n")
    with pytest.raises(
        ConfigError, match=r"unknown setting 'speed'; valid: dt, label, hold, \[profile\]"
    ):
        load_settings(ControllerSpec(name=spec_name, config=bad))
    typed = tmp_path / "typed.toml"
    typed.write_text('dt = "fast"\n')
    with pytest.raises(ConfigError, match="dt must be a float"):
        load_settings(ControllerSpec(name=spec_name, config=typed))


def test_shipped_config_checks_reach_the_user(tmp_path: Path) -> None:
    bad = tmp_path / "pp.toml"
    bad.write_text("max_vx = -1.0\n")
    with pytest.raises(ConfigError, match="max_vx"):
        load_settings(ControllerSpec(name="pure-pursuit", config=bad))


def test_profile_table_names_the_believed_profile(tmp_path: Path) -> None:
    """[profile] path (relative to the TOML) is the profile the controller believes."""
    (tmp_path / "mine.toml").write_text("[command]\ndead_band_linear = 0.3\n")
    cfg = tmp_path / "pp.toml"
    cfg.write_text('[profile]\npath = "mine.toml"\n')
    built = make_controller(ControllerSpec(name="pure-pursuit", config=cfg), kinematic=False)
    assert built.profile.command.dead_band_linear == pytest.approx(0.3)
    missing = tmp_path / "missing.toml"
    missing.write_text('[profile]\npath = "nowhere.toml"\n')
    with pytest.raises(ConfigError, match="not a file"):
        load_settings(ControllerSpec(name="pure-pursuit", config=missing))


def test_resolved_records_name_class_and_every_setting(tmp_path: Path) -> None:
    cfg = tmp_path / "pp.toml"
    cfg.write_text("max_vx = 0.4\n")
    out = resolved(ControllerSpec(name="pure-pursuit", config=cfg))
    assert out["name"] == "pure-pursuit"
    assert out["class"] == "traj_vln_mj.control.pure_pursuit:PurePursuitController"
    assert out["settings"]["max_vx"] == 0.4
    assert out["settings"]["lookahead_time_s"] == 1.0
    assert len(out["profile_sha256"]) == 16
