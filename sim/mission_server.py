"""The simulated autopilot's MAVLink mission server, a pure state machine like ArduSub's.

`MissionServer.handle(msg, now_s)` takes one received pymavlink message and returns the
messages to send; `poll(now_s)` drives re-requests and the upload timeout. It holds the
vehicle's mission `items` (item 0 is always the vehicle's current home, as ArduPilot reports
it), `version` (incremented whenever a new mission lands: completed upload, empty upload,
clear) and `current_seq`.

Behaviour (mavlink.io mission protocol; ArduPilot GCS_MAVLink/MissionItemProtocol.cpp where
the spec leaves a choice):
- Upload: MISSION_COUNT -> MISSION_REQUEST(seq) (the legacy message, as ArduPilot sends it;
  `use_request_int=True` for MISSION_REQUEST_INT) -> MISSION_ITEM_INT or MISSION_ITEM ->
  ... -> MISSION_ACK ACCEPTED. An item with the wrong seq is dropped and the expected one
  re-requested (spec). The new mission replaces the old only when the last item arrives; an
  error or an abandoned upload leaves it untouched (spec: "A new mission should be fully
  uploaded and accepted before the old mission is replaced"). A new MISSION_COUNT from the
  same sender restarts the upload; from another sender it is DENIED while one runs
  (ArduPilot). A repeat of the final item after completion is answered with the ACK again,
  so a lost final ACK does not strand the client. A MISSION_ACK error/cancel from the uploader
  abandons the upload.
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT or MISSION_REQUEST ->
  MISSION_ITEM_INT (spec: answer the legacy request "as though it received
  MISSION_REQUEST_INT"); the client's final MISSION_ACK needs no answer.
- MISSION_CLEAR_ALL -> ACK (home kept). Fence/rally: upload and clear -> MAV_MISSION_UNSUPPORTED,
  download -> MISSION_COUNT 0 (echoing the mission_type, as everywhere).
- MISSION_SET_CURRENT, COMMAND_LONG/COMMAND_INT MAV_CMD_DO_SET_MISSION_CURRENT and
  `set_current(seq)` -> MISSION_CURRENT (broadcast), or STATUSTEXT on a bad seq (spec).
  Seq 0 means "restart at the first item" (AP_Mission::set_current_cmd).

Faults (`MissionFaults`, all off by default; drawn from the `rng` given, never the simulation's):
`nack` refuses an upload with MAV_MISSION_ERROR at a random item (as ArduPilot does when it
cannot store one), `wrong_seq` makes a MISSION_REQUEST ask for, or a download answer carry, the
wrong item, `ignore` drops a received mission-protocol message unanswered (1 = never answers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from agent.core.mavlink import mavlink

from agent.core.plans import NON_LOCATION_COMMANDS, MissionItem, home_item, item_from_msg, item_to_msg

# Spec "Timeouts and Retries": 250 ms while waiting for mission items, 5 retries.
# (PX4 re-requests every 250 ms but gives up only after 5 s without progress; ArduPilot
# re-requests every 1 s. Both are configurable here.)
ITEM_TIMEOUT_S = 0.25
MAX_RETRIES = 5

_MISSION = mavlink.MAV_MISSION_TYPE_MISSION
_ALL = mavlink.MAV_MISSION_TYPE_ALL
_SUPPORTED_FRAMES = frozenset({
    mavlink.MAV_FRAME_MISSION,
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})


@dataclass(frozen=True)
class MissionFaults:
    nack: float = 0.0
    wrong_seq: float = 0.0
    ignore: float = 0.0

    def __post_init__(self) -> None:
        for name in ("nack", "wrong_seq", "ignore"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"mission fault probability {name} must be in [0, 1], got {p!r}")


@dataclass
class _Upload:
    sysid: int
    compid: int
    count: int
    received: list[MissionItem] = field(default_factory=list)
    deadline_s: float = 0.0
    retries: int = 0
    fail_at: int | None = None      # fault injection: NACK when this item arrives

    @property
    def expected(self) -> int:
        return len(self.received)


class MissionServer:
    """Mission protocol server of one autopilot (see module docstring)."""

    _HANDLERS = {
        "MISSION_COUNT": "_on_count",
        "MISSION_ITEM_INT": "_on_item",
        "MISSION_ITEM": "_on_item",
        "MISSION_REQUEST_LIST": "_on_request_list",
        "MISSION_REQUEST_INT": "_on_request",
        "MISSION_REQUEST": "_on_request",
        "MISSION_CLEAR_ALL": "_on_clear_all",
        "MISSION_SET_CURRENT": "_on_set_current",
        "MISSION_ACK": "_on_ack",
        "COMMAND_LONG": "_on_command",
        "COMMAND_INT": "_on_command",
    }

    def __init__(self, own_system: int = 1, own_component: int = 1,
                 home: MissionItem | None = None, *, use_request_int: bool = False,
                 item_timeout_s: float = ITEM_TIMEOUT_S, max_retries: int = MAX_RETRIES,
                 max_items: int = 700, faults: MissionFaults = MissionFaults(), rng=None):
        self.faults = faults
        self.rng = rng
        if rng is None and (faults.nack or faults.wrong_seq or faults.ignore):
            raise ValueError("MissionServer faults need an rng (numpy Generator)")
        self.own_system = own_system
        self.own_component = own_component
        self.use_request_int = use_request_int
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.max_items = max_items
        # Without a home the autopilot reports zeros, as ArduPilot does before its first fix.
        self.items: list[MissionItem] = [_as_home(home or home_item(0.0, 0.0, 0.0))]
        self.uploaded_home: MissionItem | None = None   # item 0 of the last upload (unused)
        self.version = 0
        self.current_seq = 0
        self._rx: _Upload | None = None
        self._done: tuple[int, int, int] | None = None  # (sysid, compid, count) of last upload

    # ------------------------------------------------------------------ entry points

    def handle(self, msg, now_s: float) -> list:
        """Feed one received message; return the messages to send."""
        if getattr(msg, "target_system", 0) not in (0, self.own_system):
            return []
        if getattr(msg, "target_component", 0) not in (0, self.own_component):
            return []
        handler = self._HANDLERS.get(msg.get_type())
        if handler is None or self._chance(self.faults.ignore):
            return []
        return getattr(self, handler)(msg, now_s)

    def _chance(self, p: float) -> bool:
        return p > 0.0 and float(self.rng.random()) < p

    def poll(self, now_s: float) -> list:
        """Re-request the expected item on timeout; abandon the upload after `max_retries`."""
        rx = self._rx
        if rx is None or now_s < rx.deadline_s:
            return []
        if rx.retries >= self.max_retries:
            self._rx = None
            return [self._ack(rx.sysid, rx.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED)]
        rx.retries += 1
        rx.deadline_s = now_s + self.item_timeout_s
        return [self._request(rx)]

    @property
    def next_deadline_s(self) -> float | None:
        return None if self._rx is None else self._rx.deadline_s

    @property
    def receiving(self) -> bool:
        return self._rx is not None

    @property
    def home(self) -> MissionItem:
        return self.items[0]

    def set_current(self, seq: int) -> list:
        """Make `seq` the current item: MISSION_CURRENT, or a STATUSTEXT if it does not exist."""
        ok, out = self._set_current(seq)
        return out

    def item_reached(self, seq: int) -> list:
        """The vehicle reached item `seq`: MISSION_ITEM_REACHED, then advance to the next item."""
        out = [mavlink.MAVLink_mission_item_reached_message(seq)]
        if seq + 1 < len(self.items):
            self.current_seq = seq + 1
            out.append(self.mission_current_msg())
        return out

    def mission_current_msg(self):
        """MISSION_CURRENT as streamed by the autopilot."""
        total = len(self.items) - 1
        state = mavlink.MISSION_STATE_NO_MISSION if total == 0 else mavlink.MISSION_STATE_UNKNOWN
        return mavlink.MAVLink_mission_current_message(self.current_seq, total, state)

    # ------------------------------------------------------------------ upload

    def _on_count(self, msg, now_s: float) -> list:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.mission_type != _MISSION:
            return [self._ack(src, comp, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self._rx is not None and (src, comp) != (self._rx.sysid, self._rx.compid):
            return [self._ack(src, comp, mavlink.MAV_MISSION_DENIED)]
        self._rx = None
        self._done = None
        if msg.count > self.max_items:
            return [self._ack(src, comp, mavlink.MAV_MISSION_NO_SPACE)]
        if msg.count == 0:
            # Spec: uploading an empty mission has the same effect as clearing it.
            self._replace([])
            return [self._ack(src, comp, mavlink.MAV_MISSION_ACCEPTED)]
        self._rx = _Upload(src, comp, int(msg.count), deadline_s=now_s + self.item_timeout_s)
        if self._chance(self.faults.nack):
            self._rx.fail_at = int(self.rng.integers(0, self._rx.count))
        return [self._request(self._rx)]

    def _on_item(self, msg, now_s: float) -> list:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        rx = self._rx
        if rx is None:
            if self._done == (src, comp, msg.seq + 1) and msg.mission_type == _MISSION:
                return [self._ack(src, comp, mavlink.MAV_MISSION_ACCEPTED)]
            return []
        if (src, comp) != (rx.sysid, rx.compid):
            return [self._ack(src, comp, mavlink.MAV_MISSION_DENIED, msg.mission_type)]
        if msg.mission_type != _MISSION:
            return []
        if msg.seq != rx.expected:
            rx.deadline_s = now_s + self.item_timeout_s
            return [self._request(rx)]
        item = item_from_msg(msg)
        error = _check_item(item)
        if rx.fail_at == msg.seq:
            error = mavlink.MAV_MISSION_ERROR
        if error is not None:
            self._rx = None
            return [self._ack(src, comp, error)]
        rx.received.append(item)
        rx.retries = 0
        rx.deadline_s = now_s + self.item_timeout_s
        if rx.expected < rx.count:
            return [self._request(rx)]
        self._rx = None
        self._done = (src, comp, rx.count)
        self.uploaded_home = rx.received[0]
        self._replace(rx.received[1:])
        return [self._ack(src, comp, mavlink.MAV_MISSION_ACCEPTED)]

    def _on_ack(self, msg, now_s: float) -> list:
        # From the uploader mid-upload: a cancel or error ends it, mission untouched (spec
        # "Canceling Operations"). Otherwise it is a downloader's final ACK: nothing to do.
        rx = self._rx
        if (rx is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (rx.sysid, rx.compid)
                and msg.mission_type == _MISSION and msg.type != mavlink.MAV_MISSION_ACCEPTED):
            self._rx = None
        return []

    # ------------------------------------------------------------------ download

    def _on_request_list(self, msg, now_s: float) -> list:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.mission_type != _MISSION:
            return [mavlink.MAVLink_mission_count_message(src, comp, 0, msg.mission_type)]
        if self._rx is not None:
            return [self._ack(src, comp, mavlink.MAV_MISSION_DENIED)]
        return [mavlink.MAVLink_mission_count_message(src, comp, len(self.items), _MISSION)]

    def _on_request(self, msg, now_s: float) -> list:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.mission_type != _MISSION:
            return [self._ack(src, comp, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self._rx is not None:
            return [self._ack(src, comp, mavlink.MAV_MISSION_DENIED)]
        if not 0 <= msg.seq < len(self.items):
            return [self._ack(src, comp, mavlink.MAV_MISSION_INVALID_SEQUENCE)]
        seq = int(msg.seq)
        if len(self.items) > 1 and self._chance(self.faults.wrong_seq):
            seq = seq + 1 if seq + 1 < len(self.items) else seq - 1
        item = replace(self.items[seq], current=int(seq == self.current_seq))
        return [item_to_msg(item, src, comp)]

    # ------------------------------------------------------------------ clear / current

    def _on_clear_all(self, msg, now_s: float) -> list:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.mission_type not in (_MISSION, _ALL):
            return [self._ack(src, comp, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self._rx is not None:
            return [self._ack(src, comp, mavlink.MAV_MISSION_ERROR, msg.mission_type)]
        self._done = None
        self._replace([])
        return [self._ack(src, comp, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)]

    def _on_set_current(self, msg, now_s: float) -> list:
        return self.set_current(int(msg.seq))

    def _on_command(self, msg, now_s: float) -> list:
        if msg.command != mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return []   # other commands belong to the autopilot shell
        p1 = msg.param1
        ok, out = (False, []) if not math.isfinite(p1) else self._set_current(int(p1))
        result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED
        ack = mavlink.MAVLink_command_ack_message(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        return [ack, *out]

    def _set_current(self, seq: int) -> tuple[bool, list]:
        n = len(self.items)
        if n <= 1 or not 0 <= seq < n:
            text = f"Mission seq {seq} invalid ({n - 1} items)".encode()
            return False, [mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, text)]
        self.current_seq = max(seq, 1)
        return True, [self.mission_current_msg()]

    # ------------------------------------------------------------------ helpers

    def _replace(self, mission: list[MissionItem]) -> None:
        self.items = [self.items[0]] + [replace(it, seq=k) for k, it in enumerate(mission, 1)]
        self.version += 1
        if not 1 <= self.current_seq < len(self.items):
            self.current_seq = 1 if len(self.items) > 1 else 0

    def _request(self, rx: _Upload):
        cls = (mavlink.MAVLink_mission_request_int_message if self.use_request_int
               else mavlink.MAVLink_mission_request_message)
        seq = rx.expected
        if rx.count > 1 and self._chance(self.faults.wrong_seq):
            seq = seq + 1 if seq + 1 < rx.count else seq - 1
        return cls(rx.sysid, rx.compid, seq, _MISSION)

    def _ack(self, sysid: int, compid: int, result: int, mission_type: int = _MISSION):
        return mavlink.MAVLink_mission_ack_message(sysid, compid, result, mission_type)


def _as_home(item: MissionItem) -> MissionItem:
    return replace(item, seq=0, current=0, mission_type=_MISSION)


def _check_item(item: MissionItem) -> int | None:
    """The MAV_MISSION_* error for an item the vehicle cannot store, else None."""
    if item.seq == 0:
        return None     # home: replaced by the vehicle's own on download
    if item.frame not in _SUPPORTED_FRAMES:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if item.command not in NON_LOCATION_COMMANDS:
        if not abs(item.lat_deg) <= 90.0:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not abs(item.lon_deg) <= 180.0:
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    return None
