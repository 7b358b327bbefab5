"""The agent: wires the pure core to the link, the recorder and an estimation worker.

    link --msg--> Agent.on_message --> SurfacingDetector --Surfaced--> worker: GP-EM + compensation
      ^                 |                                                     |
      |                 +--every packet--> Recorder <--cycle, estimate, field--+
      +--MISSION_ITEM_INT-- MissionClient <--compensated plan-----------------+

`Agent` is the same object live and in replay: live it gets messages from a `Link`, sends
through it, and runs estimation in one worker thread (`ThreadSubmit`) so the event loop never
stalls; replay feeds it logged packets, sends nothing and runs estimation inline. The worker
takes jobs strictly in order (update, then re-learning), so both give identical estimates.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import json
import logging
import math
import os
import signal
import time
import tomllib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from agent.recording import channels

from agent.recording import foxglove
from agent.estimation.estimator import CurrentEstimator
from agent.shell.link import COMPANION_COMPONENT, Link, is_autopilot_heartbeat, load_signing_key, mavlink
from agent.navigation.mission import (ChangeSign, CurrentSet, DownloadComplete, MissionClient, OperationFailed, PlanWatch,
                      UploadComplete)
from agent.core.plans import load_mission, waypoints
from agent.recording.recorder import Recorder, RecorderLogHandler
from agent.shell.resume import Resumer
from agent.navigation.steering import plan_after_surfacing
from agent.detection.surfacing import CycleDropped, DetectorConfig, OriginSet, Rebooted, Surfaced, SurfacingDetector

log = logging.getLogger("driftnav.agent")


@dataclass
class AgentConfig:
    """Everything `python -m agent run` can be told; a TOML `--config` file sets the same names
    (top level) plus [estimator] (CurrentEstimator arguments) and [detector] (DetectorConfig)."""

    connect: str | None = None
    log_dir: Path | None = Path("logs")
    passive: bool = False
    mission_file: Path | None = None
    speed_mps: float | None = None        # nominal through-water speed; else learned from DR velocity
    accept_radius_m: float = 100.0
    target_system: int | None = None
    signing_key_file: str | None = None
    summary_json: Path | None = None
    rotate_mb: float = 256.0
    learn_every: int = 1
    link_quiet_s: float = 10.0           # reopen the link after this long without a packet (wall s)
    upload_retries: int = 3              # further attempts of a failed compensated upload ...
    upload_retry_s: float = 2.0          # ... the first after this long, each next one twice as late
    resume: bool = True                  # rebuild from earlier recordings in log_dir first (agent.shell.resume)
    estimator: dict = field(default_factory=dict)
    detector: dict = field(default_factory=dict)

    def metadata(self) -> dict:
        out = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}
        out.pop("signing_key_file", None)
        return out


def load_config(path: str | Path, **overrides) -> AgentConfig:
    """AgentConfig from a TOML file, then non-None keyword overrides (the command line)."""
    data = tomllib.loads(Path(path).read_text()) if path else {}
    names = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"config {path}: unknown keys {sorted(unknown)}; known: {sorted(names)}")
    data |= {k: v for k, v in overrides.items() if v is not None}
    for key in ("log_dir", "mission_file", "summary_json"):
        if isinstance(data.get(key), str):
            data[key] = Path(data[key])
    return AgentConfig(**data)


# ----------------------------------------------------------------------------- estimation worker
@dataclass
class Update:
    """What the worker returns for one surfacing."""

    index: int
    surfaced: Surfaced
    result: object = None            # CycleResult, or None when the estimator refused the cycle
    error: str = ""
    hyperparameters: dict = field(default_factory=dict)
    current_mean: np.ndarray | None = None   # (2,) at the surfacing fix
    current_cov: np.ndarray | None = None
    grid_en_m: np.ndarray | None = None
    grid_mean: np.ndarray | None = None
    grid_cov: np.ndarray | None = None
    plan: object = None              # SteeringPlan or None
    plan_error: str = ""
    plan_version: int = 0            # which intended plan it compensates (Agent._intent_version)


class EstimatorWorker:
    """Owns the CurrentEstimator; every method runs on the worker thread (or inline in replay).

    Never raises and never keeps a bad state: each update or re-learning works on the estimator
    as it was, and if anything fails or comes out non-finite the estimator is put back as it
    was before (the last good estimate) and the error is returned for the agent to log.
    """

    def __init__(self, config: AgentConfig):
        kwargs = dict(config.estimator)
        kwargs.setdefault("learn_every", 0)  # learning is scheduled by the agent as its own job
        self.estimator = CurrentEstimator(**kwargs)
        self.learn_every = config.learn_every
        self.accept_radius_m = config.accept_radius_m
        self._area: list[np.ndarray] = []

    def update(self, index: int, surfaced: Surfaced, plan_request) -> Update:
        cycle = surfaced.cycle
        before = _snapshot(self.estimator)
        try:
            result = self.estimator.add_cycle(cycle, learn=False)
            area = self._area + [cycle.dr_en_m[0], cycle.fix_en_m]
            mean, cov = self.estimator.predict(cycle.fix_en_m)
            grid = channels.field_grid_en_m(np.array(area))
            gmean, gcov = self.estimator.predict(grid)
            bad = [name for name, a in (("forecast", result.predicted_drift_en_m),
                                        ("forecast covariance", result.predicted_drift_cov_m2),
                                        ("current", mean), ("current covariance", cov), ("field", gmean),
                                        ("field covariance", gcov)) if not np.all(np.isfinite(a))]
            if bad:
                raise FloatingPointError(f"non-finite {', '.join(bad)}")
        except Exception as exc:  # refused (ValueError) or failed: the estimate stays as it was
            self.estimator = before
            error = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            return Update(index, surfaced, error=error, hyperparameters=self.estimator.hyperparameters_)
        self._area = area
        up = Update(index, surfaced, result, "", self.estimator.hyperparameters_, mean[0], cov[0], grid, gmean, gcov)
        if plan_request is not None:
            up.plan, up.plan_error = self.plan(plan_request, cycle.fix_en_m)
            up.plan_version = plan_request[4]
        return up

    def plan(self, plan_request, start_en_m) -> tuple[object, str]:
        """(SteeringPlan or None, error): the compensated mission from `start_en_m`."""
        intended, current_seq, frame, speed = plan_request[:4]
        try:
            plan = plan_after_surfacing(intended, current_seq, start_en_m, frame, self.estimator, speed,
                                        self.accept_radius_m)
            if plan is not None and not all(np.all(np.isfinite(a.aim_en_m)) for a in plan.aims):
                raise FloatingPointError("non-finite aim point")
        except Exception as exc:
            return None, f"{type(exc).__name__}: {exc}"
        return plan, ""

    def replan(self, plan_request, start_en_m) -> tuple[object, str, int]:
        plan, error = self.plan(plan_request, start_en_m)
        return plan, error, plan_request[4]

    def learn(self, n_cycles: int) -> dict | None:
        """New hyperparameters, None when not due, or {"error": ...} (the old ones kept)."""
        if not (self.learn_every and n_cycles and n_cycles % self.learn_every == 0):
            return None
        before = _snapshot(self.estimator)
        try:
            hyper = self.estimator.learn_hyperparameters()
            probe = self.estimator.predict(np.zeros((1, 2)))
            if not (all(math.isfinite(v) for v in hyper.values()) and all(np.all(np.isfinite(a)) for a in probe)):
                raise FloatingPointError(f"non-finite hyperparameters or estimate: {hyper}")
        except Exception as exc:
            self.estimator = before
            return {"error": f"{type(exc).__name__}: {exc}"}
        return hyper


def _snapshot(obj):
    """A copy of `obj` that its next update cannot touch: attributes that are objects are deep
    copies (the GP and its arrays), lists are new lists of the same (never mutated) records."""
    snap = copy.copy(obj)
    snap.__dict__ = {k: list(v) if isinstance(v, list) else copy.deepcopy(v) if hasattr(v, "__dict__") else v
                     for k, v in obj.__dict__.items()}
    return snap


def inline_submit(fn, args, callback) -> None:
    """Replay's executor: run now, deliver now."""
    callback(fn(*args))


