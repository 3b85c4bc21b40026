"""``python -m traj_vln_mj.scene show SCENE [--episode ID] [--out DIR]``: preview a scene.

Prints the placement (up axis and its confidence, storey, floor size, warnings), the objects
(label, position, size, room), the episodes, the floor and free areas, and writes a labelled
top-down map and the neck and head views from the start pose into DIR (default: the current
folder), printing their paths. Exit code 0, or 2 for bad input (a one-line ``error:``).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.scene.loader import load_scene
from traj_vln_mj.scene.mesh_import import SceneWarning
from traj_vln_mj.scene.up_axis import UP_AXIS_CHOICES
from traj_vln_mj.scene_preview import make_preview, write_preview


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m traj_vln_mj.scene", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    show = sub.add_parser("show", help="preview a scene: objects, episodes, areas, map, views")
    show.add_argument("scene", help="shipped scene name, scene folder / scene.toml, or mesh file")
    show.add_argument("--episode", help="episode id: its storey, start, goal and reference path")
    show.add_argument("--out", type=Path, default=Path("."), help="output folder (default: .)")
    show.add_argument(
        "--up-axis", choices=UP_AXIS_CHOICES, default=None, help="mesh up axis (default auto)"
    )
    show.add_argument("--scale", type=float, default=None, help="metres per mesh file unit")
    return p


def show(args: argparse.Namespace) -> list[str]:
    """Run ``show``; returns the lines to print (the written paths last)."""

    overrides = {k: v for k, v in (("up_axis", args.up_axis), ("scale", args.scale)) if v}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)  # the preview prints them as lines
        scene = load_scene(args.scene, **overrides)
    episode = scene.episode(args.episode)
    preview = make_preview(scene, episode)
    paths = write_preview(preview, args.out)
    return [*preview.lines, "wrote:", *(f"  {name}: {p}" for name, p in paths.items())]


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        lines = show(args)
    except TrajVlnError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return BAD_INPUT_EXIT
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
