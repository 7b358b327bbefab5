"""Another vehicle's dive, free of any one vehicle's frame and clock: Unix times and lat/lon.

Each mission keeps its dives in its own local frame (its EKF origin or first fix) and on its own
clock (the autopilot's boot time, or Unix seconds for glider logs). To put several vehicles'
dives into one estimate they go through lat/lon and Unix time: `FleetDive.from_cycle` takes a
cycle out of its mission's frame and clock, `to_cycle` puts it into another's, every track
sample converted (so the east/north axes of frames far apart, which differ by a turn, come out
right). `to_dict`/`from_dict` are its JSON form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import Cycle


SAME_TIME_S = 1e-3   # track samples closer than this are one time on the Unix clock (its float64 step: ~0.2 us)


@dataclass(frozen=True)
class FleetDive:
    """One dive of `vehicle`: its dead-reckoned track at Unix times, and the fix that ended it."""

    vehicle: str
    unix_s: np.ndarray        # (T,) track times, the last one the fix's
    dr_lat_deg: np.ndarray    # (T,)
    dr_lon_deg: np.ndarray    # (T,)
    fix_lat_deg: float
    fix_lon_deg: float
    start_std_m: float
    fix_std_m: float

    def __post_init__(self) -> None:
        for name in ("unix_s", "dr_lat_deg", "dr_lon_deg"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        if not (len(self.unix_s) == len(self.dr_lat_deg) == len(self.dr_lon_deg) >= 2):
            raise ValueError(f"fleet dive of {self.vehicle!r}: needs >= 2 track samples with matching times and "
                             f"positions, got {len(self.unix_s)}, {len(self.dr_lat_deg)}, {len(self.dr_lon_deg)}")
        values = np.concatenate([self.unix_s, self.dr_lat_deg, self.dr_lon_deg,
                                 [self.fix_lat_deg, self.fix_lon_deg, self.start_std_m, self.fix_std_m]])
        if not np.all(np.isfinite(values)):
            raise ValueError(f"fleet dive of {self.vehicle!r}: non-finite times, positions or stds")

    @property
    def surface_unix_s(self) -> float:
        return float(self.unix_s[-1])

    @classmethod
    def from_cycle(cls, cycle: Cycle, frame: LocalFrame, unix_offset_s: float, vehicle: str) -> "FleetDive":
        """A cycle of a mission whose frame is `frame` and whose clock is Unix minus `unix_offset_s`.
        Track samples less than `SAME_TIME_S` after the one kept before them are dropped (the fix
        is always kept): on the Unix clock float64 no longer tells them apart."""
        t = np.asarray(cycle.time_s, dtype=np.float64)
        keep = np.ones(len(t), dtype=bool)
        last = t[0]
        for i in range(1, len(t) - 1):
            keep[i] = t[i] - last >= SAME_TIME_S and t[-1] - t[i] >= SAME_TIME_S
            last = t[i] if keep[i] else last
        lat, lon = frame.to_latlon(cycle.dr_en_m[keep])
        fix_lat, fix_lon = frame.to_latlon(cycle.fix_en_m)
        return cls(vehicle, t[keep] + unix_offset_s, lat, lon, float(np.ravel(fix_lat)[0]),
                   float(np.ravel(fix_lon)[0]), float(cycle.start_std_m), float(cycle.fix_std_m))

    def to_cycle(self, frame: LocalFrame, unix_offset_s: float = 0.0) -> Cycle:
        """The dive in `frame` on a clock that is Unix minus `unix_offset_s`, named by its vehicle."""
        return Cycle(self.unix_s - unix_offset_s, frame.to_en_m(self.dr_lat_deg, self.dr_lon_deg),
                     frame.to_en_m(self.fix_lat_deg, self.fix_lon_deg)[0], self.start_std_m, self.fix_std_m,
                     vehicle=self.vehicle)

    def to_dict(self) -> dict:
        return {"vehicle": self.vehicle, "unix_s": self.unix_s.tolist(), "dr_lat_deg": self.dr_lat_deg.tolist(),
                "dr_lon_deg": self.dr_lon_deg.tolist(), "fix_lat_deg": self.fix_lat_deg,
                "fix_lon_deg": self.fix_lon_deg, "start_std_m": self.start_std_m, "fix_std_m": self.fix_std_m}

    @classmethod
    def from_dict(cls, d: dict) -> "FleetDive":
        """The dive a `to_dict` made; ValueError naming what is missing or wrong."""
        try:
            return cls(str(d["vehicle"]), d["unix_s"], d["dr_lat_deg"], d["dr_lon_deg"], float(d["fix_lat_deg"]),
                       float(d["fix_lon_deg"]), float(d["start_std_m"]), float(d["fix_std_m"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"fleet dive record: missing or malformed {exc}") from None
