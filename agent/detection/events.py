"""What the surfacing detector reports: small frozen records, each with a one-line `describe()`.

`level` says how loud the agent should log it: single fix rejections are "debug" (they come
in bursts at every surfacing with glitches); `FixRejections` sums them once per surfacing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.core.records import Cycle

# Which through-water speed an own-DR dive used; "autopilot" = the autopilot's own track.
SPEED_SOURCE_NAMES = ("autopilot", "dvl", "throttle", "speed_mps", "nominal")


class Event:
    """Base of everything the detector returns."""

    level = "info"

    def describe(self) -> str:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True)
class OriginSet(Event):
    lat_deg: float
    lon_deg: float
    source: str                  # "ekf_origin", "ekf_inferred" or "first_fix"

    def describe(self) -> str:
        return f"frame origin {self.lat_deg:.7f}, {self.lon_deg:.7f} from {self.source}"


@dataclass(frozen=True, eq=False)
class DiveStarted(Event):
    time_s: float
    start_en_m: np.ndarray
    dr_source: str

    def describe(self) -> str:
        e, n = self.start_en_m
        return f"dive from t={self.time_s:.1f} s at E {e:.1f} N {n:.1f} m, DR {self.dr_source}"


@dataclass(frozen=True, eq=False)
class Surfaced(Event):
    """A dive cycle. `speed_source` names the through-water speed of an own-DR dive
    ("nominal" = nothing measured it: a speed scale should be learned with the field);
    `rejected_fixes` counts the fixes refused since the dive started, by reason."""

    cycle: Cycle
    dr_source: str
    fix_lat_deg: float
    fix_lon_deg: float
    dr_lat_deg: float
    dr_lon_deg: float
    hdop: float
    satellites: int
    speed_source: str = "autopilot"
    speed_mps: float = math.nan
    rejected_fixes: dict = field(default_factory=dict)

    def describe(self) -> str:
        d = self.cycle.drift_en_m
        dur = self.cycle.duration_s
        speed = "" if self.dr_source == "autopilot" else f" at {self.speed_mps:.2f} m/s ({self.speed_source})"
        return (f"surfaced t={self.cycle.surface_time_s:.1f} s after {dur:.0f} s: drift E {d[0]:+.1f} "
                f"N {d[1]:+.1f} m ({math.hypot(*d) / dur:.3f} m/s), DR {self.dr_source}{speed}, "
                f"HDOP {self.hdop:.1f}, {self.satellites} sats")


@dataclass(frozen=True)
class CycleDropped(Event):
    time_s: float
    reason: str
    level = "warning"

    def describe(self) -> str:
        return f"cycle dropped at t={self.time_s:.1f} s: {self.reason}"


@dataclass(frozen=True)
class FixRejected(Event):
    time_s: float
    reason: str
    key: str = ""
    level = "debug"

    def describe(self) -> str:
        return f"fix rejected at t={self.time_s:.1f} s: {self.reason}"


@dataclass(frozen=True, eq=False)
class FixRejections(Event):
    """Fixes refused since the previous summary, by reason key; once per surfacing."""

    time_s: float
    counts: dict

    def describe(self) -> str:
        parts = ", ".join(f"{n} {k}" for k, n in sorted(self.counts.items()))
        return f"{sum(self.counts.values())} fixes rejected by t={self.time_s:.1f} s ({parts})"


@dataclass(frozen=True)
class Rebooted(Event):
    time_s: float
    level = "warning"

    def describe(self) -> str:
        return f"autopilot rebooted (boot clock back to {self.time_s:.1f} s); open dive discarded"


@dataclass(frozen=True)
class DrSourceChanged(Event):
    time_s: float
    source: str
    reason: str = ""

    def describe(self) -> str:
        return f"DR source -> {self.source} at t={self.time_s:.1f} s: {self.reason}"
