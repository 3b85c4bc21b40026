"""episode.py stays glue: no function (or method) in it is longer than 60 lines, and the check
itself catches a 61-line function."""

from __future__ import annotations

import ast
from pathlib import Path

import traj_vln_mj.episode

MAX_LINES = 60


def long_functions(source: str, limit: int = MAX_LINES) -> list[tuple[str, int]]:
    """(name, lines) of every function in ``source`` longer than ``limit`` lines (its def line
    to its last line, decorators left out)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            lines = (node.end_lineno or node.lineno) - node.lineno + 1
            if lines > limit:
                out.append((node.name, lines))
    return out


def test_no_function_in_episode_py_is_over_60_lines():
    source = Path(traj_vln_mj.episode.__file__).read_text(encoding="utf-8")
    assert long_functions(source) == []


def test_the_check_catches_a_61_line_function_and_passes_a_60_line_one():
    body = "".join(f"    x{i} = {i}\n" for i in range(59))
    sixty = "def f():\n" + body  # def + 59 lines
    assert long_functions(sixty) == []
    nested = "class C:\n" + "".join(
        "    " + line + "\n" for line in (sixty + "    y = 1\n").splitlines()
    )
    assert long_functions(sixty + "    y = 1\n") == [("f", 61)]
    assert long_functions(nested) == [("f", 61)]  # methods count too
