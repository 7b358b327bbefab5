"""Which dead reckoning a dive uses, and the track it gives at the surfacing (rules 6 and 7 of
`agent.detection.surfacing`).

`DrSource` owns both dead reckonings of one boot of the autopilot (its LOCAL_POSITION_NED track,
`agent.detection.autopilot`, and the agent's own, `agent.detection.deadreckoning`), the stamps of
their streams, the dive's source ("autopilot" or "own"), where the autopilot's track must end (a
3-D fix mid-dive, which the autopilot may fuse), and what spoils either track (a non-increasing
stamp, an outage in which the vehicle came up). It reads the clock, the streams' cadence, depth,
the EKF status and the frame from their owners, and reports a switch to its own DR as an event.
"""

from __future__ import annotations

import math

from agent.detection.autopilot import AutopilotTrack
from agent.detection.cadence import Cadence
from agent.detection.config import DetectorConfig
from agent.detection.cycles import DrTrack, duration_problem, hole_problem, make_cycle
from agent.detection.deadreckoning import OwnDeadReckoning
from agent.detection.depth import DepthWatch
from agent.detection.events import DrSourceChanged, Event
from agent.detection.fixes import Fix
from agent.detection.inputs import MAX_SPEED_MPS, EkfStatus, StreamStamps, VehicleClock, finite
from agent.detection.origin import Frames

FREEZE_EPS_M = 1e-3
MOVING_SPEED_MPS = 0.1
LPN = "LOCAL_POSITION_NED"


