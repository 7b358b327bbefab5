"""Stream cadence: how long each telemetry stream may stay silent before it counts as stopped.

A link may be thinned (a slow radio, a simulator run faster than real time), so every
"stopped"/"fresh" timeout is at least `STREAM_TIMEOUT_PERIODS` times the stream's recent
median arrival interval (by the boot clock) and the clock's own step; `floor_s` is the
least. A hole in the boot clock itself (no message at all for more than `max_gap_s`) is an
outage of the link or of the agent, not a stream stopping: `Cadence.outages` keeps them.
"""

from __future__ import annotations

from collections import deque

import numpy as np

STREAM_TIMEOUT_PERIODS = 2.5
CADENCE_WINDOW = 9
CLOCK = "clock"


def _median(values) -> float:
    """Median of a short window (plain Python: numpy's call overhead dominates at this size)."""
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


class Cadence:
    """Arrival times per stream on the boot clock, their median periods, and clock outages."""

    def __init__(self, floor_s: float) -> None:
        self.floor_s = floor_s
        self._arrival_s: dict[str, float] = {}
        self._periods: dict[str, deque[float]] = {}
        self._period_s: dict[str, float] = {}
        self._timeouts: dict[str, float] = {}     # timeout_s per stream, until a period changes
        self.outages: list[tuple[float, float]] = []

    def note(self, stream: str, now_s: float | None) -> None:
        """`stream` delivered a message at clock time `now_s`."""
        if now_s is None:
            return
        last = self._arrival_s.get(stream)
        if last is not None and now_s > last:
            window = self._periods.get(stream)
            if window is None:
                window = self._periods[stream] = deque(maxlen=CADENCE_WINDOW)
            window.append(now_s - last)
            period = _median(window)
            if period != self._period_s.get(stream):
                self._period_s[stream] = period
                if stream == CLOCK:
                    self._timeouts.clear()      # every stream's timeout counts the clock's step
                else:
                    self._timeouts.pop(stream, None)
        self._arrival_s[stream] = now_s

    def period_s(self, stream: str) -> float:
        """Median arrival interval of `stream` (0 until known)."""
        return self._period_s.get(stream, 0.0)

    def timeout_s(self, stream: str) -> float:
        """How long `stream` may be silent before it counts as stopped."""
        timeout = self._timeouts.get(stream)
        if timeout is None:
            period = max(self._period_s.get(stream, 0.0), self._period_s.get(CLOCK, 0.0))
            timeout = self._timeouts[stream] = max(self.floor_s, STREAM_TIMEOUT_PERIODS * period)
        return timeout

    def outage(self, t0: float, t1: float) -> None:
        """No clock message from t0 to t1: forget arrival times (periods stay)."""
        self.outages.append((t0, t1))
        self._arrival_s = {}

    def outage_s(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Seconds of outage inside each interval [a_i, b_i]."""
        out = np.zeros(len(a))
        for t0, t1 in self.outages:
            out += np.clip(np.minimum(b, t1) - np.maximum(a, t0), 0.0, None)
        return out
