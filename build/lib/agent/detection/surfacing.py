"""Surfacing detector: decoded MAVLink messages in, dive cycles out. A pure state machine.

Theory of operation
-------------------
The vehicle alternates between the surface, where GPS fixes arrive, and dives, where it
navigates by dead reckoning (DR). Each dive gives one `Cycle`: the DR track restarted from the
last fix before the dive, up to the first good fix after it; their difference is what the
current did. The detector watches the autopilot's message stream and reports when a dive
started, how it ended, and the cycle -- or why the cycle cannot be trusted.

Like h11 it does no I/O and reads no clock: pass every message to `handle(msg)` and act on the
events it returns. Every state change goes through the one table `TRANSITIONS`:

    WAITING --fix--> SURFACE --submerged | fixes_stopped--> DIVING --fix--> CONFIRMING
                        ^                                                     |
                        +----------------------decided------------------------+
    any state --reboot | origin_changed--> WAITING

Rules
-----
1. Clock: seconds of the autopilot's boot time, from `time_boot_ms` (LOCAL_POSITION_NED,
   GLOBAL_POSITION_INT, ATTITUDE, SYSTEM_TIME). Only these advance the clock and run the
   timeouts; GPS stamps can be stale (ArduPilot stamps GPS_RAW_INT with its last fix time).
   A GPS `time_usec` above 1e15 is Unix time, mapped to boot time with the latest SYSTEM_TIME;
   without a mapping, or if the result is more than `max_gap_s` from the clock, the fix takes
   the clock's time. A boot time more than 1 s behind the clock is a reboot: `Rebooted`, the
   open dive gives no cycle, and the time mapping, EKF origin and stream state are cleared.
2. Frame: `frame` is set once, from GPS_GLOBAL_ORIGIN (the EKF origin) if it comes first,
   else from the first accepted fix (`OriginSet`); it never moves, so all cycles share it.
   LOCAL_POSITION_NED is relative to the EKF origin: it is used only once GPS_GLOBAL_ORIGIN is
   known, through lat/lon when the two origins differ. A changed EKF origin ends the open dive
   (`CycleDropped`) and restarts from WAITING.
3. Fixes: a GPS_RAW_INT with fix_type < 3 is simply no fix. One with fix_type >= 3 is valid
   only with satellites >= min_satellites (255 = unknown), HDOP = eph/100 <= max_hdop
   (65535 = unknown), finite lat/lon in range and not (0, 0), a time after the previous fix,
   within 500 km of the origin, and depth not submerged; otherwise `FixRejected` (repeats of
   one reason are reported once). At the surface a fix more than `fix_consistency_m` (plus
   `SURFACE_SPEED_MPS` x the time between them) from the DR restart point is held back until
   a second fix agrees with it, so a GPS glitch never starts a dive. A fix with the time of the previous one is a repeat and
   is ignored.
4. Depth: LOCAL_POSITION_NED.z and -GLOBAL_POSITION_INT.relative_alt; a reading counts for
   `frozen_timeout_s`. Submerged = the newest fresh reading is deeper than `surface_depth_m`.
5. Dive: SURFACE -> DIVING when depth says submerged or no valid fix came for
   `frozen_timeout_s`. The dive starts at the last accepted fix (the DR restart point).
   The first valid fix after it -> CONFIRMING, which collects `confirm_fixes` fixes (or what
   came within `confirm_timeout_s`, or before going back under), drops outliers (a fix more
   than `fix_consistency_m` from the median of the others, worst first; of two that disagree,
   the earlier) and takes the earliest kept fix as the surfacing fix.
6. DR source: "autopilot" (LOCAL_POSITION_NED) if at the dive start it streams, has a sample
   within `frozen_timeout_s` before the start fix, and EKF_STATUS_REPORT (if seen) says
   horizontal position is aided (0x08 | 0x10, not 0x80). It switches to "own" for the whole
   dive (`DrSourceChanged`) if for `frozen_timeout_s` it stops, or freezes (constant position
   while its velocity says moving), or a 3-D fix came but no surfacing followed; or at once
   if the EKF stops aiding. "own" integrates ATTITUDE yaw (east = sin, north = cos, midpoint
   heading) while submerged (with no fresh depth reading: while DIVING, counted from the
   start fix), restarted at every accepted fix, scaled by the median horizontal speed of
   this dive's aided submerged autopilot samples, else `speed_mps`. With `speed_source =
   "vfr_hud"` the speed is instead VFR_HUD.airspeed, interpolated between its reports: a vehicle
   with a speed log or a water-track DVL reports its through-water speed there, and it shows
   when the vehicle is not propelled (e.g. rising at the end of a leg).
7. Cycle: DR samples from the start fix to the surfacing fix. The autopilot may reset its
   estimate to GPS at the first 3-D fix, so its samples stamped at or after that fix's time
   are never used; the track is carried on with the last sample's velocity to that fix or to
   the first surface depth reading after the dive, whichever is first, and held from there to
   the surfacing fix (the vehicle is at the surface; it may wait there a while for its fix).
   Dropped (`CycleDropped`, reason named): non-increasing stamps in the DR stream, a dive
   shorter than `min_dive_s`, a hole in the DR track longer than `max_gap_s`, or a drift
   faster than `max_drift_speed_mps`.
8. Cadence: a telemetry link may be thinned (a slow radio, a simulator run faster than real
   time), so every "stopped"/"fresh" timeout on a stream is at least `STREAM_TIMEOUT_PERIODS`
   times that stream's recent median arrival interval (by the boot clock) and the clock's own
   step (the first interval of a stream is not known when it is due), and the confirm
   window is long enough for `confirm_fixes` GPS messages. `frozen_timeout_s` and
   `confirm_timeout_s` are the floors.
   A hole in the boot clock itself (no message at all for more than `max_gap_s`) is a link
   outage, not a stream stopping: timers restart after it, and an autopilot-DR track is
   bridged across it (the autopilot went on dead reckoning; its next sample is as good).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import MAX_DRIFT_SPEED_MPS, Cycle

UNIX_MIN_US = 1e15
REBOOT_BACKSTEP_S = 1.0
MAX_RANGE_M = 500e3
FREEZE_EPS_M = 1e-3
MOVING_SPEED_MPS = 0.1
EKF_POS_HORIZ_REL = 0x08
EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80
STREAM_TIMEOUT_PERIODS = 2.5
SPEED_SOURCES = ("nominal", "vfr_hud")
SURFACE_SPEED_MPS = 3.0        # the most a vehicle moves at the surface between two fixes
CADENCE_WINDOW = 9


class DetectorError(RuntimeError):
    """A trigger with no transition from the current state (a bug in the detector)."""


class State(enum.Enum):
    WAITING = "WAITING"          # no accepted fix yet (start, reboot, EKF origin change)
    SURFACE = "SURFACE"          # valid fixes arriving; the latest is the DR restart point
    DIVING = "DIVING"            # submerged, dead reckoning
    CONFIRMING = "CONFIRMING"    # back at the surface, collecting fixes to pick one


TRANSITIONS: dict[tuple[State, str], State] = {
    (State.WAITING, "fix"): State.SURFACE,
    (State.SURFACE, "fix"): State.SURFACE,
    (State.SURFACE, "submerged"): State.DIVING,
    (State.SURFACE, "fixes_stopped"): State.DIVING,
    (State.DIVING, "fix"): State.CONFIRMING,
    (State.CONFIRMING, "fix"): State.CONFIRMING,
    (State.CONFIRMING, "decided"): State.SURFACE,
    **{(s, "reboot"): State.WAITING for s in State},
    **{(s, "origin_changed"): State.WAITING for s in State},
}


@dataclass(frozen=True)
class DetectorConfig:
    min_satellites: int = 6
    max_hdop: float = 3.0
    fix_consistency_m: float = 30.0
    confirm_fixes: int = 3
    confirm_timeout_s: float = 10.0
    min_dive_s: float = 60.0
    max_gap_s: float = 30.0
    max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS
    surface_depth_m: float = 0.5
    speed_mps: float = 1.0
    fix_std_m: float = 3.0
    frozen_timeout_s: float = 5.0
    speed_source: str = "nominal"

    def __post_init__(self) -> None:
        if self.speed_source not in SPEED_SOURCES:
            raise ValueError(f"DetectorConfig.speed_source must be one of {SPEED_SOURCES}, got {self.speed_source!r}")
        for f in fields(self):
            if f.name == "speed_source":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"DetectorConfig.{f.name} must be a finite number, got {v!r}")
            zero_ok = f.name in ("min_satellites", "min_dive_s", "surface_depth_m")
            if v < 0 or (v == 0 and not zero_ok):
                raise ValueError(f"DetectorConfig.{f.name} must be {'>= 0' if zero_ok else '> 0'}, got {v!r}")
        if self.confirm_fixes != int(self.confirm_fixes):
            raise ValueError(f"DetectorConfig.confirm_fixes must be an integer, got {self.confirm_fixes!r}")


class Event:
    """Base of everything `handle` returns; `describe()` is one line for the agent's log."""

    def describe(self) -> str:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True)
