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
2. The newest session (by its last part's modification time) is resumed when it was
   written within `max_pause_s` (default 6 h) and, if `--target-system` is given, its
   autopilot (first autopilot HEARTBEAT it received) is that system. Otherwise the agent
   starts fresh: yesterday's mission or another vehicle is not today's.
3. A resumed session names the sessions it resumed in its "driftnav.resume" record (written
   and flushed before it reads them), so the chain is those still present, then it: a
   mission killed several times is rebuilt whole.

How (`rebuild`): the chain's received packets (`/mavlink/in`, authenticated ones only: with
signing on, the link never lets others reach the recorder) go through the agent's own
`on_message`, passive (nothing sent, no mission client), estimation inline and in order,
nothing recorded again -- exactly what replay does, into the live Agent object itself. So the
cycles, the hyperparameters, the latched autopilot, MISSION_CURRENT, the time mapping and the
detector's state come out as replay gives them, and an open dive (its DR restart point is the
last fix before the kill) carries on into the live stream. The intended plan is the chain's
latest complete mission download (MISSION_COUNT and items from the autopilot to us: what the
autopilot holds now is our compensated plan, not the intent); with `--mission`, the intent is
not uploaded again when the chain shows an accepted upload. Uploads come back from the chain's
`/driftnav/upload` records.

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

from agent.recording import channels
from agent.shell.link import COMPANION_COMPONENT, is_autopilot_heartbeat
from agent.recording.readers import DecodeStats, decode, iter_mcap_json, iter_mcap_raw, iter_raw, mcap_metadata
from agent.navigation.mission import PlanWatch
from agent.core.plans import item_from_msg, waypoints
from agent.recording.recorder import SESSION_METADATA_NAME

log = logging.getLogger("driftnav.agent")

RESUME_METADATA_NAME = "driftnav.resume"
MAX_PAUSE_S = 6 * 3600.0
_IDENTITY_SCAN_PACKETS = 20_000
_PREFIXED_LOGGERS = ("driftnav.agent", "driftnav.replay", "agent.recording.readers")


@dataclass(frozen=True)
class Session:
    """One earlier agent run in the log directory."""

    session_id: str
    files: tuple[Path, ...]           # parts in order
    modified_s: float                 # last part's mtime (Unix s)
    resumed: tuple[str, ...] = ()     # sessions it had resumed, oldest first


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
def find_sessions(log_dir, exclude_session: str | None = None) -> list[Session]:
    """The agent's sessions in `log_dir` (rule 1), oldest first by last modification."""
    groups: dict[str, list[tuple[int, Path]]] = {}
    resumed: dict[str, tuple[str, ...]] = {}
    for path in sorted(Path(log_dir).glob("*.mcap")):
        try:
            meta = mcap_metadata(path)
        except (OSError, ValueError) as exc:
            log.warning("resume: %s unreadable, left out: %s", path, exc)
            continue
        rec = meta.get(SESSION_METADATA_NAME)
        if not rec or "session" not in rec or rec["session"] == exclude_session:
            continue
        try:
            part = int(rec.get("part", 1))
        except ValueError:
            part = 1
        groups.setdefault(rec["session"], []).append((part, path))
        chain = meta.get(RESUME_METADATA_NAME, {}).get("sessions", "")
        if chain:
            resumed[rec["session"]] = tuple(s for s in chain.split(",") if s)
    out = []
    for sid, parts in groups.items():
        files = tuple(p for _, p in sorted(parts))
        out.append(Session(sid, files, max(p.stat().st_mtime for p in files), resumed.get(sid, ())))
    return sorted(out, key=lambda s: s.modified_s)


def session_autopilot(session: Session) -> int | None:
    """System id of the first autopilot HEARTBEAT the session received."""
    for k, (_, msg) in enumerate(decode(iter_mcap_raw(session.files[0]))):
        if is_autopilot_heartbeat(msg):
            return msg.get_srcSystem()
        if k >= _IDENTITY_SCAN_PACKETS:
            break
    return None


def plan_resume(log_dir, *, now_s: float, exclude_session: str | None = None, target_system: int | None = None,
                max_pause_s: float = MAX_PAUSE_S) -> ResumePlan | None:
    """The recordings to rebuild from (the module's rule), or None for a fresh start."""
    sessions = find_sessions(log_dir, exclude_session)
    if not sessions:
        return None
    newest = sessions[-1]
    pause = now_s - newest.modified_s
    if pause > max_pause_s:
        log.info("resume: newest recording %s was last written %.1f h ago (> %.1f h): starting fresh",
                 newest.files[-1].name, pause / 3600, max_pause_s / 3600)
        return None
    if target_system is not None:
        seen = session_autopilot(newest)
        if seen is not None and seen != target_system:
            log.info("resume: newest recording %s is of autopilot %d, not --target-system %d: starting fresh",
                     newest.files[-1].name, seen, target_system)
            return None
    by_id = {s.session_id: s for s in sessions}
    chain = [by_id[sid] for sid in newest.resumed if sid in by_id and sid != newest.session_id]
    missing = [sid for sid in newest.resumed if sid not in by_id]
    if missing:
        log.warning("resume: %d earlier session(s) of this mission are gone from %s: %s", len(missing),
                    log_dir, ", ".join(missing))
    chain.append(newest)
    return ResumePlan(tuple(chain), f"newest session {newest.session_id}, last written {pause:.0f} s ago")


