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

from agent.core.clock import BootClock
from agent.core.geo import LocalFrame
from agent.detection.autopilot import AutopilotTrack
from agent.detection.cadence import CLOCK, Cadence
from agent.detection.config import DetectorConfig
from agent.detection.cycles import DrTrack, duration_problem, hole_problem, make_cycle
from agent.detection.deadreckoning import OwnDeadReckoning
from agent.detection.depth import DepthWatch
from agent.detection.events import (
    CycleDropped,
    DiveStarted,
    DrSourceChanged,
    Event,
    FixRejected,
    FixRejections,
    OriginSet,
    Rebooted,
    Surfaced,
)
from agent.detection.fixes import Fix, Problem, consistent
from agent.detection.inputs import MessageInputs
from agent.detection.machine import CONFIRMING, DIVING, SURFACE, WAITING, Trigger, step
from agent.detection.origin import EkfOrigin


REBOOT_BACKSTEP_S = 1.0
FREEZE_EPS_M = 1e-3
MOVING_SPEED_MPS = 0.1
EKF_POS_HORIZ_REL = 0x08
EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80


class SurfacingDetector(MessageInputs):
    """Turns an autopilot's MAVLink stream into dive cycles; see the module docstring for rules."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = DetectorConfig() if config is None else config
        if not isinstance(self.config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self.frame: LocalFrame | None = None
        self.state = WAITING
        self._clock_s: float | None = None
        self._work: LocalFrame | None = None       # frame the fixes are compared in until `frame` is set
        self._first_fix: tuple[float, float] | None = None
        self._autopilot: int | None = None
        self._reset_session()

    # ---------------------------------------------------------------- entry points
    def finish(self) -> list[Event]:
        """The log ended: decide a surfacing still being confirmed with the fixes in hand."""
        events: list[Event] = []
        if self.state is CONFIRMING:
            self._fire(Trigger.DECIDED, events)
        return events

    @property
    def dive_start_s(self) -> float | None:
        """Boot time of the open dive's start fix (its DR restart point); None when no dive is open."""
        if self.state in (DIVING, CONFIRMING) and self._anchor is not None:
            return self._anchor.time_s
        return None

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
        self._depth.restart()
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
        self._unix = BootClock()
        self._origin = EkfOrigin()
        self._ekf_flags: int | None = None
        self._ekf_rx_s: float | None = None
        self._depth = DepthWatch(self.config.surface_depth_m)
        self._stamps: dict[str, tuple[float, object]] = {}
        self._last_fix_time_s: float | None = None
        self._cadence = Cadence(self.config.frozen_timeout_s)
        self._own = OwnDeadReckoning()
        self._ap = AutopilotTrack()
        self._rejections: Counter = Counter()
        self._reset_segment()

    def _reset_segment(self) -> None:
        """Forget the DR restart point and everything recorded since."""
        self._anchor: Fix | None = None
        self._own.forget_track()
        self._source: str | None = None
        self._taint: dict[str, str] = {}
        self._cut_s = self._cut_rx_s = None
        self._depth.restart()
        self._still: tuple[float, float, float] | None = None
        self._candidates: list[Fix] = []
        self._suspect: Fix | None = None
        self._confirm_rx_s: float | None = None
        self._last_valid_rx_s: float | None = None
        self._reject_key: str | None = None
        self._outage_check = False

    def _now(self) -> float:
        return math.nan if self._clock_s is None else self._clock_s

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
        return self._origin.ned(self.ned_convention)

    def _origin_known(self, source: str, events: list[Event]) -> None:
        if self.frame is None:
            ned = self._ned()
            self._set_frame(ned.lat0_deg, ned.lon0_deg, source, events)

    def _pair(self, stream: str, ms: float, a: float, b: float, events: list[Event]) -> None:
        if self._origin.key is not None:
            return          # the origin is known: nothing left to infer
        known = self.config.ned_convention != "auto" or self._autopilot is not None   # else wait for HEARTBEAT
        if known and math.isfinite(ms) and self._origin.pair(stream, int(ms), a, b, self.ned_convention):
            self._origin_known("ekf_inferred", events)

    # ---------------------------------------------------------------- clock
    def _advance_clock(self, ms: float, events: list[Event]) -> float | None:
        """Take time_boot_ms `ms` as the clock; returns it in seconds (None if unusable)."""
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
        self._depth.forget_readings()
        self._outage_check = self.state is DIVING

    def _tick(self, events: list[Event]) -> None:
        now = self._clock_s
        if (self.state is SURFACE and self._last_valid_rx_s is not None
                and now - self._last_valid_rx_s > self._cadence.timeout_s("GPS_RAW_INT")):
            self._fire(Trigger.FIXES_STOPPED, events, fixes_stopped=True)
        if self.state is DIVING and self._source == "autopilot":
            lpn_timeout = self._cadence.timeout_s("LOCAL_POSITION_NED")
            if self._ap.rx_s is None or now - self._ap.rx_s > lpn_timeout:
                if self._ekf_aiding_fresh():
                    self._ap.pause()
                else:
                    self._switch_own("LOCAL_POSITION_NED stopped", events)
            elif self._cut_rx_s is not None and now - self._cut_rx_s > lpn_timeout:
                self._switch_own("a 3-D fix came mid-dive; the autopilot may have reset to it", events)
        if (self.state is CONFIRMING and self._confirm_rx_s is not None
                and now - self._confirm_rx_s >= self._confirm_timeout()):
            self._fire(Trigger.DECIDED, events)

    # ---------------------------------------------------------------- depth
    def _submerged(self) -> bool | None:
        return self._depth.submerged(self._clock_s, self._cadence.timeout_s)

    def _note_depth(self, stream: str, t: float, depth_m: float) -> None:
        in_dive = self.state in (DIVING, CONFIRMING)
        under = self._depth.note(stream, t, depth_m, in_dive)
        if in_dive and self._outage_check:
            self._outage_check = False
            if not under:
                t0, t1 = self._cadence.outages[-1]
                self._taint.setdefault("own", f"the vehicle came up while no message arrived (outage of "
                                              f"{t1 - t0:.0f} s): no own DR for when it surfaced")

    def _moving_now(self) -> bool:
        """Whether the own DR should integrate: submerged, or DIVING when depth is unknown."""
        sub = self._submerged()
        return sub is True or (sub is None and self.state is DIVING)

    def _depth_transitions(self, events: list[Event]) -> None:
        if (self.state is not CONFIRMING and self.state is not SURFACE) or self._submerged() is not True:
            return
        if self.state is CONFIRMING:
            self._fire(Trigger.DECIDED, events)     # went back under: decide with the fixes in hand
        if self.state is SURFACE:
            self._fire(Trigger.SUBMERGED, events)

    # ---------------------------------------------------------------- DR sources
    def _aided(self) -> bool:
        f = self._ekf_flags
        return f is None or (bool(f & (EKF_POS_HORIZ_ABS | EKF_POS_HORIZ_REL)) and not f & EKF_CONST_POS_MODE)

    def _ekf_aiding_fresh(self) -> bool:
        """EKF_STATUS_REPORT came within its timeout and says horizontal position is aided."""
        return (self._ekf_flags is not None and self._ekf_rx_s is not None and self._aided()
                and self._clock_s - self._ekf_rx_s <= self._cadence.timeout_s("EKF_STATUS_REPORT"))

    def _autopilot_ready(self, t0: float) -> bool:
        return (self._ned() is not None and self._aided()
                and self._ap.ready(t0, self._clock_s, self._cadence.timeout_s("LOCAL_POSITION_NED")))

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
        if self.state is not DIVING or self._source != "autopilot" or after_cut:
            return
        speed = math.hypot(ve, vn)
        if speed <= MOVING_SPEED_MPS or self._still is None or \
                math.hypot(e - self._still[1], n - self._still[2]) > FREEZE_EPS_M:
            self._still = (t, e, n)
        elif t - self._still[0] >= self._cadence.timeout_s("LOCAL_POSITION_NED"):
            self._switch_own(f"LOCAL_POSITION_NED frozen for {t - self._still[0]:.1f} s "
                             f"while reporting {speed:.2f} m/s", events)

    # ---------------------------------------------------------------- the cycle
    def _cycle(self, fix: Fix, events: list[Event]):
        """(Cycle, speed source, mean speed) ending at `fix`, or the reason it is dropped."""
        a, ts = self._anchor, fix.time_s
        short = duration_problem(a.time_s, ts, self.config)
        if short is not None:
            return short
        if self._source == "autopilot":
            track = self._track("autopilot", a, ts)
            if not (isinstance(track, str) and self._ap.unresolved_pause(self._cut(a.time_s, ts))):
                return track if isinstance(track, str) else self._with_speed(make_cycle(fix, track, self.config), track)
            self._switch_own("LOCAL_POSITION_NED paused and did not come back before the surfacing", events)
        track = self._track("own", a, ts)
        return track if isinstance(track, str) else self._with_speed(make_cycle(fix, track, self.config), track)

    @staticmethod
    def _with_speed(cycle, track: DrTrack):
        return cycle if isinstance(cycle, str) else (cycle, track.speed_source, track.speed_mps)

    def _cut(self, t0: float, ts: float) -> float:
        """Where the autopilot track ends: the surfacing fix, a 3-D fix before it, or the surface."""
        return min(x for x in (ts, self._cut_s, self._depth.surfaced_s) if x is not None and x > t0)

    def _track(self, source: str, a: Fix, ts: float) -> DrTrack | str:
        """The `source` DR track from the start fix `a` to ts with its holes checked, or why there is none."""
        if source in self._taint:
            return self._taint[source]
        cut = self._cut(a.time_s, ts)
        if source == "autopilot":
            got = self._ap.track(a.time_s, a.en_m, ts, cut, self._ned(), self.frame)
        else:
            got = self._own.track(a.time_s, a.en_m, ts, self.config)
        if isinstance(got, str):
            return got
        samples = got[2]
        bridged = self._cadence.outage_s(samples[:-1], samples[1:])
        if source == "autopilot":
            bridged = bridged + self._ap.bridged_s(samples[:-1], samples[1:], cut)
            got = (*got, "autopilot", math.nan)
        hole = hole_problem(source, samples, bridged, self.config.max_gap_s)
        return hole if hole is not None else DrTrack(got[0], got[1], got[3], got[4])
