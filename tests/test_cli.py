"""The shared command-line wrapper (traj_vln_mj/cli.py) and the config tree's one EpisodeConfig
builder (traj_vln_mj/config_tree.py)."""

from __future__ import annotations

import json
import pickle
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import pytest
import tyro

from traj_vln_mj import cli
from traj_vln_mj.config_tree import (
    ControllerBlock,
    EpisodeBlock,
    EpisodeBlocks,
    PlantBlock,
    TimingBlock,
    episode_config,
)
from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.registry import ControllerSpec
from traj_vln_mj.episode import PlanningMode
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.interrupts import received
from traj_vln_mj.outcomes import BAD_INPUT_EXIT


@dataclass(frozen=True, kw_only=True)
class _Args:
    names: Annotated[tuple[str, ...], tyro.conf.Positional, cli.one_or_more("NAME")]
    count: int = 1
    timing: Annotated[TimingBlock, tyro.conf.OmitArgPrefixes] = TimingBlock()
    plant: Annotated[PlantBlock, tyro.conf.OmitArgPrefixes] = PlantBlock()


def _body(args: _Args) -> int:
    if args.count < 0:
        raise ConfigError(f"--count must be >= 0, got {args.count}")
    return args.count


def test_run_parses_nested_blocks_under_their_flat_flags() -> None:
    """OmitArgPrefixes: a block's fields are plain flags; the body's return is the exit code."""
    code = cli.run(
        _Args,
        _body,
        ["a", "b", "--count", "7", "--planning", "async"],
        prog="t",
        signals=cli.Signals.RAISE,
    )
    assert code == 7
    parsed = cli.parse(_Args, ["a", "--plant", "response"], prog="t")
    assert parsed.names == ("a",) and parsed.plant.plant is PlantKind.RESPONSE


def test_bad_input_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    """A TrajVlnError from the body: exactly one stderr line ``error: ...``, exit 2."""
    code = cli.run(_Args, _body, ["a", "--count", "-1"], prog="t", signals=cli.Signals.RAISE)
    assert code == BAD_INPUT_EXIT == 2
    assert capsys.readouterr().err.splitlines() == ["error: --count must be >= 0, got -1"]


def test_one_or_more_refuses_an_empty_list() -> None:
    """argparse's nargs='+': no NAME is a usage error (tyro exits 2)."""
    with pytest.raises(SystemExit) as exc:
        cli.parse(_Args, [], prog="t")
    assert exc.value.code == 2


def test_safe_points_install_the_flag_handler_only_inside_the_work() -> None:
    """SAFE_POINTS: inside the body SIGINT only sets the flag (received() sees it); after it the
    previous handler is back. RAISE leaves the handlers alone."""
    before = signal.getsignal(signal.SIGINT)
    seen: list[int | None] = []

    def body(_: _Args) -> int:
        signal.raise_signal(signal.SIGINT)  # would raise KeyboardInterrupt without the flags
        seen.append(received())
        return 0

    assert cli.run(_Args, body, ["a"], prog="t", signals=cli.Signals.SAFE_POINTS) == 0
    assert seen == [signal.SIGINT]
    assert signal.getsignal(signal.SIGINT) is before
    with pytest.raises(KeyboardInterrupt):
        cli.run(_Args, body, ["a"], prog="t", signals=cli.Signals.RAISE)


def test_raise_raises_on_the_first_sigint_whatever_was_installed_before() -> None:
    """RAISE gives the body Python's own SIGINT behaviour even under a flag-only handler (what
    ``interrupts.exit_with`` installs for the whole process, or an earlier test left); the
    handler is back afterwards."""
    ignored: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: ignored.append(signum))
    try:

        def body(_: _Args) -> int:
            signal.raise_signal(signal.SIGINT)
            return 0

        with pytest.raises(KeyboardInterrupt):
            cli.run(_Args, body, ["a"], prog="t", signals=cli.Signals.RAISE)
        assert ignored == []
        signal.raise_signal(signal.SIGINT)  # the flag-only handler is back
        assert ignored == [signal.SIGINT]
    finally:
        signal.signal(signal.SIGINT, previous)


def test_split_commas_reads_argparse_style_lists() -> None:
    assert cli.split_commas("tracking,sway") == ["tracking", "sway"]
    assert cli.split_commas(["a, b", "c"]) == ["a", "b", "c"]


def test_replace_flat_sets_nested_leaves_and_names_valid_keys() -> None:
    """A flat TOML mapping lands on the nested field of that name; enum strings are coerced;
    an unknown key or value is a ConfigError listing the valid ones."""
    args = cli.replace_flat(
        _Args(names=("a",)), {"count": 3, "planning": "async", "plant": "physics"}
    )
    assert args.count == 3 and args.timing.planning is PlanningMode.ASYNC
    assert args.plant.plant is PlantKind.PHYSICS
    with pytest.raises(ConfigError, match="valid: .*planner_latency"):
        cli.replace_flat(args, {"max_cals": 3})
    with pytest.raises(ConfigError, match="sync, async"):
        cli.replace_flat(args, {"planning": "later"})


def test_config_tree_is_versioned_json_and_flat_dict_keeps_the_flat_keys() -> None:
    args = _Args(names=("a",), count=2)
    tree = cli.config_tree(run=args)
    assert tree["version"] == cli.CONFIG_TREE_VERSION == 1
    assert json.loads(json.dumps(tree)) == tree
    assert tree["run"]["timing"] == {"planner_latency": "0", "planning": "sync"}
    flat = cli.flat_dict(args)
    assert set(flat) == {"names", "count", "planner_latency", "planning", "plant", "guard"}


def test_episode_config_is_built_from_the_blocks_and_pickles() -> None:
    """The one builder: the blocks' values (and the entry point's fixed fields) reach the
    EpisodeConfig, its ControllerSpec included; it crosses a process boundary unchanged."""
    blocks = EpisodeBlocks(
        episode=EpisodeBlock(max_calls=5, waypoints_per_call=2),
        timing=TimingBlock(planner_latency="0.5", planning=PlanningMode.ASYNC),
        controller=ControllerBlock(controller="mpc", controller_config=Path("c.toml")),
    )
    cfg = episode_config(blocks, seed=4, max_steps_per_call=9)
    assert (cfg.max_calls, cfg.waypoints_per_call, cfg.seed, cfg.max_steps_per_call) == (5, 2, 4, 9)
    assert cfg.latency.seconds == 0.5 and cfg.planning is PlanningMode.ASYNC
    assert cfg.controller == ControllerSpec(name="mpc", config=Path("c.toml"))
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    assert episode_config(EpisodeBlocks()).controller == ControllerSpec()
