"""The autopilot's receiving side: commands, parameters, stream requests and the mission protocol.

`handle(msg, wall_s)` answers one received message and returns the replies (the caller sends
them on every link, as a router would). Mission-protocol messages go to
`sim.mission_server.MissionServer`, whose timeouts run on `wall_s` because its peer lives in
wall time. Unknown or hostile input is ignored or refused with the MAVLink result code a real
autopilot gives; it never raises.
"""

from __future__ import annotations

import logging
import math

from agent.core.mavlink import mavlink
from sim.config import FORCE_ARM_MAGIC, MAX_SPEED_MPS, MODE_AUTO
from sim.telemetry import DATA_STREAMS, STREAM_DEFAULT_HZ, statustext

CM_PER_M = 100.0
MIN_INTERVAL_S = 1e-3
MAX_SPEEDUP = 10_000.0
PARAM_LIMITS = {"WPNAV_RADIUS": (1.0, 1e7), "WPNAV_SPEED": (1.0, MAX_SPEED_MPS * CM_PER_M),
                "SIM_SPEEDUP": (1.0, MAX_SPEEDUP)}
READ_ONLY_PARAMS = ("SYSID_THISMAV",)

log = logging.getLogger("sim")


def ack(msg, command: int, result: int):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent())


def _int(x) -> int:
    """A command parameter as an int; -1 for NaN, infinities and absurd values."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return -1
    if not math.isfinite(x) or abs(x) > 2**31:
        return -1
    return int(round(x))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


class CommandHandlers:
    """The receiving side of `sim.autopilot.Autopilot` (module docstring)."""

    # ------------------------------------------------------------------ parameters

    def _default_params(self) -> dict[str, list]:
        c = self.config
        f, i8 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT8
        return {
            "SYSID_THISMAV": [float(self.SYSTEM_ID), i8],
            "WPNAV_RADIUS": [c.accept_radius_m * 100.0, f],      # cm
            "WPNAV_SPEED": [c.speed_mps * 100.0, f],             # cm/s
            "WPNAV_SPEED_DN": [c.descent_mps * 100.0, f],
            "WPNAV_SPEED_UP": [c.ascent_mps * 100.0, f],
            "SURFACE_DEPTH": [-10.0, f],                         # cm
            "GPS_TYPE": [1.0, i8],
            "EK3_SRC1_VELXY": [0.0 if c.nav == "ardusub" else 6.0, i8],
            "FS_EKF_ACTION": [0.0, i8],
            "SIM_SPEEDUP": [float(c.speedup), f],
        }

    def _param_value(self, name: str):
        value, ptype = self.params[name]
        return mavlink.MAVLink_param_value_message(name.encode(), float(value), ptype,
                                                   len(self._param_names),
                                                   self._param_names.index(name))

    def _set_param(self, name: str, value: float) -> bool:
        """Set a parameter; values a vehicle could not take are refused (False)."""
        lo, hi = PARAM_LIMITS.get(name, (-1e9, 1e9))
        if not lo <= value <= hi or name in READ_ONLY_PARAMS:
            return False
        ptype = self.params[name][1]
        if ptype != mavlink.MAV_PARAM_TYPE_REAL32:
            value = float(int(round(value)))
        self.params[name][0] = float(value)
        if name == "WPNAV_RADIUS":
            self.runner.set_accept_radius(value / 100.0)
        elif name == "WPNAV_SPEED":
            self.runner.set_speed(value / 100.0)
        elif name == "SIM_SPEEDUP":     # as ArduPilot SITL's: the pace changes at once, the physics not
            self.speedup = float(value)
            log.info("t=%9.1f s  SIM_SPEEDUP %g", self.time_s, value)
        return True

    # ------------------------------------------------------------------ receiving

    def handle(self, msg, wall_s: float | None = None) -> list:
        """Answer one received message; returns the replies (the caller sends them to all links)."""
        if wall_s is None:
            wall_s = self._last_wall_s
        kind = msg.get_type()
        if msg.get_srcSystem() == self.SYSTEM_ID and msg.get_srcComponent() == self.COMPONENT_ID:
            return []  # our own packets echoed by a router
        if kind == "HEARTBEAT":
            if msg.type != mavlink.MAV_TYPE_SUBMARINE or msg.get_srcSystem() != self.SYSTEM_ID:
                self.runner.peer_seen = True
            return []
        if getattr(msg, "target_system", 0) not in (0, self.SYSTEM_ID):
            return []
        if kind.startswith("MISSION_") or (kind in ("COMMAND_LONG", "COMMAND_INT") and
                                           msg.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT):
            if getattr(msg, "target_component", 0) not in (0, self.COMPONENT_ID):
                return []
            out = self.server.handle(msg, wall_s)
            if self.server.version != self._version:
                self._version = self.server.version
                self.runner.mission_changed()
                n = len(self.server.items) - 1
                text = f"Mission accepted: {n} items" if n else "Mission cleared"
                out.append(statustext(text))
                log.info("t=%9.1f s  %s", self.time_s, text)
            return out
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is None:
            return []
        if getattr(msg, "target_component", 0) not in (0, self.COMPONENT_ID):
            return []
        return handler(msg)

    def _on_command_long(self, msg) -> list:
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg) -> list:
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.x, msg.y, msg.z))

    def _command(self, msg, command: int, p) -> list:
        A = mavlink
        r = self.runner
        if command in (A.MAV_CMD_REQUEST_MESSAGE, A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = A.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != A.MAV_CMD_REQUEST_MESSAGE \
                else _int(p[0])
            reply = self._one_shot(msg_id)
            if reply is None:
                known = msg_id in (A.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, A.MAVLINK_MSG_ID_HOME_POSITION,
                                   A.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
                return [ack(msg, command, A.MAV_RESULT_TEMPORARILY_REJECTED if known
                             else A.MAV_RESULT_FAILED)]
            return [reply, ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = self._stream_name(p[0])
            if name is None:
                return [ack(msg, command, A.MAV_RESULT_FAILED)]
            us = p[1]
            if not math.isfinite(us):
                return [ack(msg, command, A.MAV_RESULT_DENIED)]
            if us == 0:
                hz = STREAM_DEFAULT_HZ[name]
                self.intervals[name] = 1.0 / hz if hz > 0 else None
            elif us < 0:
                self.intervals[name] = None
            else:
                self.intervals[name] = max(float(us) * 1e-6, MIN_INTERVAL_S)
            self._next_due[name] = self.time_s
            return [ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._stream_name(p[0])
            if name is None:
                return [ack(msg, command, A.MAV_RESULT_FAILED)]
            iv = self.intervals[name]
            us = -1 if iv is None else int(round(iv * 1e6))
            return [A.MAVLink_message_interval_message(_int(p[0]), us),
                    ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_DO_SET_MODE:
            if _int(p[0]) < 0 or not (_int(p[0]) & A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return [ack(msg, command, A.MAV_RESULT_DENIED)]
            return self._set_mode(msg, command, _int(p[1]))
        if command == A.MAV_CMD_COMPONENT_ARM_DISARM:
            if _int(p[0]) not in (0, 1):
                return [ack(msg, command, A.MAV_RESULT_DENIED)]
            ok, text = r.arm(_int(p[0]) == 1, force=_int(p[1]) == FORCE_ARM_MAGIC)
            out = [ack(msg, command, A.MAV_RESULT_ACCEPTED if ok else A.MAV_RESULT_FAILED)]
            out.append(statustext(text, A.MAV_SEVERITY_INFO if ok else A.MAV_SEVERITY_CRITICAL))
            self._pending.append(self._heartbeat())
            return out
        if command == A.MAV_CMD_MISSION_START:
            if len(self.server.items) <= 1:
                return [ack(msg, command, A.MAV_RESULT_FAILED)]
            first = _int(p[0])
            if 1 <= first < len(self.server.items):
                self.server.current_seq = first
            return self._set_mode(msg, command, MODE_AUTO)
        if command == A.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p[1]) and 0 < p[1] <= MAX_SPEED_MPS):
                return [ack(msg, command, A.MAV_RESULT_DENIED)]
            r.set_speed(float(p[1]))
            self.params["WPNAV_SPEED"][0] = float(p[1]) * 100.0
            return [ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and _int(p[0]) == 1:
            self._reboots.insert(0, self.time_s)  # at the next step, after the ACK went out
            return [ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        return [ack(msg, command, A.MAV_RESULT_UNSUPPORTED)]

    def _set_mode(self, msg, command: int, mode: int) -> list:
        ok, text = self.runner.set_mode(mode)
        out = [ack(msg, command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)]
        if not ok:
            out.append(statustext(text, mavlink.MAV_SEVERITY_WARNING))
        self._pending.append(self._heartbeat())
        return out

    def _one_shot(self, msg_id: int):
        A = mavlink
        if msg_id == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if msg_id == A.MAVLINK_MSG_ID_SIMSTATE:
            return self._simstate()
        names = {getattr(A, "MAVLINK_MSG_ID_" + n): n for n in STREAM_DEFAULT_HZ}
        name = names.get(msg_id)
        return None if name is None else self._build(name)

    def _stream_name(self, msg_id) -> str | None:
        if not math.isfinite(msg_id):
            return None
        msg_id = int(msg_id)
        for name in STREAM_DEFAULT_HZ:
            if getattr(mavlink, "MAVLINK_MSG_ID_" + name) == msg_id:
                return name
        return None

    def _on_set_mode(self, msg) -> list:
        if not (msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return [ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAV_RESULT_DENIED)]
        return self._set_mode(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, int(msg.custom_mode))

    def _on_request_data_stream(self, msg) -> list:
        groups = list(DATA_STREAMS) if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL \
            else [msg.req_stream_id]
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                if msg.start_stop == 0 or msg.req_message_rate == 0:
                    self.intervals[name] = None
                else:
                    self.intervals[name] = 1.0 / float(msg.req_message_rate)
                self._next_due[name] = self.time_s
        return []

    def _on_param_request_list(self, msg) -> list:
        return [self._param_value(n) for n in self._param_names]

    def _on_param_request_read(self, msg) -> list:
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                return []
            name = self._param_names[msg.param_index]
        return [self._param_value(name)] if name in self.params else []

    def _on_param_set(self, msg) -> list:
        name = _param_name(msg.param_id)
        if name not in self.params or not math.isfinite(msg.param_value):
            return []
        self._set_param(name, float(msg.param_value))
        return [self._param_value(name)]   # the value now in force (unchanged if refused)

    def _on_timesync(self, msg) -> list:
        if msg.tc1 != 0:
            return []
        return [mavlink.MAVLink_timesync_message(int(self.runner.boot_time_s * 1e9), msg.ts1)]
