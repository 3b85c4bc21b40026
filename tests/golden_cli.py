"""Capture every entry point's command line (flags, arity, defaults, choices) as JSON.

``python tests/golden_cli.py`` writes ``tests/data/cli_golden.json``; ``tests/test_cli_golden.py``
compares the parsers as they stand against it. The capture runs each entry point's ``main`` with
``tyro.cli`` and ``argparse.ArgumentParser.parse_args`` patched to stop at the parse, so it sees
the parser the entry point really builds (argparse or tyro) without running anything. Defaults are
the values an option takes when it is not given: the parser is run once on the least command line
it accepts (every required argument given a dummy ``1`` or its first choice) and each option's
value is read off the result by its ``dest`` (tyro: the dotted field path).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import importlib
import json
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from unittest import mock

import tyro

GOLDEN_PATH = Path(__file__).parent / "data" / "cli_golden.json"

#: entry point name -> (module, argv prefix main needs before it parses)
ENTRY_POINTS: dict[str, tuple[str, list[str]]] = {
    "run": ("traj_vln_mj.run", []),
    "eval": ("traj_vln_mj.eval.__main__", []),
    "deploy": ("traj_vln_mj.deploy", []),
    "twin": ("traj_vln_mj.twin", []),
    "dataset": ("traj_vln_mj.dataset", []),
    "replay": ("traj_vln_mj.replay", []),
    "scene": ("traj_vln_mj.scene.__main__", []),
    "scene.authoring": ("traj_vln_mj.scene.authoring", []),
    "recording": ("traj_vln_mj.recording", ["capture"]),
    "control.identify": ("traj_vln_mj.control.identify", []),
    "finetune": ("traj_vln_mj.finetune", []),
    "tiny": ("traj_vln_mj.tiny", []),
    "serve": ("traj_vln_mj.serve", []),
    "extrinsics": ("traj_vln_mj.extrinsics.__main__", []),
}

_REAL_TYRO_CLI = tyro.cli
_REAL_PARSE_ARGS = argparse.ArgumentParser.parse_args
_REAL_PARSE_KNOWN = argparse.ArgumentParser.parse_known_args


class _CaughtParseError(Exception):
    """Raised by the patched parse: carries how to build and run the parser."""

    def __init__(self, parser: argparse.ArgumentParser, parse: Callable[[list[str]], Any]) -> None:
        super().__init__("caught")
        self.parser = parser
        self.parse = parse


def _tyro_stub(f: Any, *_: Any, **kwargs: Any) -> Any:
    kw = {k: v for k, v in kwargs.items() if k in ("prog", "description", "default", "config")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        parser: Any = tyro.extras.get_parser(f, **kw)
    run_kw = {k: v for k, v in kwargs.items() if k != "args"}

    def parse(argv: list[str]) -> Any:
        return _REAL_TYRO_CLI(f, args=argv, **run_kw)

    raise _CaughtParseError(parser, parse)


def _argparse_stub(self: argparse.ArgumentParser, *_: Any, **__: Any) -> Any:
    def parse(argv: list[str]) -> Any:
        return _REAL_PARSE_ARGS(self, argv)

    raise _CaughtParseError(self, parse)


@contextmanager
def _patched() -> Iterator[None]:
    with (
        mock.patch.object(tyro, "cli", _tyro_stub),
        mock.patch.object(argparse.ArgumentParser, "parse_args", _argparse_stub),
        mock.patch.object(argparse.ArgumentParser, "parse_known_args", _argparse_stub),
    ):
        yield


def catch_parser(name: str) -> _CaughtParseError:
    """The parser entry point ``name`` builds (its ``main`` stopped at the parse)."""
    module_name, prefix = ENTRY_POINTS[name]
    module = importlib.import_module(module_name)
    with _patched():
        try:
            module.main([*prefix, "--help"])
        except _CaughtParseError as caught:
            return caught
    raise RuntimeError(f"{name}: main returned without parsing its command line")


def _jsonable(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if dataclasses.is_dataclass(value):
        return repr(value)
    return str(value)


def _nargs(action: argparse.Action) -> str:
    return "1" if action.nargs is None else str(action.nargs)


def _is_required(action: argparse.Action) -> bool:
    if action.option_strings:
        return bool(action.required)
    return action.nargs in (None, "+") or isinstance(action.nargs, int)


def _dummy(action: argparse.Action) -> list[str]:
    choices = list(action.choices) if action.choices else None
    value = str(choices[0]) if choices else "1"
    count = action.nargs if isinstance(action.nargs, int) else 1
    return [value] * count


def _least_argv(
    parser: argparse.ArgumentParser, also: tuple[argparse.Action, ...] = ()
) -> list[str]:
    argv: list[str] = []
    for action in _actions(parser):
        if _is_required(action) or action in also:
            argv += [*action.option_strings[:1], *_dummy(action)]
    return argv


def _actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in parser._actions
        if a.dest != "help" and a.nargs != argparse.PARSER and a.help != argparse.SUPPRESS
    ]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in parser._actions:
        if a.nargs == argparse.PARSER:
            return dict(a.choices or {})
    return {}


def _value_of(result: Any, dest: str) -> Any:
    if isinstance(result, argparse.Namespace):
        return getattr(result, dest)
    value = result
    for part in dest.split("."):
        if part.startswith("__tyro"):  # tyro's wrapper of a subcommand's fields
            continue
        value = getattr(value, part.replace("-", "_"))
    return value


def _choices(action: argparse.Action) -> list[str] | None:
    """The accepted values, less tyro's ``None`` of an optional field (its default unset)."""
    if not action.choices:
        return None
    return sorted(str(c) for c in action.choices if str(c) != "None")


