"""The autopilot's clocks: its boot time and its Unix (GPS) time, related by SYSTEM_TIME.

One offset, in integer nanoseconds: `unix_ns = offset_ns + time_boot_ms * 1e6`. The agent runs on
the boot clock (it never jumps); Unix time only stamps records and maps GPS time stamps.
"""

from __future__ import annotations

UNIX_MIN_US = 1e15          # a time_unix_usec below this (2001) is no Unix time (no GPS time yet)


class BootClock:
    """The SYSTEM_TIME offset between the autopilot's Unix and boot clocks."""

    def __init__(self) -> None:
        self.offset_ns: int | None = None

    def set(self, time_unix_usec: float, time_boot_ms: float) -> int | None:
        """Take one SYSTEM_TIME; returns how far the offset moved (ns) when it was known, None when
        it was not, or when this is no Unix time (then nothing changes)."""
        if not time_unix_usec > UNIX_MIN_US:
            return None
        offset = int(round(time_unix_usec * 1000 - time_boot_ms * 1_000_000))
        moved = None if self.offset_ns is None else offset - self.offset_ns
        self.offset_ns = offset
        return moved

    def reset(self) -> None:
        """Forget the offset (the autopilot rebooted: its next SYSTEM_TIME gives the new one)."""
        self.offset_ns = None

    def unix_ns(self, time_boot_ms: float) -> int | None:
        """A boot time as Unix ns (None without the offset, or before 1970)."""
        if self.offset_ns is None:
            return None
        t = int(self.offset_ns + time_boot_ms * 1_000_000)
        return t if t >= 0 else None

    def boot_s(self, time_unix_usec: float) -> float | None:
        """A Unix time stamp (µs) as boot seconds, None without the offset."""
        if self.offset_ns is None:
            return None
        return (time_unix_usec * 1000 - self.offset_ns) / 1e9
