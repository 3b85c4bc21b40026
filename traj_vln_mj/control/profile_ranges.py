"""Response profiles as ranges: each value's plausible range and source, and seeded draws.

The shipped profile (``assets/g1/response.toml``) gives one value per parameter; what is known of
the real G1 is mostly a range (the field report's dead band lies between 0.12 m/s, which did not
move the robot, and 0.20 m/s, which did). ``assets/g1/response_ranges.toml`` gives, per section
and key of the profile, an inline table ``{ low, high, source }``; :func:`load_profile_ranges`
reads and checks it against :class:`~traj_vln_mj.control.response.ResponseProfile`, and
:func:`draw_profile` draws one profile with every ranged value uniform and independent over its
range (seeded by ``(seed, index)``; unranged values stay at the base profile's). ``eval
--profile-sweep N`` runs every episode under the draws ``0 .. N-1``.

Units are the profile's (s, m/s, rad/s, deg).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from traj_vln_mj.control.response import ResponseProfile, load_response_profile
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.toml_config import read_toml

#: The shipped ranges of the G1 profile's values, with their sources.
DEFAULT_RANGES_PATH = shipped_dir("assets") / "g1" / "response_ranges.toml"


class ValueRange(NamedTuple):
    """The plausible range ``[low, high]`` of ``section.key`` and where it comes from."""

    section: str
    key: str
    low: float
    high: float
    source: str

    @property
    def name(self) -> str:
        """``section.key``."""
        return f"{self.section}.{self.key}"


def _sections() -> dict[str, type]:
    """Profile section name -> its dataclass (the fields of ResponseProfile that are sections)."""
    base = ResponseProfile()
    return {
        f.name: type(getattr(base, f.name))
        for f in dataclasses.fields(ResponseProfile)
        if dataclasses.is_dataclass(getattr(base, f.name))
    }


def ranges_from_dict(raw: dict, *, source: str = "profile ranges") -> tuple[ValueRange, ...]:
    """Checked :class:`ValueRange` s of a TOML-shaped dict; one-line :class:`ConfigError` naming
    the entry (unknown section or key, missing low / high / source, low > high)."""
    sections = _sections()
    out: list[ValueRange] = []
    for section, table in raw.items():
        if section not in sections or not isinstance(table, dict):
            valid = ", ".join(sorted(sections))
            raise ConfigError(f"{source}: [{section}] is not a profile section; valid: {valid}")
        keys = {f.name for f in dataclasses.fields(sections[section])}
        for key, entry in table.items():
            where = f"{source}: {section}.{key}"
            if key not in keys:
                raise ConfigError(f"{where} is not a key of [{section}]; valid: {sorted(keys)}")
            if not isinstance(entry, dict) or set(entry) != {"low", "high", "source"}:
                raise ConfigError(f'{where} must be {{ low = N, high = N, source = "..." }}')
            low, high = entry["low"], entry["high"]
            numbers = all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in (low, high)
            )
            if not numbers or low > high:
                raise ConfigError(f"{where}: low and high must be numbers, low <= high")
            out.append(ValueRange(section, key, float(low), float(high), str(entry["source"])))
    return tuple(out)


def load_profile_ranges(path: str | Path | None = None) -> tuple[ValueRange, ...]:
    """Read a ranges TOML (default: the shipped ``assets/g1/response_ranges.toml``)."""
    path = Path(path) if path is not None else DEFAULT_RANGES_PATH
    return ranges_from_dict(read_toml(path, what="profile ranges"), source=str(path))


def draw_values(ranges: tuple[ValueRange, ...], seed: int, index: int) -> dict[str, float]:
    """``section.key`` -> a value uniform over its range; draw ``index`` of run ``seed``."""
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, int(index)])
    return {r.name: float(rng.uniform(r.low, r.high)) for r in ranges}


def with_values(base: ResponseProfile, values: dict[str, float]) -> ResponseProfile:
    """``base`` with ``section.key`` values replaced (the sections' checks apply)."""
    by_section: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        section, key = name.split(".", 1)
        by_section.setdefault(section, {})[key] = value
    return dataclasses.replace(
        base,
        **{s: dataclasses.replace(getattr(base, s), **kv) for s, kv in by_section.items()},
    )


class ProfileDraw(NamedTuple):
    """Profile draw ``index``: the profile and the drawn values (``section.key`` -> value)."""

    index: int
    profile: ResponseProfile
    values: dict[str, float]


def draw_profile(
    index: int,
    *,
    seed: int = 0,
    base: ResponseProfile | None = None,
    ranges: tuple[ValueRange, ...] | None = None,
) -> ProfileDraw:
    """Profile draw ``index`` of run ``seed``: ``base`` (default the shipped profile) with every
    value of ``ranges`` (default the shipped ranges) drawn uniformly and independently."""
    base = base or load_response_profile()
    ranges = load_profile_ranges() if ranges is None else ranges
    values = draw_values(ranges, seed, index)
    return ProfileDraw(int(index), with_values(base, values), values)


__all__ = [
    "DEFAULT_RANGES_PATH",
    "ProfileDraw",
    "ValueRange",
    "draw_profile",
    "draw_values",
    "load_profile_ranges",
    "ranges_from_dict",
    "with_values",
]
