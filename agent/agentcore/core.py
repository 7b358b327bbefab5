"""AgentCore: the whole agent as a pure function of what it hears (sans-IO, like h11).

Theory of operation
-------------------
Every decision a test must pin down lives here or in the parts it composes; the drivers
(`agent.shell.runtime` live, `agent.shell.resume`, `agent.shell.feed` for recordings) only move
bytes and run the actions this returns (`agent.agentcore.actions`). One entry point,
`handle(input, t_ns)`, takes every typed input (`agent.agentcore.inputs`) at the driver's time
`t_ns` (the core reads no clock). Which input the core takes in which `Phase` is its one table
`TABLE` (`agent.core.machine`); an input without a row raises `CoreError` naming input and phase.

The road of one message (`Telemetry`): it is recorded raw (unless the driver keeps no
recording, see `recording`); dropped if it is a duplicate or arrived late (`SequenceFilter`);
the first autopilot HEARTBEAT latches the target in the core's `AutopilotIdentity` (from the
given system, if one was given); anything not from it is ignored. From the target it feeds the
mission scheduler (which hands it on to its mission client), telemetry records (one handler per
message type), the answers to the core's own requests (`agent.agentcore.queries`), and the
surfacing detector. A `Surfaced` event submits an `UpdateJob` (GP-EM update, field and the
compensated plan) and a `LearnJob`; their results (`EstimationDone`) become cycle, estimate,
field and track records, built by `agent.recording.presenter`, and the ground station's report
(`agent.agentcore.gcs`), and the compensated plan goes to the `MissionScheduler`, which lands it
through its `MissionClient` and says what to send, log and record.

One owner per fact: the core owns the autopilot's identity (drivers read `identity` and
`target_system`; a driver holding packets back hands them in as `AutopilotSeen`) and its clock
offset (the `BootClock` from SYSTEM_TIME, handed to the detector, which only reads it).

Phases: a core built with `steering=False` is fed from recordings (`FROM_LOG`) until `GoLive`
(resume) or `EndOfLog` (replay); any other is `LIVE` from the start. A live core steers
(creates the scheduler at the autopilot's HEARTBEAT) unless the config is passive.
"""

from __future__ import annotations

import enum
import logging

import numpy as np

from agent.agentcore.actions import AddMetadata, Log, Record, RecordRaw, Rotate, Send, Submit, SummaryChanged
from agent.agentcore.fleet import FleetIntake
from agent.agentcore.gcs import GroundStationReport
from agent.agentcore.inputs import (AutopilotSeen, EndOfLog, EstimationDone, FleetDiveReceived, FrameGiven, GoLive,
                                    LoggedSurfacing, RecordedMeasurements, RecordedPlan, Telemetry, Tick)
from agent.agentcore.jobs import (LearnJob, LearnResult, MeasureJob, MeasureResult, PlanRequest, ReplanJob,
                                  ReplanResult, UpdateJob, UpdateResult)
from agent.agentcore.queries import AutopilotQueries
from agent.agentcore.telemetry import SequenceFilter, TelemetryRecords, system_time
from agent.core.clock import BootClock
from agent.core.config import AgentConfig
from agent.core.identity import AutopilotIdentity
from agent.core.machine import ANY, ProtocolError, Table, Transition
from agent.core.mavlink import COMPANION_COMPONENT, mavlink
from agent.core.plans import waypoints
from agent.detection import (CycleDropped, DetectorConfig, DiveStarted, OriginSet,
                             Rebooted, Surfaced, SurfacingDetector)
from agent.navigation import scheduler as sched
from agent.navigation.mission import MissionClient
from agent.navigation.plan_watch import PlanWatch
from agent.recording import presenter
from agent.recording.skill import SkillReport, dive_forecasts, forecast_skill

LOG_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING}


class CoreError(ProtocolError):
    """An input the core's table has no row for in its phase (a bug of the driver)."""


class Phase(enum.Enum):
    FROM_LOG = "from a log"    # fed from recordings (replay, a rebuild, a live core before it goes live)
    LIVE = "live"              # fed by the vehicle
    ENDED = "ended"            # the log ended: only results of jobs already submitted come


