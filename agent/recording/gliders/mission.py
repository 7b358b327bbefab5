"""What a glider log reader produces: per-dive cycles (or current measurements) in one local frame.

Pure data: no estimator, no recorder. Times are Unix seconds; positions are ENU metres about
the mission's first GPS fix (`frame`), column 0 east, column 1 north.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.recording.well_known import GLIDER_FORMATS as FORMATS


def displaced_en_m(frame: LocalFrame, start_latlon_deg, local_en_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points given as east/north metres from `start_latlon_deg` in *its own* tangent plane (a
    vehicle's through-water displacement, along true east and north where it is) as
    (en_m in `frame`, lat_deg, lon_deg). Adding them in the mission frame's axes instead would
    turn them by the meridian convergence between the two places (about 1 deg at 60 km east at
    60 N: 50 m on a 3 km dive)."""
    lat, lon = LocalFrame(float(start_latlon_deg[0]), float(start_latlon_deg[1])).to_latlon(local_en_m)
    return frame.to_en_m(lat, lon), lat, lon


@dataclass(frozen=True)
class GliderDive:
    """One dive of a glider log as a driftnav cycle, plus what the vehicle itself estimated.

    `onboard_forecast_en_mps` is the current the vehicle (or its basestation) believed in
    *before* this dive's surfacing fix (Seaglider: the previous dive's depth-averaged current;
    Slocum: the `m_water_vx/vy` in force during the dive), so it is a fair forecast baseline.
    `onboard_dac_en_mps` is the vehicle's own hindcast for this dive (computed from this
    dive's fix), kept for comparison and plots, never for forecasting this dive.
    `notes` says what was assumed for this dive (track source, correction removed, ...).
    `dive` is the glider's own name for the dive: the Seaglider's dive number, the Slocum
    segment (`2016-252-1-3`, from its file name) the descent was logged in.
    """

    dive: int | str
    cycle: Cycle
    start_latlon_deg: tuple[float, float]
    fix_latlon_deg: tuple[float, float]
    track_latlon_deg: np.ndarray
    onboard_forecast_en_mps: np.ndarray | None = None
    onboard_dac_en_mps: np.ndarray | None = None
    onboard_dac_error_mps: float | None = None
    surface_current_en_mps: np.ndarray | None = None
    notes: tuple[str, ...] = ()

    @property
    def drift_en_m(self) -> np.ndarray:
        return self.cycle.drift_en_m

    @property
    def duration_s(self) -> float:
        return self.cycle.duration_s


@dataclass(frozen=True)
class CurrentMeasurements:
    """Depth-averaged currents, one per underwater segment (IOOS `time_uv, lat_uv, lon_uv, u, v`)."""

    time_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    en_m: np.ndarray
    current_en_mps: np.ndarray

    def __post_init__(self) -> None:
        for name in ("time_s", "lat_deg", "lon_deg"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        object.__setattr__(self, "en_m", np.asarray(self.en_m, dtype=np.float64).reshape(-1, 2))
        object.__setattr__(self, "current_en_mps", np.asarray(self.current_en_mps, dtype=np.float64).reshape(-1, 2))
        n = self.time_s.size
        if not all(a.shape[0] == n for a in (self.lat_deg, self.lon_deg, self.en_m, self.current_en_mps)):
            raise ValueError(f"CurrentMeasurements: arrays disagree in length (time_s has {n})")

    def __len__(self) -> int:
        return int(self.time_s.size)


@dataclass(frozen=True)
class GliderMission:
    """A whole glider deployment read from disk: the frame, the vehicle and its dives.

    `assumptions` lists, in words, every choice the reader made that the log did not state
    (a unit taken from the format's documentation, the current-correction mode, a GPS error
    default, dives skipped and why); replay prints them and the summary keeps them.
    """

    format: str
    vehicle: str
    frame: LocalFrame
    dives: tuple[GliderDive, ...] = ()
    measurements: CurrentMeasurements | None = None
    assumptions: tuple[str, ...] = field(default_factory=tuple)

    @property
    def cycles(self) -> list[Cycle]:
        return [d.cycle for d in self.dives]

    @property
    def origin_latlon_deg(self) -> tuple[float, float]:
        return (self.frame.lat0_deg, self.frame.lon0_deg)
