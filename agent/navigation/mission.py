"""The companion's MAVLink mission client as a pure state machine (bring your own I/O).

Theory of operation
-------------------
`MissionClient` speaks the MAVLink mission protocol (https://mavlink.io/en/services/mission.html)
to one autopilot. It never touches a socket or a clock: the shell feeds it every received
message with `handle(msg, now_s)`, calls `poll(now_s)` regularly (or at `next_deadline_s`),
and sends whatever pymavlink message objects these return. Commands (`start_upload`,
`start_download`, `start_clear`, `start_set_current`, `cancel`) also return the messages to
send. Outcomes are queued as events and collected with `take_events()`:
`UploadComplete`, `DownloadComplete`, `Cleared`, `CurrentSet`, `OperationFailed`.
`agent.navigation.plan_watch.PlanWatch` tells an operator's plan change from the agent's own uploads.

Rules of this module:

1. One operation at a time. A command issued while another runs fails at once with
   `OperationFailed(op, "busy: ...")`; the running one is not disturbed.
2. Only messages from the target system and addressed to us (own ids, 0 = broadcast) whose
   `mission_type` equals ours are considered; everything else is ignored silently, as are
   messages that mean nothing in the current state (a late duplicate, a stream).
3. `TABLE` (agent.core.machine) is the whole protocol: (state, message type or command) -> the
   states that may follow and the handler. A command is a row from IDLE (a command without a
   row is refused as busy, rule 1); a message without a row means nothing in that state (rule
   2). A handler either moves the machine on (and resets the retry counter) or leaves it where
   it is; a timeout resends or fails (rule 4); a cancel ends the operation.
4. Every message that expects an answer arms a deadline. When it passes, the message is
   resent; after `max_retries` resends without progress the operation fails (spec
   "Timeouts and Retries": 1500 ms default, 250 ms while waiting for mission items, 5 retries).
   A deadline passes by the arrival time of what was heard, not by the time it is handled
   (`poll(now_s, heard_until_s)`): a client that falls behind its input never times out an
   answer that came in time.
5. A MISSION_ACK carrying an error ends the operation (spec: errors are unrecoverable), with
   one exception: MAV_MISSION_INVALID_SEQUENCE is ignored, because ArduPilot answers an
   out-of-sequence item with that NACK instead of re-requesting and keeps the upload going
   (mavlink.io "ArduPilot ... A MISSION_ACK returning an error value (NACK) does not terminate
   the upload"); our deadline or the vehicle's re-request carries on.

Upload: MISSION_COUNT -> (MISSION_REQUEST_INT | legacy MISSION_REQUEST)(seq) -> MISSION_ITEM_INT
(seq), any order the vehicle asks, repeats answered again -> MISSION_ACK. Download:
MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) -> items (a wrong seq is
re-requested) -> our MISSION_ACK. Clear: MISSION_CLEAR_ALL -> MISSION_ACK. Set current:
COMMAND_LONG MAV_CMD_DO_SET_MISSION_CURRENT (or legacy MISSION_SET_CURRENT) -> MISSION_CURRENT
with that seq or an accepting COMMAND_ACK.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace

from agent.core.machine import ProtocolError, Table, Transition
from agent.core.mavlink import mavlink
from agent.core.plans import MissionItem, item_from_msg, item_to_msg

DEFAULT_TIMEOUT_S = 1.5     # spec: "Timeout (default): 1500 ms"
ITEM_TIMEOUT_S = 0.25       # spec: "Timeout (mission items): 250 ms"
MAX_RETRIES = 5             # spec: "Retries (max): 5"

_RESULT_NAMES = {k: v.name for k, v in mavlink.enums["MAV_MISSION_RESULT"].items()}
# NACKs worth retrying: a generic error (ArduPilot's answer to a momentary storage failure), a
# vehicle busy with another peer's transfer, an operation cancelled by the vehicle.
TRANSIENT_RESULTS = frozenset({mavlink.MAV_MISSION_ERROR, mavlink.MAV_MISSION_DENIED,
                               mavlink.MAV_MISSION_OPERATION_CANCELLED})
_TRANSIENT_MAV_RESULTS = frozenset({mavlink.MAV_RESULT_TEMPORARILY_REJECTED})
_MAV_RESULT_NAMES = {k: v.name for k, v in mavlink.enums["MAV_RESULT"].items()}


def mission_result_name(code: int) -> str:
    return _RESULT_NAMES.get(code, f"MAV_MISSION_RESULT({code})")


# --------------------------------------------------------------------------- events


@dataclass(frozen=True)
class UploadComplete:
    count: int


@dataclass(frozen=True)
class DownloadComplete:
    items: tuple[MissionItem, ...]


@dataclass(frozen=True)
class Cleared:
    pass


@dataclass(frozen=True)
class CurrentSet:
    seq: int


@dataclass(frozen=True)
class OperationFailed:
    """`op` failed for `reason`. `result`: the MAV_MISSION_RESULT (or, for set_current, MAV_RESULT)
    of a NACK, None otherwise. `transient`: worth retrying later (timeouts, cancels, a busy or
    momentarily failing vehicle); False for a NACK that will come again (the plan is refused)."""

    op: str
    reason: str
    result: int | None = None
    transient: bool = True


Event = UploadComplete | DownloadComplete | Cleared | CurrentSet | OperationFailed


class State(enum.Enum):
    IDLE = "IDLE"
    UPLOAD = "UPLOAD"                   # sent MISSION_COUNT; answering requests until the ACK
    DOWNLOAD_COUNT = "DOWNLOAD_COUNT"   # sent MISSION_REQUEST_LIST; awaiting MISSION_COUNT
    DOWNLOAD_ITEMS = "DOWNLOAD_ITEMS"   # requesting items one by one
    CLEAR = "CLEAR"                     # sent MISSION_CLEAR_ALL; awaiting MISSION_ACK
    SET_CURRENT = "SET_CURRENT"         # awaiting MISSION_CURRENT / COMMAND_ACK


_OP_NAMES = {
    State.UPLOAD: "upload",
    State.DOWNLOAD_COUNT: "download",
    State.DOWNLOAD_ITEMS: "download",
    State.CLEAR: "clear",
    State.SET_CURRENT: "set_current",
}

class MissionError(ProtocolError):
    """A transition the mission client's table does not have (a bug of the client itself)."""


