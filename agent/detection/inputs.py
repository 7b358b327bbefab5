"""Reading MAVLink messages into the facts the surfacing detector decides on.

`MessageInputs` is the detector's input side: one handler per message type validates the
fields it needs (a NaN, a missing field or a value out of range is ignored, never raised),
advances the boot clock, records samples, and names the trigger a fact implies; the
transition table in `agent.detection.machine` decides what follows. Messages read:
GPS_RAW_INT, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, SYSTEM_TIME, ATTITUDE,
EKF_STATUS_REPORT, HEARTBEAT (which autopilot, hence its NED convention), and the speed
sources VFR_HUD.throttle, SERVO_OUTPUT_RAW, VISION_POSITION_DELTA and VISION_SPEED_ESTIMATE (a DVL).
"""

from __future__ import annotations

import math
from typing import ClassVar

from agent.core.clock import UNIX_MIN_US
from agent.core.geo import LocalFrame
from agent.detection.config import servo_channel
from agent.detection.events import CycleDropped, Event
from agent.detection.fixes import (
    Fix,
    Problem,
    excess_m,
    position_problem,
    quality_problem,
)
from agent.detection.machine import CONFIRMING, DIVING, SURFACE, Trigger
from agent.detection.origin import GLOBAL, LOCAL

MAX_RANGE_M = 500e3
MAX_LOCAL_M = 1e6
MAX_DEPTH_M = 1e5
MAX_SPEED_MPS = 1e3
# HEARTBEAT.autopilot (MAV_AUTOPILOT): whose NED convention LOCAL_POSITION_NED follows.
MAV_AUTOPILOT_CONVENTION = {3: "ardupilot", 12: "px4"}
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6


def _num(msg, name: str) -> float:
    """Field `name` as a float; NaN if missing or not a number."""
    try:
        return float(getattr(msg, name))
    except (AttributeError, TypeError, ValueError, OverflowError):
        return math.nan


def _fin(a: float, b: float) -> bool:
    return math.isfinite(a) and math.isfinite(b)


