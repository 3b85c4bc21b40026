"""Files shipped with the package: the G1 assets, the scenes and the policy cards.

The repository keeps them in its top-level ``assets/``, ``scenes/`` and ``policies/`` folders;
``traj_vln_mj/_data`` links to them and the wheel carries them as package data, so a source
checkout, an editable install and a wheel read them the same way, through
:mod:`importlib.resources`.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Literal

Shipped = Literal["assets", "scenes", "policies"]


def shipped_dir(name: Shipped) -> Path:
    """The folder of shipped ``name`` files (a real directory on disk)."""
    return Path(str(files("traj_vln_mj") / "_data" / name))


__all__ = ["Shipped", "shipped_dir"]