class AgentCore:
    """Typed inputs in, actions out (see the module docstring)."""

    def __init__(self, config: AgentConfig, *, intended: list | None = None, steering: bool | None = None,
                 recording: bool = True):
        self.config = config
        # False when the driver keeps no recording: then the per-packet record actions (RecordRaw,
        # the GPS and dead-reckoning LocationFix records), which it would drop, are never built
        self.recording = recording
        detector = dict(config.detector)
        if config.speed_mps is not None:
            detector.setdefault("speed_mps", config.speed_mps)   # --speed-mps is the dead reckoning's speed too
        self._clock = BootClock()
        self.detector = SurfacingDetector(DetectorConfig(**detector), clock=self._clock)
        self.phase = Phase.FROM_LOG if steering is False else Phase.LIVE
        self._rows = ROWS[self.phase]
        self.steering = (not config.passive) if steering is None else bool(steering)
        self.scheduler: sched.MissionScheduler | None = None
        self._intended = intended
        self._upload_intent = intended is not None
        self._seq = SequenceFilter()
        self._telemetry = TelemetryRecords()
        self._queries = AutopilotQueries()
        self._gcs = GroundStationReport(enabled=not config.quiet_gcs)
        self._radius_told: str | None = None   # the acceptance radius last logged
        self._last_surfaced: Surfaced | None = None
        self.mission_current = 0
        self.cycles: list[dict] = []
        self.uploads: list[dict] = []
        self.dropped: list[str] = []
        self.surfacings = 0
        self.hyperparameters: dict = {}
        self.failures = 0                  # messages the core could not digest
        self.dive_start_s: float | None = None
        self._frame = None
        self.identity = AutopilotIdentity(wanted_system=config.target_system)
        self._identity_recorded = 0        # the identity revision last written (0: nothing learnt yet)
        self._onboard: dict[int, np.ndarray] = {}     # cycle index -> the vehicle's own current forecast
        self._dive_names: dict[int, int | str] = {}   # cycle index -> the vehicle's own name for the dive
        self._fleet = FleetIntake()                  # other vehicles' dives (agentcore.fleet)

    # ----------------------------------------------------------------- the entry point
    def handle(self, event, t_ns: int) -> list:
        """Take one input (`agent.agentcore.inputs`) at the driver's time `t_ns`; the actions
        to carry out, in order. `CoreError` for an input the phase has no row for."""
        found = self._rows.get(type(event))    # TABLE's rows of the phase: every packet comes this way
        if found is None:
            raise CoreError(TABLE.machine, type(event), self.phase)
        row, action = found
        if not row.targets:
            return action(self, event, t_ns)
        out = TABLE.run(self, row, event, t_ns)    # a change of phase: entered and checked by the table
        self._rows = ROWS[self.phase]
        return out

    # ----------------------------------------------------------------- public state
    @property
    def target_system(self) -> int | None:
        """The autopilot's system id: the one given, else the latched one."""
        return self.identity.target_system

    def identity_settled(self, t_ns: int) -> bool:
        """Whether the autopilot's identity is complete enough to decide on (which recording to
        resume): latched, the simulator probe answered or given its time, AUTOPILOT_VERSION heard
        or waited for (`agent.agentcore.queries`)."""
        return self._queries.settled(t_ns / 1e9, self.identity)

    def accept_radius(self):
        """The acceptance radius plans use (`AcceptRadius`: the autopilot's, else the configured)."""
        return self._queries.accept_radius(self.config.accept_radius_m)

    @property
    def frame(self):
        """The local ENU frame every east/north is relative to (the detector's, or one given)."""
        return self.detector.frame if self.detector.frame is not None else self._frame

    @property
    def intended(self) -> list | None:
        return self.scheduler.intended if self.scheduler is not None else self._intended

    @property
    def intent_version(self) -> int:
        return self.scheduler.intent_version if self.scheduler is not None else 0

    @property
    def dropped_packets(self) -> int:
        return self._seq.dropped

    @property
    def unix_offset_s(self) -> float | None:
        """Unix time minus the agent's (boot) time, from the autopilot's SYSTEM_TIME; None until known."""
        offset = self._clock.offset_ns
        return None if offset is None else offset / 1e9

    def publish_ns(self, msg) -> int | None:
        """The autopilot's Unix time of `msg` (from SYSTEM_TIME), for recording a packet the core
        did not handle."""
        boot_ms = getattr(msg, "time_boot_ms", None)
        return None if boot_ms is None else self._clock.unix_ns(boot_ms)

    def speed_mps(self) -> float:
        """Through-water speed for steering: the user's, else the nominal one times the learned scale."""
        if self.config.speed_mps:
            return float(self.config.speed_mps)
        return float(self.detector.config.cruise_speed_mps) * float(self.hyperparameters.get("speed_scale", 1.0))

    def origin_lat_deg(self) -> float | None:
        """The frame origin's latitude (EKF origin, else the first good fix), None before one."""
        frame = self.frame
        return None if frame is None else float(frame.lat0_deg)

    def forecast_skill(self) -> SkillReport:
        """How well each cycle's drift was forecast before its fix: driftnav, persistence and the
        vehicle's own estimate where known (`agent.recording.skill`)."""
        c = self.cycles
        forecasts = dive_forecasts(
            [self._dive_names.get(r["index"], r["index"]) for r in c], [r["duration_s"] for r in c],
            [(r["drift_east_m"], r["drift_north_m"]) for r in c],
            [None if k == 0 else (r["predicted_drift_east_m"], r["predicted_drift_north_m"]) for k, r in enumerate(c)],
            [self._onboard.get(r["index"]) for r in c])
        return forecast_skill(forecasts)

    def summary(self, *, partial: bool = False) -> dict:
        return presenter.summary(self.cycles, self.hyperparameters, uploads=self.uploads, dropped=self.dropped,
                                 partial=partial, forecast=self.forecast_skill().to_dict() if self.cycles else None,
                                 fleet=self._fleet.dives)

    # ----------------------------------------------------------------- inputs (TABLE's actions)
    def _on_telemetry(self, ev: Telemetry, t_ns: int) -> list:
        msg, raw = ev
        out: list = []
        publish_ns = None           # the autopilot's time of the message: it stamps records only
        if self.recording:
            publish_ns = self.publish_ns(msg)
            out.append(RecordRaw("in", raw if type(raw) is bytes else bytes(raw), publish_ns))
        try:
            if not self._seq.drop(msg, raw):
                self._message(ev, t_ns / 1e9, publish_ns, out)
        except Exception as exc:  # one message the core cannot digest must never stop it
            self.failures += 1
            if self.failures & (self.failures - 1) == 0:   # 1st, 2nd, 4th ...: visible, never a flood
                out.append(Log(logging.ERROR, f"could not handle {msg.get_type()} from {msg.get_srcSystem()}/"
                                              f"{msg.get_srcComponent()}: {exc!r} ({self.failures} such messages "
                                              f"so far); carrying on"))
        return out

    def _on_autopilot_seen(self, ev: AutopilotSeen | Telemetry, t_ns: int) -> list:
        """What the message tells of the autopilot's identity; a log line when it latches."""
        ident = self.identity
        was_known = ident.known
        if not ident.observe(ev.msg) or was_known:
            return []
        kind = mavlink.enums["MAV_TYPE"].get(ident.vehicle_type)
        return [Log(logging.INFO, f"autopilot is system {ident.system_id} "
                                  f"({kind.name if kind is not None else ident.vehicle_type}); companion speaks as "
                                  f"{ident.system_id}/{COMPANION_COMPONENT}")]

    def _on_tick(self, ev: Tick, t_ns: int) -> list:
        now = t_ns / 1e9
        out = [Send(m) for m in self._queries.due(now, self.identity)] + self._fleet.flush(self)
        heard = None if ev.heard_until_ns is None else ev.heard_until_ns / 1e9
        return out + self._schedule(sched.Tick(heard), now)

    def _on_logged_surfacing(self, ev: LoggedSurfacing, t_ns: int) -> list:
        if ev.onboard_current_en_mps is not None:
            self._onboard[len(self.cycles)] = np.asarray(ev.onboard_current_en_mps, float)
        if ev.dive is not None:
            self._dive_names[len(self.cycles)] = ev.dive
        return self._on_surfaced(ev.surfaced, t_ns / 1e9)

    def _on_measurements(self, ev: RecordedMeasurements, t_ns: int) -> list:
        return [Submit(MeasureJob(np.asarray(ev.time_s, float), np.asarray(ev.points_en_m, float),
                                  np.asarray(ev.currents_en_mps, float), float(ev.std_mps), self.origin_lat_deg()))]

    def _on_fleet_dive(self, ev: FleetDiveReceived, t_ns: int) -> list:
        return self._fleet.take(ev.dive, self)

    def _on_frame(self, ev: FrameGiven, t_ns: int) -> list:
        if self.frame is not None:
            raise ValueError(f"AgentCore: FrameGiven, but the frame is already {self.frame}")
        self._frame = ev.frame
        return [AddMetadata(*presenter.origin(ev.frame))]

    def _on_recorded_plan(self, ev: RecordedPlan, t_ns: int) -> list:
        if ev.intended is not None and self._intended is None:
            self._intended = ev.intended
        if ev.intent_uploaded:
            self._upload_intent = False
        self.uploads.extend(ev.uploads)
        return []

    def _on_go_live(self, ev: GoLive, t_ns: int) -> list:
        """Steer unless passive; forget sequence counts and the last report's time (the rebuild's)."""
        self.steering = not self.config.passive
        self._seq.reset()
        self._gcs.reset()
        return []

    def _on_end_of_log(self, ev: EndOfLog, t_ns: int) -> list:
        out: list = []
        for detected in self.detector.finish():
            out += self._detector_event(detected, t_ns / 1e9)
        return out

    def _on_estimation_done(self, ev: EstimationDone, t_ns: int) -> list:
        result, now = ev.result, t_ns / 1e9
        if isinstance(result, UpdateResult):
            return self._fleet.on_update(result, self.frame) if result.fleet else \
                self._on_update(result, now, ev.elapsed_ms)
        if isinstance(result, LearnResult):
            return self._on_learned(result, ev.elapsed_ms)
        if isinstance(result, MeasureResult):
            return self._on_measured(result)
        if isinstance(result, ReplanResult):
            if result.error:
                return [Log(logging.ERROR, f"compensation of the adopted plan failed: {result.error}")]
            return [] if result.plan is None else \
                self._schedule(sched.PlanReady(result.plan, result.time_s, result.version), now)
        raise TypeError(f"AgentCore: EstimationDone of an unknown result {type(result).__name__}")

    # ----------------------------------------------------------------- telemetry
    def _message(self, ev: Telemetry, now: float, publish_ns: int | None, out: list) -> None:
        """One message past the sequence filter: its actions appended to `out`."""
        ident, msg = self.identity, ev.msg
        out += self._on_autopilot_seen(ev, 0)
        target = self.target_system
        if target is None or msg.get_srcSystem() != target or msg.get_srcComponent() == COMPANION_COMPONENT:
            return  # only our autopilot steers the agent; never our own echoes
        kind = msg.get_type()
        if ident.revision != self._identity_recorded:
            self._identity_recorded = ident.revision
            out.append(AddMetadata(*presenter.autopilot(ident)))
        if self.scheduler is None and self.steering and kind == "HEARTBEAT":
            self._start_mission(msg.get_srcComponent())
        if self.scheduler is not None:
            out += self._schedule(sched.Heard(msg), now)
        if kind == "MISSION_CURRENT":
            self.mission_current = int(msg.seq)
        elif self.recording and kind == "GPS_RAW_INT":
            self._telemetry.gps_fix(msg, publish_ns, out)
        elif self.recording and kind == "GLOBAL_POSITION_INT":
            self._telemetry.dr_position(msg, publish_ns, out)
        if self._queries.heard(msg, ident):
            out.append(Log(logging.INFO, self.accept_radius().describe(self.config.accept_radius_m)))
        try:
            events = self.detector.handle(msg)
        except Exception as exc:  # a detector bug must not stop the agent
            out.append(Log(logging.ERROR, f"surfacing detector failed on {kind}: {exc!r}"))
            events = []
        for ev in events:
            out += self._detector_event(ev, now)
        if kind == "SYSTEM_TIME":   # after the detector: a reboot it saw in this message resets the clock first
            out += system_time(self._clock, msg)

    def _start_mission(self, component: int) -> None:
        target = self.target_system
        client = MissionClient(target, component, own_system=target, own_component=COMPANION_COMPONENT)
        self.scheduler = sched.MissionScheduler(client, PlanWatch(target, target, COMPANION_COMPONENT),
                                                intended=self._intended, upload_intent=self._upload_intent,
                                                upload_retries=self.config.upload_retries,
                                                upload_retry_s=self.config.upload_retry_s)

    def _detector_event(self, ev, now: float) -> list:
        out: list = [Log(LOG_LEVELS[ev.level], ev.describe())]
        if isinstance(ev, DiveStarted):
            self.dive_start_s = ev.time_s
        elif isinstance(ev, Surfaced):
            self.dive_start_s = None
            out += self._on_surfaced(ev, now)
        elif isinstance(ev, CycleDropped):
            self.dive_start_s = None
            self.dropped.append(ev.describe())
            out.append(SummaryChanged())
        elif isinstance(ev, OriginSet):
            out.append(AddMetadata(*presenter.origin(self.frame)))
        elif isinstance(ev, Rebooted):
            self._queries.rebooted()
            self._clock.reset()       # the new boot's SYSTEM_TIME gives the new offset
            self.dive_start_s = None
        return out

    # ----------------------------------------------------------------- estimation
    def _plan_request(self) -> PlanRequest | None:
        intended = self.intended
        if not self.steering or not intended or self.frame is None:
            return None
        radius = self.accept_radius()
        return PlanRequest(intended, self.mission_current, self.frame, self.speed_mps(), radius.radius_m,
                           self.intent_version, self.config.max_shift_legs, radius.item_overrides)

    def _on_surfaced(self, ev: Surfaced, now: float) -> list:
        index = self.surfacings
        self.surfacings += 1
        self._last_surfaced = ev
        out = self._schedule(sched.Surfaced(), now)   # verify the vehicle's plan before steering it
        plan = self._plan_request()
        told = self.accept_radius().describe(self.config.accept_radius_m)
        if plan is not None and told != self._radius_told:
            self._radius_told = told
            out.append(Log(logging.INFO, f"planning with the {told}"))
        out.append(Submit(UpdateJob(index, ev, plan, self.origin_lat_deg())))
        out.append(Submit(LearnJob(index + 1)))
        return out

    def _on_learned(self, res: LearnResult, elapsed_ms: float | None) -> list:
        if res.error:
            return [Log(logging.ERROR, f"re-learning the hyperparameters failed: {res.error}; keeping the "
                                       f"previous ones")]
        if not res.hyperparameters:
            return []
        self.hyperparameters = dict(res.hyperparameters)
        text = ", ".join(f"{k}={v:.4g}" for k, v in res.hyperparameters.items())
        return [Log(logging.INFO, f"hyperparameters re-learned: {text}"),
                Record(*presenter.timing("learn", len(self.cycles), elapsed_ms))]

    def _on_update(self, up: UpdateResult, now: float, elapsed_ms: float | None) -> list:
        if up.result is None:
            self.dropped.append(up.error)
            return [Log(logging.WARNING, f"estimator refused cycle {up.index}: {up.error}; keeping the last good "
                                         f"estimate"), SummaryChanged()]
        self.hyperparameters = dict(up.hyperparameters)
        index, cycle = len(self.cycles), up.surfaced.cycle
        shown = presenter.cycle(index, up, self.frame, self.unix_offset_s, elapsed_ms)
        self.cycles.append(shown.row)
        out: list = [Log(logging.INFO, shown.text), *[Record(*e) for e in shown.entries], SummaryChanged()]
        out += [Send(m) for m in self._gcs.messages(now, cycle.surface_time_s, up.current_mean, up.current_cov,
                                                    up.plan)]
        if up.plan_error:
            out.append(Log(logging.ERROR, f"compensation after cycle {index} failed: {up.plan_error}; no "
                                          f"upload this time"))
        if up.plan is not None:
            out += [Log(logging.WARNING, f"waypoint #{seq}: {a.limit}") for seq, a in zip(up.plan.moved_seqs,
                                                                                         up.plan.aims) if a.limit]
            out += self._schedule(sched.PlanReady(up.plan, cycle.surface_time_s, up.plan_version), now)
        return out

    def _on_measured(self, res: MeasureResult) -> list:
        if res.error:
            return [Log(logging.WARNING, f"current measurements refused: {res.error}")]
        self.hyperparameters = dict(res.hyperparameters)
        out: list = [Log(logging.INFO, f"{res.count} current measurements added to the estimate")]
        if self.frame is not None:
            out.append(Record(*presenter.field(self.frame, res.grid_en_m, res.grid_mean, res.grid_cov)))
        return out + [SummaryChanged()]

    # ----------------------------------------------------------------- mission
    def _schedule(self, event, now: float) -> list:
        """Feed the scheduler (it drives the mission client) and carry out what it says."""
        if self.scheduler is None:
            return []
        out: list = []
        for cmd in self.scheduler.handle(event, now):
            kind = type(cmd)
            if kind is sched.Transmit:
                out.append(Send(cmd.msg))
            elif kind is sched.Note:
                out.append(Log(cmd.level, cmd.text))
            elif kind is sched.UploadOutcome:
                rec, entries = presenter.upload(self.frame, cmd, [(it.lat_deg, it.lon_deg)
                                                                  for it in waypoints(self.intended or [])])
                self.uploads.append(rec)
                out += [Record(*e) for e in entries] + [SummaryChanged()]
            elif kind is sched.IntentChanged:
                out += [Rotate("mission")] + self._replan()
        return out

    def _replan(self) -> list:
        """After adopting a new plan at the surface: compensate it from the last surfacing fix."""
        ev = self._last_surfaced
        request = self._plan_request()
        if ev is None or request is None or self.detector.state.name == "DIVING" or not self.cycles:
            return []
        return [Submit(ReplanJob(request, ev.cycle.fix_en_m, ev.cycle.surface_time_s))]


