"""The progress bar of an evaluation: episodes done (resumed ones included), SR so far, ETA."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any


class Progress:
    """A tqdm bar on stderr; ``enabled=False`` makes every method a no-op.

    SR so far is over the episodes with metrics (resumed and new); errors and crashes are counted
    beside it. tqdm's ETA uses this session's rate only (resumed episodes do not distort it).
    """

    def __init__(
        self, total: int, done: Iterable[dict[str, Any]] = (), *, enabled: bool = True
    ) -> None:
        self.enabled = enabled
        self._sr_sum = 0.0
        self._ok = 0
        self._failed = 0
        done = list(done)
        for rec in done:
            self._count(rec)
        self._bar = None
        if enabled:
            from tqdm import tqdm

            tty = sys.stderr.isatty()
            self._bar = tqdm(
                total=total,
                initial=len(done),
                unit="ep",
                desc="eval",
                file=sys.stderr,
                dynamic_ncols=True,
                smoothing=0.1,
                mininterval=0.5 if tty else 30.0,
            )  # a log file gets few lines
            self._bar.set_postfix_str(self._postfix(), refresh=True)

    def _count(self, rec: dict[str, Any]) -> None:
        metrics = rec.get("metrics")
        if rec.get("status") == "ok" and metrics:
            self._ok += 1
            self._sr_sum += float(metrics.get("sr") or 0.0)
        else:
            self._failed += 1

    def _postfix(self) -> str:
        sr = f"{100.0 * self._sr_sum / self._ok:.1f}%" if self._ok else "-"
        return f"SR={sr} failed={self._failed}"

    def update(self, record: dict[str, Any]) -> None:
        """Count one finished episode."""
        self._count(record)
        if self._bar is not None:
            self._bar.set_postfix_str(self._postfix(), refresh=False)
            self._bar.update(1)

    def close(self) -> None:
        """Finish the bar."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
