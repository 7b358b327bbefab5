"""AgentCore: the whole agent as a pure function of what it hears (sans-IO, like h11).

Theory of operation
-------------------
Every decision a test must pin down lives here or in the parts it composes; the drivers
(`agent.shell.runtime` live, `agent.shell.resume`, `agent.shell.replay`) only move bytes and
run the actions this returns (`agent.agentcore.actions`). Three entry points, each taking
the driver's time `t_ns` as an argument (the core reads no clock):

    handle(msg, raw, t_ns)   a received, decoded MAVLink message and its packet
    poll(t_ns)               timers (mission deadlines and retries, asking for the EKF origin)
    on_result(result, t_ns)  the outcome of a `Submit`ted estimation job

The road of one message: it is recorded raw (unless the driver keeps no recording, see
`recording`); dropped if it is a duplicate or arrived late (`SequenceFilter`); the first
autopilot HEARTBEAT latches the target in the core's `AutopilotIdentity` (from the given
system, if one was given); anything not from it is ignored. From the target it feeds the
mission scheduler (signs of a foreign plan change), the mission client (transfer replies),
telemetry records (one handler per message type), the answers to the core's own requests
(`agent.agentcore.queries`), and the surfacing detector. A `Surfaced` event submits an
`UpdateJob` (GP-EM update, field and the compensated plan) and a `LearnJob`; their results
become cycle, estimate, field and track records and the ground station's report
(`agent.agentcore.gcs`), and the compensated plan goes to the `MissionScheduler`, whose
commands the core carries out on the `MissionClient` (whose replies are `Send` actions).

One owner per fact: the core owns the autopilot's identity (drivers read `identity` and
`target_system`; a driver holding packets back hands them to `observe_autopilot`) and its
clock offset (the `BootClock` from SYSTEM_TIME, handed to the detector, which only reads it).

The core steers (creates a mission client at the autopilot's HEARTBEAT) only when built with
`steering=True` (the default unless the config is passive). Resume rebuilds a core with
steering off from recordings, then calls `go_live()`.
"""

from __future__ import annotations

import logging
import math
from typing import ClassVar

import numpy as np

from agent.agentcore.actions import AddMetadata, Log, Record, RecordRaw, Rotate, Send, Submit, SummaryChanged
from agent.agentcore.fleet import FleetIntake
from agent.agentcore.gcs import GroundStationReport
from agent.agentcore.jobs import (LearnJob, LearnResult, MeasureJob, MeasureResult, PlanRequest, ReplanJob,
                                  ReplanResult, UpdateJob, UpdateResult)
from agent.agentcore.queries import AutopilotQueries
from agent.agentcore.telemetry import SequenceFilter, TelemetryRecords, system_time
from agent.core.clock import BootClock
from agent.core.config import AgentConfig
from agent.core.identity import AutopilotIdentity
from agent.core.mavlink import COMPANION_COMPONENT, mavlink
from agent.core.plans import waypoints
from agent.detection import (CycleDropped, DetectorConfig, DiveStarted, OriginSet,
                             Rebooted, Surfaced, SurfacingDetector)
from agent.navigation import scheduler as sched
from agent.navigation.mission import MissionClient
from agent.navigation.plan_watch import PlanWatch
from agent.recording import channels, foxglove
from agent.recording.skill import SkillReport, dive_forecasts, forecast_skill

AUTOPILOT_METADATA_NAME = "driftnav.autopilot"
LOG_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING}