_BUSY = tuple(_OP_NAMES)
_TRANSFERS = (State.UPLOAD, State.DOWNLOAD_COUNT, State.DOWNLOAD_ITEMS)   # a cancel tells the vehicle
# The protocol: (state, received message type or command) -> the states that may follow and the
# handler. A message not listed is ignored in that state; a command not listed is refused (busy).
TABLE = Table("mission client", (
    Transition(State.IDLE, "start_upload", (State.UPLOAD,), "_begin_upload"),
    Transition(State.IDLE, "start_download", (State.DOWNLOAD_COUNT,), "_begin_download"),
    Transition(State.IDLE, "start_clear", (State.CLEAR,), "_begin_clear"),
    Transition(State.IDLE, "start_set_current", (State.SET_CURRENT,), "_begin_set_current"),
    Transition(State.UPLOAD, "MISSION_REQUEST_INT", (State.UPLOAD,), "_upload_on_request"),
    Transition(State.UPLOAD, "MISSION_REQUEST", (State.UPLOAD,), "_upload_on_request"),
    Transition(State.UPLOAD, "MISSION_ACK", (State.UPLOAD, State.IDLE), "_upload_on_ack"),
    Transition(State.DOWNLOAD_COUNT, "MISSION_COUNT", (State.DOWNLOAD_ITEMS, State.IDLE), "_download_on_count"),
    Transition(State.DOWNLOAD_COUNT, "MISSION_ACK", (State.DOWNLOAD_COUNT, State.IDLE), "_on_nack"),
    Transition(State.DOWNLOAD_ITEMS, "MISSION_ITEM_INT", (State.DOWNLOAD_ITEMS, State.IDLE), "_download_on_item"),
    Transition(State.DOWNLOAD_ITEMS, "MISSION_ITEM", (State.DOWNLOAD_ITEMS, State.IDLE), "_download_on_item"),
    Transition(State.DOWNLOAD_ITEMS, "MISSION_ACK", (State.DOWNLOAD_ITEMS, State.IDLE), "_on_nack"),
    Transition(State.CLEAR, "MISSION_ACK", (State.CLEAR, State.IDLE), "_clear_on_ack"),
    Transition(State.SET_CURRENT, "MISSION_CURRENT", (State.SET_CURRENT, State.IDLE), "_set_current_on_current"),
    Transition(State.SET_CURRENT, "COMMAND_ACK", (State.SET_CURRENT, State.IDLE), "_set_current_on_command_ack"),
    *(Transition(s, "timeout", (s, State.IDLE), "_on_timeout") for s in _BUSY),
    *(Transition(s, "cancel", (State.IDLE,), "_cancel_transfer" if s in _TRANSFERS else "_cancel_quietly")
      for s in _BUSY),
    Transition(State.IDLE, "cancel", (), "_no_operation"),
), error=MissionError)

