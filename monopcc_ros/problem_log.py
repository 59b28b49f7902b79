"""Counting and rate-limited logging of bad input, one log line per kind of problem per interval.

A camera that sends garbage at 60 Hz must neither flood the log nor go unnoticed: every problem is counted
under its kind ("image", "camera_info", …) and the first one of each kind in an interval is logged, with
how many of that kind were left unlogged since the previous line. rclpy's own throttling is per call site,
so one site reporting several kinds would hide all but the first; this is per kind.
"""
from __future__ import annotations

import threading
import time
from collections import Counter

from monopcc.data.images import ImageDecodeError
from monopcc.inference.engine import NonFiniteOutput


def frame_problem_kind(error: Exception) -> tuple[str, str]:
    """(kind, log severity) of what made a frame fail: bad input is a warning, anything else is a bug."""
    if isinstance(error, ImageDecodeError):
        return "image", "warning"
    if isinstance(error, NonFiniteOutput):
        return "model_output", "warning"
    if isinstance(error, ValueError):  # e.g. a camera_info the node cannot use
        return "frame", "warning"
    return "internal", "error"


class ProblemLog:
    """`report(kind, text)` counts and (at most once per `interval` seconds per kind) logs a problem.

    `counts[kind]` is how many were reported, `lines[kind]` how many log lines they produced. Thread-safe:
    the executor's callbacks and the node's worker thread report into the same instance.
    """

    def __init__(self, logger, interval: float, clock=time.monotonic):
        self.counts: Counter = Counter()
        self.lines: Counter = Counter()
        self._logger, self._interval, self._clock = logger, interval, clock
        self._last_line: dict[str, float] = {}
        self._unlogged: Counter = Counter()
        self._lock = threading.Lock()

    def report(self, kind: str, text: str, severity: str = "warning") -> None:
        with self._lock:
            self.counts[kind] += 1
            now = self._clock()
            last = self._last_line.get(kind)
            if last is not None and now - last < self._interval:
                self._unlogged[kind] += 1
                return
            unlogged = self._unlogged.pop(kind, 0)
            self._last_line[kind] = now
            self.lines[kind] += 1
        more = f" ({unlogged} more {kind} problems since the last report)" if unlogged else ""
        # rclpy fixes a call site's severity at its first call, so each severity has its own line
        if severity == "error":
            self._logger.error(f"{kind}: {text}{more}")
        else:
            self._logger.warning(f"{kind}: {text}{more}")

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> str:
        with self._lock:
            return ", ".join(f"{kind} {n}" for kind, n in sorted(self.counts.items())) or "none"
