"""Surfacing detector: decoded MAVLink messages in, dive cycles out. A pure state machine.

The vehicle alternates between the surface, where GPS fixes arrive, and dives, where it
navigates by dead reckoning (DR). Each dive gives one `Cycle`: the DR track restarted from the
last fix before the dive, up to the first good fix after it; their difference is what the
current did. Like h11 it does no I/O and reads no clock: pass every message to `handle(msg)`
and act on the events it returns; at the end of a log call `finish()`. Every state change goes
through the one table in `agent.detection.machine`. One handler per message type reads its
fields and hands them to helpers that compute facts, each owning its own state (the clock, the
EKF status and the streams' stamps in `agent.detection.inputs`, the frame in `origin`, depth,
cadence, both dead reckonings); the detector keeps the dive: its start fix, the candidates at
the surface, the DR source and what spoils a track.

Rules
-----
1. Clock: seconds of the autopilot's boot time, from `time_boot_ms` (LOCAL_POSITION_NED,
   GLOBAL_POSITION_INT, ATTITUDE, SYSTEM_TIME). Only these advance the clock and run the
   timeouts; GPS stamps can be stale. A GPS `time_usec` above 1e15 is Unix time, mapped with
   the Unix offset of the `BootClock` given (AgentCore owns it and keeps it from SYSTEM_TIME;
   a detector given none keeps its own); without a mapping, or more than `max_gap_s` from the
   clock, the fix takes the clock's time. A boot time more than 1 s behind the clock is a
   reboot (`Rebooted`: the offset's owner forgets it).
2. Frame: `frame` (ENU about its origin) is the EKF origin: GPS_GLOBAL_ORIGIN, or inferred from
   a GLOBAL_POSITION_INT / LOCAL_POSITION_NED pair of one time_boot_ms by inverting the
   autopilot's convention. Until then it is held (fixes are compared in a provisional frame);
   a dive that starts before it is known takes the first accepted fix. It never moves after.
   A changed EKF origin ends the open dive (`CycleDropped`) and restarts from WAITING.
3. Fixes (`agent.detection.fixes`): invalid ones are `FixRejected` (level debug, repeats of a
   reason once) and counted; the counts go out once per surfacing (`FixRejections`, and on
   `Surfaced.rejected_fixes`). At the surface a fix farther from the DR restart point than
   `fix_consistency_m` + `surface_drift_mps` x the time between them is held back until a
   second agrees, so one glitch never starts a dive.
4. Depth: LOCAL_POSITION_NED.z and -GLOBAL_POSITION_INT.relative_alt, each fresh for its
   stream's timeout. Submerged = the newest fresh reading is deeper than `surface_depth_m`.
5. Dive: SURFACE -> DIVING when submerged or no valid fix came for the GPS timeout. The first
   valid fix after it -> CONFIRMING, which collects `confirm_fixes` fixes (or what came within
   the confirm timeout, before going back under, or by `finish()`), drops outliers (allowing
   surface drift) and takes the earliest kept fix.
6. DR source: "autopilot" (`agent.detection.autopilot`) if at the dive start LOCAL_POSITION_NED
   streams with a recent sample, the EKF origin is known and EKF_STATUS_REPORT (if seen) says
   horizontal position is aided; else "own" (`agent.detection.deadreckoning`). It switches to
   own for the whole dive (`DrSourceChanged`) when the EKF stops aiding, the stream stops with
   no fresh aided EKF status, freezes (constant position while its velocity says moving), a
   3-D fix came with no surfacing after it, or it paused and never came back.
7. Cycle: dropped (`CycleDropped`, reason named) for a dive already under way when the
   detector started (submerged before its first fix), non-increasing stamps in the DR stream, a
   dive shorter than `min_dive_s`, a hole in the DR track longer than `max_gap_s` (outages of
   the boot clock and aided pauses are bridged), own DR across an outage in which the vehicle
   came up, or a drift faster than `max_drift_speed_mps`.
8. Cadence (`agent.detection.cadence`): every timeout is at least a few of its stream's recent
   periods, so thinned telemetry is no dive.
"""

from __future__ import annotations

import math
from collections import Counter

from typing import ClassVar

