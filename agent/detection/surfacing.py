"""Surfacing detector: decoded MAVLink messages in, dive cycles out. A pure state machine.

The vehicle alternates between the surface, where GPS fixes arrive, and dives, where it
navigates by dead reckoning (DR). Each dive gives one `Cycle`: the DR track restarted from the
last fix before the dive, up to the first good fix after it; their difference is what the
current did. Like h11 it does no I/O and reads no clock: pass every message to `handle(msg)`
and act on the events it returns; at the end of a log call `finish()`. Every state change goes
through the one table in `agent.detection.machine`.

Rules
-----
1. Clock: seconds of the autopilot's boot time, from `time_boot_ms` (LOCAL_POSITION_NED,
   GLOBAL_POSITION_INT, ATTITUDE, SYSTEM_TIME). Only these advance the clock and run the
   timeouts; GPS stamps can be stale. A GPS `time_usec` above 1e15 is Unix time, mapped with
   the latest SYSTEM_TIME; without a mapping, or more than `max_gap_s` from the clock, the fix
   takes the clock's time. A boot time more than 1 s behind the clock is a reboot.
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
7. Cycle: dropped (`CycleDropped`, reason named) for non-increasing stamps in the DR stream, a
   dive shorter than `min_dive_s`, a hole in the DR track longer than `max_gap_s` (outages of
   the boot clock and aided pauses are bridged), own DR across an outage in which the vehicle
   came up, or a drift faster than `max_drift_speed_mps`.
8. Cadence (`agent.detection.cadence`): every timeout is at least a few of its stream's recent
   periods, so thinned telemetry is no dive.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from agent.core.geo import LocalFrame, autopilot_ned, infer_autopilot_origin
from agent.core.records import Cycle
from agent.detection.autopilot import AutopilotTrack
from agent.detection.cadence import CLOCK, Cadence
from agent.detection.config import SPEED_SOURCES, DetectorConfig, servo_channel
from agent.detection.deadreckoning import OwnDeadReckoning
from agent.detection.events import (
    CycleDropped, DiveStarted, DrSourceChanged, Event, FixRejected, FixRejections, OriginSet, Rebooted, Surfaced,
)
from agent.detection.fixes import Fix, Problem, consistent, excess_m, position_problem, quality_problem
from agent.detection.machine import TRANSITIONS, DetectorError, State, Transition, Trigger, step

__all__ = ["SurfacingDetector", "DetectorConfig", "DetectorError", "State", "Trigger", "Transition", "TRANSITIONS",
           "SPEED_SOURCES", "Event", "OriginSet", "DiveStarted", "Surfaced", "CycleDropped", "FixRejected",
           "FixRejections", "Rebooted", "DrSourceChanged"]

UNIX_MIN_US = 1e15
REBOOT_BACKSTEP_S = 1.0
MAX_RANGE_M = 500e3
FREEZE_EPS_M = 1e-3
MOVING_SPEED_MPS = 0.1
EKF_POS_HORIZ_REL = 0x08
EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80
# HEARTBEAT.autopilot (MAV_AUTOPILOT): whose NED convention LOCAL_POSITION_NED follows.
MAV_AUTOPILOT_CONVENTION = {3: "ardupilot", 12: "px4"}
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
# An inferred origin and a later GPS_GLOBAL_ORIGIN this close (degE7) are the same origin.
ORIGIN_MATCH_E7 = 2
PAIR_MEMORY = 8


def _num(msg, name: str) -> float:
    """Field `name` as a float; NaN if missing or not a number."""
    try:
        return float(getattr(msg, name))
    except (AttributeError, TypeError, ValueError, OverflowError):
        return math.nan


def _fin(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class SurfacingDetector:
    """Turns an autopilot's MAVLink stream into dive cycles; see the module docstring for rules."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = DetectorConfig() if config is None else config
        if not isinstance(self.config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self.frame: LocalFrame | None = None
        self.state = State.WAITING
        self._clock_s: float | None = None
        self._work: LocalFrame | None = None       # frame the fixes are compared in until `frame` is set
        self._first_fix: tuple[float, float] | None = None
        self._autopilot: int | None = None
        self._reset_session()

    # ---------------------------------------------------------------- entry points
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

    def finish(self) -> list[Event]:
        """The log ended: decide a surfacing still being confirmed with the fixes in hand."""
        events: list[Event] = []
        if self.state is State.CONFIRMING:
            self._fire(Trigger.DECIDED, events)
        return events

    handle_end_of_log = finish

    @property
    def ned_convention(self) -> str:
        """How LOCAL_POSITION_NED is read: the setting, or what HEARTBEAT.autopilot says."""
        if self.config.ned_convention != "auto":
            return self.config.ned_convention
        return MAV_AUTOPILOT_CONVENTION.get(self._autopilot, "tangent")

    # ---------------------------------------------------------------- the table
    def _fire(self, trigger: Trigger, events: list[Event], **facts) -> None:
        row = step(self.state, trigger)
        self.state = row.target
        self._reject_key = None
        getattr(self, "_do_" + row.action)(events, **facts)

    def _do_anchor(self, events: list[Event], fix: Fix) -> None:
        """Make `fix` the DR restart point."""
        self._anchor = fix
        self._ap.restart(fix.time_s)
        self._own.restart(fix.time_s)
        self._taint = {}
        self._cut_s = self._cut_rx_s = None
        self._last_sub_s = self._surfaced_s = None
        self._candidates = []
        self._suspect = None
        self._confirm_rx_s = None
        self._outage_check = False

    def _do_start_dive(self, events: list[Event], fixes_stopped: bool = False) -> None:
        if self.frame is None:
            self._set_frame(*self._first_fix, "first_fix", events)
        a = self._anchor
        self._source = "autopilot" if self._autopilot_ready(a.time_s) else "own"
        self._still = None
        if fixes_stopped and self._submerged() is None:
            self._own.moving_since_restart()
        events.append(DiveStarted(a.time_s, a.en_m.copy(), self._source))

    def _do_first_candidate(self, events: list[Event], fix: Fix) -> None:
        self._set_cut(fix.time_s)
        self._candidates = [fix]
        self._confirm_rx_s = self._clock_s

    def _do_add_candidate(self, events: list[Event], fix: Fix) -> None:
        self._candidates.append(fix)

    def _do_decide(self, events: list[Event]) -> None:
        c, cands = self.config, self._candidates
        keep, rejected = consistent(cands, c.fix_consistency_m, c.surface_drift_mps)
        for i, d in rejected:
            self._count(Problem("outlier", f"outlier first fix: {d:.0f} m from the others beyond surface drift "
                                           f"(> fix_consistency_m {c.fix_consistency_m:g})"), cands[i].time_s, events)
        fix = cands[keep[0]]
        result = self._cycle(fix, events)
        counts, self._rejections = dict(self._rejections), Counter()
        if counts:
            events.append(FixRejections(fix.time_s, counts))
        self._do_anchor(events, cands[keep[-1]])
        self._last_valid_rx_s = self._clock_s
        if isinstance(result, str):
            events.append(CycleDropped(fix.time_s, result))
            return
        cycle, speed_source, speed = result
        try:
            dr_lat, dr_lon = self.frame.to_latlon(cycle.dr_en_m[-1])
        except ValueError:
            events.append(CycleDropped(fix.time_s, "dead-reckoned position outside the local frame"))
            return
        events.append(Surfaced(cycle, self._source, fix.lat_deg, fix.lon_deg, float(dr_lat[0]), float(dr_lon[0]),
                               fix.hdop, fix.satellites, speed_source, speed, counts))

    def _do_forget_boot(self, events: list[Event]) -> None:
        self._reset_session()

    def _do_forget_dive(self, events: list[Event]) -> None:
        self._reset_segment()
        self._stamps.pop("LOCAL_POSITION_NED", None)
        self._ap.forget()

    # ---------------------------------------------------------------- bookkeeping
    def _reset_session(self) -> None:
        """Forget everything tied to one boot of the autopilot (the frame stays)."""
        self._unix_offset_us: float | None = None
        self._origin_key: tuple[int, int] | None = None
        self._origin_inferred = False
        self._ekf_flags: int | None = None
        self._ekf_rx_s: float | None = None
        self._depth: dict[str, tuple[float, float]] = {}
        self._stamps: dict[str, tuple[float, object]] = {}
        self._last_fix_time_s: float | None = None
        self._cadence = Cadence(self.config.frozen_timeout_s)
        self._own = OwnDeadReckoning()
        self._ap = AutopilotTrack()
        self._pairs: dict[str, dict[int, tuple[float, float]]] = {"GLOBAL_POSITION_INT": {}, "LOCAL_POSITION_NED": {}}
        self._rejections: Counter = Counter()
        self._reset_segment()

    def _reset_segment(self) -> None:
        """Forget the DR restart point and everything recorded since."""
        self._anchor: Fix | None = None
        self._own.forget_track()
        self._source: str | None = None
        self._taint: dict[str, str] = {}
        self._cut_s = self._cut_rx_s = None
        self._last_sub_s = self._surfaced_s = None
        self._still: tuple[float, float, float] | None = None
        self._candidates: list[Fix] = []
        self._suspect: Fix | None = None
        self._confirm_rx_s: float | None = None
        self._last_valid_rx_s: float | None = None
        self._reject_key: str | None = None
        self._outage_check = False

    def _now(self) -> float:
        return math.nan if self._clock_s is None else self._clock_s

    def _timeout(self, stream: str) -> float:
        return self._cadence.timeout_s(stream)

    def _confirm_timeout(self) -> float:
        return max(self.config.confirm_timeout_s, (self.config.confirm_fixes + 0.5) * self._cadence.period_s("GPS_RAW_INT"))

    def _set_cut(self, t: float) -> None:
        if self._cut_s is None:
            self._cut_s, self._cut_rx_s = t, self._clock_s

    def _switch_own(self, reason: str, events: list[Event]) -> None:
        if self._source != "own":
            self._source = "own"
            events.append(DrSourceChanged(self._now(), "own", reason))

    def _count(self, problem: Problem, t: float | None, events: list[Event]) -> None:
        """Count a rejected fix; report a reason once while it repeats."""
        self._rejections[problem.key] += 1
        if problem.key != self._reject_key:
            self._reject_key = problem.key
            events.append(FixRejected(math.nan if t is None else t, problem.reason, problem.key))

    # ---------------------------------------------------------------- frame and origin
    def _set_frame(self, lat: float, lon: float, source: str, events: list[Event]) -> None:
        """Fix the agent's frame; re-express the fixes held so far in it."""
        self.frame = LocalFrame(lat, lon)
        events.append(OriginSet(self.frame.lat0_deg, self.frame.lon0_deg, source))

        def moved(f: Fix | None) -> Fix | None:
            if f is None:
                return None
            return Fix(f.time_s, self.frame.to_en_m(f.lat_deg, f.lon_deg)[0], f.lat_deg, f.lon_deg, f.hdop, f.satellites)
        self._anchor, self._suspect = moved(self._anchor), moved(self._suspect)
        self._candidates = [moved(f) for f in self._candidates]
        self._work = self.frame

    def _ned(self):
        """The autopilot's NED convention about its EKF origin, or None while the origin is unknown."""
        if self._origin_key is None:
            return None
        return autopilot_ned(self.ned_convention, *self._origin_key)

    def _new_origin(self, key: tuple[int, int], inferred: bool, events: list[Event]) -> None:
        if self._origin_key is not None:
            same = self._origin_inferred and max(abs(key[0] - self._origin_key[0]),
                                                 abs(key[1] - self._origin_key[1])) <= ORIGIN_MATCH_E7
            if same or inferred:
                self._origin_key, self._origin_inferred = (key, False) if same else (self._origin_key, True)
                return
            if self.state in (State.DIVING, State.CONFIRMING):
                events.append(CycleDropped(self._now(), f"EKF origin changed to {key[0] / 1e7:.7f}, "
                                                        f"{key[1] / 1e7:.7f} during the dive"))
            self._fire(Trigger.ORIGIN_CHANGED, events)
        self._origin_key, self._origin_inferred = key, inferred
        if self.frame is None:
            ned = self._ned()
            self._set_frame(ned.lat0_deg, ned.lon0_deg, "ekf_inferred" if inferred else "ekf_origin", events)

    def _pair(self, stream: str, ms: float, a: float, b: float, events: list[Event]) -> None:
        """Remember a position by its time_boot_ms; with its twin from the other stream, infer the origin."""
        if self._origin_key is not None or not math.isfinite(ms):
            return
        mine = self._pairs[stream]
        mine[int(ms)] = (a, b)
        if len(mine) > PAIR_MEMORY:
            del mine[min(mine)]
        other = self._pairs["LOCAL_POSITION_NED" if stream == "GLOBAL_POSITION_INT" else "GLOBAL_POSITION_INT"]
        if int(ms) not in other:
            return
        (lat, lon), (north, east) = (mine[int(ms)], other[int(ms)]) if stream == "GLOBAL_POSITION_INT" \
            else (other[int(ms)], mine[int(ms)])
        guess = infer_autopilot_origin(self.ned_convention, int(lat), int(lon), north, east)
        self._new_origin((int(round(guess.lat0_deg * 1e7)), int(round(guess.lon0_deg * 1e7))), True, events)

    # ---------------------------------------------------------------- clock
    def _advance_clock(self, msg, events: list[Event]) -> float | None:
        ms = _num(msg, "time_boot_ms")
        if not (math.isfinite(ms) and 0 <= ms < 2**32):
            return None
        t = ms / 1000.0
        if self._clock_s is not None and t < self._clock_s - REBOOT_BACKSTEP_S:
            events.append(Rebooted(t))
            self._fire(Trigger.REBOOT, events)
            self._clock_s = t
        if self._clock_s is not None and t - self._clock_s > self.config.max_gap_s:
            self._outage(self._clock_s, t)
        if self._clock_s is None or t > self._clock_s:
            self._clock_s = t
            self._cadence.note(CLOCK, t)
        self._tick(events)
        return t

    def _outage(self, t0: float, t1: float) -> None:
        """No clock message at all from t0 to t1 (> max_gap_s): the link or the agent was down.
        Timers restart at t1, depth is unknown until read again, the DR tracks are bridged."""
        self._cadence.outage(t0, t1)
        for name in ("_last_valid_rx_s", "_confirm_rx_s", "_cut_rx_s", "_ekf_rx_s"):
            if getattr(self, name) is not None:
                setattr(self, name, t1)
        if self._ap.rx_s is not None:
            self._ap.rx_s = t1
        self._depth = {}
        self._outage_check = self.state is State.DIVING

    def _tick(self, events: list[Event]) -> None:
        now = self._clock_s
        if (self.state is State.SURFACE and self._last_valid_rx_s is not None
                and now - self._last_valid_rx_s > self._timeout("GPS_RAW_INT")):
            self._fire(Trigger.FIXES_STOPPED, events, fixes_stopped=True)
        if self.state is State.DIVING and self._source == "autopilot":
            lpn_timeout = self._timeout("LOCAL_POSITION_NED")
            if self._ap.rx_s is None or now - self._ap.rx_s > lpn_timeout:
                if self._ekf_aiding_fresh():
                    self._ap.pause()
                else:
                    self._switch_own("LOCAL_POSITION_NED stopped", events)
            elif self._cut_rx_s is not None and now - self._cut_rx_s > lpn_timeout:
                self._switch_own("a 3-D fix came mid-dive; the autopilot may have reset to it", events)
        if (self.state is State.CONFIRMING and self._confirm_rx_s is not None
                and now - self._confirm_rx_s >= self._confirm_timeout()):
            self._fire(Trigger.DECIDED, events)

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
        under = depth_m > self.config.surface_depth_m
        if self._outage_check:
            self._outage_check = False
            if not under:
                self._taint.setdefault("own", "the vehicle came up while no message arrived (outage of "
                                              f"{self._cadence.outages[-1][1] - self._cadence.outages[-1][0]:.0f} s): "
                                              "no own DR for when it surfaced")
        if under:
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
            self._fire(Trigger.DECIDED, events)     # went back under: decide with the fixes in hand
        if self.state is State.SURFACE:
            self._fire(Trigger.SUBMERGED, events)

    # ---------------------------------------------------------------- DR sources
    def _aided(self) -> bool:
        f = self._ekf_flags
        return f is None or (bool(f & (EKF_POS_HORIZ_ABS | EKF_POS_HORIZ_REL)) and not f & EKF_CONST_POS_MODE)

    def _ekf_aiding_fresh(self) -> bool:
        """EKF_STATUS_REPORT came within its timeout and says horizontal position is aided."""
        return (self._ekf_flags is not None and self._ekf_rx_s is not None and self._aided()
                and self._clock_s - self._ekf_rx_s <= self._timeout("EKF_STATUS_REPORT"))

    def _autopilot_ready(self, t0: float) -> bool:
        return (self._ned() is not None and self._aided()
                and self._ap.ready(t0, self._clock_s, self._timeout("LOCAL_POSITION_NED")))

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

    def _watch_autopilot(self, t: float, n: float, e: float, vn: float, ve: float, events: list[Event]) -> None:
        """During an autopilot-DR dive, catch a frozen estimate: constant position while its own
        velocity says moving (constant with zero velocity is holding station or rising)."""
        after_cut = self._cut_s is not None and t >= self._cut_s
        if self.state is not State.DIVING or self._source != "autopilot" or after_cut:
            return
        speed = math.hypot(ve, vn)
        if speed <= MOVING_SPEED_MPS or self._still is None or \
                math.hypot(e - self._still[1], n - self._still[2]) > FREEZE_EPS_M:
            self._still = (t, e, n)
        elif t - self._still[0] >= self._timeout("LOCAL_POSITION_NED"):
            self._switch_own(f"LOCAL_POSITION_NED frozen for {t - self._still[0]:.1f} s "
                             f"while reporting {speed:.2f} m/s", events)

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
            problem = Problem("submerged", f"fix while submerged (depth {max(self._depth.values())[1]:.1f} m)")
        elif problem is None:
            problem = quality_problem(_num(msg, "eph"), _num(msg, "satellites_visible"), c.min_satellites, c.max_hdop)
            if problem is not None and self.state is State.DIVING:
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
        if self.state is State.SURFACE and self._jumped(fix, events):
            return
        self._last_valid_rx_s = self._clock_s
        self._reject_key = None
        self._fire(Trigger.FIX, events, fix=fix)
        if self.state is State.CONFIRMING and len(self._candidates) >= self.config.confirm_fixes:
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
        self._count(Problem("jump", f"fix {d + c.fix_consistency_m:.0f} m from the previous one at the "
                                    f"surface; held until another agrees"), fix.time_s, events)
        return True

    def _on_local_position_ned(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        if t is None:
            return
        self._cadence.note("LOCAL_POSITION_NED", self._clock_s)
        x, y, z = _num(msg, "x"), _num(msg, "y"), _num(msg, "z")
        vx, vy = _num(msg, "vx"), _num(msg, "vy")
        if math.isfinite(z) and abs(z) < 1e5:
            self._note_depth("LOCAL_POSITION_NED", t, z)
        if _fin(x, y) and abs(x) < 1e6 and abs(y) < 1e6:
            self._pair("LOCAL_POSITION_NED", _num(msg, "time_boot_ms"), x, y, events)
            if self._anchor is not None and self._stamp_ok("LOCAL_POSITION_NED", t, (x, y), "autopilot"):
                vn, ve = (vx, vy) if _fin(vx, vy) and abs(vx) < 1e3 and abs(vy) < 1e3 else (0.0, 0.0)
                self._ap.add(t, x, y, vn, ve, self._clock_s)
                self._watch_autopilot(t, x, y, vn, ve, events)
        self._depth_transitions(events)

    def _on_global_position_int(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
        self._cadence.note("GLOBAL_POSITION_INT", self._clock_s)
        if t is None:
            return
        lat, lon = _num(msg, "lat"), _num(msg, "lon")
        if _fin(lat, lon) and not (lat == 0 and lon == 0) and abs(lat) <= 90e7 and abs(lon) <= 180e7:
            self._pair("GLOBAL_POSITION_INT", _num(msg, "time_boot_ms"), lat, lon, events)
        rel = _num(msg, "relative_alt")
        if math.isfinite(rel) and abs(rel) < 1e8:
            self._note_depth("GLOBAL_POSITION_INT", t, -rel / 1000.0)
            self._depth_transitions(events)

    def _on_attitude(self, msg, events: list[Event]) -> None:
        t = self._advance_clock(msg, events)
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
        if self.state is State.DIVING and self._source == "autopilot" and not self._aided():
            self._switch_own(f"EKF not aiding horizontal position (flags 0x{self._ekf_flags:x})", events)

    def _on_gps_global_origin(self, msg, events: list[Event]) -> None:
        lat, lon = _num(msg, "latitude"), _num(msg, "longitude")
        if not (_fin(lat, lon) and abs(lat) <= 90e7 and abs(lon) <= 180e7) or (lat == 0 and lon == 0):
            return
        key = (int(lat), int(lon))
        if key != self._origin_key:
            self._new_origin(key, False, events)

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
        "SERVO_OUTPUT_RAW": _on_servo_output_raw,
        "VISION_POSITION_DELTA": _on_vision_position_delta,
        "HEARTBEAT": _on_heartbeat,
    }

    # ---------------------------------------------------------------- the cycle
    def _cycle(self, fix: Fix, events: list[Event]):
        """(Cycle, speed source, mean speed) ending at `fix`, or the reason it is dropped."""
        c, a = self.config, self._anchor
        t0, ts = a.time_s, fix.time_s
        duration = ts - t0
        if duration <= 0 or duration < c.min_dive_s:
            return f"dive of {duration:.1f} s is shorter than min_dive_s {c.min_dive_s:g} s"
        if self._source == "autopilot":
            result = self._track("autopilot", t0, a.en_m, ts)
            if not (isinstance(result, str) and self._ap.unresolved_pause(self._cut(t0, ts))):
                return result if isinstance(result, str) else self._finish_cycle(fix, *result, "autopilot", math.nan)
            self._switch_own("LOCAL_POSITION_NED paused and did not come back before the surfacing", events)
        result = self._track("own", t0, a.en_m, ts)
        return result if isinstance(result, str) else self._finish_cycle(fix, *result)

    def _cut(self, t0: float, ts: float) -> float:
        """Where the autopilot track ends: the surfacing fix, a 3-D fix before it, or the surface."""
        return min(x for x in (ts, self._cut_s, self._surfaced_s) if x is not None and x > t0)

    def _track(self, source: str, t0: float, p0: np.ndarray, ts: float):
        """The `source` DR track (times, dr, ...) with its holes checked, or the reason there is none."""
        if source in self._taint:
            return self._taint[source]
        cut = self._cut(t0, ts)
        if source == "autopilot":
            track = self._ap.track(t0, p0, ts, cut, self._ned(), self.frame)
        else:
            track = self._own.track(t0, p0, ts, self.config)
        if isinstance(track, str):
            return track
        sample_times = track[2]
        holes = np.diff(sample_times) - self._cadence.outage_s(sample_times[:-1], sample_times[1:])
        if source == "autopilot":
            holes = holes - self._ap.bridged_s(sample_times[:-1], sample_times[1:], cut)
        gap = float(np.max(holes))
        if gap > self.config.max_gap_s:
            return f"gap of {gap:.1f} s in the {source} DR track (> max_gap_s {self.config.max_gap_s:g} s)"
        if not np.all(np.isfinite(track[1])):
            return f"non-finite {source} DR track"
        return (track[0], track[1]) + tuple(track[3:])

    def _finish_cycle(self, fix: Fix, times, dr, speed_source: str, speed_mps: float):
        c = self.config
        duration = fix.time_s - times[0]
        drift = float(np.hypot(*(fix.en_m - dr[-1])))
        if drift / duration > c.max_drift_speed_mps:
            return (f"drift of {drift:.0f} m in {duration:.0f} s implies {drift / duration:.2f} m/s "
                    f"> max_drift_speed_mps {c.max_drift_speed_mps:g}")
        cycle = Cycle(time_s=times, dr_en_m=dr, fix_en_m=fix.en_m, start_std_m=c.fix_std_m, fix_std_m=c.fix_std_m)
        return cycle, speed_source, speed_mps