class OriginSet(Event):
    lat_deg: float
    lon_deg: float
    source: str                  # "ekf_origin" or "first_fix"

    def describe(self) -> str:
        return f"frame origin {self.lat_deg:.7f}, {self.lon_deg:.7f} from {self.source}"


@dataclass(frozen=True, eq=False)
class DiveStarted(Event):
    time_s: float
    start_en_m: np.ndarray
    dr_source: str

    def describe(self) -> str:
        e, n = self.start_en_m
        return f"dive from t={self.time_s:.1f} s at E {e:.1f} N {n:.1f} m, DR {self.dr_source}"


@dataclass(frozen=True, eq=False)
class Surfaced(Event):
    cycle: Cycle
    dr_source: str
    fix_lat_deg: float
    fix_lon_deg: float
    dr_lat_deg: float
    dr_lon_deg: float
    hdop: float
    satellites: int

    def describe(self) -> str:
        d = self.cycle.drift_en_m
        dur = self.cycle.duration_s
        return (f"surfaced t={self.cycle.surface_time_s:.1f} s after {dur:.0f} s: drift E {d[0]:+.1f} "
                f"N {d[1]:+.1f} m ({math.hypot(*d) / dur:.3f} m/s), DR {self.dr_source}, "
                f"HDOP {self.hdop:.1f}, {self.satellites} sats")


