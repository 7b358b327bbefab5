"""The autopilot's EKF origin: told (GPS_GLOBAL_ORIGIN) or inferred, and its NED convention.

Without GPS_GLOBAL_ORIGIN the origin follows from one position reported both ways with one
time_boot_ms (GLOBAL_POSITION_INT lat/lon and LOCAL_POSITION_NED north/east), inverting the
autopilot's convention (`agent.core.geo.infer_autopilot_origin`). A told origin within
`ORIGIN_MATCH_E7` of the inferred one replaces it quietly; any other told origin is a change.
"""

from __future__ import annotations

from agent.core.geo import autopilot_ned, infer_autopilot_origin

ORIGIN_MATCH_E7 = 2
PAIR_MEMORY = 8
GLOBAL, LOCAL = "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"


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
