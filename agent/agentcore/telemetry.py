"""Small pure pieces of the core's input side: packet order, the autopilot's clock, telemetry records."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from agent.agentcore.actions import Log, Record
from agent.core.clock import BootClock
from agent.recording import presenter

UNIX_TIME_JUMP_NS = 1_000_000_000   # a SYSTEM_TIME offset that moves more than this is a jump
DR_RECORD_INTERVAL_S = 1.0          # /dr/position at most this often (GLOBAL_POSITION_INT streams faster)
GPS_STD_PER_HDOP_M = 3.0            # horizontal std of a fix per unit of HDOP (a common rule of thumb)
ORDER_FREE_PREFIXES = ("MISSION_", "COMMAND_ACK")   # message types the sequence filter lets through


class SequenceFilter:
    """Drops duplicated and late (reordered) packets, by each sender's MAVLink sequence number.

    A packet with the bytes of the sender's newest one is a duplicate; one 1 to `window`
    behind it arrived late (the newer ones already went into the detector, whose streams must
    move forward in time). Anything further behind is a sender that restarted its count (a
    reboot): taken, and the count follows it. A sender that never advances its count (not
    MAVLink-conformant, but it happens) only loses repeats of identical packets.
    """

    def __init__(self, window: int = 32):
        self.window = window
        self._newest: dict[tuple[int, int], tuple[int, bytes]] = {}
        self._order_free: dict[str, bool] = {}    # message type -> exempt (see `drop`), as met
        self.dropped = 0

    def drop(self, msg, packet: bytes) -> bool:
        """Duplicates, and late packets, except the mission protocol's and command ACKs: they cope
        with any order and repeats, and a link may hand them on ahead of telemetry read before
        them, so they neither count as late nor move the sender's count on."""
        kind = msg.get_type()
        free = self._order_free.get(kind)
        if free is None:
            free = self._order_free[kind] = kind.startswith(ORDER_FREE_PREFIXES)
        if free:
            return False
        header = msg.get_header()
        key = (header.srcSystem, header.srcComponent)
        seq = header.seq
        newest = self._newest.get(key)
        if newest is not None:
            ahead = (seq - newest[0]) % 256
            if (ahead == 0 and packet == newest[1]) or ahead > 255 - self.window:
                self.dropped += 1
                return True
        self._newest[key] = (seq, packet)
        return False

    def reset(self) -> None:
        """Forget every sender's count (after a gap in which counts moved on unseen)."""
        self._newest.clear()


def system_time(clock: BootClock, msg) -> list:
    """Take a SYSTEM_TIME into `clock`; a log line if the autopilot's Unix (GPS) time jumped."""
    moved = clock.set(msg.time_unix_usec, msg.time_boot_ms)
    if moved is not None and abs(moved) > UNIX_TIME_JUMP_NS:
        return [Log(logging.WARNING, f"SYSTEM_TIME: the autopilot's Unix (GPS) time jumped by {moved / 1e9:+.0f} s; "
                                     f"the agent keeps to the boot clock")]
    return []


@dataclass
class TelemetryRecords:
    """GPS fixes and the autopilot's dead-reckoned position as Foxglove LocationFix records.

    Timestamps are the autopilot's (Unix when SYSTEM_TIME gave the mapping, else boot time),
    never the host's, so a replay records exactly what live recorded."""

    last_dr_s: float = -math.inf

    @staticmethod
    def _stamp(msg, publish_ns: int | None) -> int:
        return publish_ns if publish_ns is not None else int(getattr(msg, "time_boot_ms", 0)) * 1_000_000

    def gps_fix(self, msg, publish_ns: int | None, out: list) -> None:
        """A GPS_RAW_INT with a 3-D fix: its LocationFix record appended to `out`."""
        if msg.fix_type >= 3 and (msg.lat, msg.lon) != (0, 0):
            hdop = msg.eph / 100.0 if msg.eph != 65535 else float("nan")
            std = GPS_STD_PER_HDOP_M * hdop if math.isfinite(hdop) else None
            out.append(Record(*presenter.gps_fix(self._stamp(msg, publish_ns), msg.lat / 1e7, msg.lon / 1e7,
                                                 msg.alt / 1e3, std, publish_ns)))

    def dr_position(self, msg, publish_ns: int | None, out: list) -> None:
        """A GLOBAL_POSITION_INT: the autopilot's position record appended to `out`, at most
        every `DR_RECORD_INTERVAL_S` of its boot time."""
        if (msg.lat, msg.lon) != (0, 0):
            t = msg.time_boot_ms / 1e3
            if abs(t - self.last_dr_s) >= DR_RECORD_INTERVAL_S:
                self.last_dr_s = t
                out.append(Record(*presenter.dr_position(self._stamp(msg, publish_ns), msg.lat / 1e7, msg.lon / 1e7,
                                                         msg.relative_alt / 1e3, publish_ns)))
