"""Load shedding for the MAVLink link: which messages to skip, in a stated order, while the
agent is behind, and the link's keeping-up figures (`LinkStats`). No clock and no I/O here:
lags and times come in as arguments (see docs/reliability.md for the order and thresholds).
"""

from __future__ import annotations

import dataclasses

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
