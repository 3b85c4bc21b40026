"""The one command-line wrapper every entry point uses: parsing, bad input, exit codes, signals.

An entry point's ``main(argv)`` is::

    def main(argv: list[str] | None = None) -> int:
        return cli.run(MyArgs, execute, prog="python -m traj_vln_mj.thing", signals=...)

:func:`parse` turns ``argv`` into the entry point's tyro dataclass (``--help`` and tyro's own
usage errors exit as tyro makes them, code 2). :func:`run` parses and calls the body; a
:class:`~traj_vln_mj.errors.TrajVlnError` from either becomes ONE line ``error: ...`` on stderr
and :data:`~traj_vln_mj.outcomes.BAD_INPUT_EXIT` (2). The signal behaviour is the entry point's
(:class:`Signals`):

- ``SAFE_POINTS``: SIGINT/SIGTERM only set :mod:`traj_vln_mj.interrupts`' flag, the work ends at
  its next safe point (``run``, ``eval``, ``dataset``; their own ``main`` reads the flag).
- ``RAISE``: the first SIGINT raises ``KeyboardInterrupt`` at once (Python's default), SIGTERM
  ends the process, whatever handlers were installed before
  (:func:`~traj_vln_mj.interrupts.default_signals`; short commands: ``scene``, ``tiny``,
  ``finetune``, ``identify``, ...).
- ``OWN``: the entry point installs its own handlers (``serve`` and ``twin``'s graceful shutdown,
  ``deploy``'s StopMove-first handler); the wrapper leaves the signals alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import io
import sys
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any, TypeVar

import tyro

from traj_vln_mj.atomic import jsonable
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.interrupts import default_signals, signal_flags
from traj_vln_mj.outcomes import BAD_INPUT_EXIT

T = TypeVar("T")

#: Version of the ``config_tree`` saved in episode.json and run.json.
CONFIG_TREE_VERSION = 1


class Signals(enum.Enum):
    """How an entry point treats SIGINT / SIGTERM (see the module doc)."""

    SAFE_POINTS = "safe_points"
    RAISE = "raise"
    OWN = "own"


def argv_or_sys(argv: Sequence[str] | None) -> list[str]:
    """``argv`` as a list (``sys.argv[1:]`` when None)."""
    return list(sys.argv[1:] if argv is None else argv)


def parse(
    cls: Callable[..., T],
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str | None = None,
    default: T | None = None,
) -> T:
    """``argv`` (None: ``sys.argv[1:]``) -> an instance of the tyro dataclass ``cls``."""
    kwargs: dict[str, Any] = {"prog": prog}
    if description is not None:
        kwargs["description"] = description
    if default is not None:
        kwargs["default"] = default
    tyro_stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(tyro_stderr):
            parsed = tyro.cli(cls, args=argv_or_sys(argv), **kwargs)
    except SystemExit as exc:
        rejected = _config_error_in(exc)
        if rejected is not None:
            raise rejected from None  # one line (the caller's bad_input), not tyro's box
        sys.stderr.write(tyro_stderr.getvalue())
        raise
    sys.stderr.write(tyro_stderr.getvalue())
    return parsed


def _config_error_in(exc: BaseException) -> TrajVlnError | None:
    """The :class:`TrajVlnError` a config's own validation raised while tyro built it (tyro
    reports a ``ValueError`` of a constructor in a box and exits 2; the error is in the exit's
    context chain), or None (help, a usage error)."""
    seen: BaseException | None = exc.__context__
    while seen is not None:
        if isinstance(seen, TrajVlnError):
            return seen
        seen = seen.__context__
    return None


def signal_context(signals: Signals) -> AbstractContextManager[None]:
    """The context an entry point's work runs in for ``signals``."""
    if signals is Signals.SAFE_POINTS:
        return signal_flags()
    return default_signals() if signals is Signals.RAISE else nullcontext()


def bad_input(exc: TrajVlnError) -> int:
    """Print the one-line error of bad input; return its exit code."""
    print(f"error: {exc}", file=sys.stderr)
    return BAD_INPUT_EXIT


def run(
    cls: Callable[..., T],
    body: Callable[[T], int],
    argv: Sequence[str] | None,
    *,
    prog: str,
    signals: Signals,
    description: str | None = None,
) -> int:
    """Parse ``argv`` into ``cls``, run ``body`` on it; bad input -> one line and exit 2."""
    with signal_context(signals):
        try:
            return int(body(parse(cls, argv, prog=prog, description=description)))
        except TrajVlnError as exc:
            return bad_input(exc)


def _one_or_more(strings: list[str]) -> tuple[str, ...]:
    if not strings:
        raise ValueError("at least one value is required")
    return tuple(strings)