# (phase, input type) -> the phase that follows and the action. Telemetry, time and the fleet's
# dives come from a log and live alike; a frame, a recorded plan and the end of the log only
# from a log, which a rebuilt core leaves by going live; results come until the very end.
_FED = (Phase.FROM_LOG, Phase.LIVE)
TABLE = Table("agent core", (
    *(Transition(phase, kind, (), action) for phase in _FED for kind, action in (
        (Telemetry, "_on_telemetry"), (AutopilotSeen, "_on_autopilot_seen"), (Tick, "_on_tick"),
        (LoggedSurfacing, "_on_logged_surfacing"), (RecordedMeasurements, "_on_measurements"),
        (FleetDiveReceived, "_on_fleet_dive"))),
    Transition(ANY, EstimationDone, (), "_on_estimation_done"),
    Transition(Phase.FROM_LOG, FrameGiven, (), "_on_frame"),
    Transition(Phase.FROM_LOG, RecordedPlan, (), "_on_recorded_plan"),
    Transition(Phase.FROM_LOG, GoLive, (Phase.LIVE,), "_on_go_live"),
    Transition(Phase.FROM_LOG, EndOfLog, (Phase.ENDED,), "_on_end_of_log"),
), state_attr="phase", error=CoreError)
# TABLE looked up once: phase -> input type -> (row, action)
ROWS = {phase: {row.event: (TABLE.row(phase, row.event), getattr(AgentCore, TABLE.row(phase, row.event).action))
                for row in TABLE.rows if TABLE.row(phase, row.event)} for phase in Phase}
