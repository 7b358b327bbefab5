"""Which mission transfer to run next: the agent's plan-scheduling policy as a pure state machine.

Theory of operation
-------------------
The agent shares the vehicle's one mission with the operator. Everything that decides what
the agent does with it lives here: the intended plan, verifying the vehicle's plan before
steering it, the compensated plan waiting to land, retries with back-off, and adopting an
operator's new plan. It does no I/O and reads no clock: feed it events with `handle(event,
now_s)`. It drives its `MissionClient` itself: it starts and cancels the transfers, hands the
client every message heard (`Heard`) and the time (`Tick`), and takes the client's outcomes
(`UploadComplete`, `OperationFailed` ...) as events of its own table. What it returns is what
its owner carries out, in order: `Transmit` (a message for the autopilot), `Note` (a log
line), `UploadOutcome` (an upload record), `IntentChanged` (compensate the adopted plan again).

State: the one transfer under way (`Op`). Every event goes through the one table `TABLE`
(agent.core.machine), keyed by (op, event type), which also says which op follows; an event
the table does not name for the current op is a bug of the caller and raises `SchedulerError`
naming both. After every event, when no transfer runs, the table's `Next` row starts one
(`_start_next`), in this order:

1. the intended plan's upload (a `--mission` file), once;
2. a download: while no plan is known (every `NO_PLAN_RETRY_S`), when `PlanWatch` saw a
   sign that someone changed the vehicle's plan, or when a compensated plan waits for the
   vehicle's plan to be verified (at every surfacing it is unverified again);
3. the compensated plan's upload, then its set-current.

One compensated plan at a time: a newer one replaces a waiting one, but never one whose
transfer is in flight; it then waits for that to end (a landed older plan beats none). A
failed attempt is retried `upload_retries` times, `upload_retry_s` x 1, 2, 4 ... later, the
vehicle's plan verified again first; a non-transient failure gives up at once.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

from agent.core.machine import ANY, ProtocolError, Table, Transition
from agent.core.plans import MissionItem, waypoints
from agent.navigation.mission import CurrentSet, DownloadComplete, MissionClient, OperationFailed, UploadComplete
from agent.navigation.plan_watch import ChangeSign, PlanWatch

DOWNLOAD_RETRY_S = 1.0        # after a failed download (the client's own 5 retries already spent)
NO_PLAN_RETRY_S = 10.0        # ask again for a plan while the vehicle holds none with waypoints
FOREIGN_UPLOAD_WAIT_S = 2.0   # let another peer's upload finish before checking the plan
INTENT_RETRY_S = 10.0         # after a failed upload of the intended plan


class SchedulerError(ProtocolError):
    """An event the scheduler's table does not name for the transfer under way."""


class Op(enum.Enum):
    IDLE = "idle"
    INTENT_UPLOAD = "intent upload"
    DOWNLOAD = "download"
    PLAN_UPLOAD = "plan upload"
    SET_CURRENT = "set current"


# ----------------------------------------------------------------------------- events in
@dataclass(frozen=True)
class Tick:
    """Time passed (timers: retries, checks, fetching a plan; the client's deadlines, which pass
    by `heard_until_s`, see `MissionClient.poll`)."""

    heard_until_s: float | None = None


@dataclass(frozen=True)
class Heard:
    """A message from the latched autopilot: `PlanWatch`'s signs of a foreign change, then the
    mission client's transfer replies."""

    msg: object


@dataclass(frozen=True)
class Next:
    """No transfer runs (after any event): start the next one that is due (the scheduler's own)."""


@dataclass(frozen=True)
class Surfaced:
    """The vehicle surfaced: verify its plan before steering it again."""


@dataclass(frozen=True)
class PlanReady:
    """A compensated plan (`SteeringPlan`) made at the surfacing at `time_s` for intent `version`."""

    plan: object
    time_s: float
    version: int


# ----------------------------------------------------------------------------- commands out
@dataclass(frozen=True)
class Transmit:
    """Send this message (the mission client's) to the autopilot."""

    msg: object