# ----------------------------------------------------------------------------- rebuilding
class MissionObserver:
    """The intended plan and the uploads, as the recorded mission traffic tells them.

    Mirrors the agent's own reasoning with its `PlanWatch`: our uploads (MISSION_COUNT and
    items we sent, on /mavlink/out) and the autopilot's answers to them; every complete
    download (MISSION_COUNT and items the autopilot sent us) is classified like the live agent
    does -- "first" or "operator" make it the intent, "own" (one of our compensated plans read
    back) does not.
    """

    def __init__(self) -> None:
        self.plan: list | None = None
        self.upload_accepted = False
        self.watch = None
        self._down: tuple[int, dict] | None = None
        self._up: tuple[int, dict] | None = None

    def handle(self, msg, autopilot: int | None, direction: str) -> None:
        kind = msg.get_type()
        if kind not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK") or autopilot is None \
                or getattr(msg, "mission_type", 0) != 0:
            return
        if self.watch is None:
            self.watch = PlanWatch(autopilot, autopilot, COMPANION_COMPONENT)
        if direction == "out":
            if msg.get_srcComponent() != COMPANION_COMPONENT or msg.target_system != autopilot:
                return
            if kind == "MISSION_COUNT":
                self._up = (int(msg.count), {})
            elif kind != "MISSION_ACK" and self._up is not None:
                self._up = self._complete(self._up, msg, self.watch.own_upload_started)
            return
        if msg.get_srcSystem() != autopilot or msg.target_component not in (0, COMPANION_COMPONENT):
            return
        if kind == "MISSION_COUNT":
            self._down = (int(msg.count), {})
        elif kind == "MISSION_ACK":
            accepted = msg.type == 0
            self.upload_accepted |= accepted
            self.watch.own_upload_finished(accepted)
        elif self._down is not None:
            self._down = self._complete(self._down, msg, self._downloaded)

    @staticmethod
    def _complete(state, msg, done):
        count, items = state
        if 0 <= msg.seq < count:
            items[int(msg.seq)] = item_from_msg(msg)
        if len(items) < count:
            return state
        done([items[i] for i in range(count)])
        return None

    def _downloaded(self, items: list) -> None:
        verdict = self.watch.classify(items)
        if verdict in ("first", "operator") and waypoints(items):
            self.plan = items


class _OutOnly:
    """The live recorder as the rebuild sees it: sent packets pass, everything else is dropped."""

    def __init__(self, recorder) -> None:
        self._recorder = recorder

    def raw(self, direction: str, packet: bytes, publish_time_ns=None) -> None:
        if direction == "out":
            self._recorder.raw(direction, packet, publish_time_ns)

    def record(self, *args, **kwargs) -> None:
        pass

    def __getattr__(self, name):
        return getattr(self._recorder, name)


class _NoRawIn(_OutOnly):
    """The live recorder while queued packets are handed over: they were recorded on arrival."""

    def raw(self, direction: str, packet: bytes, publish_time_ns=None) -> None:
        if direction != "in":
            self._recorder.raw(direction, packet, publish_time_ns)

    def record(self, *args, **kwargs) -> None:
        self._recorder.record(*args, **kwargs)


class _Prefix(logging.Filter):
    """Prefix "resume: " to log lines of one thread (the rebuild's)."""

    def __init__(self, thread_id: int) -> None:
        super().__init__()
        self.thread_id = thread_id

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread == self.thread_id and not str(record.msg).startswith("resume: "):
            record.msg = "resume: " + str(record.msg)
        return True


