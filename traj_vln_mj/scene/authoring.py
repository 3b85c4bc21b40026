"""Author a shipped scene's ``episodes.json`` from its ``[[episode_specs]]`` (reference paths).

``python -m traj_vln_mj.scene.authoring apartment_1 [more names]`` loads the scene, turns every
spec ``{id, instruction, start = [x, y], yaw_deg, goal = [x, y]}`` (world m, deg) into an
:class:`~traj_vln_mj.scene.episodes.Episode` whose reference path is the clearance-keeping
geodesic (z = floor), validates it (free start and goal, reachable, geodesic start-goal distance
at least ``MIN_SHIPPED_GEODESIC`` = 5 m), and writes the file named by ``[episodes] file``
atomically; nothing is written when any spec fails.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from traj_vln_mj import cli
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.scene.episodes import (
    MIN_SHIPPED_GEODESIC,
    Episode,
    make_episode,
    save_episodes,
)
from traj_vln_mj.scene.loader import Scene, load_scene


def episodes_from_specs(scene: Scene) -> tuple[Episode, ...]:
    """Build the episodes described by the scene config's ``episode_specs``."""
    assert scene.config is not None
    out = []
    for k, s in enumerate(scene.config.episode_specs):
        missing = [f for f in ("id", "instruction", "start", "goal") if f not in s]
        if missing:
            raise ConfigError(f"{scene.name} episode_specs[{k}]: missing {missing}")
        out.append(
            make_episode(
                scene.walkable,
                str(s["id"]),
                scene.name,
                str(s["instruction"]),
                s["start"],
                math.radians(float(s.get("yaw_deg", 0.0))),
                s["goal"],
                scene.floor_z,
                trajectory_id=str(s["id"]),
                min_geodesic=MIN_SHIPPED_GEODESIC,
            )
        )
    return tuple(out)


def author(name: str) -> Path:
    """Regenerate the episodes file of scene ``name``; returns its path."""
    scene = load_scene(name, with_episodes=False)
    cfg = scene.config
    if cfg is None or cfg.episodes is None:
        raise ConfigError(f"scene {name}: no [episodes] file in scene.toml")
    eps = episodes_from_specs(scene)
    save_episodes(cfg.episodes, eps, up_axis="z")
    return cfg.episodes


@dataclass(frozen=True, kw_only=True)
class AuthoringArgs:
    """Author shipped scenes' episodes.json from their [[episode_specs]]."""

    scenes: Annotated[tuple[str, ...], tyro.conf.Positional, cli.one_or_more("SCENE")]
    """Shipped scene names."""


def execute(args: AuthoringArgs) -> int:
    """Author every named scene's episodes; print the files written."""
    for name in args.scenes:
        print(author(name))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; 0, or 2 with one line on bad input."""
    return cli.run(
        AuthoringArgs,
        execute,
        argv,
        prog="python -m traj_vln_mj.scene.authoring",
        signals=cli.Signals.RAISE,
        description=__doc__,
    )


if __name__ == "__main__":
    raise SystemExit(main())