def one_or_more(metavar: str) -> tyro.constructors.PrimitiveConstructorSpec[tuple[str, ...]]:
    """A variable-length positional that refuses to be empty (argparse's ``nargs="+"``):
    ``Annotated[tuple[str, ...], tyro.conf.Positional, cli.one_or_more("LOGS")]``."""
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs="*",
        metavar=f"{metavar} [{metavar} ...]",
        instance_from_str=_one_or_more,
        is_instance=lambda value: isinstance(value, tuple),
        str_from_instance=list,
    )


def split_commas(values: str | Sequence[str]) -> list[str]:
    """``"a,b"`` or ``["a,b", "c"]`` -> ``["a", "b", "c"]`` (comma lists as argparse gave)."""
    items = [values] if isinstance(values, str) else list(values)
    return [part.strip() for item in items for part in item.split(",") if part.strip()]


def _leaves(cls: type) -> Iterator[tuple[tuple[str, ...], dataclasses.Field[Any]]]:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        nested = hints.get(f.name)
        if isinstance(nested, type) and dataclasses.is_dataclass(nested):
            for path, leaf in _leaves(nested):
                yield (f.name, *path), leaf
        else:
            yield (f.name,), f


def _coerce(current: Any, value: Any, name: str) -> Any:
    """``value`` as the enum ``current`` is one of (TOML has strings), else unchanged."""
    if not isinstance(current, enum.Enum) or isinstance(value, enum.Enum):
        return value
    try:
        return type(current)(value)
    except ValueError:
        valid = ", ".join(str(m.value) for m in type(current))
        raise ConfigError(f"{name} {value!r} is not one of {valid}") from None


def _replace_path(obj: Any, path: tuple[str, ...], value: Any) -> Any:
    if len(path) == 1:
        value = _coerce(getattr(obj, path[0]), value, path[0])
        return dataclasses.replace(obj, **{path[0]: value})
    inner = _replace_path(getattr(obj, path[0]), path[1:], value)
    return dataclasses.replace(obj, **{path[0]: inner})


def replace_flat(obj: T, values: Mapping[str, Any]) -> T:
    """``obj`` (a dataclass with nested blocks) with its leaf fields named in ``values`` set
    (a flat ``--config`` TOML onto a nested tree; an unknown key is a ConfigError)."""
    paths = {path[-1]: path for path, _ in _leaves(type(obj))}
    unknown = sorted(set(values) - set(paths))
    if unknown:
        raise ConfigError(
            f"unknown option(s) {', '.join(unknown)}; valid: {', '.join(sorted(paths))}"
        )
    for key, value in values.items():
        obj = _replace_path(obj, paths[key], value)
    return obj


def leaf_names(cls: type) -> list[str]:
    """The leaf field names of a dataclass with nested blocks (what a flat TOML may set)."""
    return [path[-1] for path, _ in _leaves(cls)]


#: The marker of ``tyro.conf.Suppress`` (a field that is no flag).
_SUPPRESS_MARKER = typing.get_args(tyro.conf.Suppress[int])[1]
_ARG_CONFIG = type(tyro.conf.arg())


def _flag_name(cls: type, f: dataclasses.Field[Any]) -> str | None:
    """The flag name of field ``f`` of ``cls`` with underscores (its ``tyro.conf.arg(name=...)``
    or the field's name), or None when it is ``tyro.conf.Suppress``-ed."""
    hint = typing.get_type_hints(cls, include_extras=True).get(f.name)
    if typing.get_origin(hint) is not typing.Annotated:
        return f.name
    name = f.name
    for meta in typing.get_args(hint)[1:]:
        if meta is _SUPPRESS_MARKER:
            return None
        given = getattr(meta, "name", None) if isinstance(meta, _ARG_CONFIG) else None
        if isinstance(given, str):
            name = given.replace("-", "_")
    return name


def flat_dict(obj: Any) -> dict[str, Any]:
    """A dataclass with nested blocks as one flat ``{flag name: value}`` dict (the shape the
    entry points' flat argument dataclasses had: episode.json's ``config.run``, deploy's
    ``config.deploy``): a field renamed with ``tyro.conf.arg(name=...)`` is keyed by that name
    (``iface``), a ``tyro.conf.Suppress``-ed one is left out."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        name = _flag_name(type(obj), f)
        if name is None:
            continue
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(flat_dict(value))
        else:
            out[name] = value
    return out


def config_tree(**blocks: Any) -> dict[str, Any]:
    """The versioned resolved config tree: ``{"version": 1, name: block as JSON, ...}``."""
    return {"version": CONFIG_TREE_VERSION, **{k: jsonable(v) for k, v in blocks.items()}}


__all__ = [
    "CONFIG_TREE_VERSION",
    "Signals",
    "argv_or_sys",
    "bad_input",
    "config_tree",
    "flat_dict",
    "leaf_names",
    "one_or_more",
    "parse",
    "replace_flat",
    "run",
    "signal_context",
    "split_commas",
]