@dataclass(frozen=True)
class CycleDropped(Event):
    time_s: float
    reason: str

    def describe(self) -> str:
        return f"cycle dropped at t={self.time_s:.1f} s: {self.reason}"


@dataclass(frozen=True)
class FixRejected(Event):
    time_s: float
    reason: str

    def describe(self) -> str:
        return f"fix rejected at t={self.time_s:.1f} s: {self.reason}"


@dataclass(frozen=True)
class Rebooted(Event):
    time_s: float

    def describe(self) -> str:
        return f"autopilot rebooted (boot clock back to {self.time_s:.1f} s); open dive discarded"


@dataclass(frozen=True)
class DrSourceChanged(Event):
    time_s: float
    source: str
    reason: str = ""

    def describe(self) -> str:
        return f"DR source -> {self.source} at t={self.time_s:.1f} s: {self.reason}"


@dataclass(frozen=True)
class _Fix:
    time_s: float
    en_m: np.ndarray
    lat_deg: float
    lon_deg: float
    hdop: float
    satellites: int


def _median(values) -> float:
    """Median of a short window (plain Python: numpy's call overhead dominates at this size)."""
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def _num(msg, name: str) -> float:
    """Field `name` as a float; NaN if missing or not a number."""
    try:
        return float(getattr(msg, name))
    except (AttributeError, TypeError, ValueError, OverflowError):
        return math.nan


