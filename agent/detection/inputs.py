"""Reading MAVLink messages into facts: field readers and the helpers that keep what the
messages say, each owning its own state.

The surfacing detector's message handlers (`agent.detection.surfacing`) validate the fields they
need with `number` (a NaN, a missing field or a value out of range is ignored, never raised)
and hand them to these helpers, which compute facts; the detector's transition table decides
what follows:

- `VehicleClock`: the autopilot's boot time from time_boot_ms, its reboots and the outages of
  the link, and GPS time stamps mapped onto it through the Unix offset of a `BootClock` (the
  one AgentCore owns and hands over; a detector on its own keeps one);
- `EkfStatus`: whether EKF_STATUS_REPORT says the horizontal position is aided, and how fresh;
- `StreamStamps`: each stream's last sample, so that a sample must come later than the last.

Frames and origins (`agent.detection.origin`), fixes (`fixes`), depth (`depth`), stream
cadence (`cadence`) and the two dead reckonings (`autopilot`, `deadreckoning`) have theirs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agent.core.clock import UNIX_MIN_US, BootClock

REBOOT_BACKSTEP_S = 1.0     # a boot time this far behind the clock is a reboot
MAX_RANGE_M = 500e3
MAX_LOCAL_M = 1e6
MAX_DEPTH_M = 1e5
MAX_SPEED_MPS = 1e3
EKF_POS_HORIZ_REL = 0x08
EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80


def number(msg, name: str) -> float:
    """Field `name` as a float; NaN if missing or not a number."""
    try:
        return float(getattr(msg, name))
    except (AttributeError, TypeError, ValueError, OverflowError):
        return math.nan


def finite(a: float, b: float) -> bool:
    return math.isfinite(a) and math.isfinite(b)


@dataclass(frozen=True)
class ClockStep:
    """What one time_boot_ms said: the time (s), a reboot (the clock stepped back and restarts
    there), an outage (no clock message from t0 to t1, longer than `max_gap_s`), and whether
    the clock moved on."""

    time_s: float
    rebooted: bool = False
    outage: tuple[float, float] | None = None
    moved: bool = False


class VehicleClock:
    """The autopilot's boot clock in seconds (rule 1 of `agent.detection.surfacing`); GPS stamps
    are mapped with `unix`, which this class only reads."""

    def __init__(self, max_gap_s: float, unix: BootClock) -> None:
        self.max_gap_s = max_gap_s
        self.now_s: float | None = None
        self._unix = unix

    @property
    def now_or_nan(self) -> float:
        return math.nan if self.now_s is None else self.now_s

    def advance(self, ms: float) -> ClockStep | None:
        """Take time_boot_ms `ms` as the clock (None if unusable). After a reboot the clock starts
        again (and the Unix offset's owner starts it again too: a new boot's SYSTEM_TIME)."""
        if not (math.isfinite(ms) and 0 <= ms < 2**32):
            return None
        t = ms / 1000.0
        now = self.now_s
        if now is not None and t < now - REBOOT_BACKSTEP_S:
            self.now_s = t
            return ClockStep(t, rebooted=True)
        outage = (now, t) if now is not None and t - now > self.max_gap_s else None
        moved = now is None or t > now
        if moved:
            self.now_s = t
        return ClockStep(t, outage=outage, moved=moved)

    def gps_time(self, time_usec: float) -> float | None:
        """A GPS stamp on the boot clock: Unix time (above 1e15) through the SYSTEM_TIME offset, else
        boot time; the clock's time without a mapping, or when the stamp is more than
        `max_gap_s` from the clock (a stale stamp)."""
        now = self.now_s
        if math.isfinite(time_usec) and time_usec > UNIX_MIN_US:
            t = now if self._unix.offset_ns is None else self._unix.boot_s(time_usec)
        elif math.isfinite(time_usec) and time_usec > 0:
            t = time_usec / 1e6
        else:
            t = now
        if t is not None and now is not None and abs(t - now) > self.max_gap_s:
            t = now
        return t


class EkfStatus:
    """EKF_STATUS_REPORT: are the autopilot's horizontal positions aided, and since when heard."""

    def __init__(self) -> None:
        self.flags: int | None = None
        self.rx_s: float | None = None

    def note(self, flags: float, rx_s: float | None) -> bool:
        """Keep a report's flags (False for flags that are no 32-bit value: ignored)."""
        if not (math.isfinite(flags) and 0 <= flags < 2**32):
            return False
        self.flags, self.rx_s = int(flags), rx_s
        return True

    @property
    def aided(self) -> bool:
        """Aided, or never told otherwise."""
        f = self.flags
        return f is None or (bool(f & (EKF_POS_HORIZ_ABS | EKF_POS_HORIZ_REL)) and not f & EKF_CONST_POS_MODE)

    def aiding_fresh(self, now_s: float, timeout_s: float) -> bool:
        """A report came within `timeout_s` and says horizontal position is aided."""
        return self.flags is not None and self.rx_s is not None and self.aided and now_s - self.rx_s <= timeout_s

    def outage(self, t1: float) -> None:
        """The link was down until t1: freshness counts from then."""
        if self.rx_s is not None:
            self.rx_s = t1


class StreamStamps:
    """Each stream's last sample (time, value): a sample counts only with a later time."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[float, object]] = {}

    def take(self, stream: str, t: float, value: object) -> tuple[bool, str | None]:
        """(taken, why not): a sample no later than the last is refused, with a reason unless it
        is the same sample again."""
        last = self._last.get(stream)
        if last is not None and t <= last[0]:
            same = t == last[0] and value == last[1]
            return False, None if same else f"non-increasing time stamps in {stream} ({t:.3f} s after {last[0]:.3f} s)"
        self._last[stream] = (t, value)
        return True, None

    def forget(self, stream: str) -> None:
        self._last.pop(stream, None)
