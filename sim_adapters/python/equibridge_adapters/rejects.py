"""Counting and rate-limited logging of rejected input (as Rust's `bridge::rejects`), so bad
messages never crash a node and never flood its log."""

from __future__ import annotations

import logging
import threading
import time

from .wire import REJECT_KINDS, WireError

log = logging.getLogger("equibridge")


class Rejects:
    """Per-kind reject counters with logging limited to once per second per kind, so a flood of
    bad messages never floods the log and never stops the node."""

    def __init__(self, log_every_s: float = 1.0) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self._last: dict[str, float] = {}
        self._every = log_every_s

    def record(self, key: str, err: WireError) -> None:
        with self._lock:
            self.counts[err.kind] += 1
            n = self.counts[err.kind]
            now = time.monotonic()
            last = self._last.get(err.kind)
            should_log = last is None or now - last >= self._every
            if should_log:
                self._last[err.kind] = now
        if should_log:
            log.warning("rejected message on %s: kind=%s total=%d: %s", key, err.kind, n, err)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in self.counts.items() if v}
