"""Every entry point's command line matches tests/data/cli_golden.json (captured from main before
the config-tree renovation): no flag changed spelling, arity, default or choices."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pytest
import tyro

sys.path.insert(0, str(Path(__file__).parent))
import golden_cli  # noqa: E402

GOLDEN: dict[str, Any] = json.loads(golden_cli.GOLDEN_PATH.read_text())


def test_golden_names_every_entry_point() -> None:
    """The golden file and the capture list name the same 14 entry points."""
    assert sorted(GOLDEN) == sorted(golden_cli.ENTRY_POINTS)
    assert len(GOLDEN) == 14


@pytest.mark.parametrize("name", sorted(golden_cli.ENTRY_POINTS))
def test_entry_point_matches_golden(name: str) -> None:
    """The parser entry point ``name`` builds today gives the golden flags, defaults, choices."""
    assert golden_cli.differences(golden_cli.capture(name), GOLDEN[name]) == []


def _argparse_toy(default: int) -> golden_cli._CaughtParseError:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--max-calls", type=int, default=default)
    parser.add_argument("--plant", choices=["kinematic", "physics"], default="kinematic")
    parser.add_argument("--insecure", action="store_true")
    return golden_cli._CaughtParseError(parser, parser.parse_args)


@dataclass(frozen=True, kw_only=True)
class _Toy:
    out: tyro.conf.Positional[str]
    max_calls: int = 80
    plant: Literal["kinematic", "physics"] = "kinematic"
    insecure: tyro.conf.FlagCreatePairsOff[bool] = False


def _describe(caught: golden_cli._CaughtParseError) -> dict[str, Any]:
    return golden_cli.describe_parser(caught.parser, caught.parse, [])


def test_capture_is_backend_neutral_and_sees_a_changed_default() -> None:
    """An argparse parser and a tyro dataclass with the same flags capture alike; a changed
    default (80 -> 81) or spelling does not."""
    with golden_cli._patched(), pytest.raises(golden_cli._CaughtParseError) as tyro_caught:
        tyro.cli(_Toy, args=[])
    tyro_side = _describe(tyro_caught.value)
    assert _describe(_argparse_toy(80)) == tyro_side
    assert _describe(_argparse_toy(81)) != tyro_side
    renamed = _describe(_argparse_toy(80))
    renamed["options"]["--max-call"] = renamed["options"].pop("--max-calls")
    assert renamed != tyro_side