class AgentCore:
    """Messages and results in, actions out (see the module docstring)."""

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
        self.steering = (not config.passive) if steering is None else bool(steering)
        self.mission: MissionClient | None = None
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

    def _unix_ns(self, msg) -> int | None:
        boot_ms = getattr(msg, "time_boot_ms", None)
        return None if boot_ms is None else self._clock.unix_ns(boot_ms)

    @property
    def unix_offset_s(self) -> float | None:
        """Unix time minus the agent's (boot) time, from the autopilot's SYSTEM_TIME; None until known."""
        offset = self._clock.offset_ns
        return None if offset is None else offset / 1e9

    def publish_ns(self, msg) -> int | None:
        """The autopilot's Unix time of `msg` (from SYSTEM_TIME), for recording a packet the core
        did not handle."""
        return self._unix_ns(msg)

    def speed_mps(self) -> float:
        """Through-water speed for steering: the user's, else the nominal one times the learned scale."""
        if self.config.speed_mps:
            return float(self.config.speed_mps)
        return float(self.detector.config.cruise_speed_mps) * float(self.hyperparameters.get("speed_scale", 1.0))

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
        return channels.summary(self.cycles, self.hyperparameters, uploads=self.uploads, dropped=self.dropped,
                                partial=partial, forecast=self.forecast_skill().to_dict() if self.cycles else None,
                                fleet=self._fleet.dives)

    # ----------------------------------------------------------------- resume
    def adopt_recorded(self, *, intended: list | None, intent_uploaded: bool, uploads: list[dict]) -> None:
        """What recordings of an earlier run say about the plan: its intent (unless a mission file
        gave one), whether that intent already went up, and the uploads made."""
        if intended is not None and self._intended is None:
            self._intended = intended
        if intent_uploaded:
            self._upload_intent = False
        self.uploads.extend(uploads)

    def go_live(self) -> None:
        """After a rebuild: steer unless passive, and forget sequence counts (they moved on
        meanwhile) and the last ground-station report's time (taken on the rebuild's clock)."""
        self.steering = not self.config.passive
        self._seq.reset()
        self._gcs.reset()

    def observe_autopilot(self, msg) -> list:
        """What `msg` tells of the autopilot's identity (the core's: `handle` calls this too, and a
        driver holding packets back hands them here meanwhile); a log line when it latches."""
        ident = self.identity
        was_known = ident.known
        if not ident.observe(msg) or was_known:
            return []
        kind = mavlink.enums["MAV_TYPE"].get(ident.vehicle_type)
        return [Log(logging.INFO, f"autopilot is system {ident.system_id} "
                                  f"({kind.name if kind is not None else ident.vehicle_type}); companion speaks as "
                                  f"{ident.system_id}/{COMPANION_COMPONENT}")]

    # ----------------------------------------------------------------- entry points
    def handle(self, msg, raw: bytes, t_ns: int) -> list:
        out: list = []
        publish_ns = None           # the autopilot's time of the message: it stamps records only
        if self.recording:
            publish_ns = self._unix_ns(msg)
            out.append(RecordRaw("in", raw if type(raw) is bytes else bytes(raw), publish_ns))
        try:
            if not self._seq.drop(msg, raw):
                self._handle(msg, t_ns / 1e9, publish_ns, out)
        except Exception as exc:  # one message the core cannot digest must never stop it
            self.failures += 1
            if self.failures & (self.failures - 1) == 0:   # 1st, 2nd, 4th ...: visible, never a flood
                out.append(Log(logging.ERROR, f"could not handle {msg.get_type()} from {msg.get_srcSystem()}/"
                                              f"{msg.get_srcComponent()}: {exc!r} ({self.failures} such messages "
                                              f"so far); carrying on"))
        return out

    def set_frame(self, frame) -> list:
        """The local frame for input that does not come through the detector (a glider log)."""
        if self.frame is not None:
            raise ValueError(f"AgentCore.set_frame: the frame is already {self.frame}")
        self._frame = frame
        return [AddMetadata(channels.ORIGIN_METADATA_NAME, channels.origin_metadata(frame))]

    def handle_surfacing(self, ev: Surfaced, t_ns: int, onboard_current_en_mps=None, dive: int | str | None = None) -> list:
        """A surfacing that did not come through the detector (a glider log's dive, a test):
        the same estimation and steering as a detected one. `onboard_current_en_mps`: the
        vehicle's own current estimate in force during the dive, and `dive` the vehicle's own
        name for it (a glider's dive number), for the forecast skill."""
        if onboard_current_en_mps is not None:
            self._onboard[len(self.cycles)] = np.asarray(onboard_current_en_mps, float)
        if dive is not None:
            self._dive_names[len(self.cycles)] = dive
        return self._on_surfaced(ev, t_ns / 1e9)

    def handle_measurements(self, time_s, points_en_m, currents_en_mps, std_mps: float, t_ns: int) -> list:
        """Direct, time-stamped current measurements (e.g. a glider archive's depth-averaged
        currents): into the estimate, no drift integral."""
        return [Submit(MeasureJob(np.asarray(time_s, float), np.asarray(points_en_m, float),
                                  np.asarray(currents_en_mps, float), float(std_mps), self.origin_lat_deg()))]

    def handle_fleet_dive(self, dive, t_ns: int) -> list:
        """Another vehicle's dive (a FleetDive) into the estimate, never a cycle (agentcore.fleet)."""
        return self._fleet.take(dive, self)

    def origin_lat_deg(self) -> float | None:
        """The frame origin's latitude (EKF origin, else the first good fix), None before one."""
        frame = self.frame
        return None if frame is None else float(frame.lat0_deg)

    def finish(self, t_ns: int) -> list:
        """The log ended (replay): decide a surfacing still being confirmed with the fixes it has."""
        out: list = []
        for ev in self.detector.finish():
            out += self._detector_event(ev, t_ns / 1e9)
        return out

    def poll(self, t_ns: int, heard_until_ns: int | None = None) -> list:
        """Timers at `t_ns`. `heard_until_ns` (same clock): everything that arrived before it has
        been handled; mission deadlines pass by it (see `MissionClient.poll`)."""
        now = t_ns / 1e9
        out = self._requests(now) + self._fleet.flush(self)
        if self.mission is None:
            return out
        heard = None if heard_until_ns is None else heard_until_ns / 1e9
        out += [Send(m) for m in self.mission.poll(now, heard)]
        out += self._mission_events(now)
        out += self._schedule(sched.Tick(), now)
        return out

    def on_result(self, result, t_ns: int, elapsed_ms: float | None = None) -> list:
        now = t_ns / 1e9
        if isinstance(result, UpdateResult):
            return self._fleet.on_update(result, self.frame) if result.fleet else \
                self._on_update(result, now, elapsed_ms)
        if isinstance(result, LearnResult):
            return self._on_learned(result, elapsed_ms)
        if isinstance(result, MeasureResult):
            return self._on_measured(result)
        if isinstance(result, ReplanResult):
            if result.error:
                return [Log(logging.ERROR, f"compensation of the adopted plan failed: {result.error}")]
            if result.plan is not None:
                return self._schedule(sched.PlanReady(result.plan, result.time_s, result.version), now)
            return []
        raise TypeError(f"AgentCore.on_result: unknown result {type(result).__name__}")

    def _requests(self, now: float) -> list:
        """What the latched autopilot is asked for until it answers (`agent.agentcore.queries`)."""
        return [Send(m) for m in self._queries.due(now, self.identity)]

    # ----------------------------------------------------------------- input
    def _handle(self, msg, now: float, publish_ns: int | None, out: list) -> None:
        """One message past the sequence filter: its actions appended to `out`."""
        ident = self.identity
        out += self.observe_autopilot(msg)
        target = self.target_system
        if target is None or msg.get_srcSystem() != target or msg.get_srcComponent() == COMPANION_COMPONENT:
            return  # only our autopilot steers the agent; never our own echoes
        kind = msg.get_type()
        if ident.revision != self._identity_recorded:
            self._identity_recorded = ident.revision
            out.append(AddMetadata(AUTOPILOT_METADATA_NAME, ident.to_metadata()))
        if self.mission is None and self.steering and kind == "HEARTBEAT":
            self._start_mission(msg.get_srcComponent())
        if self.mission is not None:
            out += self._schedule(sched.Heard(msg), now)
            out += [Send(m) for m in self.mission.handle(msg, now)]
            out += self._mission_events(now)
        telemetry = self._TELEMETRY.get(kind)
        if telemetry is not None:
            telemetry(self, msg, publish_ns, out)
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
        self.mission = MissionClient(self.target_system, component, own_system=self.target_system,
                                     own_component=COMPANION_COMPONENT)
        watch = PlanWatch(self.target_system, self.target_system, COMPANION_COMPONENT)
        self.scheduler = sched.MissionScheduler(watch, intended=self._intended, upload_intent=self._upload_intent,
                                                upload_retries=self.config.upload_retries,
                                                upload_retry_s=self.config.upload_retry_s)

    # what the core itself reads of the telemetry, by message type: the mission's progress, and
    # the fixes and positions recorded as LocationFix
    def _mission_current_in(self, msg, publish_ns: int | None, out: list) -> None:
        self.mission_current = int(msg.seq)

    def _gps_in(self, msg, publish_ns: int | None, out: list) -> None:
        if self.recording:
            self._telemetry.gps_fix(msg, publish_ns, out)

    def _dr_in(self, msg, publish_ns: int | None, out: list) -> None:
        if self.recording:
            self._telemetry.dr_position(msg, publish_ns, out)

    _TELEMETRY: ClassVar[dict] = {
        "MISSION_CURRENT": _mission_current_in, "GPS_RAW_INT": _gps_in, "GLOBAL_POSITION_INT": _dr_in,
    }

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
            out.append(AddMetadata(channels.ORIGIN_METADATA_NAME, channels.origin_metadata(self.frame)))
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

    def _timing(self, job: str, index: int, elapsed_ms: float | None, **extra) -> Record:
        obj = {"job": job, "index": index, "elapsed_ms": float(elapsed_ms) if elapsed_ms is not None else None}
        return Record(channels.TOPIC_TIMING, channels.TIMING_SCHEMA_NAME, obj | extra)

    def _on_learned(self, res: LearnResult, elapsed_ms: float | None) -> list:
        if res.error:
            return [Log(logging.ERROR, f"re-learning the hyperparameters failed: {res.error}; keeping the "
                                       f"previous ones")]
        if not res.hyperparameters:
            return []
        self.hyperparameters = dict(res.hyperparameters)
        text = ", ".join(f"{k}={v:.4g}" for k, v in res.hyperparameters.items())
        return [Log(logging.INFO, f"hyperparameters re-learned: {text}"),
                self._timing("learn", len(self.cycles), elapsed_ms)]

    def _on_update(self, up: UpdateResult, now: float, elapsed_ms: float | None) -> list:
        if up.result is None:
            self.dropped.append(up.error)
            return [Log(logging.WARNING, f"estimator refused cycle {up.index}: {up.error}; keeping the last good "
                                         f"estimate"), SummaryChanged()]
        self.hyperparameters = dict(up.hyperparameters)
        frame = self.frame
        cycle = up.surfaced.cycle
        rec = channels.cycle_record(len(self.cycles), up.surfaced, up.result, up.hyperparameters,
                                    self.unix_offset_s)
        spent = elapsed_ms if elapsed_ms is not None else up.result.update_ms
        # the track (~100 kB a dive) goes to the recording only: kept here it would grow memory per dive
        self.cycles.append({k: v for k, v in rec.items() if k != "track"} | {"update_ms": round(float(spent), 3)})
        std = np.sqrt(np.maximum(np.diag(up.current_cov), 0.0))
        pred_err = math.hypot(*(up.result.predicted_drift_en_m - cycle.drift_en_m))
        weights = rec["weights"]
        models = ("; models " + ", ".join(f"{m} {w:.2f}" for m, w in weights.items())) if weights else ""
        out: list = [Log(logging.INFO, f"estimate updated (cycle {rec['index']}): current at vehicle E "
                                       f"{up.current_mean[0]:+.3f} N {up.current_mean[1]:+.3f} m/s (± {std[0]:.3f}, "
                                       f"{std[1]:.3f}); drift {math.hypot(*cycle.drift_en_m):.0f} m, forecast off by "
                                       f"{pred_err:.0f} m (± {rec['predicted_drift_std_m']:.0f}); EM "
                                       f"{up.result.em_iterations} it{models}")]
        out.append(self._timing("update", rec["index"], elapsed_ms, update_ms=float(up.result.update_ms)))
        if frame is not None:
            out += [
                Record(channels.TOPIC_CYCLE, "driftnav.Cycle", rec),
                Record(channels.TOPIC_ESTIMATE, "driftnav.Estimate",
                       channels.estimate_record(rec["index"], frame, cycle, up.current_mean, std)),
                Record(channels.TOPIC_FIELD, foxglove.GEOJSON, foxglove.geojson(
                    channels.field_geojson(frame, up.grid_en_m, up.grid_mean, up.grid_cov))),
                Record(channels.TOPIC_TRACKS, foxglove.GEOJSON, foxglove.geojson(
                    channels.tracks_geojson(frame, cycle, up.result))),
            ]
        out.append(SummaryChanged())
        out += [Send(m) for m in self._gcs.messages(now, cycle.surface_time_s, up.current_mean, up.current_cov,
                                                    up.plan)]
        if up.plan_error:
            out.append(Log(logging.ERROR, f"compensation after cycle {rec['index']} failed: {up.plan_error}; no "
                                          f"upload this time"))
        if up.plan is not None:
            out += [Log(logging.WARNING, f"waypoint #{seq}: {a.limit}") for seq, a in zip(up.plan.moved_seqs,
                                                                                         up.plan.aims) if a.limit]
        if up.plan is not None and self.scheduler is not None:
            out += self._schedule(sched.PlanReady(up.plan, cycle.surface_time_s, up.plan_version), now)
        return out

    def _on_measured(self, res: MeasureResult) -> list:
        if res.error:
            return [Log(logging.WARNING, f"current measurements refused: {res.error}")]
        self.hyperparameters = dict(res.hyperparameters)
        out: list = [Log(logging.INFO, f"{res.count} current measurements added to the estimate")]
        if self.frame is not None:
            out.append(Record(channels.TOPIC_FIELD, foxglove.GEOJSON, foxglove.geojson(
                channels.field_geojson(self.frame, res.grid_en_m, res.grid_mean, res.grid_cov))))
        return out + [SummaryChanged()]

    # ----------------------------------------------------------------- mission
    def _mission_events(self, now: float) -> list:
        out: list = []
        for ev in self.mission.take_events():
            out += self._schedule(ev, now)
        return out

    def _schedule(self, event, now: float) -> list:
        """Feed the scheduler and carry out its commands (transfers through the mission client)."""
        if self.scheduler is None:
            return []
        out: list = []
        m = self.mission
        for cmd in self.scheduler.handle(event, now):
            if isinstance(cmd, sched.StartUpload):
                out += [Send(x) for x in m.start_upload(cmd.items, now)]
            elif isinstance(cmd, sched.StartDownload):
                out += [Send(x) for x in m.start_download(now)]
            elif isinstance(cmd, sched.StartSetCurrent):
                out += [Send(x) for x in m.start_set_current(cmd.seq, now)]
            elif isinstance(cmd, sched.CancelTransfer):
                out += [Send(x) for x in m.cancel(now)]
            elif isinstance(cmd, sched.Note):
                out.append(Log(cmd.level, cmd.text))
            elif isinstance(cmd, sched.UploadOutcome):
                out += self._upload_record(cmd)
            elif isinstance(cmd, sched.IntentChanged):
                out += [Rotate("mission")] + self._replan()
        out += self._mission_events(now)
        return out

    def _replan(self) -> list:
        """After adopting a new plan at the surface: compensate it from the last surfacing fix."""
        ev = self._last_surfaced
        request = self._plan_request()
        if ev is None or request is None or self.detector.state.name == "DIVING" or not self.cycles:
            return []
        return [Submit(ReplanJob(request, ev.cycle.fix_en_m, ev.cycle.surface_time_s))]

    def _upload_record(self, o: sched.UploadOutcome) -> list:
        rec = channels.upload_record(self.frame, o.plan, float(o.time_s), o.ok, o.reason, int(o.attempt),
                                     bool(o.gave_up))
        self.uploads.append(rec)
        aims = rec["aims"]
        intended = [(it.lat_deg, it.lon_deg) for it in waypoints(self.intended or [])]
        return [Record(channels.TOPIC_UPLOAD, "driftnav.Upload", rec),
                Record(channels.TOPIC_INTENDED, foxglove.GEOJSON, foxglove.geojson(
                    channels.intended_waypoints_geojson(intended))),
                Record(channels.TOPIC_COMPENSATED, foxglove.GEOJSON, foxglove.geojson(
                    channels.compensated_waypoints_geojson([(a["target_lat"], a["target_lon"]) for a in aims],
                                                           [(a["aim_lat"], a["aim_lon"]) for a in aims]))),
                SummaryChanged()]
