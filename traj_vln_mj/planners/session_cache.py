"""Stage 1's cache kept between a server's calls: the planner server's session state.

In process, a planner can reuse stage 1's KV cache for the stage 2 of the same call (the prompt
of stage 2 starts with stage 1's conversation). Through the planner server the two stages are two
HTTP requests, and many robots and evaluation workers share the planner, so the server keeps the
caches of every conversation itself: a :class:`SessionCache` keyed by ``(session, call_index)``
(the ``X-TrajVLN-Session`` header of the client, the call's index in its episode), bounded in
entries and in bytes (least recently used dropped first), expired by age, and emptied for a
session by its ``/reset``.

A planner takes part through the optional hook :class:`KeepsStage1Cache`: after a stage-1 batch
the server asks it for the cache each session left (:meth:`~KeepsStage1Cache.pop_stage1_cache`)
and keeps it; before a stage-2 batch it hands the cache of that call back
(:meth:`~KeepsStage1Cache.put_stage1_cache`), and the planner decides whether the cache fits
(its own check: same call, same instruction and images). A planner without the hook is served as
before (and may keep its own bounded cache per session).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

from traj_vln_mj.errors import ConfigError


@dataclass(frozen=True)
class Stage1Cache:
    """What a planner left after a stage-1 call, opaque to the server.

    ``call_index``: the call it belongs to; ``value``: the planner's own object (the VLM: its KV
    cache and the digest of the prompt it encodes); ``nbytes``: its size in bytes, as the planner
    measures it (what the server's byte bound counts)."""

    call_index: int
    value: Any
    nbytes: int


@runtime_checkable
class KeepsStage1Cache(Protocol):
    """The optional planner hook of stage-1 cache reuse through the server (see the module doc)."""

    def pop_stage1_cache(self, session: str) -> Stage1Cache | None:
        """Take the cache the last stage 1 of ``session`` left out of the planner (None: none)."""

    def put_stage1_cache(self, session: str, cache: Stage1Cache) -> None:
        """Give ``session``'s stage-1 cache back before its stage 2 (the planner may ignore it)."""


@dataclass(frozen=True, kw_only=True)
class SessionCacheConfig:
    """Bounds of a :class:`SessionCache`: at most ``max_entries`` caches and ``max_bytes`` bytes
    (least recently used dropped first), none older than ``max_age_s`` seconds."""

    max_entries: int = 64
    max_bytes: int = 2 << 30
    max_age_s: float = 300.0

    def __post_init__(self) -> None:
        if self.max_entries < 1 or self.max_bytes < 1 or not self.max_age_s > 0:
            raise ConfigError(
                f"session cache bounds must be > 0, got max_entries={self.max_entries}, "
                f"max_bytes={self.max_bytes}, max_age_s={self.max_age_s}"
            )


class SessionCacheStats(NamedTuple):
    """What a :class:`SessionCache` holds now and has dropped so far."""

    entries: int
    nbytes: int
    hits: int
    misses: int
    evicted: int


class SessionCache:
    """Stage-1 caches keyed by ``(session, call_index)`` within :class:`SessionCacheConfig`'s
    bounds (thread-safe). ``clock`` (seconds, monotonic) is replaceable for tests."""

    def __init__(
        self,
        config: SessionCacheConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or SessionCacheConfig()
        self._clock = clock
        self._lock = threading.Lock()
        self._entries: OrderedDict[tuple[str, int], tuple[float, Stage1Cache]] = OrderedDict()
        self._nbytes = 0
        self._hits = self._misses = self._evicted = 0

    def put(self, session: str, cache: Stage1Cache) -> None:
        """Keep ``cache`` as ``(session, cache.call_index)``'s, dropping what the bounds require
        (a cache larger than ``max_bytes`` on its own is not kept)."""
        key = (session, int(cache.call_index))
        with self._lock:
            self._drop(key)
            if cache.nbytes > self.config.max_bytes:
                self._evicted += 1
                return
            self._entries[key] = (self._clock(), cache)
            self._nbytes += cache.nbytes
            self._expire()
            while (
                len(self._entries) > self.config.max_entries or self._nbytes > self.config.max_bytes
            ):
                self._drop(next(iter(self._entries)))
                self._evicted += 1

    def take(self, session: str, call_index: int) -> Stage1Cache | None:
        """Remove and return ``(session, call_index)``'s cache (None: none, or it expired)."""
        with self._lock:
            self._expire()
            entry = self._entries.pop((session, int(call_index)), None)
            if entry is None:
                self._misses += 1
                return None
            self._nbytes -= entry[1].nbytes
            self._hits += 1
            return entry[1]

    def evict_session(self, session: str) -> int:
        """Drop every cache of ``session`` (its ``/reset``); returns how many were dropped."""
        with self._lock:
            keys = [k for k in self._entries if k[0] == session]
            for key in keys:
                self._drop(key)
            self._evicted += len(keys)
            return len(keys)

    def stats(self) -> SessionCacheStats:
        """Entries and bytes held (after dropping the expired), hits, misses, evictions."""
        with self._lock:
            self._expire()
            return SessionCacheStats(
                len(self._entries), self._nbytes, self._hits, self._misses, self._evicted
            )

    def _drop(self, key: tuple[str, int]) -> None:
        entry = self._entries.pop(key, None)
        if entry is not None:
            self._nbytes -= entry[1].nbytes

    def _expire(self) -> None:
        oldest = self._clock() - self.config.max_age_s
        while self._entries:
            key, (stored, _) = next(iter(self._entries.items()))
            if stored > oldest:  # insertion order is age order: every later one is younger
                break
            self._drop(key)
            self._evicted += 1


__all__ = [
    "KeepsStage1Cache",
    "SessionCache",
    "SessionCacheConfig",
    "SessionCacheStats",
    "Stage1Cache",
]
