"""Resume after a crash: rebuild the agent's estimate from its own previous recordings.

Theory of operation
-------------------
A `kill -9` loses nothing that was flushed (the recorder flushes every second and
agent.recording.readers reads a file cut anywhere). On restart with the same `--log-dir` the agent reads
its previous recordings before it acts on the live link, so no surfacing is forgotten.

Which recordings belong (`plan_resume`, the rule):
1. The MCAP files of the log directory, grouped into sessions by their "driftnav.session"
   record (one session per agent run, its parts in order); the session being written now
   is left out, and so are files without that record (not the agent's).
2. Nothing is resumed before the live autopilot's identity is settled (the core's
   `identity_settled`): its HEARTBEAT (system id, autopilot, vehicle type), its answer to the
   simulator probe (agent.core.identity) and, asked for at once, its AUTOPILOT_VERSION (the
   board's unique id). The newest session written within `max_pause_s` (default 6 h) whose autopilot is the
   same (`AutopilotIdentity.same_vehicle`: system id, autopilot and vehicle type, board uid
   when both have one, and never a simulator's recording into a real run or the reverse) is
   resumed; one log line names the newer ones left out and why. Otherwise the agent starts
   fresh: yesterday's mission or another vehicle is not today's.
3. A resumed session names the sessions it resumed in its "driftnav.resume" record (written
   and flushed before it reads them), so the chain is those still present, then it: a
   mission killed several times is rebuilt whole.

How (`rebuild`): the chain's received packets (`/mavlink/in`, authenticated ones only: with
signing on, the link never lets others reach the recorder) go through the live core itself by
the feed loop replay uses (`agent.shell.feed`), passive (nothing sent, no mission client),
estimation inline and in order, nothing recorded again. So the cycles, the hyperparameters,
the latched autopilot, MISSION_CURRENT, the time mapping and the detector's state come out as
replay gives them, and an open dive (its DR restart point is the last fix before the kill)
carries on into the live stream. The intended plan is the chain's latest complete mission
download (MISSION_COUNT and items from the autopilot to us: what the autopilot holds now is
our compensated plan, not the intent), read from both directions' packets by
`agent.navigation.transcript`; with `--mission`, the intent is not uploaded again when the
chain shows an accepted upload. Uploads come back from the chain's `/driftnav/upload` records.

Live (`Resumer`): the link starts at once; while the rebuild runs in a thread, live packets
are recorded on arrival and queued; when it is done they go through the agent in order and
the agent is live. Log lines of the rebuild are prefixed "resume: ".
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from agent.agentcore import AgentCore
from agent.agentcore.inputs import AutopilotSeen, GoLive, RecordedPlan, Telemetry, Tick
from agent.core.identity import AutopilotIdentity
from agent.core.plans import waypoints
from agent.navigation.transcript import MissionTranscript
from agent.recording import channels
from agent.recording.reader import open_recording
from agent.recording.sessions import RESUME_METADATA_NAME, Session, find_sessions
from agent.shell.driver import ActionRunner
from agent.shell.feed import feed

log = logging.getLogger("driftnav.shell.resume")

MAX_PAUSE_S = 6 * 3600.0
_IDENTITY_SCAN_PACKETS = 20_000
_SIM_SCAN_PACKETS = 2_000      # once the uid is known, look this far for a simulator's messages
QUEUE_LIMIT = 200_000          # packets held while deciding (all are recorded on arrival anyway)
_PREFIXED_LOGGERS = ("driftnav.core", "driftnav.shell", "driftnav.recording")


@dataclass(frozen=True)
class ResumePlan:
    sessions: tuple[Session, ...]     # oldest first; the last is the newest session
    reason: str

    @property
    def files(self) -> list[Path]:
        return [f for s in self.sessions for f in s.files]

    @property
    def session_ids(self) -> list[str]:
        return [s.session_id for s in self.sessions]


@dataclass
class ResumeReport:
    files: list[Path] = field(default_factory=list)
    sessions: list[str] = field(default_factory=list)
    packets: int = 0
    cycles: int = 0
    surfacings: int = 0
    hyperparameters: dict = field(default_factory=dict)
    detector_state: str = ""
    dive_start_s: float | None = None
    target_system: int | None = None
    intended_waypoints: int = 0
    uploads: int = 0
    queued: int = 0
    elapsed_s: float = 0.0
    error: str = ""

    def describe(self) -> str:
        hyper = ", ".join(f"{k}={v:.4g}" for k, v in self.hyperparameters.items())
        state = self.detector_state + (f" since the fix at t={self.dive_start_s:.1f} s (the dive in progress "
                                       f"carries on)" if self.dive_start_s is not None else "")
        return (f"resumed {self.cycles} cycles ({self.surfacings} surfacings) from {len(self.sessions)} "
                f"session(s), {len(self.files)} file(s), {self.packets} packets in {self.elapsed_s:.1f} s: "
                f"autopilot {self.target_system}, detector {state}, hyperparameters {hyper or 'none'}, "
                f"intended plan {self.intended_waypoints} waypoints, {self.uploads} uploads; "
                f"{self.queued} live packets queued meanwhile; going live"
                + (f" (rebuild stopped early: {self.error})" if self.error else ""))


# ----------------------------------------------------------------------------- which recordings
def session_identity(session: Session) -> AutopilotIdentity:
    """The autopilot a session heard: its first autopilot HEARTBEAT, that autopilot's
    AUTOPILOT_VERSION and any sign of a simulator, from the first `_IDENTITY_SCAN_PACKETS`."""
    ident = AutopilotIdentity()
    for k, (_, msg) in enumerate(open_recording([session.files[0]])):
        ident.observe(msg)
        if k >= _IDENTITY_SCAN_PACKETS or (ident.uid is not None and k >= _SIM_SCAN_PACKETS):
            break
    return ident


def plan_resume(log_dir, *, now_s: float, identity: AutopilotIdentity, exclude_session: str | None = None,
                max_pause_s: float = MAX_PAUSE_S) -> ResumePlan | None:
    """The recordings to rebuild from (the module's rule), or None for a fresh start: the newest
    session written within `max_pause_s` whose autopilot is `identity`'s. One log line names
    every newer session left out and why."""
    sessions = find_sessions(log_dir, exclude_session)
    skipped: list[str] = []
    chosen = None
    for session in reversed(sessions):
        pause = now_s - session.modified_s
        if pause > max_pause_s:
            skipped.append(f"{session.files[-1].name} (last written {pause / 3600:.1f} h ago, > "
                           f"{max_pause_s / 3600:.1f} h)")
            break   # older ones are older still
        same, why = identity.same_vehicle(session_identity(session))
        if same:
            chosen = (session, pause, why)
            break
        skipped.append(f"{session.files[-1].name} ({why})")
    if skipped:
        log.info("resume: left out %s", "; ".join(skipped))
    if chosen is None:
        return None
    newest, pause, why = chosen
    by_id = {s.session_id: s for s in sessions}
    chain = [by_id[sid] for sid in newest.resumed if sid in by_id and sid != newest.session_id]
    missing = [sid for sid in newest.resumed if sid not in by_id]
    if missing:
        log.warning("resume: %d earlier session(s) of this mission are gone from %s: %s", len(missing),
                    log_dir, ", ".join(missing))
    chain.append(newest)
    return ResumePlan(tuple(chain), f"session {newest.session_id}, last written {pause:.0f} s ago, of {why}")


# ----------------------------------------------------------------------------- rebuilding
class _Prefix(logging.Filter):
    """Prefix "resume: " to log lines of one thread (the rebuild's)."""

    def __init__(self, thread_id: int) -> None:
        super().__init__()
        self.thread_id = thread_id

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread == self.thread_id and not str(record.msg).startswith("resume: "):
            record.msg = "resume: " + str(record.msg)
        return True


def rebuild(core: AgentCore, runner: ActionRunner, files, should_stop=lambda: False) -> ResumeReport:
    """Feed `files`' received packets through `core` (not steering) with `runner` (inline
    estimation, no sending, nothing re-recorded but the origin metadata), then hand the core
    what the recordings say of the plan (`MissionTranscript`, from both directions' packets).
    Stops early, keeping what it rebuilt, when `should_stop()` turns true."""
    report = ResumeReport(files=[Path(f) for f in files])
    t0 = time.monotonic()
    transcript = MissionTranscript()
    prefix = _Prefix(threading.get_ident())
    loggers = [logging.getLogger(n) for n in _PREFIXED_LOGGERS]
    for lg in loggers:
        lg.addFilter(prefix)
    uploads: list[dict] = []

    def heard(packet) -> bool:
        transcript.handle(packet.msg, core.target_system, packet.raw.direction)
        if packet.raw.direction != "in":
            return False
        report.packets += 1
        if not report.packets & 1023 and should_stop():
            report.error = "the agent is stopping"
            return True
        return False

    try:
        recording = open_recording(report.files, directions=("in", "out"))
        feed(core, runner, recording, on_packet=heard, finish=False)   # the dive in progress carries on live
        uploads = recording.records(channels.TOPIC_UPLOAD)
    except Exception as exc:  # a damaged recording must not stop the agent from going live
        report.error = f"{type(exc).__name__}: {exc}"
        log.error("reading the previous recordings failed: %s; keeping what was rebuilt", report.error)
    finally:
        for lg in loggers:
            lg.removeFilter(prefix)
    runner.run(core.handle(RecordedPlan(transcript.plan, transcript.upload_accepted, uploads), runner.clock_ns()))
    report.cycles, report.surfacings = len(core.cycles), core.surfacings
    report.hyperparameters = dict(core.hyperparameters)
    report.detector_state = core.detector.state.name
    report.dive_start_s = core.dive_start_s
    report.target_system = core.target_system
    report.intended_waypoints = len(waypoints(core.intended)) if core.intended else 0
    report.uploads = len(core.uploads)
    report.elapsed_s = time.monotonic() - t0
    return report


# ----------------------------------------------------------------------------- live glue
class Resumer:
    """Stands between the link and the live core until it knows what to resume (module docstring).

    `run_live` builds the core with steering off, passes `on_message` to the Link, calls
    `start()` once the link is up and `poll()` regularly. Without a log directory to resume
    from, the core goes live at once; otherwise packets are recorded and held (the core reads
    the autopilot's identity from them meanwhile) until the core says the identity is settled,
    then the matching recording (if any) is rebuilt in a thread and the held packets follow.
    The rebuilt records go to `views` (the status page), so it shows the whole mission.
    """

    def __init__(self, core: AgentCore, runner: ActionRunner, stop: asyncio.Event | None = None, *,
                 now_s: float | None = None, views=None):
        self.core = core
        self.runner = runner
        self.stop = stop
        self.live = False
        self.report: ResumeReport | None = None
        self.plan: ResumePlan | None = None
        self.views = views
        self._now_s = now_s
        self._deciding = False
        self._queue: deque = deque()
        config = core.config
        self.enabled = bool(config.log_dir is not None and config.resume and Path(config.log_dir).is_dir())

    def on_message(self, msg, packet: bytes, host_time_ns: int) -> None:
        if self.live:
            self.runner.run(self.core.handle(Telemetry(msg, packet), time.monotonic_ns()))
            return
        if self.runner.recorder is not None:
            self.runner.recorder.raw("in", packet, None)   # recorded on arrival, handled after the decision
        if len(self._queue) >= QUEUE_LIMIT:
            self._queue.popleft()
        self._queue.append((msg, packet))
        if self._deciding:
            return
        known = self.core.identity.known
        self.runner.run(self.core.handle(AutopilotSeen(msg), time.monotonic_ns()))
        if not known and self.core.identity.known:
            self.runner.run(self.core.handle(Tick(), time.monotonic_ns()))    # ask it who it is at once
        self.poll()

    def start(self) -> None:
        """Go live at once when there is nothing to resume from; else wait for the autopilot."""
        if not self.enabled:
            self._go_live()
        elif self.runner.recorder is not None:
            log.info("resume: waiting for the autopilot to tell which recording in %s is its own",
                     self.core.config.log_dir)

    def poll(self) -> None:
        """While waiting: the core's requests (only those: it steers nothing before it is live),
        and the decision once the identity is settled."""
        if self.live or self._deciding:
            return
        now_ns = time.monotonic_ns()
        if self.core.identity_settled(now_ns):
            self._decide()
        else:
            self.runner.run(self.core.handle(Tick(), now_ns))

    def _decide(self) -> None:
        self._deciding = True
        config, rec = self.core.config, self.runner.recorder
        try:
            self.plan = plan_resume(config.log_dir, now_s=time.time() if self._now_s is None else self._now_s,
                                    identity=self.core.identity, exclude_session=getattr(rec, "session_id", None))
        except Exception as exc:  # never let a bad directory stop the agent
            log.error("resume: cannot read %s: %s; starting fresh", config.log_dir, exc)
            self.plan = None
        if self.plan is None:
            log.info("resume: no recording of this autopilot (%s) to resume; starting fresh",
                     ", ".join(f"{k} {v}" for k, v in self.core.identity.to_metadata().items()))
            self._go_live()
            return
        if rec is not None:
            rec.add_metadata(RESUME_METADATA_NAME, {"sessions": ",".join(self.plan.session_ids)})
            rec.flush()  # a kill during the rebuild must not lose the chain
        log.info("resuming from %d earlier session(s) in %s (%s): %s", len(self.plan.sessions),
                 config.log_dir, self.plan.reason, ", ".join(f.name for f in self.plan.files))
        rebuilder = ActionRunner(self.core, self.runner.worker, clock_ns=time.monotonic_ns,
                                 recorder=_Rebuilt(rec, self.views), min_log_level=logging.WARNING)
        loop = asyncio.get_running_loop()
        should_stop = (lambda: self.stop.is_set()) if self.stop is not None else (lambda: False)
        fut = loop.run_in_executor(None, rebuild, self.core, rebuilder, self.plan.files, should_stop)
        fut.add_done_callback(self._done)

    def _done(self, fut) -> None:
        exc = fut.exception()
        self.report = ResumeReport(error=repr(exc)) if exc is not None else fut.result()
        self.report.sessions = self.plan.session_ids
        self.report.queued = len(self._queue)
        if exc is not None:
            log.error("resume failed: %r; carrying on live with what was rebuilt", exc)
        log.info("%s", self.report.describe())
        self._go_live()

    def _go_live(self) -> None:
        self.runner.run(self.core.handle(GoLive(), time.monotonic_ns()))
        self.runner.record_raw_in = False      # the held packets were recorded on arrival
        try:
            while self._queue:
                msg, packet = self._queue.popleft()
                self.runner.run(self.core.handle(Telemetry(msg, packet), time.monotonic_ns()))
        finally:
            self.runner.record_raw_in = True
            self.live = True


class _Rebuilt:
    """Where a rebuild's actions go: metadata (the frame origin) to the live recorder, records
    to the views (the status page shows the whole mission); the packets and records themselves
    the earlier run recorded."""

    def __init__(self, recorder, views) -> None:
        self._recorder, self._views = recorder, views

    def add_metadata(self, name: str, data: dict) -> None:
        if self._recorder is not None:
            self._recorder.add_metadata(name, data)

    def raw(self, *args) -> None:
        pass

    def record(self, topic: str, schema_name: str, obj: dict, publish_time_ns: int | None = None) -> None:
        if self._views is not None:
            self._views.record(topic, schema_name, obj, publish_time_ns)

    def rotate(self, reason: str) -> None:
        pass
