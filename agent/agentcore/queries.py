"""What the core asks the latched autopilot, and what its answers tell (pure, no clock).

Asked once the autopilot is latched, each until answered (a broadcast may be lost):
- GPS_GLOBAL_ORIGIN, a few times a second: the detector reads LOCAL_POSITION_NED only relative
  to a known EKF origin;
- AUTOPILOT_VERSION, a few times: the board's unique id (which vehicle this is);
- SIMSTATE, the simulator probe of `agent.core.identity`: a simulator answers it, a real
  autopilot does not; the identity is settled once the answer had `PROBE_WAIT_S` to come;
- the waypoint acceptance radius: ArduPilot's WPNAV_RADIUS (AC_WPNav, in cm; ArduSub and Copter
  ignore a mission item's own radius, AP_Mission keeps param2 for Plane only), PX4's NAV_ACC_RAD
  (m), which a mission item's param2 overrides when positive (PX4 navigator). Until it is heard
  the configured radius stands in.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.identity import SIMULATOR_PROBE_ID, AutopilotIdentity
from agent.core.mavlink import mavlink

ORIGIN_REQUEST_S = 0.25
IDENTITY_REQUEST_S = 1.0
IDENTITY_REQUESTS = 10
IDENTITY_WAIT_S = 3.0         # after the HEARTBEAT: the wait for AUTOPILOT_VERSION before deciding without it
PROBE_REQUESTS = 2
PROBE_WAIT_S = 2.0            # the simulator probe is answered within this, or never
PARAM_REQUEST_S = 1.0
PARAM_REQUESTS = 5
# MAV_AUTOPILOT -> (parameter, metres per unit, whether a mission item's param2 overrides it)
RADIUS_PARAMETERS = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ("WPNAV_RADIUS", 0.01, False),
                     mavlink.MAV_AUTOPILOT_PX4: ("NAV_ACC_RAD", 1.0, True)}


@dataclass(frozen=True)
class AcceptRadius:
    """The acceptance radius plans use, and where it came from."""

    radius_m: float
    source: str               # "WPNAV_RADIUS", "NAV_ACC_RAD" or "configured"
    item_overrides: bool = False   # a mission item's positive param2 is its own radius (PX4)

    def describe(self, configured_m: float) -> str:
        if self.source == "configured":
            return f"acceptance radius {self.radius_m:g} m (configured; the autopilot's not heard)"
        items = "; a mission item's own param2 radius wins" if self.item_overrides else ""
        return (f"acceptance radius {self.radius_m:g} m from the autopilot's {self.source}{items} (the "
                f"configured {configured_m:g} m is only the fallback)")


class AutopilotQueries:
    """The requests above and the facts their answers give (see the module docstring)."""

    def __init__(self) -> None:
        self.origin_seen = False          # GPS_GLOBAL_ORIGIN since the autopilot's last boot
        self._origin_due_s = 0.0
        self._identity_asked = 0
        self._identity_due_s = 0.0
        self._probe_asked = 0
        self._probe_due_s = 0.0
        self._first_probe_s: float | None = None
        self._latched_s: float | None = None
        self._param_asked = 0
        self._param_due_s = 0.0
        self.radius: AcceptRadius | None = None   # heard from the autopilot

    def due(self, now_s: float, ident: AutopilotIdentity) -> list:
        """The requests due at `now_s` (driver time) to the latched autopilot."""
        if ident.component_id is None:
            return []
        if self._latched_s is None:
            self._latched_s = now_s
        out: list = []
        if not self.origin_seen and now_s >= self._origin_due_s:
            self._origin_due_s = now_s + ORIGIN_REQUEST_S
            out.append(_request(ident, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
        if ident.uid is None and self._identity_asked < IDENTITY_REQUESTS and now_s >= self._identity_due_s:
            self._identity_asked += 1
            self._identity_due_s = now_s + IDENTITY_REQUEST_S
            out.append(_request(ident, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        if not ident.simulated and self._probe_asked < PROBE_REQUESTS and now_s >= self._probe_due_s:
            self._probe_asked += 1
            self._probe_due_s = now_s + IDENTITY_REQUEST_S
            self._first_probe_s = now_s if self._first_probe_s is None else self._first_probe_s
            out.append(_request(ident, SIMULATOR_PROBE_ID))
        param = RADIUS_PARAMETERS.get(ident.autopilot)
        if param is not None and self.radius is None and self._param_asked < PARAM_REQUESTS \
                and now_s >= self._param_due_s:
            self._param_asked += 1
            self._param_due_s = now_s + PARAM_REQUEST_S
            out.append(mavlink.MAVLink_param_request_read_message(ident.system_id, ident.component_id,
                                                                  param[0].encode(), -1))
        return out

    def settled(self, now_s: float, ident: AutopilotIdentity) -> bool:
        """Whether the identity is complete enough to decide on: latched, the simulator probe
        answered or given its time, and AUTOPILOT_VERSION heard or waited for."""
        if not ident.known or self._latched_s is None:
            return False
        probed = ident.simulated or (self._first_probe_s is not None and now_s - self._first_probe_s >= PROBE_WAIT_S)
        return probed and (ident.uid is not None or now_s - self._latched_s >= IDENTITY_WAIT_S)

    def heard(self, msg, ident: AutopilotIdentity) -> bool:
        """Take an answer from the autopilot; True when it changed the acceptance radius."""
        kind = msg.get_type()
        if kind == "GPS_GLOBAL_ORIGIN":
            self.origin_seen = True
        elif kind == "PARAM_VALUE":
            param = RADIUS_PARAMETERS.get(ident.autopilot)
            name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
            if param is None or name.split("\x00", 1)[0] != param[0]:
                return False
            value = float(msg.param_value) * param[1]
            if not value > 0 or (self.radius is not None and self.radius.radius_m == value):
                return False
            self.radius = AcceptRadius(value, param[0], param[2])
            return True
        return False

    def rebooted(self) -> None:
        """The autopilot rebooted: its origin is asked for again."""
        self.origin_seen = False

    def accept_radius(self, configured_m: float) -> AcceptRadius:
        return self.radius if self.radius is not None else AcceptRadius(float(configured_m), "configured")


def _request(ident: AutopilotIdentity, msg_id: int):
    return mavlink.MAVLink_command_long_message(ident.system_id, ident.component_id, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                0, msg_id, 0, 0, 0, 0, 0, 0)