def _fin(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _consistent(points: np.ndarray, threshold_m: float) -> tuple[list[int], list[tuple[int, float]]]:
    """Indices kept and (index, distance) rejected: worst-first against the median of the others."""
    keep = list(range(len(points)))
    rejected: list[tuple[int, float]] = []
    while len(keep) >= 3:
        d = [float(np.hypot(*(points[i] - np.median(points[[j for j in keep if j != i]], axis=0))))
             for i in keep]
        worst = int(np.argmax(d))
        if d[worst] <= threshold_m:
            break
        rejected.append((keep.pop(worst), d[worst]))
    if len(keep) == 2:
        d2 = float(np.hypot(*(points[keep[0]] - points[keep[1]])))
        if d2 > threshold_m:
            rejected.append((keep.pop(0), d2))
    return keep, rejected


def _value_at(t: np.ndarray, x: np.ndarray, v: np.ndarray, tq: float) -> np.ndarray:
    """x at time tq: linear between samples, carried on with the last sample's velocity past the end."""
    i = int(np.searchsorted(t, tq, side="right")) - 1
    if i < 0:
        return x[0] - v[0] * (t[0] - tq)
    if t[i] == tq or i + 1 == len(t):
        return x[i] + v[i] * (tq - t[i])
    a = (tq - t[i]) / (t[i + 1] - t[i])
    return (1.0 - a) * x[i] + a * x[i + 1]


class SurfacingDetector:
    """Turns an autopilot's MAVLink stream into dive cycles; see the module docstring for rules."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = DetectorConfig() if config is None else config
        if not isinstance(self.config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self.frame: LocalFrame | None = None
        self.state = State.WAITING
        self._clock_s: float | None = None
        self._reset_session()

    # ---------------------------------------------------------------- entry point
    def handle(self, msg) -> list[Event]:
        """Feed one decoded message; returns the events it caused (often none)."""
        get_type = getattr(msg, "get_type", None)
        if not callable(get_type):
            raise TypeError(f"handle() takes a decoded MAVLink message with get_type(); got "
                            f"{type(msg).__name__} in state {self.state.name}")
        handler = self._HANDLERS.get(get_type())
        events: list[Event] = []
        if handler is not None:
            handler(self, msg, events)
        return events

    # ---------------------------------------------------------------- state
    def _fire(self, trigger: str) -> None:
        nxt = TRANSITIONS.get((self.state, trigger))
        if nxt is None:
            raise DetectorError(f"trigger {trigger!r} has no transition from state {self.state.name}")
        self.state = nxt
        self._reject_key = None

    def _reset_session(self) -> None:
        """Forget everything tied to one boot of the autopilot (the frame stays)."""
        self._unix_offset_us: float | None = None
        self._ekf_origin: tuple[int, int] | None = None
        self._ekf_frame: LocalFrame | None = None
        self._ekf_flags: int | None = None
        self._depth: dict[str, tuple[float, float]] = {}
        self._stamps: dict[str, tuple[float, object]] = {}
        self._last_fix_time_s: float | None = None
        self._own_cursor_s: float | None = None
        self._own_yaw: float | None = None
        self._own_moving = False
        self._water: list[tuple[float, float]] = []     # (clock s, VFR_HUD.airspeed m/s)
        self._ap_rx_s: float | None = None
        self._arrival_s: dict[str, float] = {}
        self._periods: dict[str, deque[float]] = {}
        self._period_s: dict[str, float] = {}        # median of each window, kept current
        self._outages: list[tuple[float, float]] = []
        self._reset_segment()

    def _reset_segment(self) -> None:
        """Forget the DR restart point and everything recorded since."""
        self._anchor: _Fix | None = None
        self._ap: list[tuple[float, float, float, float, float]] = []   # t, east, north, v_e, v_n (EKF frame)
        self._own_track: list[tuple[float, ...]] = []   # t, unit e, n, rate e, n, yaw
        self._own_u = (0.0, 0.0)
        self._source: str | None = None
        self._taint: dict[str, str] = {}
        self._cut_s: float | None = None
        self._cut_rx_s: float | None = None
        self._last_sub_s: float | None = None
        self._surfaced_s: float | None = None
        self._speeds: list[float] = []
        self._still: tuple[float, float, float] | None = None
        self._candidates: list[_Fix] = []
        self._suspect: _Fix | None = None
        self._confirm_rx_s: float | None = None
        self._last_valid_rx_s: float | None = None
        self._reject_key: str | None = None

    def _now(self) -> float:
        return math.nan if self._clock_s is None else self._clock_s

    # ---------------------------------------------------------------- clock
    def _advance_clock(self, msg, events: list[Event]) -> float | None:
        ms = _num(msg, "time_boot_ms")
        if not (math.isfinite(ms) and 0 <= ms < 2**32):
            return None
        t = ms / 1000.0
        if self._clock_s is not None and t < self._clock_s - REBOOT_BACKSTEP_S:
            self._reboot(t, events)
        if self._clock_s is not None and t - self._clock_s > self.config.max_gap_s:
            self._outage(self._clock_s, t)
        if self._clock_s is None or t > self._clock_s:
            self._clock_s = t
            self._note_arrival("clock")
        self._tick(events)
        return t

    def _outage(self, t0: float, t1: float) -> None:
        """No clock message at all from t0 to t1 (> max_gap_s): the link or the agent was down,
        not one stream stopping. Timers restart at t1, depth is unknown until read again, and
        an autopilot-DR dive is bridged across the hole (the autopilot kept dead reckoning)."""
        self._outages.append((t0, t1))
        for name in ("_ap_rx_s", "_last_valid_rx_s", "_confirm_rx_s", "_cut_rx_s"):
            if getattr(self, name) is not None:
                setattr(self, name, t1)
        self._depth = {}
        self._arrival_s = {}

    def _outage_s(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Seconds of link outage inside each interval [a_i, b_i]."""
        out = np.zeros(len(a))
        for t0, t1 in self._outages:
            out += np.clip(np.minimum(b, t1) - np.maximum(a, t0), 0.0, None)
        return out

    def _note_arrival(self, stream: str) -> None:
        now = self._clock_s
        if now is None:
            return
        last = self._arrival_s.get(stream)
        if last is not None and now > last:
            window = self._periods.setdefault(stream, deque(maxlen=CADENCE_WINDOW))
            window.append(now - last)
            self._period_s[stream] = _median(window)
        self._arrival_s[stream] = now

    def _timeout(self, stream: str) -> float:
        """How long `stream` may be silent before it counts as stopped (rule 8)."""
        period = max(self._period_s.get(stream, 0.0), self._period_s.get("clock", 0.0))
        return max(self.config.frozen_timeout_s, STREAM_TIMEOUT_PERIODS * period)

    def _confirm_timeout(self) -> float:
        period = self._period_s.get("GPS_RAW_INT", 0.0)
        return max(self.config.confirm_timeout_s, (self.config.confirm_fixes + 0.5) * period)

    def _reboot(self, t: float, events: list[Event]) -> None:
        events.append(Rebooted(t))
        self._fire("reboot")
        self._clock_s = t
        self._reset_session()

    def _tick(self, events: list[Event]) -> None:
        now = self._clock_s
        if (self.state is State.SURFACE and self._last_valid_rx_s is not None
                and now - self._last_valid_rx_s > self._timeout("GPS_RAW_INT")):
            self._start_dive("fixes_stopped", events)
        if self.state is State.DIVING and self._source == "autopilot":
            lpn_timeout = self._timeout("LOCAL_POSITION_NED")
            if self._ap_rx_s is None or now - self._ap_rx_s > lpn_timeout:
                self._switch_own("LOCAL_POSITION_NED stopped", events)
            elif self._cut_rx_s is not None and now - self._cut_rx_s > lpn_timeout:
                self._switch_own("a 3-D fix came mid-dive; the autopilot may have reset to it", events)
        if (self.state is State.CONFIRMING and self._confirm_rx_s is not None
                and now - self._confirm_rx_s >= self._confirm_timeout()):
            self._decide(events)

    def _gps_time(self, time_usec: float) -> float | None:
        now = self._clock_s
        if math.isfinite(time_usec) and time_usec > UNIX_MIN_US:
            t = now if self._unix_offset_us is None else (time_usec - self._unix_offset_us) / 1e6
        elif math.isfinite(time_usec) and time_usec > 0:
            t = time_usec / 1e6
        else:
            t = now
        if t is not None and now is not None and abs(t - now) > self.config.max_gap_s:
            t = now
        return t

    # ---------------------------------------------------------------- depth
    def _submerged(self) -> bool | None:
        now, c = self._clock_s, self.config
        fresh = [(t, d) for (s, (t, d)) in self._depth.items() if now is None or now - t <= self._timeout(s)]
        if not fresh:
            return None
        return max(fresh)[1] > c.surface_depth_m    # the newest reading (a tie: the deeper one)

    def _note_depth(self, stream: str, t: float, depth_m: float) -> None:
        """Keep the reading; during a dive, bracket the moment the vehicle broke the surface."""
        self._depth[stream] = (t, depth_m)
        if self.state not in (State.DIVING, State.CONFIRMING):
            return
        if depth_m > self.config.surface_depth_m:
            self._last_sub_s, self._surfaced_s = t, None
        elif self._last_sub_s is not None and self._surfaced_s is None and t > self._last_sub_s:
            self._surfaced_s = t

    def _moving_now(self) -> bool:
        """Whether the own DR should integrate: submerged, or DIVING when depth is unknown."""
        sub = self._submerged()
        return sub is True or (sub is None and self.state is State.DIVING)

    def _depth_transitions(self, events: list[Event]) -> None:
        if self._submerged() is not True:
            return
        if self.state is State.CONFIRMING:
            self._decide(events)     # went back under: decide with the fixes in hand
        if self.state is State.SURFACE:
            self._start_dive("submerged", events)

    # ---------------------------------------------------------------- dive bookkeeping
    def _set_anchor(self, fix: _Fix) -> None:
        """Make `fix` the DR restart point; keep one autopilot sample before it to interpolate."""
        self._anchor = fix
        k = len(self._ap) - 1
        while k >= 0 and self._ap[k][0] > fix.time_s:
            k -= 1
        if k > 0:
            del self._ap[:k]
        k = len(self._water) - 1
        while k >= 0 and self._water[k][0] > fix.time_s:
            k -= 1
        if k > 0:
            del self._water[:k]
        self._own_u = (0.0, 0.0)
        self._own_cursor_s = fix.time_s if self._own_cursor_s is None else max(self._own_cursor_s, fix.time_s)
        self._own_track = [(fix.time_s, 0.0, 0.0, *self._own_rate(), self._yaw_or_nan())]
        self._taint = {}
        self._cut_s = self._cut_rx_s = None
        self._last_sub_s = self._surfaced_s = None
        self._speeds = []
        self._candidates = []
        self._suspect = None
        self._confirm_rx_s = None

    def _autopilot_ready(self, t0: float) -> bool:
        """LOCAL_POSITION_NED streams, is aided, and has a sample shortly before the start fix.

        After `_set_anchor`, `_ap[0]` is the last sample at or before the fix, if there is one.
        """
        timeout = self._timeout("LOCAL_POSITION_NED")
        return (self._ekf_frame is not None and bool(self._ap) and t0 - timeout <= self._ap[0][0] <= t0
                and self._ap_rx_s is not None and self._clock_s - self._ap_rx_s <= timeout and self._aided())

    def _aided(self) -> bool:
        f = self._ekf_flags
        return f is None or (bool(f & (EKF_POS_HORIZ_ABS | EKF_POS_HORIZ_REL)) and not f & EKF_CONST_POS_MODE)

    def _start_dive(self, trigger: str, events: list[Event]) -> None:
        self._fire(trigger)
        a = self._anchor
        self._source = "autopilot" if self._autopilot_ready(a.time_s) else "own"
        self._still = None
        if trigger == "fixes_stopped" and self._submerged() is None:
            self._own_moving_since_anchor()
        events.append(DiveStarted(a.time_s, a.en_m.copy(), self._source))

    def _switch_own(self, reason: str, events: list[Event]) -> None:
        if self._source != "own":
            self._source = "own"
            events.append(DrSourceChanged(self._now(), "own", reason))

    def _set_cut(self, t: float) -> None:
        if self._cut_s is None:
            self._cut_s, self._cut_rx_s = t, self._clock_s

    def _stamp_ok(self, stream: str, t: float, value: object, track: str) -> bool:
        """Accept a sample only with a time after the stream's previous one; flag the track if not."""
        last = self._stamps.get(stream)
        if last is not None and t <= last[0]:
            if not (t == last[0] and value == last[1]) and self._anchor is not None:
                self._taint.setdefault(track, f"non-increasing time stamps in {stream} "
                                              f"({t:.3f} s after {last[0]:.3f} s)")
            return False
        self._stamps[stream] = (t, value)
        return True

    # ---------------------------------------------------------------- message handlers
    def _on_gps_raw_int(self, msg, events: list[Event]) -> None:
        self._note_arrival("GPS_RAW_INT")
        if not _num(msg, "fix_type") >= 3:
            return
        c = self.config
        t = self._gps_time(_num(msg, "time_usec"))
        lat, lon = _num(msg, "lat"), _num(msg, "lon")
        eph, sats = _num(msg, "eph"), _num(msg, "satellites_visible")
        key = reason = None
        if t is None:
            key, reason = "time", "no boot clock yet to time the fix"
        elif not _fin(lat, lon):
            key, reason = "nan", f"non-finite lat/lon ({lat}, {lon})"
        elif lat == 0 and lon == 0:
            key, reason = "zero", "lat/lon is (0, 0)"
        elif abs(lat) > 90e7 or abs(lon) > 180e7:
            key, reason = "range", f"lat/lon ({lat:.0f}, {lon:.0f}) degE7 out of range"
        elif self._last_fix_time_s is not None and t == self._last_fix_time_s:
            return                                  # the same fix sent again
        elif self._last_fix_time_s is not None and t < self._last_fix_time_s:
            key, reason = "order", f"fix time {t:.3f} s before the previous fix at {self._last_fix_time_s:.3f} s"
        if key is not None:
            self._reject(t, key, reason, events)
            return
        if self._submerged() is True:
            depth = max(self._depth.values())[1]
            self._reject(t, "submerged", f"fix while submerged (depth {depth:.1f} m)", events)
            return
        if not math.isfinite(sats) or sats == 255 or sats < c.min_satellites:
            key, reason = "sats", f"satellites {sats:g} < min_satellites {c.min_satellites}"
        elif not math.isfinite(eph) or eph >= 65535 or eph < 0:
            key, reason = "hdop", f"HDOP unknown (eph {eph:g})"
        elif eph / 100.0 > c.max_hdop:
            key, reason = "hdop", f"HDOP {eph / 100.0:.2f} > max_hdop {c.max_hdop:g}"
        if key is not None:
            if self.state is State.DIVING:
                self._set_cut(t)        # a 3-D fix: the autopilot may fuse it even if we do not
            self._reject(t, key, reason, events)
            return
        self._take_fix(t, lat / 1e7, lon / 1e7, eph / 100.0, int(sats), events)

    def _reject(self, t: float | None, key: str, reason: str, events: list[Event]) -> None:
        if key != self._reject_key:
            self._reject_key = key
            events.append(FixRejected(math.nan if t is None else t, reason))

    def _take_fix(self, t: float, lat: float, lon: float, hdop: float, sats: int, events: list[Event]) -> None:
        if self.frame is None:
            self.frame = LocalFrame(lat, lon)
            events.append(OriginSet(lat, lon, "first_fix"))
        en = self.frame.to_en_m(lat, lon)[0]
        if not (math.hypot(*en) <= MAX_RANGE_M):
            self._reject(t, "far", f"fix {math.hypot(*en) / 1e3:.0f} km from the frame origin", events)
            return
        fix = _Fix(t, en, lat, lon, hdop, sats)
        self._last_fix_time_s = t
        if self.state is State.SURFACE and self._jumped(fix, events):
            return
        self._last_valid_rx_s = self._clock_s
        self._reject_key = None
        if self.state in (State.WAITING, State.SURFACE):
            self._fire("fix")
            self._set_anchor(fix)
            return
        if self.state is State.DIVING:
            self._fire("fix")
            self._set_cut(t)
            self._candidates = [fix]
            self._confirm_rx_s = self._clock_s
        else:
            self._fire("fix")
            self._candidates.append(fix)
        if len(self._candidates) >= self.config.confirm_fixes:
            self._decide(events)

    def _jumped(self, fix: _Fix, events: list[Event]) -> bool:
        """A fix at the surface far from the DR restart point is held back until a second one
        agrees with it: a single glitch must not become the start of the next dive."""
        c = self.config

        def apart(a: _Fix) -> float:
            return math.hypot(*(fix.en_m - a.en_m)) - SURFACE_SPEED_MPS * abs(fix.time_s - a.time_s)

        d = apart(self._anchor)
        if d <= c.fix_consistency_m or (self._suspect is not None and apart(self._suspect) <= c.fix_consistency_m):
            self._suspect = None
            return False
        self._suspect = fix
        self._reject(fix.time_s, "jump", f"fix {d + c.fix_consistency_m:.0f} m from the previous one at the "
                                         f"surface; held until another agrees", events)
        return True

    def _on_local_position_ned(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        if t is None:
            return
        self._note_arrival("LOCAL_POSITION_NED")
        x, y, z = _num(msg, "x"), _num(msg, "y"), _num(msg, "z")
        vx, vy = _num(msg, "vx"), _num(msg, "vy")
        if math.isfinite(z) and abs(z) < 1e5:
            self._note_depth("LOCAL_POSITION_NED", t, z)
        if (self._ekf_frame is not None and self._anchor is not None and _fin(x, y)
                and abs(x) < 1e6 and abs(y) < 1e6 and self._stamp_ok("LOCAL_POSITION_NED", t, (x, y), "autopilot")):
            ve, vn = (vy, vx) if _fin(vx, vy) and abs(vx) < 1e3 and abs(vy) < 1e3 else (0.0, 0.0)
            self._ap.append((t, y, x, ve, vn))
            self._ap_rx_s = self._clock_s
            self._watch_autopilot(t, y, x, ve, vn, events)
        self._depth_transitions(events)

    def _watch_autopilot(self, t: float, e: float, n: float, ve: float, vn: float, events: list[Event]) -> None:
        """During an autopilot-DR dive: collect speeds for the own DR, and catch a frozen estimate."""
        after_cut = self._cut_s is not None and t >= self._cut_s
        if self.state is not State.DIVING or self._source != "autopilot" or after_cut:
            return
        speed = math.hypot(ve, vn)
        if self._submerged() is True and self._aided():
            self._speeds.append(speed)
        # Frozen = constant position while its own velocity says moving. A constant position with
        # zero velocity is a vehicle holding station or rising vertically, not a failure.
        moving = speed > MOVING_SPEED_MPS
        if not moving or self._still is None or math.hypot(e - self._still[1], n - self._still[2]) > FREEZE_EPS_M:
            self._still = (t, e, n)
        elif t - self._still[0] >= self._timeout("LOCAL_POSITION_NED"):
            self._switch_own(f"LOCAL_POSITION_NED frozen for {t - self._still[0]:.1f} s "
                             f"while reporting {speed:.2f} m/s", events)

    def _on_global_position_int(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        rel = _num(msg, "relative_alt")
        self._note_arrival("GLOBAL_POSITION_INT")
        if t is None or not (math.isfinite(rel) and abs(rel) < 1e8):
            return
        self._note_depth("GLOBAL_POSITION_INT", t, -rel / 1000.0)
        self._depth_transitions(events)

    def _on_attitude(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        yaw = _num(msg, "yaw")
        if t is None or not math.isfinite(yaw) or not self._stamp_ok("ATTITUDE", t, yaw, "own"):
            return
        cursor = self._own_cursor_s
        if self._own_yaw is not None and self._own_moving and cursor is not None and t > cursor:
            mid = self._own_yaw + ((yaw - self._own_yaw + math.pi) % (2 * math.pi) - math.pi) / 2
            dt = t - cursor
            self._own_u = (self._own_u[0] + dt * math.sin(mid), self._own_u[1] + dt * math.cos(mid))
        self._own_cursor_s = t if cursor is None else max(cursor, t)
        self._own_yaw = yaw
        self._own_moving = self._moving_now()
        if self._anchor is not None and t > self._own_track[-1][0]:
            self._own_track.append((t, *self._own_u, *self._own_rate(), yaw))

    def _yaw_or_nan(self) -> float:
        return math.nan if self._own_yaw is None else self._own_yaw

    def _own_moving_since_anchor(self) -> None:
        """Re-integrate the own DR as if submerged since the start fix.

        Used when a dive is noticed only by the fixes stopping and no depth is known: the
        last fix is the best guess of when the vehicle went under.
        """
        rows = self._own_track
        yaws = [r[5] for r in rows]
        if not math.isfinite(yaws[0]) and len(rows) > 1:
            yaws[0] = yaws[1]
        u = (0.0, 0.0)
        new = []
        for k, r in enumerate(rows):
            if k and math.isfinite(yaws[k - 1]) and math.isfinite(yaws[k]):
                mid = yaws[k - 1] + ((yaws[k] - yaws[k - 1] + math.pi) % (2 * math.pi) - math.pi) / 2
                dt = r[0] - rows[k - 1][0]
                u = (u[0] + dt * math.sin(mid), u[1] + dt * math.cos(mid))
            rate = (math.sin(yaws[k]), math.cos(yaws[k])) if math.isfinite(yaws[k]) else (0.0, 0.0)
            new.append((r[0], *u, *rate, r[5]))
        self._own_track = new
        self._own_u = u
        self._own_moving = True

    def _own_rate(self) -> tuple[float, float]:
        if self._own_yaw is None or not self._own_moving:
            return (0.0, 0.0)
        return (math.sin(self._own_yaw), math.cos(self._own_yaw))

    def _on_vfr_hud(self, msg, events: list[Event]) -> None:
        v = _num(msg, "airspeed")
        if self._clock_s is not None and math.isfinite(v) and 0.0 <= v < 20.0 and \
                (not self._water or self._clock_s > self._water[-1][0]):
            self._water.append((self._clock_s, v))

    def _on_ekf_status_report(self, msg, events: list[Event]) -> None:
        flags = _num(msg, "flags")
        if not (math.isfinite(flags) and 0 <= flags < 2**32):
            return
        self._ekf_flags = int(flags)
        if self.state is State.DIVING and self._source == "autopilot" and not self._aided():
            self._switch_own(f"EKF not aiding horizontal position (flags 0x{self._ekf_flags:x})", events)

    def _on_gps_global_origin(self, msg, events: list[Event]) -> None:
        lat, lon = _num(msg, "latitude"), _num(msg, "longitude")
        if not (_fin(lat, lon) and abs(lat) <= 90e7 and abs(lon) <= 180e7) or (lat == 0 and lon == 0):
            return
        key = (int(lat), int(lon))
        if key == self._ekf_origin:
            return
        if self._ekf_origin is not None:
            if self.state in (State.DIVING, State.CONFIRMING):
                events.append(CycleDropped(self._now(), f"EKF origin changed to {lat / 1e7:.7f}, "
                                                        f"{lon / 1e7:.7f} during the dive"))
            self._fire("origin_changed")
            self._reset_segment()
            self._stamps.pop("LOCAL_POSITION_NED", None)
            self._ap_rx_s = None
        self._ekf_origin = key
        self._ekf_frame = LocalFrame(lat / 1e7, lon / 1e7)
        if self.frame is None:
            self.frame = self._ekf_frame
            events.append(OriginSet(lat / 1e7, lon / 1e7, "ekf_origin"))

    def _on_system_time(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        unix = _num(msg, "time_unix_usec")
        if t is not None and math.isfinite(unix) and unix > UNIX_MIN_US:
            self._unix_offset_us = unix - _num(msg, "time_boot_ms") * 1000.0

    _HANDLERS = {
        "GPS_RAW_INT": _on_gps_raw_int,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "GPS_GLOBAL_ORIGIN": _on_gps_global_origin,
        "SYSTEM_TIME": _on_system_time,
        "ATTITUDE": _on_attitude,
        "EKF_STATUS_REPORT": _on_ekf_status_report,
        "VFR_HUD": _on_vfr_hud,
        # HEARTBEAT carries no time or position: nothing for the detector to do.
    }

    # ---------------------------------------------------------------- surfacing decision
    def _decide(self, events: list[Event]) -> None:
        c, cands = self.config, self._candidates
        keep, rejected = _consistent(np.array([f.en_m for f in cands]), c.fix_consistency_m)
        for i, d in rejected:
            events.append(FixRejected(cands[i].time_s, f"outlier first fix: {d:.0f} m from the others "
                                                       f"(> fix_consistency_m {c.fix_consistency_m:g})"))
        fix = cands[keep[0]]
        source = self._source
        result = self._cycle(fix)
        self._fire("decided")
        self._set_anchor(cands[keep[-1]])
        self._last_valid_rx_s = self._clock_s
        if isinstance(result, str):
            events.append(CycleDropped(fix.time_s, result))
            return
        try:
            dr_lat, dr_lon = self.frame.to_latlon(result.dr_en_m[-1])
        except ValueError:
            events.append(CycleDropped(fix.time_s, "dead-reckoned position outside the local frame"))
            return
        events.append(Surfaced(result, source, fix.lat_deg, fix.lon_deg, float(dr_lat[0]), float(dr_lon[0]),
                               fix.hdop, fix.satellites))

    def _cycle(self, fix: _Fix) -> Cycle | str:
        """The cycle ending at `fix`, or the reason it is dropped."""
        c, a, source = self.config, self._anchor, self._source
        t0, ts = a.time_s, fix.time_s
        duration = ts - t0
        if source in self._taint:
            return self._taint[source]
        if duration <= 0 or duration < c.min_dive_s:
            return f"dive of {duration:.1f} s is shorter than min_dive_s {c.min_dive_s:g} s"
        track = self._autopilot_track(t0, a.en_m, ts) if source == "autopilot" else self._own_dr_track(t0, a.en_m, ts)
        if isinstance(track, str):
            return track
        times, dr, sample_times = track
        holes = np.diff(sample_times)
        if source == "autopilot":
            holes = holes - self._outage_s(sample_times[:-1], sample_times[1:])
        gap = float(np.max(holes))
        if gap > c.max_gap_s:
            return f"gap of {gap:.1f} s in the {source} DR track (> max_gap_s {c.max_gap_s:g} s)"
        if not np.all(np.isfinite(dr)):
            return f"non-finite {source} DR track"
        drift = float(np.hypot(*(fix.en_m - dr[-1])))
        if drift / duration > c.max_drift_speed_mps:
            return (f"drift of {drift:.0f} m in {duration:.0f} s implies {drift / duration:.2f} m/s "
                    f"> max_drift_speed_mps {c.max_drift_speed_mps:g}")
        return Cycle(time_s=times, dr_en_m=dr, fix_en_m=fix.en_m, start_std_m=c.fix_std_m, fix_std_m=c.fix_std_m)

    def _autopilot_track(self, t0: float, p0: np.ndarray, ts: float):
        cut = min(x for x in (ts, self._cut_s, self._surfaced_s) if x is not None and x > t0)
        a = np.asarray(self._ap, dtype=np.float64).reshape(-1, 5)
        a = a[a[:, 0] < cut]       # a sample stamped with the fix time may already have fused it
        if self._ekf_frame is None or len(a) == 0 or a[0, 0] > t0:
            return "no LOCAL_POSITION_NED sample at the dive start"
        t, v = a[:, 0], a[:, 3:5]
        q = a[:, 1:3]
        if self._ekf_frame != self.frame:
            q = self.frame.to_en_m(*self._ekf_frame.to_latlon(q))
        q0 = _value_at(t, q, v, t0)
        inside = (t > t0) & (t < ts)
        # carried on to the first 3-D fix, then held: from there on the vehicle is at the surface
        rel = np.vstack([np.zeros(2), q[inside] - q0, _value_at(t, q, v, cut) - q0])
        times = np.concatenate([[t0], t[inside], [ts]])
        sample_times = np.concatenate([t[t <= t0][-1:], t[t > t0], [cut]])
        return times, p0 + rel, sample_times

    def _own_dr_track(self, t0: float, p0: np.ndarray, ts: float):
        o = np.asarray(self._own_track, dtype=np.float64).reshape(-1, 6)
        o = o[o[:, 0] <= ts]
        if len(o) == 0 or o[0, 0] != t0:
            return "no own DR since the dive start"
        t = o[:, 0]
        inside = (t > t0) & (t < ts)
        end = o[-1, 1:3] + o[-1, 3:5] * (ts - o[-1, 0])
        unit = np.vstack([np.zeros(2), o[inside, 1:3], end])     # time spent moving along each heading
        times = np.concatenate([[t0], t[inside], [ts]])
        water = np.asarray(self._water, dtype=np.float64).reshape(-1, 2)
        if self.config.speed_source == "vfr_hud" and len(water):
            # the measured water speed, interpolated to the middle of each step between ATTITUDEs
            speed = np.interp(0.5 * (times[1:] + times[:-1]), water[:, 0], water[:, 1])
            rel = np.vstack([np.zeros(2), np.cumsum(np.diff(unit, axis=0) * speed[:, None], axis=0)])
        else:
            speed = float(np.median(self._speeds)) if self._speeds else self.config.speed_mps
            rel = speed * unit
        return times, p0 + rel, np.concatenate([t, [ts]])
