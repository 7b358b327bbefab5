"""Load shedding for the MAVLink link: which messages to skip, in a stated order, while the
agent is behind, and the link's keeping-up figures (`LinkStats`). No clock and no I/O here:
lags and times come in as arguments (see docs/reliability.md for the order and thresholds).
"""

from __future__ import annotations

import dataclasses
import math

BEHIND_S = 1.0           # processing or loop lag beyond one heartbeat period: behind
CAUGHT_UP_S = 0.2        # shedding stops when the lag is back under this
SHED_MORE_S = 5.0        # beyond this lag, all non-essential telemetry is thinned too
THIN_INTERVAL_S = 1.0    # a thinned stream keeps one message per this much vehicle time

# Shedding classes, by message name (see the module docstring for the order).
THIN_FIRST = frozenset({"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                        "VFR_HUD", "SCALED_IMU", "SCALED_IMU2", "RAW_IMU", "SCALED_PRESSURE",
                        "SCALED_PRESSURE2", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "AHRS", "AHRS2",
                        "VIBRATION", "NAMED_VALUE_FLOAT", "TIMESYNC"})
NEVER_SHED = frozenset({"HEARTBEAT", "GPS_RAW_INT", "GPS2_RAW", "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN",
                        "HOME_POSITION", "STATUSTEXT", "AUTOPILOT_VERSION", "COMMAND_ACK", "COMMAND_LONG",
                        "COMMAND_INT", "PARAM_VALUE", "EKF_STATUS_REPORT"})
# Answers a transfer in flight waits for: handled as soon as they are read, ahead of telemetry
# read before them (the mission protocol copes with any order).
URGENT = frozenset({"MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM",
                    "MISSION_ITEM_INT", "COMMAND_ACK"})


def shed_class(msg_type: str) -> int:
    """0: thinned first; 1: thinned when far behind; 2: never shed (MISSION_* included)."""
    if msg_type in NEVER_SHED or msg_type.startswith("MISSION_"):
        return 2
    return 0 if msg_type in THIN_FIRST else 1


class LoadShedder:
    """Which messages to skip while the agent is behind; no clock of its own (times come in).

    Level 0: nothing shed. Level 1 (lag > `behind_s`): class-0 streams keep one message per
    `interval_s` of the sender's own clock (`time_boot_ms`, else the host clock) per
    (system, component, message). Level 2 (lag > `more_s`): class-1 streams too. The level
    drops to 1 once the lag is under `behind_s`, to 0 once under `caught_up_s` (hysteresis: no
    flapping at the edge).
    """

    def __init__(self, behind_s: float = BEHIND_S, more_s: float = SHED_MORE_S,
                 caught_up_s: float = CAUGHT_UP_S, interval_s: float = THIN_INTERVAL_S):
        if not 0 <= caught_up_s < behind_s <= more_s:
            raise ValueError(f"LoadShedder needs 0 <= caught_up_s < behind_s <= more_s, got "
                             f"{caught_up_s}, {behind_s}, {more_s}")
        self.behind_s, self.more_s, self.caught_up_s, self.interval_s = behind_s, more_s, caught_up_s, interval_s
        self.level = 0
        self.shed = 0
        self.shed_by_type: dict[str, int] = {}
        self._kept_s: dict[tuple[int, int, str], float] = {}

    def update(self, lag_s: float) -> int:
        """The shedding level for a lag of `lag_s` (the worse of processing and loop lag)."""
        if lag_s > self.more_s:
            self.level = 2
        elif lag_s > self.behind_s:
            self.level = max(self.level, 1)
        elif lag_s < self.caught_up_s:
            self.level = 0
        else:
            self.level = min(self.level, 1)
        return self.level

    def shed_message(self, msg_type: str, src: tuple[int, int], vehicle_s: float | None, host_s: float) -> bool:
        """True: skip this message (at the current level). Kept ones are noted per stream."""
        cls = shed_class(msg_type)
        key = (src[0], src[1], msg_type)
        t = vehicle_s if vehicle_s is not None else host_s
        last = self._kept_s.get(key)
        if self.level > cls and last is not None and last <= t < last + self.interval_s:
            self.shed += 1
            self.shed_by_type[msg_type] = self.shed_by_type.get(msg_type, 0) + 1
            return True
        self._kept_s[key] = t      # a reboot (t < last) starts the stream again
        return False


@dataclasses.dataclass(frozen=True)
class LinkStats:
    """How the link keeps up. Lags in wall seconds; `*_max_s` since the link started."""

    received: int                # accepted messages (before shedding)
    delivered: int               # given to on_message
    shed: int                    # accepted but not given to on_message (still given to on_raw)
    shed_by_type: dict
    rejected: int                # unauthenticated packets dropped
    batches: int                 # reader wake-ups
    loop_lag_s: float
    loop_lag_max_s: float
    processing_lag_s: float      # the last handled packet's wait in the kernel (UDP), else 0
    processing_lag_max_s: float
    queued_bytes: int            # receive-queue size now (see _queued_bytes)
    shedding_level: int          # LoadShedder.level
    behind: bool
    read_ahead: int = 0          # packets read off the socket, not yet handled


SLOW_SETTLE_S = 2.0          # wall s between two slow-down steps: let the last request take effect
SLOW_RESTORE_S = 5.0         # wall s caught up before each step back towards the normal rates
SLOW_MAX_FACTOR = 8          # a stream is slowed to at most this many times its normal interval ...
SLOW_MAX_INTERVAL_S = 2.0    # ... and never beyond this much vehicle time between two samples: the
                             # detector's own dead reckoning integrates heading between ATTITUDE samples,
                             # whose error at 2 s spacing stays far below a GPS fix's
