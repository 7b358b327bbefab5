"""The autopilots' own local frames: how they turn lat/lon into LOCAL_POSITION_NED and back.

Neither autopilot uses a WGS84 tangent plane, and an agent that assumes one is wrong by
metres to tens of metres over a long leg. Both conventions are implemented here from the
autopilots' sources, independently of the agent's code, working on the degE7 integers that
MAVLink carries:

- ArduPilot (`libraries/AP_Common/Location.cpp`): equirectangular on a sphere of radius
  6378100 m. `Location::get_distance_NE(loc2)` gives north = dlat * LOCATION_SCALING_FACTOR
  and east = diff_longitude(lng2, lng1) * LOCATION_SCALING_FACTOR * longitude_scale(mid),
  where LOCATION_SCALING_FACTOR = 0.011131884502145034 m per 1e-7 deg (1e-7 * DEG_TO_RAD *
  RADIUS_OF_EARTH), mid = (lat1 + lat2) / 2 in integer arithmetic, and
  `longitude_scale(lat) = max(cos(lat), 0.01)`. `Location::offset(ofs_north, ofs_east)`
  inverts it: dlat = int32(ofs_north / LOCATION_SCALING_FACTOR), dlng = int64(ofs_east /
  LOCATION_SCALING_FACTOR / longitude_scale(lat + dlat / 2)) (C casts truncate toward zero).
  EKF3 places a GPS fix at `EKF_origin.get_distance_NE_ftype(gpsloc)` and reports its global
  position as `EKF_origin.offset(position.x, position.y)`: LOCAL_POSITION_NED is that NE.
- PX4 (`src/lib/geo/geo.cpp`, `MapProjection::project / reproject`): azimuthal equidistant
  projection about the reference point on a sphere of CONSTANTS_RADIUS_OF_EARTH = 6371000 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ARDUPILOT_RADIUS_M = 6378100.0
LOCATION_SCALING_FACTOR = 0.011131884502145034     # m per 1e-7 deg of latitude (ArduPilot)
LONGITUDE_SCALE_MIN = 0.01
PX4_RADIUS_M = 6371000.0
DEG_E7 = 1e7
AUTOPILOTS = ("ardupilot", "px4")


def _e7(x) -> np.ndarray:
    """degE7 as int64 when integral (what MAVLink carries), else float64 (an EKF's own state)."""
    a = np.atleast_1d(np.asarray(x))
    return a.astype(np.int64) if np.issubdtype(a.dtype, np.integer) else a.astype(np.float64)


def _c_div2(x: np.ndarray) -> np.ndarray:
    """x / 2 as C integer division (truncates toward zero); plain halving for floats."""
    if not np.issubdtype(x.dtype, np.integer):
        return 0.5 * x
    return np.where(x >= 0, x // 2, -((-x) // 2))


def _longitude_scale(lat_e7: np.ndarray) -> np.ndarray:
    return np.maximum(np.cos(np.radians(lat_e7 * 1e-7)), LONGITUDE_SCALE_MIN)


def _wrap_lon_e7(lon: np.ndarray) -> np.ndarray:
    lon = np.where(lon > 1800000000, lon - 3600000000, lon)
    return np.where(lon < -1800000000, lon + 3600000000, lon)


@dataclass(frozen=True)
class ArduPilotFrame:
    """ArduPilot's `Location` offsets from an EKF origin given in degE7 (module docstring)."""

    origin_lat_e7: int
    origin_lon_e7: int
    name: str = "ardupilot"

    def to_ne_m(self, lat_e7, lon_e7) -> np.ndarray:
        """(N, 2) north, east metres from the origin: `origin.get_distance_NE(loc)`; integer
        degE7 exactly as ArduPilot, fractional degE7 (a filter's unquantised state) smoothly."""
        lat, lon = _e7(lat_e7), _e7(lon_e7)
        dlat = lat - self.origin_lat_e7
        dlon = _wrap_lon_e7(lon - self.origin_lon_e7)
        mid = _c_div2(lat + self.origin_lat_e7)
        north = dlat * LOCATION_SCALING_FACTOR
        east = dlon * LOCATION_SCALING_FACTOR * _longitude_scale(mid)
        return np.column_stack([north, east])

    def ne_at(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) of an unquantised position (an EKF's own state) on Python floats."""
        lat, lon = lat_deg * DEG_E7, lon_deg * DEG_E7
        dlon = lon - self.origin_lon_e7
        if dlon > 1800000000:
            dlon -= 3600000000
        elif dlon < -1800000000:
            dlon += 3600000000
        scale = max(math.cos(math.radians(0.5 * (lat + self.origin_lat_e7) * 1e-7)), LONGITUDE_SCALE_MIN)
        return (lat - self.origin_lat_e7) * LOCATION_SCALING_FACTOR, dlon * LOCATION_SCALING_FACTOR * scale

    def to_e7(self, ne_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_e7, lon_e7) int64 arrays of `origin.offset(north, east)`."""
        p = np.asarray(ne_m, dtype=np.float64).reshape(-1, 2)
        dlat = np.trunc(p[:, 0] / LOCATION_SCALING_FACTOR).astype(np.int64)
        lat = self.origin_lat_e7 + dlat
        scale = _longitude_scale(self.origin_lat_e7 + _c_div2(dlat))
        dlon = np.trunc(p[:, 1] / LOCATION_SCALING_FACTOR / scale).astype(np.int64)
        return lat, _wrap_lon_e7(self.origin_lon_e7 + dlon)


@dataclass(frozen=True)
class Px4Frame:
    """PX4's `MapProjection` about a reference point (module docstring)."""

    origin_lat_e7: int
    origin_lon_e7: int
    name: str = "px4"

    def to_ne_m(self, lat_e7, lon_e7) -> np.ndarray:
        """(N, 2) north, east metres: `MapProjection::project`."""
        lat0 = math.radians(self.origin_lat_e7 / DEG_E7)
        lon0 = math.radians(self.origin_lon_e7 / DEG_E7)
        lat = np.radians(_e7(lat_e7) / DEG_E7)
        dlon = np.radians(_e7(lon_e7) / DEG_E7) - lon0
        s0, c0 = math.sin(lat0), math.cos(lat0)
        s, c, cd = np.sin(lat), np.cos(lat), np.cos(dlon)
        arc = np.arccos(np.clip(s0 * s + c0 * c * cd, -1.0, 1.0))
        k = np.where(arc > 0, arc / np.where(arc > 0, np.sin(arc), 1.0), 1.0)
        north = k * (c0 * s - s0 * c * cd) * PX4_RADIUS_M
        east = k * c * np.sin(dlon) * PX4_RADIUS_M
        return np.column_stack([north, east])

    def ne_at(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) of one position on Python floats."""
        ne = self.to_ne_m(np.array([lat_deg * DEG_E7]), np.array([lon_deg * DEG_E7]))[0]
        return float(ne[0]), float(ne[1])

    def to_e7(self, ne_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_e7, lon_e7) int64 arrays: `MapProjection::reproject`, rounded to degE7."""
        p = np.asarray(ne_m, dtype=np.float64).reshape(-1, 2)
        lat0 = math.radians(self.origin_lat_e7 / DEG_E7)
        lon0 = math.radians(self.origin_lon_e7 / DEG_E7)
        s0, c0 = math.sin(lat0), math.cos(lat0)
        x, y = p[:, 0] / PX4_RADIUS_M, p[:, 1] / PX4_RADIUS_M
        arc = np.hypot(x, y)
        sa, ca = np.sin(arc), np.cos(arc)
        safe = np.where(arc > 0, arc, 1.0)
        lat = np.where(arc > 0, np.arcsin(np.clip(ca * s0 + x * sa * c0 / safe, -1.0, 1.0)), lat0)
        lon = np.where(arc > 0, lon0 + np.arctan2(y * sa, arc * c0 * ca - x * s0 * sa), lon0)
        return (np.rint(np.degrees(lat) * DEG_E7).astype(np.int64),
                _wrap_lon_e7(np.rint(np.degrees(lon) * DEG_E7).astype(np.int64)))


def deg_to_e7(deg) -> np.ndarray:
    """Degrees to the nearest degE7 integers (what a receiver puts on the wire)."""
    return np.rint(np.asarray(deg, dtype=np.float64) * DEG_E7).astype(np.int64)


def nav_frame(autopilot: str, origin_lat_deg: float, origin_lon_deg: float):
    """The local frame `autopilot` ("ardupilot" or "px4") uses about an EKF origin in degrees."""
    lat0, lon0 = int(deg_to_e7(origin_lat_deg)), int(deg_to_e7(origin_lon_deg))
    if autopilot == "ardupilot":
        return ArduPilotFrame(lat0, lon0)
    if autopilot == "px4":
        return Px4Frame(lat0, lon0)
    raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {autopilot!r}")