from agent.core.clock import BootClock
from agent.core.geo import LocalFrame
from agent.detection.cadence import CLOCK, Cadence
from agent.detection.config import DetectorConfig, servo_channel
from agent.detection.depth import DepthWatch
from agent.detection.drsource import DrSource
from agent.detection.events import (
    CycleDropped, DiveStarted, Event, FixRejected, FixRejections, OriginSet, Rebooted, Surfaced,
)
from agent.detection.fixes import Fix, Problem, consistent, excess_m, position_problem, quality_problem
from agent.detection.inputs import MAX_DEPTH_M, MAX_LOCAL_M, MAX_RANGE_M, EkfStatus, VehicleClock, finite, number
from agent.detection.machine import CONFIRMING, DIVING, SURFACE, TABLE, WAITING, Trigger
from agent.detection.origin import GLOBAL, LOCAL, Frames


class SurfacingDetector:
    """Turns an autopilot's MAVLink stream into dive cycles; see the module docstring for rules."""

    def __init__(self, config: DetectorConfig | None = None, clock: BootClock | None = None) -> None:
        self.config = DetectorConfig() if config is None else config
        if not isinstance(self.config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self.state = WAITING
        # the autopilot's Unix offset: read here; kept here only when nobody hands one over
        self._own_unix = BootClock() if clock is None else None
        self._clock = VehicleClock(self.config.max_gap_s, clock if clock is not None else self._own_unix)
        self._fixed = False              # any fix taken since the detector started
        self._under_at_start = False     # submerged before that first fix: a dive already under way
        self._frames = Frames(self.config.ned_convention)
        self._reset_session()

    # ---------------------------------------------------------------- entry points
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

    def finish(self) -> list[Event]:
        """The log ended: decide a surfacing still being confirmed with the fixes in hand."""
        events: list[Event] = []
        if self.state is CONFIRMING:
            self._fire(Trigger.DECIDED, events)
        return events

    @property
    def frame(self) -> LocalFrame | None:
        """The agent's frame (ENU about the EKF origin, else the first fix); None until known."""
        return self._frames.frame

    @property
    def ned_convention(self) -> str:
        """How LOCAL_POSITION_NED is read: the setting, or what HEARTBEAT.autopilot says."""
        return self._frames.convention

    @property
    def dive_start_s(self) -> float | None:
        """Boot time of the open dive's start fix (its DR restart point); None when no dive is open."""
        if self.state in (DIVING, CONFIRMING) and self._anchor is not None:
            return self._anchor.time_s
        return None

    # ---------------------------------------------------------------- the table's actions
    def _fire(self, trigger: Trigger, events: list[Event], **facts) -> None:
        self._reject_key = None
        TABLE.fire(self, trigger, events, **facts)

    def _do_anchor(self, events: list[Event], fix: Fix) -> None:
        """Make `fix` the DR restart point."""
        self._anchor = fix
        self._dr.restart(fix.time_s)
        self._depth.restart()
        self._candidates = []
        self._suspect = None
        self._confirm_rx_s = None

    def _do_start_dive(self, events: list[Event], fixes_stopped: bool = False) -> None:
        if self.frame is None:
            self._set_frame(*self._frames.first_fix, "first_fix", events)
        a = self._anchor
        source = self._dr.start(a.time_s, fixes_stopped and self._submerged() is None)
        events.append(DiveStarted(a.time_s, a.en_m.copy(), source))

    def _do_first_candidate(self, events: list[Event], fix: Fix) -> None:
        self._dr.set_cut(fix.time_s)
        self._candidates = [fix]
        self._confirm_rx_s = self._clock.now_s

    def _do_add_candidate(self, events: list[Event], fix: Fix) -> None:
        self._candidates.append(fix)

    def _do_decide(self, events: list[Event]) -> None:
        c, cands = self.config, self._candidates
        keep, rejected = consistent(cands, c.fix_consistency_m, c.surface_drift_mps)
        for i, d in rejected:
            self._count(Problem("outlier", f"outlier first fix: {d:.0f} m from the others beyond surface drift "
                                           f"(> fix_consistency_m {c.fix_consistency_m:g})"), cands[i].time_s, events)
        fix = cands[keep[0]]
        result = self._dr.cycle(self._anchor, fix, events)
        counts, self._rejections = dict(self._rejections), Counter()
        if counts:
            events.append(FixRejections(fix.time_s, counts))
        self._do_anchor(events, cands[keep[-1]])
        self._last_valid_rx_s = self._clock.now_s
        if isinstance(result, str):
            events.append(CycleDropped(fix.time_s, result))
            return
        cycle, speed_source, speed = result
        try:
            dr_lat, dr_lon = self.frame.to_latlon(cycle.dr_en_m[-1])
        except ValueError:
            events.append(CycleDropped(fix.time_s, "dead-reckoned position outside the local frame"))
            return
        events.append(Surfaced(cycle, self._dr.source, fix.lat_deg, fix.lon_deg, float(dr_lat[0]), float(dr_lon[0]),
                               fix.hdop, fix.satellites, speed_source, speed, counts))

    def _do_forget_boot(self, events: list[Event]) -> None:
        self._reset_session()

    def _do_forget_dive(self, events: list[Event]) -> None:
        self._reset_segment()
        self._dr.forget_autopilot()

    # ---------------------------------------------------------------- bookkeeping
    def _reset_session(self) -> None:
        """Forget everything tied to one boot of the autopilot (the frame stays; the Unix offset
        is forgotten by its owner)."""
        self._frames.forget_boot()
        self._ekf = EkfStatus()
        self._depth = DepthWatch(self.config.surface_depth_m)
        self._last_fix_time_s: float | None = None
        self._cadence = Cadence(self.config.frozen_timeout_s)
        self._dr = DrSource(self.config, self._clock, self._cadence, self._depth, self._ekf, self._frames)
        self._rejections: Counter = Counter()
        self._reset_segment()

    def _reset_segment(self) -> None:
        """Forget the DR restart point and everything recorded since."""
        self._anchor: Fix | None = None
        self._dr.forget()
        self._depth.restart()
        self._candidates: list[Fix] = []
        self._suspect: Fix | None = None
        self._confirm_rx_s: float | None = None
        self._last_valid_rx_s: float | None = None
        self._reject_key: str | None = None

    def _confirm_timeout(self) -> float:
        return max(self.config.confirm_timeout_s, (self.config.confirm_fixes + 0.5) * self._cadence.period_s("GPS_RAW_INT"))

    def _count(self, problem: Problem, t: float | None, events: list[Event]) -> None:
        """Count a rejected fix; report a reason once while it repeats."""
        self._rejections[problem.key] += 1
        if problem.key != self._reject_key:
            self._reject_key = problem.key
            events.append(FixRejected(math.nan if t is None else t, problem.reason, problem.key))

    # ---------------------------------------------------------------- frame and origin
    def _set_frame(self, lat: float, lon: float, source: str, events: list[Event]) -> None:
        """Fix the agent's frame; re-express the fixes held so far in it."""
        frame = self._frames.fix_frame(lat, lon)
        events.append(OriginSet(frame.lat0_deg, frame.lon0_deg, source))

        def moved(f: Fix | None) -> Fix | None:
            if f is None:
                return None
            return Fix(f.time_s, frame.to_en_m(f.lat_deg, f.lon_deg)[0], f.lat_deg, f.lon_deg, f.hdop, f.satellites)
        self._anchor, self._suspect = moved(self._anchor), moved(self._suspect)
        self._candidates = [moved(f) for f in self._candidates]

    def _origin_known(self, source: str, events: list[Event]) -> None:
        if self.frame is None:
            ned = self._frames.ned()
            self._set_frame(ned.lat0_deg, ned.lon0_deg, source, events)

    def _pair(self, stream: str, ms: float, a: float, b: float, events: list[Event]) -> None:
        if self._frames.pair(stream, ms, a, b):
            self._origin_known("ekf_inferred", events)

    # ---------------------------------------------------------------- clock
    def _advance_clock(self, ms: float, events: list[Event]) -> float | None:
        """Take time_boot_ms `ms` as the clock; returns it in seconds (None if unusable)."""
        step = self._clock.advance(ms)
        if step is None:
            return None
        if step.rebooted:
            if self._own_unix is not None:
                self._own_unix.reset()
            events.append(Rebooted(step.time_s))
            self._fire(Trigger.REBOOT, events)
        if step.outage is not None:
            self._outage(*step.outage)
        if step.moved:
            self._cadence.note(CLOCK, step.time_s)
        self._tick(events)
        return step.time_s

    def _outage(self, t0: float, t1: float) -> None:
        """No clock message at all from t0 to t1 (> max_gap_s): the link or the agent was down.
        Timers restart at t1, depth is unknown until read again, the DR tracks are bridged."""
        self._cadence.outage(t0, t1)
        for name in ("_last_valid_rx_s", "_confirm_rx_s"):
            if getattr(self, name) is not None:
                setattr(self, name, t1)
        self._ekf.outage(t1)
        self._dr.outage(t1, self.state is DIVING)
        self._depth.forget_readings()

    def _tick(self, events: list[Event]) -> None:
        now = self._clock.now_s
        if (self.state is SURFACE and self._last_valid_rx_s is not None
                and now - self._last_valid_rx_s > self._cadence.timeout_s("GPS_RAW_INT")):
            self._fire(Trigger.FIXES_STOPPED, events, fixes_stopped=True)
        self._dr.tick(self.state is DIVING, events)
        if (self.state is CONFIRMING and self._confirm_rx_s is not None
                and now - self._confirm_rx_s >= self._confirm_timeout()):
            self._fire(Trigger.DECIDED, events)

    # ---------------------------------------------------------------- depth
    def _submerged(self) -> bool | None:
        return self._depth.submerged(self._clock.now_s, self._cadence.timeout_s)

    def _note_depth(self, stream: str, t: float, depth_m: float) -> None:
        in_dive = self.state in (DIVING, CONFIRMING)
        under = self._depth.note(stream, t, depth_m, in_dive)
        if in_dive:
            self._dr.depth_noted(under)

    def _moving_now(self) -> bool:
        """Whether the own DR should integrate: submerged, or DIVING when depth is unknown."""
        sub = self._submerged()
        return sub is True or (sub is None and self.state is DIVING)

    def _depth_transitions(self, events: list[Event]) -> None:
        if self.state is WAITING and not self._fixed and self._submerged() is True:
            self._under_at_start = True
        if (self.state is not CONFIRMING and self.state is not SURFACE) or self._submerged() is not True:
            return
        if self.state is CONFIRMING:
            self._fire(Trigger.DECIDED, events)     # went back under: decide with the fixes in hand
        if self.state is SURFACE:
            self._fire(Trigger.SUBMERGED, events)

    # ---------------------------------------------------------------- message handlers (one per type)
    def _on_gps_raw_int(self, msg, events: list[Event]) -> None:
        self._cadence.note("GPS_RAW_INT", self._clock.now_s)
        if not number(msg, "fix_type") >= 3:
            return
        c = self.config
        t = self._clock.gps_time(number(msg, "time_usec"))
        lat, lon = number(msg, "lat"), number(msg, "lon")
        problem = position_problem(t, lat, lon, self._last_fix_time_s)
        if problem is None and self._submerged() is True:
            problem = Problem("submerged", f"fix while submerged (depth {self._depth.deepest_m():.1f} m)")
        elif problem is None:
            problem = quality_problem(number(msg, "eph"), number(msg, "satellites_visible"), c.min_satellites, c.max_hdop)
            if problem is not None and self.state is DIVING:
                self._dr.set_cut(t)        # a 3-D fix: the autopilot may fuse it even if we do not
        if problem is not None:
            if problem.key != "repeat":
                self._count(problem, t, events)
            return
        self._take_fix(t, lat / 1e7, lon / 1e7, number(msg, "eph") / 100.0, int(number(msg, "satellites_visible")), events)

    def _take_fix(self, t: float, lat: float, lon: float, hdop: float, sats: int, events: list[Event]) -> None:
        en = self._frames.work_en_m(lat, lon)
        if not (math.hypot(*en) <= MAX_RANGE_M):
            self._count(Problem("far", f"fix {math.hypot(*en) / 1e3:.0f} km from the frame origin"), t, events)
            return
        fix = Fix(t, en, lat, lon, hdop, sats)
        self._last_fix_time_s = t
        if self.state is SURFACE and self._jumped(fix, events):
            return
        self._last_valid_rx_s = self._clock.now_s
        self._reject_key = None
        if self._under_at_start:
            self._under_at_start = False
            events.append(CycleDropped(t, "the dive was already under way when the agent started (no fix before "
                                          "it to dead-reckon from); the next dive starts at this fix"))
        self._fixed = True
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
        ms = number(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        if t is None:
            return
        self._cadence.note("LOCAL_POSITION_NED", self._clock.now_s)
        x, y, z = number(msg, "x"), number(msg, "y"), number(msg, "z")
        vx, vy = number(msg, "vx"), number(msg, "vy")
        if math.isfinite(z) and abs(z) < MAX_DEPTH_M:
            self._note_depth("LOCAL_POSITION_NED", t, z)
        if finite(x, y) and abs(x) < MAX_LOCAL_M and abs(y) < MAX_LOCAL_M:
            self._pair(LOCAL, ms, x, y, events)
            self._dr.local_position(t, x, y, vx, vy, self.state is DIVING, events)
        self._depth_transitions(events)

    def _on_global_position_int(self, msg, events: list[Event]) -> None:
        ms = number(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        self._cadence.note("GLOBAL_POSITION_INT", self._clock.now_s)
        if t is None:
            return
        lat, lon = number(msg, "lat"), number(msg, "lon")
        if finite(lat, lon) and not (lat == 0 and lon == 0) and abs(lat) <= 90e7 and abs(lon) <= 180e7:
            self._pair(GLOBAL, ms, lat, lon, events)
        rel = number(msg, "relative_alt")
        if math.isfinite(rel) and abs(rel) < 1e8:
            self._note_depth("GLOBAL_POSITION_INT", t, -rel / 1000.0)
            self._depth_transitions(events)

    def _on_attitude(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(number(msg, "time_boot_ms"), events)
        yaw = number(msg, "yaw")
        if t is not None and math.isfinite(yaw):
            self._dr.attitude(t, yaw, self._moving_now())

    def _on_vfr_hud(self, msg, events: list[Event]) -> None:
        if self.config.throttle_input == "vfr_hud" and self._clock.now_s is not None:
            self._dr.own.throttle_sample(self._clock.now_s, number(msg, "throttle"))

    def _on_servo_output_raw(self, msg, events: list[Event]) -> None:
        ch = servo_channel(self.config.throttle_input)
        if ch is not None and self._clock.now_s is not None:
            self._dr.own.throttle_sample(self._clock.now_s, number(msg, f"servo{ch}_raw"))

    def _on_vision_position_delta(self, msg, events: list[Event]) -> None:
        delta = getattr(msg, "position_delta", None)
        try:
            dx, dy = float(delta[0]), float(delta[1])
        except (TypeError, ValueError, IndexError):
            return
        if self._clock.now_s is not None:
            self._dr.own.dvl_delta(self._clock.now_s, dx, dy, number(msg, "time_delta_usec"))

    def _on_vision_speed_estimate(self, msg, events: list[Event]) -> None:
        if self._clock.now_s is not None:
            self._dr.own.dvl_speed(self._clock.now_s, math.hypot(number(msg, "x"), number(msg, "y")))

    def _on_heartbeat(self, msg, events: list[Event]) -> None:
        self._frames.heartbeat(number(msg, "autopilot"), number(msg, "type"))

    def _on_ekf_status_report(self, msg, events: list[Event]) -> None:
        if not self._ekf.note(number(msg, "flags"), self._clock.now_s):
            return
        self._cadence.note("EKF_STATUS_REPORT", self._clock.now_s)
        if self.state is DIVING and self._dr.source == "autopilot" and not self._ekf.aided:
            self._dr.switch_own(f"EKF not aiding horizontal position (flags 0x{self._ekf.flags:x})", events)

    def _on_gps_global_origin(self, msg, events: list[Event]) -> None:
        lat, lon = number(msg, "latitude"), number(msg, "longitude")
        if not (finite(lat, lon) and abs(lat) <= 90e7 and abs(lon) <= 180e7) or (lat == 0 and lon == 0):
            return
        verdict = self._frames.origin.told((int(lat), int(lon)))
        if verdict == "changed":
            if self.state in (DIVING, CONFIRMING):
                events.append(CycleDropped(self._clock.now_or_nan, f"EKF origin changed to {lat / 1e7:.7f}, "
                                                        f"{lon / 1e7:.7f} during the dive"))
            self._fire(Trigger.ORIGIN_CHANGED, events)
        if verdict != "same":
            self._origin_known("ekf_origin", events)

    def _on_system_time(self, msg, events: list[Event]) -> None:
        ms = number(msg, "time_boot_ms")
        t = self._advance_clock(ms, events)
        unix = number(msg, "time_unix_usec")
        if self._own_unix is not None and t is not None and math.isfinite(unix):
            self._own_unix.set(unix, ms)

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

