"""The autopilot's EKF origin: told (GPS_GLOBAL_ORIGIN) or inferred, and its NED convention.

Without GPS_GLOBAL_ORIGIN the origin follows from one position reported both ways with one
time_boot_ms (GLOBAL_POSITION_INT lat/lon and LOCAL_POSITION_NED north/east), inverting the
autopilot's convention (`agent.core.geo.infer_autopilot_origin`). A told origin within
`ORIGIN_MATCH_E7` of the inferred one replaces it quietly; any other told origin is a change.
`Frames` keeps the agent's frame: that origin, else the first accepted fix (rule 2 of
`agent.detection.surfacing`).
"""

from __future__ import annotations

import math

from agent.core.geo import LocalFrame, autopilot_ned, infer_autopilot_origin

ORIGIN_MATCH_E7 = 2
PAIR_MEMORY = 8
GLOBAL, LOCAL = "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"
# HEARTBEAT.autopilot (MAV_AUTOPILOT): whose NED convention LOCAL_POSITION_NED follows.
MAV_AUTOPILOT_CONVENTION = {3: "ardupilot", 12: "px4"}
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6


class EkfOrigin:
    """The origin as integer degE7 (`key`), whether it was inferred, and recent position pairs."""

    def __init__(self) -> None:
        self.key: tuple[int, int] | None = None
        self.inferred = False
        self._pairs: dict[str, dict[int, tuple[float, float]]] = {GLOBAL: {}, LOCAL: {}}

    def ned(self, convention: str):
        """The autopilot's NED convention about the origin, or None while it is unknown."""
        return None if self.key is None else autopilot_ned(convention, *self.key)

    def told(self, key: tuple[int, int]) -> str:
        """GPS_GLOBAL_ORIGIN said `key`: "same", "new" (first origin) or "changed"."""
        if key == self.key:
            return "same"
        old, was_inferred = self.key, self.inferred
        self.key, self.inferred = key, False
        if old is None:
            return "new"
        if was_inferred and max(abs(key[0] - old[0]), abs(key[1] - old[1])) <= ORIGIN_MATCH_E7:
            return "same"
        return "changed"

    def pair(self, stream: str, time_boot_ms: int, a: float, b: float, convention: str) -> bool:
        """Remember a position (lat/lon degE7, or north/east m) by its time; True when its twin
        from the other stream makes the origin known (inferred)."""
        if self.key is not None:
            return False
        mine = self._pairs[stream]
        mine[time_boot_ms] = (a, b)
        if len(mine) > PAIR_MEMORY:
            del mine[min(mine)]
        twin = self._pairs[LOCAL if stream == GLOBAL else GLOBAL].get(time_boot_ms)
        if twin is None:
            return False
        (lat, lon), (north, east) = ((a, b), twin) if stream == GLOBAL else (twin, (a, b))
        guess = infer_autopilot_origin(convention, int(lat), int(lon), north, east)
        self.key = (round(guess.lat0_deg * 1e7), round(guess.lon0_deg * 1e7))
        self.inferred = True
        return True


class Frames:
    """The agent's frame and the facts it comes from: the EKF origin (of this boot) in the
    autopilot's NED convention (`configured`, or "auto": what HEARTBEAT.autopilot says), the
    provisional frame fixes are compared in until the frame is known (`work`, about the first
    fix), and that first fix. The frame, once set, never moves."""

    def __init__(self, configured: str) -> None:
        self.configured = configured
        self.frame: LocalFrame | None = None
        self.work: LocalFrame | None = None
        self.first_fix: tuple[float, float] | None = None
        self.autopilot: int | None = None
        self.origin = EkfOrigin()

    @property
    def convention(self) -> str:
        """How LOCAL_POSITION_NED is read: the setting, or what HEARTBEAT.autopilot says."""
        if self.configured != "auto":
            return self.configured
        return MAV_AUTOPILOT_CONVENTION.get(self.autopilot, "tangent")

    def ned(self):
        """The autopilot's NED convention about its EKF origin (None while the origin is unknown)."""
        return self.origin.ned(self.convention)

    def heartbeat(self, autopilot: float, vehicle_type: float) -> None:
        """A HEARTBEAT's MAV_AUTOPILOT (a ground station's and MAV_AUTOPILOT_INVALID say nothing)."""
        if math.isfinite(autopilot) and autopilot != MAV_AUTOPILOT_INVALID and vehicle_type != MAV_TYPE_GCS:
            self.autopilot = int(autopilot)

    def work_en_m(self, lat: float, lon: float):
        """A fix's east/north in the working frame (about the first fix until the frame is set)."""
        if self.work is None:
            self.work, self.first_fix = LocalFrame(lat, lon), (lat, lon)
        return self.work.to_en_m(lat, lon)[0]

    def pair(self, stream: str, ms: float, a: float, b: float) -> bool:
        """A position of one time_boot_ms from `stream`; True when it makes the origin known
        (inferred; in "auto", not before HEARTBEAT names the autopilot)."""
        if self.origin.key is not None:
            return False          # the origin is known: nothing left to infer
        known = self.configured != "auto" or self.autopilot is not None
        return known and math.isfinite(ms) and self.origin.pair(stream, int(ms), a, b, self.convention)

    def fix_frame(self, lat: float, lon: float) -> LocalFrame:
        """Set the agent's frame here; fixes are compared in it from now on."""
        self.frame = self.work = LocalFrame(lat, lon)
        return self.frame

    def forget_boot(self) -> None:
        """A reboot: the EKF origin is this boot's (the frame stays)."""
        self.origin = EkfOrigin()
