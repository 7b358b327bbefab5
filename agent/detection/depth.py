"""Depth: is the vehicle submerged, and when did it break the surface.

Readings come from LOCAL_POSITION_NED.z and -GLOBAL_POSITION_INT.relative_alt; each counts
while fresh (its stream's timeout). Submerged = the newest fresh reading is deeper than the
surface depth (a tie: the deeper one). During a dive the last submerged reading and the first
surface reading after it bracket the moment the vehicle came up.
"""

from __future__ import annotations


class DepthWatch:
    def __init__(self, surface_depth_m: float) -> None:
        self.surface_depth_m = surface_depth_m
        self.readings: dict[str, tuple[float, float]] = {}    # stream -> (t, depth m)
        self.last_under_s: float | None = None
        self.surfaced_s: float | None = None

    def submerged(self, now_s: float | None, timeout_s) -> bool | None:
        """None when no reading is fresh; `timeout_s(stream)` says how long one stays fresh."""
        newest = None
        for stream, reading in self.readings.items():
            if (newest is None or reading > newest) and (now_s is None or now_s - reading[0] <= timeout_s(stream)):
                newest = reading
        return None if newest is None else newest[1] > self.surface_depth_m

    def deepest_m(self) -> float:
        return max(d for _, d in self.readings.values())

    def note(self, stream: str, t: float, depth_m: float, in_dive: bool) -> bool:
        """Keep a reading; returns whether it is below the surface."""
        self.readings[stream] = (t, depth_m)
        under = depth_m > self.surface_depth_m
        if in_dive:
            if under:
                self.last_under_s, self.surfaced_s = t, None
            elif self.last_under_s is not None and self.surfaced_s is None and t > self.last_under_s:
                self.surfaced_s = t
        return under

    def restart(self) -> None:
        """A new DR restart point: forget the surfacing bracket."""
        self.last_under_s = self.surfaced_s = None

    def forget_readings(self) -> None:
        self.readings = {}
