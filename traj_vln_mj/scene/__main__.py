"""``python -m traj_vln_mj.scene show SCENE [--episode ID] [--out DIR]``: preview a scene.

Prints the placement (up axis and its confidence, storey, floor size, warnings), the objects
(label, position, size, room), the episodes, the floor and free areas, and writes a labelled
top-down map and the neck and head views from the start pose into DIR (default: the current
folder), printing their paths. Exit code 0, or 2 for bad input (a one-line ``error:``).
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Union

import tyro

from traj_vln_mj import cli
from traj_vln_mj.scene.loader import load_scene
from traj_vln_mj.scene.mesh_import import SceneWarning
from traj_vln_mj.scene.up_axis import UpAxisChoice
from traj_vln_mj.scene_preview import make_preview, write_preview


@dataclass(frozen=True, kw_only=True)
class Show:
    """Preview a scene: objects, episodes, areas, map, views."""

    scene: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENE")]
    """Shipped scene name, scene folder / scene.toml, or mesh file."""
    episode: str | None = None
    """Episode id: its storey, start, goal and reference path."""
    out: Path = Path(".")
    """Output folder (default: .)."""
    up_axis: UpAxisChoice | None = None
    """Mesh up axis (default auto)."""
    scale: float | None = None
    """Metres per mesh file unit."""


#: The subcommands (only ``show`` today; the suppressed None makes tyro keep the subcommand
#: level, a union needing two members).
SceneCommand = Union[  # noqa: UP007
    Annotated[Show, tyro.conf.subcommand("show")], Annotated[None, tyro.conf.Suppress]
]


def show(args: Show) -> list[str]:
    """Run ``show``; returns the lines to print (the written paths last)."""

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)  # the preview prints them as lines
        scene = load_scene(args.scene, up_axis=args.up_axis or None, scale=args.scale or None)
    episode = scene.episode(args.episode)
    preview = make_preview(scene, episode)
    paths = write_preview(preview, args.out)
    return [*preview.lines, "wrote:", *(f"  {name}: {p}" for name, p in paths.items())]


def execute(args: Show) -> int:
    """Run the subcommand; print its lines; exit code 0."""
    print("\n".join(show(args)))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    return cli.run(
        SceneCommand,  # type: ignore[arg-type]
        execute,
        argv,
        prog="python -m traj_vln_mj.scene",
        signals=cli.Signals.RAISE,
        description=__doc__,
    )


if __name__ == "__main__":
    sys.exit(main())