class DrSource:
    """The dive's dead reckoning (module docstring)."""

    def __init__(self, config: DetectorConfig, clock: VehicleClock, cadence: Cadence, depth: DepthWatch,
                 ekf: EkfStatus, frames: Frames) -> None:
        self.config, self._clock, self._cadence, self._depth, self._ekf, self._frames = \
            config, clock, cadence, depth, ekf, frames
        self.ap = AutopilotTrack()
        self.own = OwnDeadReckoning()
        self._stamps = StreamStamps()
        self.forget()

    def forget(self) -> None:
        """No DR restart point: forget the track and everything that concerned it."""
        self.own.forget_track()
        self.source: str | None = None
        self._restarted = False
        self._taint: dict[str, str] = {}
        self._cut_s = self._cut_rx_s = None
        self._still: tuple[float, float, float] | None = None
        self._outage_check = False

    def forget_autopilot(self) -> None:
        """The EKF origin changed: the autopilot's track so far is in the old one."""
        self._stamps.forget(LPN)
        self.ap.forget()

    def restart(self, t0: float) -> None:
        """A new DR restart point (a fix) at t0."""
        self._restarted = True
        self.ap.restart(t0)
        self.own.restart(t0)
        self._taint = {}
        self._cut_s = self._cut_rx_s = None
        self._outage_check = False

    def start(self, t0: float, moving_unknown: bool) -> str:
        """The dive started (restart point at t0): the autopilot's DR if it can be trusted, else
        own; `moving_unknown`: the fixes stopped while depth is unknown, so own DR integrates
        from the restart point on."""
        self.source = "autopilot" if self._autopilot_ready(t0) else "own"
        self._still = None
        if moving_unknown:
            self.own.moving_since_restart()
        return self.source

    def _autopilot_ready(self, t0: float) -> bool:
        return (self._frames.ned() is not None and self._ekf.aided
                and self.ap.ready(t0, self._clock.now_s, self._cadence.timeout_s(LPN)))

    def set_cut(self, t: float) -> None:
        """A 3-D fix came at t mid-dive: the autopilot's track ends there (the first such)."""
        if self._cut_s is None:
            self._cut_s, self._cut_rx_s = t, self._clock.now_s

    def switch_own(self, reason: str, events: list[Event]) -> None:
        if self.source != "own":
            self.source = "own"
            events.append(DrSourceChanged(self._clock.now_or_nan, "own", reason))

    def _stamp_ok(self, stream: str, t: float, value: object, track: str) -> bool:
        """Accept a sample only with a time after the stream's previous one; flag the track if not."""
        taken, problem = self._stamps.take(stream, t, value)
        if problem is not None and self._restarted:
            self._taint.setdefault(track, problem)
        return taken

    # ---------------------------------------------------------------- inputs
    def local_position(self, t: float, north: float, east: float, vn: float, ve: float, diving: bool,
                       events: list[Event]) -> None:
        """A LOCAL_POSITION_NED sample (after a restart point only)."""
        if self._restarted and self._stamp_ok(LPN, t, (north, east), "autopilot"):
            vn, ve = (vn, ve) if finite(vn, ve) and abs(vn) < MAX_SPEED_MPS and abs(ve) < MAX_SPEED_MPS else (0.0, 0.0)
            self.ap.add(t, north, east, vn, ve, self._clock.now_s)
            self._watch_autopilot(t, north, east, vn, ve, diving, events)

    def attitude(self, t: float, yaw: float, moving_now: bool) -> None:
        """An ATTITUDE sample: own DR's heading (integrated while `moving_now`)."""
        if not self._stamp_ok("ATTITUDE", t, yaw, "own"):
            return
        cursor, outages = self.own.cursor_s, self._cadence.outages
        bridge = bool(outages) and cursor is not None and outages[-1][1] > cursor
        self.own.attitude(t, yaw, moving_now, bridge)

    def depth_noted(self, under: bool) -> None:
        """A depth reading during a dive: the first after an outage says whether the vehicle came up meanwhile."""
        if self._outage_check:
            self._outage_check = False
            if not under:
                t0, t1 = self._cadence.outages[-1]
                self._taint.setdefault("own", f"the vehicle came up while no message arrived (outage of "
                                              f"{t1 - t0:.0f} s): no own DR for when it surfaced")

    def outage(self, t1: float, diving: bool) -> None:
        """No clock message until t1: timers restart then; a dive's next depth is checked."""
        if self._cut_rx_s is not None:
            self._cut_rx_s = t1
        if self.ap.rx_s is not None:
            self.ap.rx_s = t1
        self._outage_check = diving

    def tick(self, diving: bool, events: list[Event]) -> None:
        """The clock moved: during an autopilot-DR dive, has LOCAL_POSITION_NED stopped (a pause
        while the EKF says aided is bridged), or did a 3-D fix's reset window pass?"""
        if not (diving and self.source == "autopilot"):
            return
        now = self._clock.now_s
        lpn_timeout = self._cadence.timeout_s(LPN)
        if self.ap.rx_s is None or now - self.ap.rx_s > lpn_timeout:
            if self._ekf.aiding_fresh(now, self._cadence.timeout_s("EKF_STATUS_REPORT")):
                self.ap.pause()
            else:
                self.switch_own("LOCAL_POSITION_NED stopped", events)
        elif self._cut_rx_s is not None and now - self._cut_rx_s > lpn_timeout:
            self.switch_own("a 3-D fix came mid-dive; the autopilot may have reset to it", events)

    def _watch_autopilot(self, t: float, n: float, e: float, vn: float, ve: float, diving: bool,
                         events: list[Event]) -> None:
        """During an autopilot-DR dive, catch a frozen estimate: constant position while its own
        velocity says moving (constant with zero velocity is holding station or rising)."""
        after_cut = self._cut_s is not None and t >= self._cut_s
        if not diving or self.source != "autopilot" or after_cut:
            return
        speed = math.hypot(ve, vn)
        if speed <= MOVING_SPEED_MPS or self._still is None or \
                math.hypot(e - self._still[1], n - self._still[2]) > FREEZE_EPS_M:
            self._still = (t, e, n)
        elif t - self._still[0] >= self._cadence.timeout_s(LPN):
            self.switch_own(f"LOCAL_POSITION_NED frozen for {t - self._still[0]:.1f} s "
                            f"while reporting {speed:.2f} m/s", events)

    # ---------------------------------------------------------------- the cycle
    def cycle(self, a: Fix, fix: Fix, events: list[Event]):
        """(Cycle, speed source, mean speed) from the restart point `a` to `fix`, or the reason it is dropped."""
        ts = fix.time_s
        short = duration_problem(a.time_s, ts, self.config)
        if short is not None:
            return short
        if self.source == "autopilot":
            track = self._track("autopilot", a, ts)
            if not (isinstance(track, str) and self.ap.unresolved_pause(self._cut(a.time_s, ts))):
                return track if isinstance(track, str) else self._with_speed(make_cycle(fix, track, self.config), track)
            self.switch_own("LOCAL_POSITION_NED paused and did not come back before the surfacing", events)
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
            got = self.ap.track(a.time_s, a.en_m, ts, cut, self._frames.ned(), self._frames.frame)
        else:
            got = self.own.track(a.time_s, a.en_m, ts, self.config)
        if isinstance(got, str):
            return got
        samples = got[2]
        bridged = self._cadence.outage_s(samples[:-1], samples[1:])
        if source == "autopilot":
            bridged = bridged + self.ap.bridged_s(samples[:-1], samples[1:], cut)
            got = (*got, "autopilot", math.nan)
        hole = hole_problem(source, samples, bridged, self.config.max_gap_s)
        return hole if hole is not None else DrTrack(got[0], got[1], got[3], got[4])