@dataclass(frozen=True)
class Note:
    level: int
    text: str


@dataclass(frozen=True)
class UploadOutcome:
    """One attempt at landing a compensated plan, for the upload record."""

    plan: object
    time_s: float
    ok: bool
    reason: str
    attempt: int
    gave_up: bool = False


@dataclass(frozen=True)
class IntentChanged:
    """The operator's plan was adopted as the intent: start a new recording part, compensate again."""

    version: int


@dataclass
class _PlanJob:
    plan: object
    time_s: float
    failures: int = 0
    due_s: float = 0.0
    uploaded: bool = False       # the items landed; only the current item is left to set


class MissionScheduler:
    """The plan policy for one autopilot (see the module docstring)."""

    def __init__(self, client: MissionClient, watch: PlanWatch, *, intended: list[MissionItem] | None = None,
                 upload_intent: bool = False, upload_retries: int = 3, upload_retry_s: float = 2.0):
        self.client = client
        self.watch = watch
        self.intended = intended
        self.intent_version = 0
        self.op = Op.IDLE
        self.upload_retries = upload_retries
        self.upload_retry_s = upload_retry_s
        self._upload_intent = upload_intent and intended is not None
        self._download_due_s = 0.0
        self._check_due_s = 0.0
        self._verified = False
        self._job: _PlanJob | None = None
        self._next_job: _PlanJob | None = None
        self._out: list = []

    @property
    def busy(self) -> bool:
        return self.op is not Op.IDLE

    def handle(self, event, now_s: float) -> list:
        """The one entry point: apply `event`, start the next transfer if none runs, and take the
        client's outcomes in turn. Time passing polls the client first; a message heard goes to
        the client after the plan watch saw it."""
        kind = type(event)
        out = self._carry(self.client.poll(now_s, event.heard_until_s), now_s) if kind is Tick else []
        out += self._step(event, now_s)
        if kind is Heard:
            out += self._carry(self.client.handle(event.msg, now_s), now_s)
        return out

    def _step(self, event, now_s: float) -> list:
        row = TABLE.step(self.op, type(event))
        self._out = []
        TABLE.run(self, row, event, now_s)
        if self.op is Op.IDLE:
            TABLE.fire(self, Next, Next(), now_s)
        out, self._out = self._out, []
        return self._carry([], now_s, out)

    def _carry(self, msgs: list, now_s: float, out: list | None = None) -> list:
        """`out` and the client's messages `msgs`, then what its outcomes lead to (each an event)."""
        out = (out or []) + [Transmit(m) for m in msgs]
        for ev in self.client.take_events():
            out += self._step(ev, now_s)
        return out

    def _transmit(self, msgs: list) -> None:
        self._out += [Transmit(m) for m in msgs]

    # ----------------------------------------------------------------- handlers
    def _note(self, level: int, text: str) -> None:
        self._out.append(Note(level, text))

    def _nothing(self, event, now_s: float) -> None:
        pass

    def _heard(self, event: Heard, now_s: float) -> None:
        pending = self.watch.check is not None
        sign = self.watch.handle(event.msg)
        if sign is not None:
            self._change_sign(sign, pending, now_s)

    def _change_sign(self, sign: ChangeSign, pending: bool, now_s: float) -> None:
        if not pending:
            self._note(logging.INFO, f"mission: {sign.text}; checking the vehicle's plan")
        self._verified = False
        if sign.kind == "foreign_upload":
            self._check_due_s = max(self._check_due_s, now_s + FOREIGN_UPLOAD_WAIT_S)
        elif sign.kind == "foreign_ack" and self.watch.uploading is not None and self.busy:
            self._note(logging.WARNING, "mission: another peer's upload landed during ours; cancelling ours")
            self._transmit(self.client.cancel(now_s))

    def _surfaced(self, event: Surfaced, now_s: float) -> None:
        self.watch.request("surfacing")
        self._verified = False

    def _plan_ready(self, event: PlanReady, now_s: float) -> None:
        if event.version != self.intent_version:
            return  # made for a plan the operator has since replaced
        job = _PlanJob(event.plan, event.time_s)
        if self.op in (Op.PLAN_UPLOAD, Op.SET_CURRENT):
            if self._next_job is not None:
                self._note(logging.WARNING, f"compensated plan of t={self._next_job.time_s:.0f} s replaced by a "
                                            f"newer one before it started")
            self._next_job = job
            return
        if self._job is not None:
            self._note(logging.WARNING, f"compensated plan of t={self._job.time_s:.0f} s replaced by a newer one "
                                        f"before it landed")
        self._job = job

    def _intent_uploaded(self, event: UploadComplete, now_s: float) -> None:
        self.watch.own_upload_finished(True)
        self._note(logging.INFO, f"intended mission uploaded ({event.count} items)")

    def _intent_failed(self, event: OperationFailed, now_s: float) -> None:
        self.watch.own_upload_finished(False)
        self._upload_intent = True
        self._check_due_s = max(self._check_due_s, now_s + INTENT_RETRY_S)
        self._note(logging.ERROR, f"intended mission upload failed: {event.reason}; trying again in "
                                  f"{INTENT_RETRY_S:.0f} s")

    def _downloaded(self, event: DownloadComplete, now_s: float) -> None:
        items = list(event.items)
        verdict = self.watch.classify(items)
        n = len(waypoints(items))
        self._verified = True
        if verdict == "operator":
            self._note(logging.WARNING, f"mission: the vehicle's plan was changed by someone else ({len(items)} "
                                        f"items, {n} waypoints, not one of the agent's uploads): adopted as the "
                                        f"intended plan")
            self.intended = items if n else None
            self.intent_version += 1
            if self._job is not None:
                self._note(logging.WARNING, f"dropping the compensated plan of t={self._job.time_s:.0f} s: it was "
                                            f"made for the previous plan")
            self._job = self._next_job = None
            self._out.append(IntentChanged(self.intent_version))
        elif self.intended is None and n:
            self.intended = items
            self._note(logging.INFO, f"mission downloaded: {n} waypoints are the intended plan")
        if self.intended is None:
            if verdict != "own":
                self._note(logging.WARNING, "autopilot mission has no waypoints; nothing to compensate yet")
            self._download_due_s = now_s + NO_PLAN_RETRY_S

    def _download_failed(self, event: OperationFailed, now_s: float) -> None:
        self._note(logging.WARNING, f"mission download failed: {event.reason}; the agent keeps going")
        self._download_due_s = now_s + DOWNLOAD_RETRY_S
        self._check_due_s = max(self._check_due_s, now_s + DOWNLOAD_RETRY_S)
        if self._job is not None and not self._job.uploaded and not self._verified:
            self._attempt_failed(f"cannot verify the vehicle's plan before uploading ({event.reason})", True, now_s)

    def _plan_uploaded(self, event: UploadComplete, now_s: float) -> None:
        self.watch.own_upload_finished(True)
        self._job.uploaded = True
        self._transmit(self.client.start_set_current(self._job.plan.next_seq, now_s))

    def _plan_upload_failed(self, event: OperationFailed, now_s: float) -> None:
        self.watch.own_upload_finished(False)
        self._attempt_failed(f"upload: {event.reason}", event.transient, now_s)

    def _current_set(self, event: CurrentSet, now_s: float) -> None:
        job = self._job
        self._job, self._next_job = self._next_job, None
        plan = job.plan
        self._out.append(UploadOutcome(plan, job.time_s, True, "", job.failures + 1))
        moved = ", ".join(f"#{s} {math.hypot(*(a.aim_en_m - a.target_en_m)):.0f} m"
                          for s, a in zip(plan.moved_seqs, plan.aims))
        self._note(logging.INFO, f"waypoints uploaded: {len(plan.moved_seqs)} moved ({moved}), heading for "
                                 f"#{plan.next_seq}" + (f" (attempt {job.failures + 1})" if job.failures else ""))

    def _set_current_failed(self, event: OperationFailed, now_s: float) -> None:
        self._attempt_failed(f"set_current: {event.reason}", event.transient, now_s)

    def _attempt_failed(self, reason: str, transient: bool, now_s: float) -> None:
        job = self._job
        job.failures += 1
        give_up = not transient or job.failures > self.upload_retries
        self._out.append(UploadOutcome(job.plan, job.time_s, False, reason, job.failures, give_up))
        if give_up or self._next_job is not None:
            self._job, self._next_job = self._next_job, None
            self._note(logging.ERROR, f"compensated plan of t={job.time_s:.0f} s "
                                      f"{'abandoned' if give_up else 'superseded by a newer one'} after "
                                      f"{job.failures} attempt(s): {reason}")
            return
        delay = self.upload_retry_s * 2 ** (job.failures - 1)
        job.due_s = now_s + delay
        if not job.uploaded:
            self._verified = False
            self._check_due_s = max(self._check_due_s, job.due_s)
        self._note(logging.WARNING, f"compensated plan upload failed (attempt {job.failures} of "
                                    f"{self.upload_retries + 1}): {reason}; retrying in {delay:.0f} s")

    # ----------------------------------------------------------------- what next
    def _start_next(self, event: Next, now_s: float) -> None:
        if self._upload_intent and now_s >= self._check_due_s:
            self._upload_intent = False
            self.op = Op.INTENT_UPLOAD
            self.watch.own_upload_started(self.intended)
            self._transmit(self.client.start_upload(list(self.intended), now_s))
            return
        job = self._job
        verify = job is not None and not job.uploaded and not self._verified
        if (self.intended is None and now_s >= self._download_due_s) or \
                ((self.watch.check is not None or verify) and now_s >= self._check_due_s):
            self.op = Op.DOWNLOAD
            self._transmit(self.client.start_download(now_s))
            return
        if job is not None and now_s >= job.due_s and (job.uploaded or self._verified):
            if job.uploaded:
                self.op = Op.SET_CURRENT
                self._transmit(self.client.start_set_current(job.plan.next_seq, now_s))
            else:
                self.op = Op.PLAN_UPLOAD
                self.watch.own_upload_started(job.plan.items)
                self._transmit(self.client.start_upload(list(job.plan.items), now_s))


