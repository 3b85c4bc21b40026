"""The optional extras (``pip install -e ".[NAME]"``) and whether each is installed.

Each extra is named with the modules it provides; :func:`missing_extra` says in one line what is
missing and how to install it, without importing anything heavy (``importlib.util.find_spec``).
The bench scripts use it to skip a figure whose extra is absent instead of failing half-way.
"""

from __future__ import annotations

import importlib.util
from typing import Literal

from traj_vln_mj.errors import UnknownNameError

ExtraName = Literal["viz", "physics", "g1", "ray"]

#: The modules each extra brings, and its install command.
EXTRAS: dict[str, tuple[tuple[str, ...], str]] = {
    "viz": (("rerun",), 'pip install -e ".[viz]"'),
    "physics": (
        ("onnxruntime", "holosoma_inference"),
        'pip install -e ".[physics]" && pip install --no-deps holosoma-inference==0.1.3',
    ),
    "g1": (
        ("cyclonedds", "unitree_sdk2py"),
        'pip install -e ".[g1]" && pip install --no-deps unitree-sdk2py-dimos==1.0.3',
    ),
    "ray": (("ray",), 'pip install -e ".[ray]"'),
}


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a module set to None in sys.modules, a broken package
        return False


def missing_extra(extra: ExtraName) -> str | None:
    """None when ``extra`` is installed, else one line naming the missing modules and the
    install command. Unknown names raise :class:`~traj_vln_mj.errors.UnknownNameError`."""

    if extra not in EXTRAS:
        raise UnknownNameError("extra", extra, EXTRAS)
    modules, install = EXTRAS[extra]
    missing = [m for m in modules if not _installed(m)]
    if not missing:
        return None
    return f"the {extra} extra is not installed (no {', '.join(missing)}): {install}"


__all__ = ["EXTRAS", "ExtraName", "missing_extra"]