INTERVAL_SAMPLES = 9         # a stream's normal interval: the median of this many of its gaps
MIN_GAPS = 3                 # a message seen fewer times is an answer or an event, not a stream


class StreamThrottle:
    """Which telemetry intervals to ask the autopilot for (SET_MESSAGE_INTERVAL) while the agent
    is behind, and which to restore once it caught up. No clock and no I/O: times come in.

    Thinning at the agent (`LoadShedder`) still reads, decodes and records every packet; only the
    sender can take load off the socket, and only that keeps the kernel from dropping datagrams at
    random, GPS fixes and mission replies among them, once the receive buffer is full. ArduPilot
    slows its own streams the same way for a radio whose buffer fills
    (GCS_MAVLINK::handle_radio_status: stream_slowdown_ms grows while RADIO_STATUS.txbuf is low
    and shrinks once it is high again).

    Slowed: streams seen arriving that the shedder may thin (`shed_class` < 2), so never GPS
    fixes, HEARTBEAT, SYSTEM_TIME, the EKF status or mission traffic. A stream's normal interval
    is the agent's own request (`requested_us`) or, for the others, its median gap in vehicle
    time measured while not slowed; slowed, it gets `factor` times the larger of that and what
    it is measured at, at most `max_interval_s` (a stream already that sparse is left alone).
    `factor` doubles every `settle_s` while behind (up to `max_factor`) and halves every
    `restore_s` once caught up (lag under `caught_up_s` for that long); back at 1 every slowed
    stream is given its normal interval.
    """

    def __init__(self, requested_us: dict[str, int] | None = None, *, settle_s: float = SLOW_SETTLE_S,
                 restore_s: float = SLOW_RESTORE_S, max_factor: int = SLOW_MAX_FACTOR,
                 max_interval_s: float = SLOW_MAX_INTERVAL_S, samples: int = INTERVAL_SAMPLES):
        if not (settle_s >= 0 and restore_s >= 0 and max_factor >= 1 and max_interval_s > 0 and samples >= 1):
            raise ValueError(f"StreamThrottle needs settle_s, restore_s >= 0, max_factor >= 1, max_interval_s > 0 "
                             f"and samples >= 1, got {settle_s}, {restore_s}, {max_factor}, {max_interval_s}, {samples}")
        self.requested_us = dict(requested_us or {})
        self.settle_s, self.restore_s = settle_s, restore_s
        self.max_factor, self.max_interval_s, self.samples = int(max_factor), max_interval_s, samples
        self.factor = 1
        self.slowed_us: dict[str, int] = {}         # stream -> interval asked for now (slowed streams only)
        self._last_s: dict[str, float] = {}
        self._gaps_s: dict[str, list[float]] = {}
        self._changed_s: float | None = None
        self._calm_since_s: float | None = None    # caught up since (wall s)

    def observe(self, msg_type: str, vehicle_s: float) -> None:
        """A message of stream `msg_type` from the autopilot at its own time `vehicle_s`."""
        if shed_class(msg_type) >= 2:
            return
        last = self._last_s.get(msg_type)
        self._last_s[msg_type] = vehicle_s
        if last is None or vehicle_s <= last or self.factor > 1:
            return              # first one, a reboot, or a gap that says how slow we asked it to be
        gaps = self._gaps_s.setdefault(msg_type, [])
        gaps.append(vehicle_s - last)
        del gaps[:-self.samples]

    def normal_interval_s(self, msg_type: str) -> float | None:
        """The interval to restore: the agent's own request, else the median measured gap."""
        if msg_type in self.requested_us:
            return self.requested_us[msg_type] / 1e6
        gaps = self._gaps_s.get(msg_type)
        return sorted(gaps)[len(gaps) // 2] if gaps and len(gaps) >= MIN_GAPS else None

    def update(self, lag_s: float, now_s: float, *, behind_s: float = BEHIND_S,
               caught_up_s: float = CAUGHT_UP_S) -> list[tuple[str, int]]:
        """(stream, interval µs) requests to send now, for a lag of `lag_s` at wall time `now_s`."""
        waited = math.inf if self._changed_s is None else now_s - self._changed_s
        if lag_s >= caught_up_s:
            self._calm_since_s = None
        elif self._calm_since_s is None:
            self._calm_since_s = now_s
        if lag_s > behind_s and self.factor < self.max_factor and waited >= self.settle_s:
            self.factor = min(2 * self.factor, self.max_factor)
        elif self._calm_since_s is not None and self.factor > 1 and \
                min(waited, now_s - self._calm_since_s) >= self.restore_s:
            self.factor //= 2
        else:
            return []
        self._changed_s = now_s
        out = []
        for name in sorted(self._last_s):
            want = self._interval_us(name)
            if want is not None and want != self.slowed_us.get(name, self._normal_us(name)):
                out.append((name, want))
            if want is not None and self.factor > 1:
                self.slowed_us[name] = want
            else:
                self.slowed_us.pop(name, None)
        return out

    def reset(self) -> None:
        """The autopilot's rates were set afresh (a reconnect, a reboot): nothing is slowed any more."""
        self.factor, self.slowed_us, self._changed_s, self._calm_since_s = 1, {}, None, None
        self._last_s.clear()

    def _normal_us(self, name: str) -> int | None:
        iv = self.normal_interval_s(name)
        return None if iv is None else round(iv * 1e6)

    def _interval_us(self, name: str) -> int | None:
        normal = self.normal_interval_s(name)
        if normal is None or shed_class(name) >= 2:
            return None
        if self.factor == 1:
            return round(normal * 1e6)
        gaps = self._gaps_s.get(name)
        base = max(normal, sorted(gaps)[len(gaps) // 2]) if gaps else normal
        slowed = min(self.factor * base, self.max_interval_s)
        return round((slowed if slowed > base else normal) * 1e6)   # already that sparse: left alone
