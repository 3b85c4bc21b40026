"""Every ``python -m traj_vln_mj.*`` command in README.md's and docs/*.md's fenced code blocks
parses with its entry point's parser (no unknown flag, no bad value), without running; a named
few run for real."""

from __future__ import annotations

import importlib
import re
import shlex
from pathlib import Path
from typing import Any, NamedTuple
from unittest import mock

import pytest
import tyro

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: Shell words that end a command.
_ENDS = {"&&", "||", "|", ";", "&", ">", "2>", ">>", "2>&1"}
#: Placeholders the docs write for a value -> something of the right type.
_PLACEHOLDERS = {"N": "1", "SCENE": "plain_room", "RUN_DIR": "runs/x"}
_REAL_TYRO_CLI = tyro.cli


class DocCommand(NamedTuple):
    """One documented command: where it is and its words after ``python -m``."""

    where: str
    module: str
    argv: list[str]


def _blocks(text: str) -> list[str]:
    return re.findall(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M)


def _clean(line: str) -> str:
    """Optional groups unwrapped (``[--card CARD]`` -> ``--card CARD``), prose ones and
    ``<...>`` placeholders replaced, ``...`` dropped."""
    line = re.sub(r"\[(--[^\[\]]*)\]", r"\1", line)
    line = re.sub(r"\[[^\[\]-][^\[\]]*\]", "", line)
    line = re.sub(r"<[^<>]+>", "x", line)
    return line.replace("...", " ")


def _commands_in(line: str) -> list[tuple[str, list[str]]]:
    if "-m traj_vln_mj." not in line:
        return []
    words = shlex.split(_clean(line), comments=True)
    found = []
    for i in range(len(words) - 2):
        if words[i] in ("python", "python3") and words[i + 1] == "-m":
            module = words[i + 2]
            if not module.startswith("traj_vln_mj."):
                continue
            argv = []
            for word in words[i + 3 :]:
                if word in _ENDS:
                    break
                argv.append(_PLACEHOLDERS.get(word, word))
            found.append((module, argv))
    return found


def doc_commands() -> list[DocCommand]:
    """Every documented command, in file order."""
    out = []
    for path in DOC_FILES:
        for block in _blocks(path.read_text(encoding="utf-8")):
            for n, line in enumerate(block.replace("\\\n", " ").splitlines()):
                for module, argv in _commands_in(line):
                    out.append(DocCommand(f"{path.name}:{n}", module, argv))
    return out


class _ParsedError(Exception):
    """Raised by the patched ``tyro.cli`` once the real parse succeeded."""

    def __init__(self, value: Any) -> None:
        super().__init__("parsed")
        self.value = value


def _parse_only(f: Any, *args: Any, **kwargs: Any) -> Any:
    raise _ParsedError(_REAL_TYRO_CLI(f, *args, **kwargs))


def _main_of(module: str) -> Any:
    try:
        return importlib.import_module(f"{module}.__main__").main
    except ModuleNotFoundError:
        return importlib.import_module(module).main


def parse_documented(cmd: DocCommand) -> Any:
    """Run the entry point's ``main`` up to its parse (the real parser on the documented
    words) and stop there; returns the parsed arguments."""
    main = _main_of(cmd.module)
    with mock.patch.object(tyro, "cli", _parse_only):
        try:
            main(list(cmd.argv))
        except _ParsedError as parsed:
            return parsed.value
    raise AssertionError(f"{cmd.where}: {cmd.module} returned without parsing {cmd.argv}")


COMMANDS = doc_commands()


def test_the_docs_hold_commands_of_every_kind() -> None:
    """The extraction finds the documented commands (not a silently empty list)."""
    modules = {c.module for c in COMMANDS}
    assert len(COMMANDS) > 60
    assert {"traj_vln_mj.run", "traj_vln_mj.eval", "traj_vln_mj.deploy"} <= modules


@pytest.mark.parametrize("cmd", COMMANDS, ids=[f"{c.where}-{c.module[12:]}" for c in COMMANDS])
def test_documented_command_parses(cmd: DocCommand) -> None:
    """The documented command's words parse with its entry point's parser."""
    assert parse_documented(cmd) is not None


def test_a_misspelt_flag_fails_to_parse() -> None:
    """The check can fail: an unknown flag is refused (tyro exits 2)."""
    with pytest.raises(SystemExit) as exc:
        parse_documented(DocCommand("x", "traj_vln_mj.run", ["plain_room", "--max-cals", "3"]))
    assert exc.value.code == 2


#: Documented commands run for real (their output folder moved into tmp_path).
RUN_FOR_REAL = (
    ("scenes.md", "python -m traj_vln_mj.scene show apartment_1 --episode a1_0 --out /tmp/preview"),
    ("README.md", "python -m traj_vln_mj.run plain_room --episode plain_0"),
)


@pytest.mark.parametrize(("doc", "line"), RUN_FOR_REAL)
def test_documented_command_runs(doc: str, line: str, tmp_path: Path) -> None:
    """The named documented commands exist in their file and exit 0 when run."""
    assert line in (ROOT / ("docs/" if doc != "README.md" else "") / doc).read_text()
    ((module, argv),) = _commands_in(line)
    if "--out" in argv:
        argv[argv.index("--out") + 1] = str(tmp_path / "out")
    else:
        argv += ["--out", str(tmp_path / "out")]
    assert _main_of(module)(argv) == 0