class ThreadSubmit:
    """Live executor: one worker thread, results delivered on the event loop in order."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="estimator")
        self.pending = 0

    def __call__(self, fn, args, callback) -> None:
        self.pending += 1

        def done(fut):
            self.pending -= 1
            exc = fut.exception()
            if exc is not None:
                log.error("estimation job %s failed: %r; keeping the last good estimate", fn.__name__, exc)
            elif callback is not None:
                callback(fut.result())

        fut = self.loop.run_in_executor(self.pool, fn, *args)
        fut.add_done_callback(done)

    async def drain(self, timeout_s: float = 30.0) -> None:
        t0 = time.monotonic()
        while self.pending and time.monotonic() - t0 < timeout_s:
            await asyncio.sleep(0.02)


# ----------------------------------------------------------------------------- the agent
class SequenceFilter:
    """Drops duplicated and late (reordered) packets, by each sender's MAVLink sequence number.

    A packet with the bytes of the sender's newest one is a duplicate; one 1 to `window`
    behind it arrived late (the newer ones already went into the detector, whose streams must
    move forward in time). Anything further behind is a sender that restarted its count (a
    reboot): taken, and the count follows it. A sender that never advances its count (not
    MAVLink-conformant, but it happens) only loses repeats of identical packets.
    """

    def __init__(self, window: int = 32):
        self.window = window
        self._newest: dict[tuple[int, int], tuple[int, bytes]] = {}
        self.dropped = 0

    def check(self, msg, packet: bytes) -> str | None:
        """"duplicate", "late" or None (in order)."""
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        newest = self._newest.get(key)
        ahead = 1 if newest is None else (seq - newest[0]) % 256
        if ahead == 0 and packet == newest[1]:
            return "duplicate"
        if ahead > 255 - self.window:
            return "late"
        self._newest[key] = (seq, packet)
        return None

    def drop(self, msg, packet: bytes) -> bool:
        """Duplicates, and late packets except the mission protocol's (which copes with any order)."""
        verdict = self.check(msg, packet)
        if verdict == "late" and msg.get_type().startswith(("MISSION_", "COMMAND_ACK")):
            verdict = None
        self.dropped += verdict is not None
        return verdict is not None


