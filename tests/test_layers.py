"""Imports point down the layers of docs/architecture.md and sit at module tops.

A project module imported inside a function hides a dependency from readers and from the layers
contract's reviewers (pyproject.toml ``[tool.importlinter]``, ``lint-imports`` in ``.ci/run``),
and it is how the old import cycles hid. Function bodies may import heavy optional third-party
libraries (torch, transformers, rerun, ray, the Unitree SDK, pyrealsense2, onnxruntime, casadi)
and load plugins by name (``importlib``), never a project module, except for the explicit list
below.
"""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

import traj_vln_mj

PACKAGE_DIR = Path(traj_vln_mj.__file__).resolve().parent
PACKAGE = "traj_vln_mj"

#: (file relative to the package, imported module) pairs a function body may import, and why.
ALLOWED: dict[tuple[str, str], str] = {
    ("planners/registry.py", "traj_vln_mj.planners.builtin"): (
        "the registry registers its built-in kinds on first use (plugin loading)"
    ),
    ("twin_api.py", "traj_vln_mj.fsm_state_idl"): (
        "the FSM state's IDL type is defined with cyclonedds (the Unitree SDK's DDS) at import"
    ),
}

#: In-function imports still waiting for a move (none left; kept so a future migration can name
#: its pending files here, with an entry deleted once its import has gone).
PENDING: dict[str, frozenset[str]] = {}

#: Optional third-party libraries no entry point may import before it needs them.
HEAVY = (
    "torch",
    "transformers",
    "rerun",
    "ray",
    "unitree_sdk2py",
    "pyrealsense2",
    "onnxruntime",
    "casadi",
    "cyclonedds",
)


class FunctionImport(NamedTuple):
    """A project module imported inside a function: ``line`` of ``module`` (dotted, absolute)."""

    line: int
    module: str


def _absolute(module: str | None, level: int, package: str) -> str:
    """The absolute dotted name of ``from <level dots><module> import ...`` in ``package``."""
    if level == 0:
        return module or ""
    parts = package.split(".")
    base = parts[: len(parts) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def function_imports(source: str, package: str) -> list[FunctionImport]:
    """Imports of ``traj_vln_mj`` modules inside function bodies of a module in ``package``
    (the dotted package the module is in, for relative imports)."""
    found: list[FunctionImport] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(
                child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda
            )
            if in_function and isinstance(child, ast.ImportFrom):
                name = _absolute(child.module, child.level, package)
                if name == PACKAGE or name.startswith(PACKAGE + "."):
                    found.append(FunctionImport(child.lineno, name))
            elif in_function and isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                        found.append(FunctionImport(child.lineno, alias.name))
            visit(child, inner)

    visit(ast.parse(source), False)
    return found


def _package_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR.parent).with_suffix("")
    parts = rel.parts if path.name == "__init__.py" else rel.parts[:-1]
    return ".".join(p for p in parts if p != "__init__")


def test_the_scan_finds_function_imports_absolute_and_relative():
    """The scanner flags project imports in functions and methods (absolute, relative, plain
    ``import``), and leaves module-level, third-party and importlib loading alone."""
    source = (
        "import numpy as np\n"
        "from traj_vln_mj.geometry import Intrinsics\n"
        "def f():\n"
        "    import torch\n"
        "    from traj_vln_mj.world import build_world\n"
        "    import importlib; importlib.import_module('traj_vln_mj.tiny')\n"
        "class C:\n"
        "    def m(self):\n"
        "        if True:\n"
        "            from ..errors import ConfigError\n"
        "            import traj_vln_mj.robot.model\n"
        "    g = lambda: None\n"
    )
    found = function_imports(source, "traj_vln_mj.control")
    assert found == [
        FunctionImport(5, "traj_vln_mj.world"),
        FunctionImport(10, "traj_vln_mj.errors"),
        FunctionImport(11, "traj_vln_mj.robot.model"),
    ]


def test_no_function_body_imports_a_project_module():
    """Every project import sits at a module top, but for :data:`ALLOWED` and :data:`PENDING`."""
    offenders = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        rel = path.relative_to(PACKAGE_DIR).as_posix()
        for hit in function_imports(path.read_text(), _package_of(path)):
            if (rel, hit.module) in ALLOWED or hit.module in PENDING.get(rel, frozenset()):
                continue
            offenders.append(f"traj_vln_mj/{rel}:{hit.line} imports {hit.module}")
    assert offenders == [], "\n".join(offenders)


def test_the_allowed_function_imports_still_exist():
    """An :data:`ALLOWED` entry names an import that is there (a stale entry would let a new
    in-function import slip through unseen)."""
    for rel, module in ALLOWED:
        path = PACKAGE_DIR / rel
        modules = {hit.module for hit in function_imports(path.read_text(), _package_of(path))}
        assert module in modules, (rel, module)


def test_the_layers_contract_holds():
    """``lint-imports`` keeps the contracts of pyproject.toml (the same run as ``.ci/run``)."""
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.skip("import-linter (the test extra) is not installed")
    root = PACKAGE_DIR.parent
    if not (root / "pyproject.toml").is_file():
        pytest.skip("not a source checkout")
    out = subprocess.run([exe, "--no-cache"], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]


def test_entry_points_import_no_heavy_optional_library():
    """Importing run, eval, deploy and serve imports none of the heavy optional libraries (they
    are imported where they are needed)."""
    probe = (
        "import importlib, json, sys\n"
        "for m in ('run', 'eval', 'eval.__main__', 'deploy', 'serve'):\n"
        "    importlib.import_module('traj_vln_mj.' + m)\n"
        f"print(json.dumps(sorted(h for h in {HEAVY!r} if h in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
