"""EpisodeConfig refuses counts below one when it is built (one line naming what is valid)."""

from __future__ import annotations

from typing import Any

import pytest

from traj_vln_mj.config_tree import EpisodeBlock, EpisodeBlocks, episode_config
from traj_vln_mj.episode import EpisodeConfig
from traj_vln_mj.errors import ConfigError


@pytest.mark.parametrize("name", ["max_calls", "waypoints_per_call", "max_moves_per_call"])
@pytest.mark.parametrize("value", [0, -3])
def test_a_count_below_one_is_refused_naming_the_field(name: str, value: int) -> None:
    """0 or a negative count is a ConfigError at construction, one line saying >= 1 is valid."""
    kwargs: dict[str, Any] = {name: value}
    with pytest.raises(ConfigError) as exc:
        EpisodeConfig(**kwargs)
    assert str(exc.value) == f"{name} must be an integer >= 1, got {value}"


def test_one_and_more_are_accepted_and_non_integers_refused() -> None:
    """1 is the least valid count; a float or a bool is no count."""
    assert EpisodeConfig(max_calls=1, waypoints_per_call=1, max_moves_per_call=1).max_calls == 1
    assert EpisodeConfig(waypoints_per_call=5).waypoints_per_call == 5
    bad: Any
    for bad in (1.5, True):
        with pytest.raises(ConfigError, match="waypoints_per_call must be an integer >= 1"):
            EpisodeConfig(waypoints_per_call=bad)


def test_the_command_line_blocks_reach_the_check() -> None:
    """--waypoints-per-call 0 (run, eval) is refused where the config is built."""
    blocks = EpisodeBlocks(episode=EpisodeBlock(waypoints_per_call=0))
    with pytest.raises(ConfigError, match="waypoints_per_call must be an integer >= 1, got 0"):
        episode_config(blocks)