# Ask for GPS_GLOBAL_ORIGIN this often until it comes: one command, a few times a second, only
# until the first dive can use the autopilot's dead reckoning (its broadcast may be lost).
ORIGIN_REQUEST_S = 0.25
DOWNLOAD_RETRY_S = 1.0      # after a failed mission download (5 retries inside already spent)


@dataclass
class _PlanJob:
    """A compensated plan on its way to the vehicle. One at a time: a newer plan replaces it,
    except while its transfer is in flight, when the newer one waits for that to end."""

    plan: object                 # SteeringPlan
    time_s: float                # the surfacing it was planned at (boot s)
    failures: int = 0
    due_s: float = 0.0           # agent clock: not before
    uploaded: bool = False       # the items landed; only the current item is left to set
    in_flight: bool = False      # its upload or set-current is under way


class Agent:
    """Messages in; recordings, estimates and (unless passive) mission uploads out."""

    def __init__(self, config: AgentConfig, *, recorder: Recorder | None = None,
                 send: Callable | None = None, submit: Callable = inline_submit,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.recorder = recorder
        self._send = send
        self.submit = submit
        self.clock = clock
        self.detector = SurfacingDetector(DetectorConfig(**config.detector))
        self.worker = EstimatorWorker(config)
        self.target_system = config.target_system
        self.mission: MissionClient | None = None
        self.intended = load_mission(config.mission_file) if config.mission_file else None
        self._upload_intent_first = self.intended is not None
        self._intent_uploading = False
        self._intent_version = 0          # +1 whenever the operator's plan is adopted
        self._download_due_s = 0.0        # agent clock: next try to fetch a plan while none is known
        self._check_due_s = 0.0           # agent clock: not before (lets another peer's upload finish)
        self._verified = False            # the vehicle's plan was checked since the last sign of change
        self._job: _PlanJob | None = None
        self._next_job: _PlanJob | None = None    # newer plan waiting for the transfer in flight
        self.watch: PlanWatch | None = None
        self._last_surfaced: Surfaced | None = None
        self._seq = SequenceFilter()
        self._failures = 0
        self._origin_seen = False         # GPS_GLOBAL_ORIGIN since the autopilot's last boot
        self._origin_due_s = 0.0
        self.mission_current = 0
        self.cycles: list[dict] = []
        self.updates: list[Update] = []
        self.uploads: list[dict] = []
        self.surfacings = 0
        self._speeds: deque[float] = deque(maxlen=600)
        self._unix_offset_ns: int | None = None
        self._last_boot_ms = 0
        self._last_dr_record_s = -math.inf
        if recorder is not None:
            for name, schema in channels.SCHEMAS.items():
                recorder.register_schema(name, schema)

    @property
    def passive(self) -> bool:
        return self._send is None or self.config.passive

    # ----- input -----
    def on_message(self, msg, packet: bytes, host_time_ns: int) -> None:
        if self.recorder is not None:
            self.recorder.raw("in", packet, self._publish_ns(msg))
        try:
            if not self._seq.drop(msg, packet):   # a duplicate, or late behind newer packets of its sender
                self._handle(msg)
        except Exception as exc:  # one message the agent cannot digest must never stop it
            self._failures += 1
            if self._failures & (self._failures - 1) == 0:   # 1st, 2nd, 4th ...: visible, never a flood
                log.error("could not handle %s from %d/%d: %r (%d such messages so far); carrying on",
                          msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), exc, self._failures)

    def _handle(self, msg) -> None:
        if self.target_system is None and is_autopilot_heartbeat(msg):
            self.target_system = msg.get_srcSystem()
        if self.target_system is None or msg.get_srcSystem() != self.target_system \
                or msg.get_srcComponent() == COMPANION_COMPONENT:
            return  # only our autopilot steers the agent; never our own echoes
        kind = msg.get_type()
        if self.mission is None and not self.passive and kind == "HEARTBEAT":
            self.mission = MissionClient(self.target_system, msg.get_srcComponent(), own_system=self.target_system,
                                         own_component=COMPANION_COMPONENT)
            self.watch = PlanWatch(self.target_system, self.target_system, COMPANION_COMPONENT)
        if self.mission is not None:
            pending = self.watch.check is not None
            sign = self.watch.handle(msg)
            if sign is not None:
                self._on_change_sign(sign, pending)
            self._send_all(self.mission.handle(msg, self.clock()))
            self._mission_events()
        self._telemetry(kind, msg)
        try:
            events = self.detector.handle(msg)
        except Exception as exc:  # a detector bug must not stop the agent
            log.error("surfacing detector failed on %s: %r", kind, exc)
            return
        for ev in events:
            level = logging.WARNING if isinstance(ev, (CycleDropped, Rebooted)) else logging.INFO
            log.log(level, "%s", ev.describe())
            if isinstance(ev, Surfaced):
                self._on_surfaced(ev)
            elif isinstance(ev, OriginSet) and self.recorder is not None:
                self.recorder.add_metadata(channels.ORIGIN_METADATA_NAME, channels.origin_metadata(self.detector.frame))
            elif isinstance(ev, Rebooted):
                self._origin_seen = False

    def on_sent(self, msg, packet: bytes, host_time_ns: int) -> None:
        if self.recorder is not None:
            self.recorder.raw("out", packet)

    def _publish_ns(self, msg) -> int | None:
        boot_ms = getattr(msg, "time_boot_ms", None)
        if self._unix_offset_ns is None or boot_ms is None:
            return None
        return int(self._unix_offset_ns + boot_ms * 1_000_000)

    def _telemetry(self, kind: str, msg) -> None:
        if kind == "SYSTEM_TIME" and msg.time_unix_usec > 0:
            offset = int(msg.time_unix_usec * 1000 - msg.time_boot_ms * 1_000_000)
            last = self._unix_offset_ns
            if last is not None and abs(offset - last) > 1e9 and msg.time_boot_ms >= self._last_boot_ms:
                log.warning("SYSTEM_TIME: the autopilot's Unix (GPS) time jumped by %+.0f s; the agent keeps to "
                            "the boot clock", (offset - last) / 1e9)
            self._unix_offset_ns = offset
            self._last_boot_ms = msg.time_boot_ms
        elif kind == "MISSION_CURRENT":
            self.mission_current = int(msg.seq)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._origin_seen = True
        elif kind == "LOCAL_POSITION_NED":
            if msg.z > 0.5 and all(map(math.isfinite, (msg.vx, msg.vy))):
                speed = math.hypot(msg.vx, msg.vy)
                if 0.05 < speed < 10.0:
                    self._speeds.append(speed)
        elif kind == "GPS_RAW_INT" and msg.fix_type >= 3 and (msg.lat, msg.lon) != (0, 0) and self.recorder:
            hdop = msg.eph / 100.0 if msg.eph != 65535 else float("nan")
            std = 3.0 * hdop if math.isfinite(hdop) else None
            self.recorder.record(channels.TOPIC_GPS, "foxglove.LocationFix", foxglove.location_fix(
                time.time_ns(), msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3, "gps", std, std), self._publish_ns(msg))
        elif kind == "GLOBAL_POSITION_INT" and (msg.lat, msg.lon) != (0, 0) and self.recorder:
            t = msg.time_boot_ms / 1e3
            if abs(t - self._last_dr_record_s) >= 1.0:
                self._last_dr_record_s = t
                self.recorder.record(channels.TOPIC_DR, "foxglove.LocationFix", foxglove.location_fix(
                    time.time_ns(), msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1e3, "dead_reckoning",
                    None, None), self._publish_ns(msg))

    def speed_mps(self) -> float:
        if self.config.speed_mps:
            return float(self.config.speed_mps)
        if len(self._speeds) >= 10:
            return float(np.median(self._speeds))
        return float(self.detector.config.speed_mps)

    # ----- estimation -----
    def _plan_request(self):
        if self.passive or not self.intended or self.detector.frame is None:
            return None
        return (self.intended, self.mission_current, self.detector.frame, self.speed_mps(), self._intent_version)

    def _on_surfaced(self, ev: Surfaced) -> None:
        index = self.surfacings
        self.surfacings += 1
        self._last_surfaced = ev
        if self.watch is not None:
            self.watch.request("surfacing")   # verify the vehicle's plan before steering it
            self._verified = False
        self.submit(self.worker.update, (index, ev, self._plan_request()), self._on_update)
        self.submit(self.worker.learn, (index + 1,), self._on_learned)

    def _on_learned(self, hyper: dict | None) -> None:
        if hyper and "error" in hyper:
            log.error("re-learning the hyperparameters failed: %s; keeping the previous ones", hyper["error"])
        elif hyper:
            log.info("hyperparameters re-learned: %s", ", ".join(f"{k}={v:.4g}" for k, v in hyper.items()))

    def _on_update(self, up: Update) -> None:
        self.updates.append(up)
        if up.result is None:
            log.warning("estimator refused cycle %d: %s; keeping the last good estimate", up.index, up.error)
            return
        frame = self.detector.frame
        rec = channels.cycle_record(len(self.cycles), up.surfaced, up.result, up.hyperparameters)
        self.cycles.append(rec)
        std = np.sqrt(np.maximum(np.diag(up.current_cov), 0.0))
        pred_err = math.hypot(*(up.result.predicted_drift_en_m - up.surfaced.cycle.drift_en_m))
        log.info("estimate updated (cycle %d): current at vehicle E %+.3f N %+.3f m/s (± %.3f, %.3f); "
                 "drift %.0f m, forecast off by %.0f m; EM %d it, %.1f ms", rec["index"], up.current_mean[0],
                 up.current_mean[1], std[0], std[1], math.hypot(*up.surfaced.cycle.drift_en_m), pred_err,
                 up.result.em_iterations, up.result.update_ms)
        if self.recorder is not None and frame is not None:
            lat, lon = frame.to_latlon(up.surfaced.cycle.fix_en_m)
            self.recorder.record(channels.TOPIC_CYCLE, "driftnav.Cycle", rec)
            self.recorder.record(channels.TOPIC_ESTIMATE, "driftnav.Estimate", {
                "cycles": rec["index"] + 1, "time_s": up.surfaced.cycle.surface_time_s,
                "lat": float(np.atleast_1d(lat)[0]), "lon": float(np.atleast_1d(lon)[0]),
                "east_mps": float(up.current_mean[0]), "north_mps": float(up.current_mean[1]),
                "std_east_mps": float(std[0]), "std_north_mps": float(std[1]),
                "speed_mps": float(math.hypot(*up.current_mean))})
            self.recorder.record(channels.TOPIC_FIELD, "foxglove.GeoJSON", foxglove.geojson(
                channels.field_geojson(frame, up.grid_en_m, up.grid_mean, up.grid_cov)))
            self.recorder.record(channels.TOPIC_TRACKS, "foxglove.GeoJSON", foxglove.geojson(
                channels.tracks_geojson(frame, up.surfaced.cycle, up.result)))
        self._write_summary()
        if up.plan_error:
            log.error("compensation after cycle %d failed: %s; no upload this time", rec["index"], up.plan_error)
        if up.plan is not None and self.mission is not None and up.plan_version == self._intent_version:
            self._queue_plan(up.plan, up.surfaced.cycle.surface_time_s)

    # ----- mission -----
    # One operation at a time through `self.mission`; `_advance` picks the next one when it is
    # idle: the intent upload (a --mission file), a download (no plan yet, a sign that someone
    # changed the vehicle's plan, or a compensated plan waiting for the vehicle's plan to be
    # verified), then the compensated plan's upload and its set-current. A failed attempt is
    # retried `upload_retries` times, `upload_retry_s` x 1, 2, 4 ... later, verified again first.
    def _send_all(self, msgs) -> None:
        if self._send is None:
            return
        for m in msgs:
            self._send(m)

    def _queue_plan(self, plan, time_s: float) -> None:
        job = _PlanJob(plan, time_s)
        if self._job is not None and self._job.in_flight:
            if self._next_job is not None:
                log.warning("compensated plan of t=%.0f s replaced by a newer one before it started",
                            self._next_job.time_s)
            self._next_job = job        # the transfer in flight ends first (a landed older plan beats none)
            return
        if self._job is not None:
            log.warning("compensated plan of t=%.0f s replaced by a newer one before it landed", self._job.time_s)
        self._job = job
        self._advance(self.clock())

    def _finish_job(self) -> None:
        """The current plan is done with (landed or given up): the waiting newer one is next."""
        self._job, self._next_job = self._next_job, None

    def _on_change_sign(self, sign: ChangeSign, pending: bool) -> None:
        now = self.clock()
        if not pending:
            log.info("mission: %s; checking the vehicle's plan", sign.text)
        self._verified = False
        if sign.kind == "foreign_upload":
            self._check_due_s = max(self._check_due_s, now + 2.0)   # let that transfer finish
        elif sign.kind == "foreign_ack" and self.watch.uploading is not None and self.mission.busy:
            log.warning("mission: another peer's upload landed during ours; cancelling ours")
            self._send_all(self.mission.cancel(now))

    def _mission_events(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        for ev in self.mission.take_events():
            if isinstance(ev, DownloadComplete):
                self._on_downloaded(list(ev.items), now)
            elif isinstance(ev, UploadComplete):
                self.watch.own_upload_finished(True)
                if self._intent_uploading:
                    self._intent_uploading = False
                    log.info("intended mission uploaded (%d items)", ev.count)
                elif self._job is not None:
                    self._job.uploaded = True
                    self._send_all(self.mission.start_set_current(self._job.plan.next_seq, now))
            elif isinstance(ev, CurrentSet):
                job = self._job
                if job is not None and job.uploaded:
                    self._finish_job()
                    plan = job.plan
                    self._record_upload(plan, job.time_s, True, "", job.failures + 1)
                    moved = ", ".join(f"#{s} {math.hypot(*(a.aim_en_m - a.target_en_m)):.0f} m" for s, a in
                                      zip(plan.moved_seqs, plan.aims))
                    log.info("waypoints uploaded: %d moved (%s), heading for #%d%s", len(plan.moved_seqs), moved,
                             plan.next_seq, f" (attempt {job.failures + 1})" if job.failures else "")
            elif isinstance(ev, OperationFailed):
                self._on_failed(ev, now)
        self._advance(now)

    def _on_downloaded(self, items: list, now: float) -> None:
        verdict = self.watch.classify(items)
        n = len(waypoints(items))
        self._verified = True
        if verdict == "operator":
            log.warning("mission: the vehicle's plan was changed by someone else (%d items, %d waypoints, not one "
                        "of the agent's uploads): adopted as the intended plan", len(items), n)
            self.intended = items if n else None
            self._intent_version += 1
            if self.recorder is not None:
                self.recorder.rotate("mission")      # one recording file per mission
            if self._job is not None:
                log.warning("dropping the compensated plan of t=%.0f s: it was made for the previous plan",
                            self._job.time_s)
            self._job = self._next_job = None
            self._replan()
        elif self.intended is None and n:
            self.intended = items
            log.info("mission downloaded: %d waypoints are the intended plan", n)
        if self.intended is None:
            if verdict != "own":
                log.warning("autopilot mission has no waypoints; nothing to compensate yet")
            self._download_due_s = now + 10.0

    def _replan(self) -> None:
        """After adopting a new plan at the surface: compensate it from the last surfacing fix."""
        ev = self._last_surfaced
        request = self._plan_request()
        if ev is None or request is None or self.detector.state.name == "DIVING" or not self.cycles:
            return
        self.submit(self.worker.replan, (request, ev.cycle.fix_en_m), self._on_replanned)

    def _on_replanned(self, result) -> None:
        plan, error, version = result
        if error:
            log.error("compensation of the adopted plan failed: %s", error)
        elif plan is not None and version == self._intent_version and self._last_surfaced is not None:
            self._queue_plan(plan, self._last_surfaced.cycle.surface_time_s)

    def _on_failed(self, ev: OperationFailed, now: float) -> None:
        if ev.op == "download":
            log.warning("mission download failed: %s; the agent keeps going", ev.reason)
            self._download_due_s = now + DOWNLOAD_RETRY_S
            self._check_due_s = max(self._check_due_s, now + DOWNLOAD_RETRY_S)
            if self._job is not None and not self._job.uploaded and not self._verified:
                self._attempt_failed(f"cannot verify the vehicle's plan before uploading ({ev.reason})", True, now)
            return
        if ev.op == "upload":
            self.watch.own_upload_finished(False)
            if self._intent_uploading:
                self._intent_uploading = False
                self._upload_intent_first = True
                self._check_due_s = max(self._check_due_s, now + 10.0)
                log.error("intended mission upload failed: %s; trying again in 10 s", ev.reason)
                return
        if self._job is not None and ev.op in ("upload", "set_current"):
            self._attempt_failed(f"{ev.op}: {ev.reason}", ev.transient, now)
        else:
            log.error("mission %s failed: %s; the agent keeps going", ev.op, ev.reason)

    def _attempt_failed(self, reason: str, transient: bool, now: float) -> None:
        job = self._job
        job.failures += 1
        job.in_flight = False
        give_up = not transient or job.failures > self.config.upload_retries
        self._record_upload(job.plan, job.time_s, False, reason, job.failures, give_up)
        if give_up or self._next_job is not None:
            self._finish_job()
            log.error("compensated plan of t=%.0f s %s after %d attempt(s): %s", job.time_s,
                      "abandoned" if give_up else "superseded by a newer one", job.failures, reason)
            return
        delay = self.config.upload_retry_s * 2 ** (job.failures - 1)
        job.due_s = now + delay
        if not job.uploaded:
            self._verified = False
            self._check_due_s = max(self._check_due_s, job.due_s)
        log.warning("compensated plan upload failed (attempt %d of %d): %s; retrying in %.0f s", job.failures,
                    self.config.upload_retries + 1, reason, delay)

    def _advance(self, now: float) -> None:
        """Start the next mission operation if the client is idle (see the section comment)."""
        m = self.mission
        if m is None or m.busy:
            return
        if self._upload_intent_first and now >= self._check_due_s:
            self._upload_intent_first = False
            self._intent_uploading = True
            self.watch.own_upload_started(self.intended)
            self._send_all(m.start_upload(self.intended, now))
            return
        job = self._job
        verify = job is not None and not job.uploaded and not self._verified
        if (self.intended is None and now >= self._download_due_s) or \
                ((self.watch.check is not None or verify) and now >= self._check_due_s):
            self._send_all(m.start_download(now))
            return
        if job is not None and now >= job.due_s and (job.uploaded or self._verified):
            job.in_flight = True
            if job.uploaded:
                self._send_all(m.start_set_current(job.plan.next_seq, now))
            else:
                self.watch.own_upload_started(job.plan.items)
                self._send_all(m.start_upload(job.plan.items, now))

    def _record_upload(self, plan, time_s: float, ok: bool, reason: str, attempt: int = 1,
                       gave_up: bool = False) -> None:
        frame = self.detector.frame
        aims = []
        for s, a in zip(plan.moved_seqs, plan.aims):
            tlat, tlon = frame.to_latlon(a.target_en_m)
            alat, alon = frame.to_latlon(a.aim_en_m)
            aims.append({"seq": s, "target_lat": float(np.ravel(tlat)[0]), "target_lon": float(np.ravel(tlon)[0]),
                         "aim_lat": float(np.ravel(alat)[0]), "aim_lon": float(np.ravel(alon)[0]),
                         "predicted_drift_east_m": float(a.predicted_drift_en_m[0]),
                         "predicted_drift_north_m": float(a.predicted_drift_en_m[1]),
                         "arrival_std_east_m": float(np.ravel(a.arrival_std_m)[0]),
                         "arrival_std_north_m": float(np.ravel(a.arrival_std_m)[1]),
                         "duration_s": float(a.duration_s)})
        rec = {"time_s": float(time_s), "ok": ok, "count": len(plan.items), "next_seq": plan.next_seq,
               "reason": reason, "attempt": int(attempt), "gave_up": bool(gave_up), "aims": aims}
        self.uploads.append(rec)
        if self.recorder is not None:
            self.recorder.record(channels.TOPIC_UPLOAD, "driftnav.Upload", rec)
            intended = [(it.lat_deg, it.lon_deg) for it in waypoints(self.intended or [])]
            self.recorder.record(channels.TOPIC_WAYPOINTS, "foxglove.GeoJSON", foxglove.geojson(
                channels.waypoints_geojson(intended, [(a["aim_lat"], a["aim_lon"]) for a in aims])))

    def poll(self, now_s: float) -> None:
        """Timers: mission protocol deadlines, retries, and fetching or checking the plan."""
        if self.mission is None:
            return
        if not self._origin_seen and now_s >= self._origin_due_s:
            # sent once by the autopilot when set (and on request): ask until it is here, since
            # the detector uses LOCAL_POSITION_NED only relative to a known EKF origin
            self._origin_due_s = now_s + ORIGIN_REQUEST_S
            self._send_all([mavlink.MAVLink_command_long_message(
                self.target_system, self.mission.target_component, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)])
        self._send_all(self.mission.poll(now_s))
        self._mission_events(now_s)

    # ----- output -----
    def summary(self) -> dict:
        return {"cycles": self.cycles, "hyperparameters": self.worker.estimator.hyperparameters_,
                "uploads": self.uploads, "dropped": [u.error for u in self.updates if u.result is None]}

    def _write_summary(self) -> None:
        path = self.config.summary_json
        if path is None:
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(path.suffix + ".tmp")
            tmp.write_text(json.dumps(self.summary(), indent=1, allow_nan=False, default=float))
            os.replace(tmp, path)
        except (OSError, ValueError) as exc:
            log.error("cannot write summary %s: %s", path, exc)


def open_recorder(config: AgentConfig, path=None) -> Recorder | None:
    if config.log_dir is None and path is None:
        return None
    rec = Recorder(config.log_dir or Path(path).parent, metadata={"config": json.dumps(config.metadata(), default=str),
                                                                    "version": "driftnav 0.1.0"},
                   rotate_bytes=int(config.rotate_mb * 2**20), path=path)
    handler = RecorderLogHandler(rec)
    handler.setLevel(logging.INFO)
    logging.getLogger("driftnav").addHandler(handler)
    return rec


async def run_live(config: AgentConfig, stop: asyncio.Event | None = None) -> Agent:
    """Run the agent on a live link until SIGINT/SIGTERM (or `stop` is set)."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    key = load_signing_key(config.signing_key_file) if config.signing_key_file else None
    recorder = open_recorder(config)
    submit = ThreadSubmit(loop)
    link: Link | None = None

    def send(msg):
        if link is not None:
            link.send(msg)

    agent = Agent(config, recorder=recorder, send=None if config.passive else send, submit=submit)
    resumer = Resumer(agent, recorder, stop)
    link = Link(config.connect, resumer.on_message, agent.on_sent, target_system=config.target_system,
                signing_key=key, quiet_s=config.link_quiet_s)
    await link.start()
    resumer.start()
    log.info("agent running on %s (%s), recording to %s", config.connect, "passive" if config.passive else "steering",
             recorder.path if recorder is not None and recorder.ok else "nowhere (see the recorder's error above)")
    try:
        while not stop.is_set():
            agent.poll(time.monotonic())
            if recorder is not None:
                recorder.maybe_flush()
            try:
                await asyncio.wait_for(stop.wait(), 0.02)
            except asyncio.TimeoutError:
                pass
    finally:
        await submit.drain()
        agent._write_summary()
        await link.close()
        if recorder is not None:
            recorder.close()
            if recorder.paths:
                log.info("recording closed: %s", ", ".join(map(str, recorder.paths)))
    return agent