def rebuild(agent, files, should_stop=lambda: False) -> ResumeReport:
    """Feed `files`' received packets through `agent` (already passive, inline, not recording).

    Sets the agent's intended plan / intent-upload flag and uploads from the recordings (see
    the module docstring). Stops early, keeping what it rebuilt, if `should_stop()` turns true.
    """
    report = ResumeReport(files=[Path(f) for f in files])
    t0 = time.monotonic()
    observer = MissionObserver()
    stats = DecodeStats()
    prefix = _Prefix(threading.get_ident())
    loggers = [logging.getLogger(n) for n in _PREFIXED_LOGGERS]
    for lg in loggers:
        lg.addFilter(prefix)
    try:
        for raw, msg in decode(iter_raw(report.files, directions=("in", "out")), stats=stats):
            if raw.direction == "in":
                agent.on_message(msg, raw.packet, raw.log_time_ns)
                report.packets += 1
            observer.handle(msg, agent.target_system, raw.direction)
            if not report.packets & 1023 and should_stop():
                report.error = "the agent is stopping"
                break
        for path in report.files:
            agent.uploads.extend(rec for _, rec in iter_mcap_json(path, channels.TOPIC_UPLOAD))
    except Exception as exc:  # a damaged recording must not stop the agent from going live
        report.error = f"{type(exc).__name__}: {exc}"
        log.error("reading the previous recordings failed: %s; keeping what was rebuilt", report.error)
    finally:
        for lg in loggers:
            lg.removeFilter(prefix)
    if observer.plan is not None and not agent.config.mission_file:
        agent.intended = observer.plan
    if observer.upload_accepted:
        agent._upload_intent_first = False
    det = agent.detector
    anchor = getattr(det, "_anchor", None)
    report.cycles, report.surfacings = len(agent.cycles), agent.surfacings
    report.hyperparameters = dict(agent.worker.estimator.hyperparameters_ or {})
    report.detector_state = det.state.name
    report.dive_start_s = anchor.time_s if det.state.name in ("DIVING", "CONFIRMING") and anchor else None
    report.target_system = agent.target_system
    report.intended_waypoints = len(waypoints(agent.intended)) if agent.intended else 0
    report.uploads = len(agent.uploads)
    report.elapsed_s = time.monotonic() - t0
    return report


# ----------------------------------------------------------------------------- live glue
class Resumer:
    """Stands between the link and a live Agent until the rebuild is done (module docstring).

    `run_live` passes `on_message` to the Link instead of `agent.on_message`, then calls
    `start()` once the link is up. With no earlier recording it is a pass-through.
    """

    def __init__(self, agent, recorder, stop: asyncio.Event | None = None, *, now_s: float | None = None):
        self.agent = agent
        self.recorder = recorder
        self.stop = stop
        self.live = True
        self.report: ResumeReport | None = None
        self._queue: deque = deque()
        self._saved = None
        self.plan: ResumePlan | None = None
        config = agent.config
        if config.log_dir is None or not getattr(config, "resume", True) or not Path(config.log_dir).is_dir():
            return
        try:
            self.plan = plan_resume(config.log_dir, now_s=time.time() if now_s is None else now_s,
                                    exclude_session=getattr(recorder, "session_id", None),
                                    target_system=config.target_system)
        except Exception as exc:  # never let a bad directory stop the agent
            log.error("resume: cannot read %s: %s; starting fresh", config.log_dir, exc)
        if self.plan is not None:
            self.live = False

    def on_message(self, msg, packet: bytes, host_time_ns: int) -> None:
        if self.live:
            self.agent.on_message(msg, packet, host_time_ns)
            return
        if self.recorder is not None:
            self.recorder.raw("in", packet, self.agent._publish_ns(msg))
        self._queue.append((msg, packet, host_time_ns))

    def start(self) -> None:
        """Begin the rebuild in a thread (no-op without a plan); the agent goes live when it ends."""
        if self.plan is None:
            return
        agent, rec = self.agent, self.recorder
        if rec is not None:
            rec.add_metadata(RESUME_METADATA_NAME, {"sessions": ",".join(self.plan.session_ids)})
            rec.flush()  # a kill during the rebuild must not lose the chain
        log.info("resuming from %d earlier session(s) in %s (%s): %s", len(self.plan.sessions),
                 agent.config.log_dir, self.plan.reason, ", ".join(f.name for f in self.plan.files))
        from agent.shell.runtime import inline_submit

        self._saved = (agent._send, agent.submit, agent.recorder)
        agent._send, agent.submit = None, inline_submit
        agent.recorder = _OutOnly(rec) if rec is not None else None
        loop = asyncio.get_running_loop()
        should_stop = (lambda: self.stop.is_set()) if self.stop is not None else (lambda: False)
        fut = loop.run_in_executor(None, rebuild, agent, self.plan.files, should_stop)
        fut.add_done_callback(self._done)

    def _done(self, fut) -> None:
        agent = self.agent
        agent._send, agent.submit, recorder = self._saved
        exc = fut.exception()
        self.report = ResumeReport(error=repr(exc)) if exc is not None else fut.result()
        self.report.sessions = self.plan.session_ids
        self.report.queued = len(self._queue)
        agent.recorder = _NoRawIn(recorder) if recorder is not None else None
        seq = getattr(agent, "_seq", None)
        if seq is not None:
            agent._seq = type(seq)()  # sequence numbers jump across the kill: not "late" packets
        try:
            while self._queue:
                agent.on_message(*self._queue.popleft())
        finally:
            agent.recorder = recorder
            self.live = True
        if exc is not None:
            log.error("resume failed: %r; carrying on live with what was rebuilt", exc)
        log.info("%s", self.report.describe())
