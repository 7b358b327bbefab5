"""Which autopilot a stream of MAVLink messages comes from: enough to never mix two vehicles.

The system id alone says little (ArduSub's default is 1 on every vehicle). An autopilot's
AUTOPILOT_VERSION carries the board's unique id (`uid`, and `uid2` on newer firmware), its
firmware and vendor/product ids.

Simulated or not, one rule: an autopilot is simulated when it sends a simulator's ground-truth
message (SIMSTATE, SIM_STATE, HIL_STATE, HIL_STATE_QUATERNION), which no real vehicle sends.
ArduPilot knows SIMSTATE only in SITL builds (its REQUEST_MESSAGE map has it only with
AP_SIM_ENABLED), so the agent asks every autopilot for one (`SIMULATOR_PROBE_ID`) and decides
only once the answer had time to come: whether SIMSTATE arrives before or after
AUTOPILOT_VERSION does not matter. Board ids decide nothing: ArduPilot SITL reports none, and
the USB id 0x1209:0x5741 is that of real ArduPilot boards.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.mavlink import is_autopilot_heartbeat, mavlink

SIMULATOR_MESSAGES = frozenset({"SIMSTATE", "SIM_STATE", "HIL_STATE", "HIL_STATE_QUATERNION"})
SIMULATOR_PROBE_ID = mavlink.MAVLINK_MSG_ID_SIMSTATE   # asked for once latched: a simulator answers it
TELLING_MESSAGES = SIMULATOR_MESSAGES | {"AUTOPILOT_VERSION"}   # what `observe` reads once latched


@dataclass
class AutopilotIdentity:
    """What is known of one autopilot; `observe` every message of a stream to fill it in.

    The first autopilot HEARTBEAT (from `wanted_system` when one is given) fixes `system_id`.
    In a run the core owns the one instance: drivers read it, only the core observes.
    """

    wanted_system: int | None = None      # the operator's --target-system, if any
    system_id: int | None = None
    component_id: int | None = None       # the HEARTBEAT's component: where commands go
    autopilot: int | None = None          # MAV_AUTOPILOT
    vehicle_type: int | None = None       # MAV_TYPE
    uid: str | None = None                # AUTOPILOT_VERSION uid (+ uid2), hex
    board: tuple[int, int] | None = None  # (vendor_id, product_id)
    simulated: bool = False               # a simulator's message was heard (the module's rule)
    revision: int = 0                     # counts what `observe` learnt: a cheap "anything new?"

    def observe(self, msg) -> bool:
        """Take one message; True when it told something new (and `revision` counts it)."""
        if self.system_id is None:
            if not is_autopilot_heartbeat(msg) or self.wanted_system not in (None, msg.get_srcSystem()):
                return False
            self.system_id, self.component_id = msg.get_srcSystem(), msg.get_srcComponent()
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
        elif msg.get_srcSystem() != self.system_id:
            return False
        else:
            kind = msg.get_type()
            if kind not in TELLING_MESSAGES:
                return False
            if kind in SIMULATOR_MESSAGES and not self.simulated:
                self.simulated = True
            elif kind == "AUTOPILOT_VERSION" and self.uid is None:
                uid2 = bytes(getattr(msg, "uid2", b"") or b"")
                self.uid = f"{int(msg.uid):016x}" + (uid2.hex() if any(uid2) else "")
                self.board = (int(msg.vendor_id), int(msg.product_id))
            else:
                return False
        self.revision += 1
        return True

    @property
    def known(self) -> bool:
        return self.system_id is not None

    @property
    def target_system(self) -> int | None:
        """The system the agent works with: the wanted one, else the latched one."""
        return self.wanted_system if self.wanted_system is not None else self.system_id

    def same_vehicle(self, other: "AutopilotIdentity") -> tuple[bool, str]:
        """(same?, why) -- the recording `other` may be resumed into a run of `self` only when same."""
        if not (self.known and other.known):
            return False, "no autopilot heard" if not self.known else "the recording heard no autopilot"
        if self.system_id != other.system_id:
            return False, f"system id {other.system_id}, not {self.system_id}"
        if (self.autopilot, self.vehicle_type) != (other.autopilot, other.vehicle_type):
            return False, (f"autopilot/vehicle type {other.autopilot}/{other.vehicle_type}, not "
                           f"{self.autopilot}/{self.vehicle_type}")
        if self.simulated != other.simulated:
            return False, "a simulator's recording" if other.simulated else "a real vehicle's recording"
        if self.uid and other.uid:
            if self.uid != other.uid:
                return False, f"board uid {other.uid}, not {self.uid}"
            return True, f"the same autopilot (system {self.system_id}, uid {self.uid})"
        return True, f"system {self.system_id} with the same autopilot and vehicle type (no board uid to compare)"

    def to_metadata(self) -> dict:
        return {"system_id": self.system_id, "autopilot": self.autopilot, "vehicle_type": self.vehicle_type,
                "uid": self.uid or "", "simulated": self.simulated}