# Messages carrying a mission_type field that must match ours.
_TYPED = {"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_COUNT",
          "MISSION_ITEM_INT", "MISSION_ITEM"}


@dataclass
class _Op:
    """Book-keeping of the running operation (reset for each new one)."""

    name: str = ""                         # the operation ("upload", "download", ...) as events name it
    deadline_s: float = 0.0
    retries: int = 0
    items: list[MissionItem] = field(default_factory=list)   # upload: to send; download: got
    count: int = 0
    last_sent_seq: int | None = None       # upload: last item sent (resent on timeout)
    sent_last_item: bool = False           # upload: item count-1 has gone out at least once
    seq: int = 0                           # set_current target
    confirmation: int = 0                  # COMMAND_LONG retransmission counter
    note: str = ""                         # detail appended to a timeout's reason


class MissionClient:
    """Mission protocol client for one target autopilot (see module docstring)."""

    def __init__(self, target_system: int, target_component: int = 1, *,
                 own_system: int | None = None, own_component: int = 191,
                 mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
                 timeout_s: float = DEFAULT_TIMEOUT_S, item_timeout_s: float = ITEM_TIMEOUT_S,
                 max_retries: int = MAX_RETRIES, set_current_by_command: bool = True):
        self.target_system = target_system
        self.target_component = target_component
        # A companion computer shares its vehicle's system id by default.
        self.own_system = target_system if own_system is None else own_system
        self.own_component = own_component
        self.mission_type = mission_type
        self.timeout_s = timeout_s
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.set_current_by_command = set_current_by_command
        self.state = State.IDLE
        self.current_seq: int | None = None   # last MISSION_CURRENT.seq seen from the target
        self._op = _Op()
        self._events: list[Event] = []

    # ------------------------------------------------------------------ entry points

    def handle(self, msg, now_s: float) -> list:
        """Feed one received message; return the messages to send in reply."""
        kind = msg.get_type()
        if not self._accepts(msg, kind):
            return []
        if kind == "MISSION_CURRENT":
            self.current_seq = int(msg.seq)
        row = TABLE.row(self.state, kind)
        if row is None:
            return []
        return TABLE.run(self, row, msg, now_s)

    def poll(self, now_s: float, heard_until_s: float | None = None) -> list:
        """Resend on a passed deadline, or fail after `max_retries` resends.

        `heard_until_s`: every message that arrived before this time has been handled (the
        arrival time of the newest handled message while older input still waits to be read;
        `now_s`, the default, when the caller is caught up). A deadline counts as passed only
        once this is past it, so an answer that arrived in time but waits behind a backlog is
        never taken for a timeout (ArduPilot stretches its own mission timeout by its stream
        slowdown for the same reason: MissionItemProtocol.cpp, 1000 ms +
        get_stream_slowdown_ms()). Resends are armed from `now_s`, when they go out.
        """
        heard_s = now_s if heard_until_s is None else min(now_s, heard_until_s)
        if self.state is State.IDLE or heard_s < self._op.deadline_s:
            return []
        return TABLE.fire(self, "timeout", now_s)

    @property
    def next_deadline_s(self) -> float | None:
        """When `poll` next has work to do (None when idle)."""
        return None if self.state is State.IDLE else self._op.deadline_s

    @property
    def busy(self) -> bool:
        return self.state is not State.IDLE

    def take_events(self) -> list[Event]:
        """Return and forget the events produced since the last call."""
        events, self._events = self._events, []
        return events

    # ------------------------------------------------------------------ commands

    def start_upload(self, items: list[MissionItem], now_s: float) -> list:
        """Upload `items` (item 0 = home, `seq` equal to list index)."""
        row = self._command("start_upload", "upload")
        if row is None:
            return []
        for k, it in enumerate(items):
            if it.seq != k:
                raise ValueError(f"start_upload: items[{k}].seq is {it.seq}, expected {k}")
        return TABLE.run(self, row, items, now_s)

    def start_download(self, now_s: float) -> list:
        row = self._command("start_download", "download")
        return [] if row is None else TABLE.run(self, row, now_s)

    def start_clear(self, now_s: float) -> list:
        row = self._command("start_clear", "clear")
        return [] if row is None else TABLE.run(self, row, now_s)

    def start_set_current(self, seq: int, now_s: float) -> list:
        row = self._command("start_set_current", "set_current")
        if row is None:
            return []
        if seq < 0:
            raise ValueError(f"start_set_current: seq {seq} is negative")
        return TABLE.run(self, row, seq, now_s)

    def cancel(self, now_s: float) -> list:
        """Abandon the running operation (OperationFailed(op, 'cancelled')).

        Upload/download send MISSION_ACK MAV_MISSION_OPERATION_CANCELLED (spec "Canceling
        Operations"); the others have nothing to tell the vehicle.
        """
        return TABLE.fire(self, "cancel", now_s)

    def _begin_upload(self, items: list[MissionItem], now_s: float) -> list:
        self._begin("upload", now_s)
        self._op.items = list(items)
        self._op.count = len(items)
        return [self._count_msg()]

    def _begin_download(self, now_s: float) -> list:
        self._begin("download", now_s)
        return [self._request_list_msg()]

    def _begin_clear(self, now_s: float) -> list:
        self._begin("clear", now_s)
        return [self._clear_msg()]

    def _begin_set_current(self, seq: int, now_s: float) -> list:
        self._begin("set_current", now_s)
        self._op.seq = seq
        return [self._set_current_msg()]

    def _cancel_transfer(self, now_s: float) -> list:
        out = [self._ack_msg(mavlink.MAV_MISSION_OPERATION_CANCELLED)]
        self._fail("cancelled")
        return out

    def _cancel_quietly(self, now_s: float) -> list:
        self._fail("cancelled")
        return []

    def _no_operation(self, now_s: float) -> list:
        return []

    # ------------------------------------------------------------------ upload

    def _upload_on_request(self, msg, now_s: float) -> list:
        seq = int(msg.seq)
        if not 0 <= seq < self._op.count:
            # Stale (e.g. from an upload we cancelled and restarted): unanswerable, so ignored;
            # if the vehicle insists, the timeout reports it.
            self._op.note = f"; last {msg.get_type()} seq {seq} out of range (count {self._op.count})"
            return []
        self._op.last_sent_seq = seq
        self._op.sent_last_item |= seq == self._op.count - 1
        self._progress(now_s)
        return [self._item_msg(seq)]

    def _upload_on_ack(self, msg, now_s: float) -> list:
        if msg.type == mavlink.MAV_MISSION_ACCEPTED:
            if self._op.count == 0 or self._op.sent_last_item:
                self._finish(UploadComplete(self._op.count))
            # else: an ACCEPTED before the last item went out is a stale ACK; ignore it.
            return []
        if msg.type == mavlink.MAV_MISSION_INVALID_SEQUENCE:
            return []
        return self._on_nack(msg, now_s)

    # ------------------------------------------------------------------ download

    def _download_on_count(self, msg, now_s: float) -> list:
        self._op.count = int(msg.count)
        if self._op.count == 0:
            self._finish(DownloadComplete(()))
            return [self._ack_msg(mavlink.MAV_MISSION_ACCEPTED)]
        self.state = State.DOWNLOAD_ITEMS
        self._progress(now_s)
        return [self._request_msg(0)]

    def _download_on_item(self, msg, now_s: float) -> list:
        expected = len(self._op.items)
        if int(msg.seq) != expected:
            # Spec: an out-of-sequence item is dropped and the expected one re-requested.
            self._arm(now_s)
            return [self._request_msg(expected)]
        self._op.items.append(item_from_msg(msg))
        if len(self._op.items) == self._op.count:
            self._finish(DownloadComplete(tuple(self._op.items)))
            return [self._ack_msg(mavlink.MAV_MISSION_ACCEPTED)]
        self._progress(now_s)
        return [self._request_msg(expected + 1)]

    # ------------------------------------------------------------------ clear / set current

    def _clear_on_ack(self, msg, now_s: float) -> list:
        if msg.type == mavlink.MAV_MISSION_ACCEPTED:
            self._finish(Cleared())
            return []
        return self._on_nack(msg, now_s)

    def _set_current_on_current(self, msg, now_s: float) -> list:
        if int(msg.seq) == self._op.seq:
            self._finish(CurrentSet(self._op.seq))
        return []

    def _set_current_on_command_ack(self, msg, now_s: float) -> list:
        if msg.command != mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return []
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            self._finish(CurrentSet(self._op.seq))
        elif msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
            name = _MAV_RESULT_NAMES.get(msg.result, f"MAV_RESULT({msg.result})")
            self._fail(f"COMMAND_ACK {name} for MAV_CMD_DO_SET_MISSION_CURRENT seq "
                       f"{self._op.seq} in state {self.state.value}", int(msg.result),
                       msg.result in _TRANSIENT_MAV_RESULTS)
        return []

    # ------------------------------------------------------------------ shared

    def _on_nack(self, msg, now_s: float) -> list:
        if msg.type in (mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_INVALID_SEQUENCE):
            return []    # stale ACK of an earlier operation / ArduPilot's recoverable NACK
        self._fail(f"MISSION_ACK {mission_result_name(msg.type)} in state {self.state.value}", int(msg.type),
                   msg.type in TRANSIENT_RESULTS)
        return []

    def _accepts(self, msg, kind: str) -> bool:
        if msg.get_srcSystem() != self.target_system or msg.get_srcComponent() != self.target_component:
            return False    # only the autopilot itself (e.g. not a gimbal or camera of its system)
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.own_system) or tc not in (0, self.own_component):
            return False
        if kind in _TYPED and getattr(msg, "mission_type", 0) != self.mission_type:
            return False
        return True

    def _command(self, command: str, op: str):
        """The table's row for a command; None (and OperationFailed "busy") while another runs."""
        row = TABLE.row(self.state, command)
        if row is None:
            self._events.append(OperationFailed(
                op, f"busy: {_OP_NAMES[self.state]} in progress (state {self.state.value})"))
        return row

    def _begin(self, op: str, now_s: float) -> None:
        """A new operation (the table has entered its first state)."""
        self._op = _Op(op)
        self._arm(now_s)

    def _arm(self, now_s: float) -> None:
        wait = self.item_timeout_s if self.state is State.DOWNLOAD_ITEMS else self.timeout_s
        self._op.deadline_s = now_s + wait

    def _progress(self, now_s: float) -> None:
        self._op.retries = 0
        self._arm(now_s)

    def _finish(self, event: Event) -> None:
        self._events.append(event)
        self.state = State.IDLE
        self._op = _Op()

    def _fail(self, reason: str, result: int | None = None, transient: bool = True) -> None:
        self._finish(OperationFailed(self._op.name, reason, result, transient))

    def _on_timeout(self, now_s: float) -> list:
        """A deadline passed: resend, or fail after `max_retries` resends."""
        if self._op.retries >= self.max_retries:
            waiting = {
                State.UPLOAD: "MISSION_REQUEST/MISSION_ACK",
                State.DOWNLOAD_COUNT: "MISSION_COUNT",
                State.DOWNLOAD_ITEMS: f"MISSION_ITEM_INT seq {len(self._op.items)}",
                State.CLEAR: "MISSION_ACK",
                State.SET_CURRENT: f"MISSION_CURRENT seq {self._op.seq}",
            }[self.state]
            self._fail(f"timeout: no {waiting} after {self.max_retries} retries "
                       f"in state {self.state.value}{self._op.note}")
            return []
        self._op.retries += 1
        out = self._resend()
        self._arm(now_s)
        return out

    def _resend(self) -> list:
        if self.state is State.UPLOAD:
            if self._op.last_sent_seq is None:
                return [self._count_msg()]
            return [self._item_msg(self._op.last_sent_seq)]
        if self.state is State.DOWNLOAD_COUNT:
            return [self._request_list_msg()]
        if self.state is State.DOWNLOAD_ITEMS:
            return [self._request_msg(len(self._op.items))]
        if self.state is State.CLEAR:
            return [self._clear_msg()]
        self._op.confirmation = min(self._op.confirmation + 1, 255)
        return [self._set_current_msg()]

    # ------------------------------------------------------------------ outgoing messages

    def _count_msg(self):
        return mavlink.MAVLink_mission_count_message(
            self.target_system, self.target_component, self._op.count, self.mission_type)

    def _item_msg(self, seq: int):
        item = self._op.items[seq]
        if item.mission_type != self.mission_type:
            item = replace(item, mission_type=self.mission_type)
        return item_to_msg(item, self.target_system, self.target_component)

    def _request_list_msg(self):
        return mavlink.MAVLink_mission_request_list_message(
            self.target_system, self.target_component, self.mission_type)

    def _request_msg(self, seq: int):
        return mavlink.MAVLink_mission_request_int_message(
            self.target_system, self.target_component, seq, self.mission_type)

    def _ack_msg(self, result: int):
        return mavlink.MAVLink_mission_ack_message(
            self.target_system, self.target_component, result, self.mission_type)

    def _clear_msg(self):
        return mavlink.MAVLink_mission_clear_all_message(
            self.target_system, self.target_component, self.mission_type)

    def _set_current_msg(self):
        if self.set_current_by_command:
            return mavlink.MAVLink_command_long_message(
                self.target_system, self.target_component,
                mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, self._op.confirmation,
                float(self._op.seq), 0, 0, 0, 0, 0, 0)
        return mavlink.MAVLink_mission_set_current_message(
            self.target_system, self.target_component, self._op.seq)


# --------------------------------------------------------------------------- whose plan is it?