def _needs_one(
    parser: argparse.ArgumentParser,
    parse: Callable[[list[str]], Any],
    action: argparse.Action,
    prefix: list[str],
) -> bool:
    """Whether a variable-length positional refuses to be empty (argparse's ``+``; tyro's
    ``*`` with a constructor refusing none): probed by parsing without it."""
    if action.nargs == "+":
        return True
    argv = [*prefix]
    for other in _actions(parser):
        if other is not action and _is_required(other):
            argv += [*other.option_strings[:1], *_dummy(other)]
    try:
        _quiet_parse(parse, argv)
    except (SystemExit, Exception):
        return True
    return False


def _describe(action: argparse.Action, result: Any, needs_one: bool) -> dict[str, Any]:
    required = _is_required(action) or needs_one
    nargs = "+" if needs_one else _nargs(action)
    return {
        "takes_value": action.nargs != 0,
        "repeatable": "append" in type(action).__name__.lower(),
        "nargs": nargs,
        "required": required,
        "default": "<required>" if required else _jsonable(_value_of(result, action.dest)),
        "choices": _choices(action),
    }


def _quiet_parse(parse: Callable[[list[str]], Any], argv: list[str]) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return parse(argv)


def describe_parser(
    parser: argparse.ArgumentParser, parse: Callable[[list[str]], Any], prefix: list[str]
) -> dict[str, Any]:
    """Options (keyed by every option string), positionals (in order) and subcommands."""
    subs = _subparsers(parser)
    if subs:
        return {
            "subcommands": {
                name: describe_parser(sub, parse, [*prefix, name]) for name, sub in subs.items()
            }
        }
    one_or_more = tuple(
        a
        for a in _actions(parser)
        if not a.option_strings and a.nargs in ("*", "+") and _needs_one(parser, parse, a, prefix)
    )
    result = _quiet_parse(parse, [*prefix, *_least_argv(parser, one_or_more)])
    options: dict[str, Any] = {}
    positionals: list[dict[str, Any]] = []
    for action in _actions(parser):
        info = _describe(action, result, action in one_or_more)
        if not action.option_strings:
            positionals.append(info)
        for option in action.option_strings:
            options[option] = {**info, "flag_group": sorted(action.option_strings)}
    return {"options": dict(sorted(options.items())), "positionals": positionals}


def capture(name: str) -> dict[str, Any]:
    """Entry point ``name``'s command line as JSON-able data."""
    caught = catch_parser(name)
    return describe_parser(caught.parser, caught.parse, [])


def differences(got: Any, want: Any, path: str = "") -> list[str]:
    """Readable differences between two captures (``path: got != want``)."""
    if isinstance(got, dict) and isinstance(want, dict):
        out: list[str] = []
        for key in sorted(set(got) | set(want)):
            if key not in want:
                out.append(f"{path}/{key}: new")
            elif key not in got:
                out.append(f"{path}/{key}: missing")
            else:
                out += differences(got[key], want[key], f"{path}/{key}")
        return out
    if isinstance(got, list) and isinstance(want, list) and len(got) == len(want):
        return [
            d
            for i, (g, w) in enumerate(zip(got, want, strict=True))
            for d in differences(g, w, f"{path}[{i}]")
        ]
    return [] if got == want else [f"{path}: {got!r} != {want!r}"]


def capture_all() -> dict[str, Any]:
    """Every entry point's command line."""
    return {name: capture(name) for name in ENTRY_POINTS}


def main() -> int:
    """Write the golden file."""
    data = capture_all()
    GOLDEN_PATH.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN_PATH.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(GOLDEN_PATH, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