# (op, event type) -> the op that follows and the handler. The whole policy is in this table.
_STARTS = (Op.IDLE, Op.INTENT_UPLOAD, Op.DOWNLOAD, Op.PLAN_UPLOAD, Op.SET_CURRENT)
TABLE = Table("mission scheduler", (
    Transition(ANY, Tick, (), "_nothing"),
    Transition(ANY, Heard, (), "_heard"),
    Transition(ANY, Surfaced, (), "_surfaced"),
    Transition(ANY, PlanReady, (), "_plan_ready"),
    Transition(Op.IDLE, Next, _STARTS, "_start_next"),   # whichever transfer is due, or none
    Transition(Op.INTENT_UPLOAD, UploadComplete, (Op.IDLE,), "_intent_uploaded"),
    Transition(Op.INTENT_UPLOAD, OperationFailed, (Op.IDLE,), "_intent_failed"),
    Transition(Op.DOWNLOAD, DownloadComplete, (Op.IDLE,), "_downloaded"),
    Transition(Op.DOWNLOAD, OperationFailed, (Op.IDLE,), "_download_failed"),
    Transition(Op.PLAN_UPLOAD, UploadComplete, (Op.SET_CURRENT,), "_plan_uploaded"),
    Transition(Op.PLAN_UPLOAD, OperationFailed, (Op.IDLE,), "_plan_upload_failed"),
    Transition(Op.SET_CURRENT, CurrentSet, (Op.IDLE,), "_current_set"),
    Transition(Op.SET_CURRENT, OperationFailed, (Op.IDLE,), "_set_current_failed"),
), state_attr="op", error=SchedulerError)