class MessageInputs:
    """Message handlers of `SurfacingDetector` (which holds the state they write)."""

    def handle(self, msg) -> list[Event]:
        """Feed one decoded message; returns the events it caused (often none)."""
        try:
            kind = msg.get_type()
        except AttributeError:
            raise TypeError(f"handle() takes a decoded MAVLink message with get_type(); got "
                            f"{type(msg).__name__} in state {self.state.name}") from None
        handler = self._HANDLERS.get(kind)
        events: list[Event] = []
        if handler is not None:
            handler(self, msg, events)
        return events

    @property
    def ned_convention(self) -> str:
        """How LOCAL_POSITION_NED is read: the setting, or what HEARTBEAT.autopilot says."""
        if self.config.ned_convention != "auto":
            return self.config.ned_convention
        return MAV_AUTOPILOT_CONVENTION.get(self._autopilot, "tangent")

    def _gps_time(self, time_usec: float) -> float | None:
        now = self._clock_s
        if math.isfinite(time_usec) and time_usec > UNIX_MIN_US:
            t = now if self._unix.offset_ns is None else self._unix.boot_s(time_usec)
        elif math.isfinite(time_usec) and time_usec > 0:
            t = time_usec / 1e6
        else:
            t = now
        if t is not None and now is not None and abs(t - now) > self.config.max_gap_s:
            t = now
        return t

    # ---------------------------------------------------------------- message handlers
    def _on_gps_raw_int(self, msg, events: list[Event]) -> None:
        self._cadence.note("GPS_RAW_INT", self._clock_s)
        if not _num(msg, "fix_type") >= 3:
            return
        c = self.config
        t = self._gps_time(_num(msg, "time_usec"))
        lat, lon = _num(msg, "lat"), _num(msg, "lon")
        problem = position_problem(t, lat, lon, self._last_fix_time_s)
        if problem is None and self._submerged() is True:
            problem = Problem("submerged", f"fix while submerged (depth {self._depth.deepest_m():.1f} m)")
        elif problem is None:
            problem = quality_problem(_num(msg, "eph"), _num(msg, "satellites_visible"), c.min_satellites, c.max_hdop)
            if problem is not None and self.state is DIVING:
                self._set_cut(t)        # a 3-D fix: the autopilot may fuse it even if we do not
        if problem is not None:
            if problem.key != "repeat":
                self._count(problem, t, events)
            return
        self._take_fix(t, lat / 1e7, lon / 1e7, _num(msg, "eph") / 100.0, int(_num(msg, "satellites_visible")), events)

    def _take_fix(self, t: float, lat: float, lon: float, hdop: float, sats: int, events: list[Event]) -> None:
        if self._work is None:
            self._work, self._first_fix = LocalFrame(lat, lon), (lat, lon)
        en = self._work.to_en_m(lat, lon)[0]
        if not (math.hypot(*en) <= MAX_RANGE_M):
            self._count(Problem("far", f"fix {math.hypot(*en) / 1e3:.0f} km from the frame origin"), t, events)
            return
        fix = Fix(t, en, lat, lon, hdop, sats)
        self._last_fix_time_s = t
        if self.state is SURFACE and self._jumped(fix, events):
            return
        self._last_valid_rx_s = self._clock_s
        self._reject_key = None
        self._fire(Trigger.FIX, events, fix=fix)
        if self.state is CONFIRMING and len(self._candidates) >= self.config.confirm_fixes:
            self._fire(Trigger.DECIDED, events)

    def _jumped(self, fix: Fix, events: list[Event]) -> bool:
        """A fix at the surface far from the DR restart point is held back until a second one
        agrees with it: a single glitch must not become the start of the next dive."""
        c = self.config
        d = excess_m(fix, self._anchor, c.surface_drift_mps)
        if d <= c.fix_consistency_m or (self._suspect is not None and
                                        excess_m(fix, self._suspect, c.surface_drift_mps) <= c.fix_consistency_m):
            self._suspect = None
            return False
        self._suspect = fix
        dist, dt = math.hypot(*(fix.en_m - self._anchor.en_m)), fix.time_s - self._anchor.time_s
        self._count(Problem("jump", f"fix {dist:.0f} m from the previous one {dt:.1f} s before at the surface; "
                                    f"held until another agrees"), fix.time_s, events)
        return True

    def _on_local_position_ned(self, msg, events: list[Event]) -> None:
        ms = _num(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        if t is None:
            return
        self._cadence.note("LOCAL_POSITION_NED", self._clock_s)
        x, y, z = _num(msg, "x"), _num(msg, "y"), _num(msg, "z")
        vx, vy = _num(msg, "vx"), _num(msg, "vy")
        if math.isfinite(z) and abs(z) < MAX_DEPTH_M:
            self._note_depth("LOCAL_POSITION_NED", t, z)
        if _fin(x, y) and abs(x) < MAX_LOCAL_M and abs(y) < MAX_LOCAL_M:
            self._pair(LOCAL, ms, x, y, events)
            if self._anchor is not None and self._stamp_ok("LOCAL_POSITION_NED", t, (x, y), "autopilot"):
                vn, ve = (vx, vy) if _fin(vx, vy) and abs(vx) < MAX_SPEED_MPS and abs(vy) < MAX_SPEED_MPS else (0.0, 0.0)
                self._ap.add(t, x, y, vn, ve, self._clock_s)
                self._watch_autopilot(t, x, y, vn, ve, events)
        self._depth_transitions(events)

    def _on_global_position_int(self, msg, events: list[Event]) -> None:
        ms = _num(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        self._cadence.note("GLOBAL_POSITION_INT", self._clock_s)
        if t is None:
            return
        lat, lon = _num(msg, "lat"), _num(msg, "lon")
        if _fin(lat, lon) and not (lat == 0 and lon == 0) and abs(lat) <= 90e7 and abs(lon) <= 180e7:
            self._pair(GLOBAL, ms, lat, lon, events)
        rel = _num(msg, "relative_alt")
        if math.isfinite(rel) and abs(rel) < 1e8:
            self._note_depth("GLOBAL_POSITION_INT", t, -rel / 1000.0)
            self._depth_transitions(events)

    def _on_attitude(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(_num(msg, "time_boot_ms"), events)
        yaw = _num(msg, "yaw")
        if t is None or not math.isfinite(yaw) or not self._stamp_ok("ATTITUDE", t, yaw, "own"):
            return
        cursor, outages = self._own.cursor_s, self._cadence.outages
        bridge = bool(outages) and cursor is not None and outages[-1][1] > cursor
        self._own.attitude(t, yaw, self._moving_now(), bridge)

    def _on_vfr_hud(self, msg, events: list[Event]) -> None:
        if self.config.throttle_input == "vfr_hud" and self._clock_s is not None:
            self._own.throttle_sample(self._clock_s, _num(msg, "throttle"))

    def _on_servo_output_raw(self, msg, events: list[Event]) -> None:
        ch = servo_channel(self.config.throttle_input)
        if ch is not None and self._clock_s is not None:
            self._own.throttle_sample(self._clock_s, _num(msg, f"servo{ch}_raw"))

    def _on_vision_position_delta(self, msg, events: list[Event]) -> None:
        delta = getattr(msg, "position_delta", None)
        try:
            dx, dy = float(delta[0]), float(delta[1])
        except (TypeError, ValueError, IndexError):
            return
        if self._clock_s is not None:
            self._own.dvl_delta(self._clock_s, dx, dy, _num(msg, "time_delta_usec"))

    def _on_vision_speed_estimate(self, msg, events: list[Event]) -> None:
        if self._clock_s is not None:
            self._own.dvl_speed(self._clock_s, math.hypot(_num(msg, "x"), _num(msg, "y")))

    def _on_heartbeat(self, msg, events: list[Event]) -> None:
        kind = _num(msg, "autopilot")
        if math.isfinite(kind) and kind != MAV_AUTOPILOT_INVALID and _num(msg, "type") != MAV_TYPE_GCS:
            self._autopilot = int(kind)

    def _on_ekf_status_report(self, msg, events: list[Event]) -> None:
        flags = _num(msg, "flags")
        if not (math.isfinite(flags) and 0 <= flags < 2**32):
            return
        self._ekf_flags, self._ekf_rx_s = int(flags), self._clock_s
        self._cadence.note("EKF_STATUS_REPORT", self._clock_s)
        if self.state is DIVING and self._source == "autopilot" and not self._aided():
            self._switch_own(f"EKF not aiding horizontal position (flags 0x{self._ekf_flags:x})", events)

    def _on_gps_global_origin(self, msg, events: list[Event]) -> None:
        lat, lon = _num(msg, "latitude"), _num(msg, "longitude")
        if not (_fin(lat, lon) and abs(lat) <= 90e7 and abs(lon) <= 180e7) or (lat == 0 and lon == 0):
            return
        verdict = self._origin.told((int(lat), int(lon)))
        if verdict == "changed":
            if self.state in (DIVING, CONFIRMING):
                events.append(CycleDropped(self._now(), f"EKF origin changed to {lat / 1e7:.7f}, "
                                                        f"{lon / 1e7:.7f} during the dive"))
            self._fire(Trigger.ORIGIN_CHANGED, events)
        if verdict != "same":
            self._origin_known("ekf_origin", events)

    def _on_system_time(self, msg, events: list[Event]) -> None:
        ms = _num(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        unix = _num(msg, "time_unix_usec")
        if t is not None and math.isfinite(unix):
            self._unix.set(unix, ms)

    _HANDLERS: ClassVar[dict] = {
        "GPS_RAW_INT": _on_gps_raw_int,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "GPS_GLOBAL_ORIGIN": _on_gps_global_origin,
        "SYSTEM_TIME": _on_system_time,
        "ATTITUDE": _on_attitude,
        "EKF_STATUS_REPORT": _on_ekf_status_report,
        "VFR_HUD": _on_vfr_hud,
        "SERVO_OUTPUT_RAW": _on_servo_output_raw,
        "VISION_POSITION_DELTA": _on_vision_position_delta,
        "VISION_SPEED_ESTIMATE": _on_vision_speed_estimate,
        "HEARTBEAT": _on_heartbeat,
    }

