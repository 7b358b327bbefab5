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

from . import channels, foxglove
from .estimator import CurrentEstimator
from .link import COMPANION_COMPONENT, Link, is_autopilot_heartbeat, load_signing_key
from .mission import CurrentSet, DownloadComplete, MissionClient, OperationFailed, UploadComplete
from .plans import load_mission, waypoints
from .recorder import Recorder, RecorderLogHandler
from .steering import plan_after_surfacing
from .surfacing import CycleDropped, DetectorConfig, FixRejected, Rebooted, Surfaced, SurfacingDetector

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


class EstimatorWorker:
    """Owns the CurrentEstimator; every method runs on the worker thread (or inline in replay)."""

    def __init__(self, config: AgentConfig):
        kwargs = dict(config.estimator)
        kwargs.setdefault("learn_every", 0)  # learning is scheduled by the agent as its own job
        self.estimator = CurrentEstimator(**kwargs)
        self.learn_every = config.learn_every
        self.accept_radius_m = config.accept_radius_m
        self._area: list[np.ndarray] = []

    def update(self, index: int, surfaced: Surfaced, plan_request) -> Update:
        cycle = surfaced.cycle
        try:
            result = self.estimator.add_cycle(cycle, learn=False)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return Update(index, surfaced, error=str(exc), hyperparameters=self.estimator.hyperparameters_)
        self._area += [cycle.dr_en_m[0], cycle.fix_en_m]
        mean, cov = self.estimator.predict(cycle.fix_en_m)
        grid = channels.field_grid_en_m(np.array(self._area))
        gmean, gcov = self.estimator.predict(grid)
        plan = None
        if plan_request is not None:
            intended, current_seq, frame, speed = plan_request
            plan = plan_after_surfacing(intended, current_seq, cycle.fix_en_m, frame, self.estimator, speed,
                                        self.accept_radius_m)
        return Update(index, surfaced, result, "", self.estimator.hyperparameters_, mean[0], cov[0],
                      grid, gmean, gcov, plan)

    def learn(self, n_cycles: int) -> dict | None:
        if self.learn_every and n_cycles and n_cycles % self.learn_every == 0:
            return self.estimator.learn_hyperparameters()
        return None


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
        self._download_due_s = 0.0
        self._pending_plan = None
        self.mission_current = 0
        self.cycles: list[dict] = []
        self.updates: list[Update] = []
        self.uploads: list[dict] = []
        self.surfacings = 0
        self._speeds: deque[float] = deque(maxlen=600)
        self._unix_offset_ns: int | None = None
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
        if self.target_system is None and is_autopilot_heartbeat(msg):
            self.target_system = msg.get_srcSystem()
        if self.target_system is None or msg.get_srcSystem() != self.target_system \
                or msg.get_srcComponent() == COMPANION_COMPONENT:
            return  # only our autopilot steers the agent; never our own echoes
        kind = msg.get_type()
        if self.mission is None and not self.passive and kind == "HEARTBEAT":
            self.mission = MissionClient(self.target_system, msg.get_srcComponent(), own_system=self.target_system,
                                         own_component=COMPANION_COMPONENT)
        if self.mission is not None:
            self._send_all(self.mission.handle(msg, self.clock()))
            self._mission_events()
        self._telemetry(kind, msg)
        try:
            events = self.detector.handle(msg)
        except Exception as exc:  # a detector bug must not stop the agent
            log.error("surfacing detector failed on %s: %r", kind, exc)
            return
        for ev in events:
            level = logging.WARNING if isinstance(ev, (CycleDropped, Rebooted)) else \
                logging.DEBUG if isinstance(ev, FixRejected) else logging.INFO
            log.log(level, "%s", ev.describe())
            if isinstance(ev, Surfaced):
                self._on_surfaced(ev)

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
            self._unix_offset_ns = int(msg.time_unix_usec * 1000 - msg.time_boot_ms * 1_000_000)
        elif kind == "MISSION_CURRENT":
            self.mission_current = int(msg.seq)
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
    def _on_surfaced(self, ev: Surfaced) -> None:
        index = self.surfacings
        self.surfacings += 1
        plan_request = None
        if not self.passive and self.intended and self.detector.frame is not None:
            plan_request = (self.intended, self.mission_current, self.detector.frame, self.speed_mps())
        self.submit(self.worker.update, (index, ev, plan_request), self._on_update)
        self.submit(self.worker.learn, (index + 1,), self._on_learned)

    def _on_learned(self, hyper: dict | None) -> None:
        if hyper:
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
        if up.plan is not None and self.mission is not None:
            self._start_upload(up.plan, up.surfaced.cycle.surface_time_s)

    # ----- mission -----
    def _send_all(self, msgs) -> None:
        if self._send is None:
            return
        for m in msgs:
            self._send(m)

    def _start_upload(self, plan, time_s: float) -> None:
        self._pending_plan = (plan, time_s)
        self._send_all(self.mission.start_upload(plan.items, self.clock()))
        self._mission_events()

    def _mission_events(self) -> None:
        for ev in self.mission.take_events():
            if isinstance(ev, DownloadComplete):
                items = list(ev.items)
                if waypoints(items):
                    self.intended = items
                    log.info("mission downloaded: %d waypoints are the intended plan", len(waypoints(items)))
                else:
                    log.warning("autopilot mission has no waypoints; nothing to compensate yet")
                    self._download_due_s = self.clock() + 10.0
            elif isinstance(ev, UploadComplete):
                if self._pending_plan is None:
                    log.info("intended mission uploaded (%d items)", ev.count)
                    continue
                self._send_all(self.mission.start_set_current(self._pending_plan[0].next_seq, self.clock()))
            elif isinstance(ev, CurrentSet):
                pending, self._pending_plan = self._pending_plan, None
                if pending is not None:
                    plan = pending[0]
                    self._record_upload(*pending, True, "")
                    moved = ", ".join(f"#{s} {math.hypot(*(a.aim_en_m - a.target_en_m)):.0f} m" for s, a in
                                      zip(plan.moved_seqs, plan.aims))
                    log.info("waypoints uploaded: %d moved (%s), heading for #%d", len(plan.moved_seqs), moved,
                             plan.next_seq)
            elif isinstance(ev, OperationFailed):
                log.error("mission %s failed: %s; the agent keeps going", ev.op, ev.reason)
                if self._pending_plan is not None:
                    self._record_upload(*self._pending_plan, False, ev.reason)
                    self._pending_plan = None
                if ev.op == "download":
                    self._download_due_s = self.clock() + 5.0

    def _record_upload(self, plan, time_s: float, ok: bool, reason: str) -> None:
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
        rec = {"time_s": float(time_s), "ok": ok,
               "count": len(plan.items), "next_seq": plan.next_seq, "reason": reason, "aims": aims}
        self.uploads.append(rec)
        if self.recorder is not None:
            self.recorder.record(channels.TOPIC_UPLOAD, "driftnav.Upload", rec)
            intended = [(it.lat_deg, it.lon_deg) for it in waypoints(self.intended)]
            self.recorder.record(channels.TOPIC_WAYPOINTS, "foxglove.GeoJSON", foxglove.geojson(
                channels.waypoints_geojson(intended, [(a["aim_lat"], a["aim_lon"]) for a in aims])))

    def poll(self, now_s: float) -> None:
        """Timers: mission protocol deadlines, and fetching the intended plan."""
        if self.mission is None:
            return
        self._send_all(self.mission.poll(now_s))
        self._mission_events()
        if not self.mission.busy and now_s >= self._download_due_s:
            if self._upload_intent_first:
                self._upload_intent_first = False
                self._send_all(self.mission.start_upload(self.intended, now_s))
            elif self.intended is None:
                self._download_due_s = now_s + 5.0
                self._send_all(self.mission.start_download(now_s))
            self._mission_events()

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
    link = Link(config.connect, agent.on_message, agent.on_sent, target_system=config.target_system,
                signing_key=key)
    await link.start()
    log.info("agent running on %s (%s), recording to %s", config.connect, "passive" if config.passive else "steering",
             recorder.path if recorder else "nowhere")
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
            log.info("recording closed: %s", ", ".join(map(str, recorder.paths)))
    return agent
