"""WGS84 local tangent plane (ENU metres about an origin) and MAVLink unit helpers.

The frame is the true tangent plane at the origin: a point on the ellipsoid is taken to
Earth-centred coordinates and projected onto the plane spanned by the local east and north
axes. To first order `east = N cos(lat0) dlon` and `north = M dlat`, with M and N the
meridional and prime-vertical radii of curvature at the origin latitude. The exact projection
keeps distances from the origin within about 1e-5 of the geodesic at 50 km at any latitude;
the first-order (equirectangular) form alone is off by 0.15 % at 45 deg and 0.4 % at 70 deg.
The inverse intersects the plane's normal line with the ellipsoid (a quadratic), so round
trips are exact to float precision. Longitude wrap at +-180 comes out of the trigonometry.

An autopilot's LOCAL_POSITION_NED is not this plane: each autopilot measures north/east from
its EKF origin in its own convention (`ArduPilotNed`, `Px4Ned`, `TangentNed`, chosen by
`autopilot_ned`). Go through lat/lon to bring its offsets into a `LocalFrame`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

A_M = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)
B_M = A_M * (1.0 - F)


def meridional_radius_m(lat_deg: float) -> float:
    """M: radius of curvature of the meridian at `lat_deg`."""
    s = np.sin(np.radians(lat_deg))
    return float(A_M * (1.0 - E2) / (1.0 - E2 * s * s) ** 1.5)


def prime_vertical_radius_m(lat_deg: float) -> float:
    """N: radius of curvature in the prime vertical at `lat_deg`."""
    s = np.sin(np.radians(lat_deg))
    return float(A_M / np.sqrt(1.0 - E2 * s * s))


def _ecef_m(lat_deg, lon_deg) -> np.ndarray:
    """Earth-centred coordinates (..., 3) of points on the ellipsoid (height 0)."""
    phi = np.radians(lat_deg)
    lam = np.radians(lon_deg)
    sp, cp = np.sin(phi), np.cos(phi)
    n = A_M / np.sqrt(1.0 - E2 * sp * sp)
    return np.stack([n * cp * np.cos(lam), n * cp * np.sin(lam), n * (1.0 - E2) * sp], axis=-1)


@dataclass(frozen=True)
class LocalFrame:
    """ENU tangent plane about (lat0_deg, lon0_deg); column 0 = east, column 1 = north."""

    lat0_deg: float
    lon0_deg: float
    _origin_ecef_m: np.ndarray = field(init=False, repr=False, compare=False)
    _enu_rows: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat0, lon0 = float(self.lat0_deg), float(self.lon0_deg)
        if not (np.isfinite(lat0) and np.isfinite(lon0)) or abs(lat0) > 90.0:
            raise ValueError(f"LocalFrame origin ({self.lat0_deg}, {self.lon0_deg}) is not a valid lat/lon")
        object.__setattr__(self, "lat0_deg", lat0)
        object.__setattr__(self, "lon0_deg", lon0)
        phi, lam = np.radians(lat0), np.radians(lon0)
        sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
        rows = np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])
        object.__setattr__(self, "_origin_ecef_m", _ecef_m(lat0, lon0))
        object.__setattr__(self, "_enu_rows", rows)

    @property
    def meridional_radius_m(self) -> float:
        return meridional_radius_m(self.lat0_deg)

    @property
    def prime_vertical_radius_m(self) -> float:
        return prime_vertical_radius_m(self.lat0_deg)

    def to_en_m(self, lat_deg, lon_deg) -> np.ndarray:
        """(N, 2) east/north metres of points given in degrees (scalars or arrays)."""
        lat = np.asarray(lat_deg, dtype=np.float64).reshape(-1)
        lon = np.asarray(lon_deg, dtype=np.float64).reshape(-1)
        if lat.shape != lon.shape:
            raise ValueError(f"to_en_m: lat has {lat.size} values, lon has {lon.size}")
        d = _ecef_m(lat, lon) - self._origin_ecef_m
        return d @ self._enu_rows[:2].T

    def to_latlon(self, en_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg) arrays of the ellipsoid points under east/north `en_m` (N, 2).

        Raises ValueError for points whose normal line misses the ellipsoid (beyond ~R).
        """
        en = np.asarray(en_m, dtype=np.float64).reshape(-1, 2)
        scale = np.array([1.0 / A_M, 1.0 / A_M, 1.0 / B_M])
        up = self._enu_rows[2] * scale
        s0 = self._origin_ecef_m * scale
        sv = (en @ self._enu_rows[:2]) * scale
        # |s0 + sv + u up|^2 = 1 with |s0| = 1: alpha u^2 + 2 beta u + gamma = 0
        alpha = up @ up
        beta = s0 @ up + sv @ up
        gamma = 2.0 * (sv @ s0) + np.einsum("ij,ij->i", sv, sv)
        disc = beta * beta - alpha * gamma
        if np.any(disc < 0.0):
            bad = int(np.flatnonzero(disc < 0.0)[0])
            raise ValueError(f"to_latlon: en_m row {bad} = {en[bad].tolist()} is beyond the tangent plane's reach")
        u = -gamma / (beta + np.copysign(np.sqrt(disc), beta))  # root nearest 0, no cancellation
        p = self._origin_ecef_m + en @ self._enu_rows[:2] + u[:, None] * self._enu_rows[2]
        lat = np.degrees(np.arctan2(p[:, 2], (1.0 - E2) * np.hypot(p[:, 0], p[:, 1])))
        lon = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        return lat, lon


def wrap_lon_deg(lon_deg):
    """Longitude folded into [-180, 180)."""
    return (np.asarray(lon_deg, dtype=np.float64) + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------- autopilot conventions
# ArduPilot, libraries/AP_Common/Location.cpp and AP_Math/definitions.h: metres per 1e-7 deg
# of latitude on a sphere of radius 6378100 m (RADIUS_OF_EARTH).
ARDUPILOT_RADIUS_M = 6378100.0
LOCATION_SCALING_FACTOR = 0.011131884502145034
LOCATION_SCALING_FACTOR_INV = 89.83204953368922
ARDUPILOT_MIN_LON_SCALE = 0.01
# PX4, src/lib/geo (MapProjection; CONSTANTS_RADIUS_OF_EARTH).
PX4_RADIUS_M = 6371000.0
AUTOPILOT_CONVENTIONS = ("ardupilot", "px4", "tangent")
INFER_ITERATIONS = 8


def _trunc_half_e7(a, b):
    """C's `(a + b) / 2` on int32 degE7: integer division truncating toward zero."""
    s = np.asarray(a, dtype=np.int64) + np.asarray(b, dtype=np.int64)
    return np.where(s >= 0, s // 2, -((-s) // 2))


def _ardupilot_lon_scale(lat_e7):
    """ArduPilot's `Location::longitude_scale(int32 lat)`: cos(lat), at least 0.01."""
    return np.maximum(np.cos(np.asarray(lat_e7, dtype=np.float64) * 1e-7 * np.pi / 180.0), ARDUPILOT_MIN_LON_SCALE)


def _wrap_e7(dlon_e7):
    return (np.asarray(dlon_e7, dtype=np.float64) + 180e7) % 360e7 - 180e7


@dataclass(frozen=True)
class ArduPilotNed:
    """ArduPilot's north/east from an EKF origin given in integer degE7 (GPS_GLOBAL_ORIGIN).

    `Location::get_distance_NE`: north = dlat * F, east = dlon * F * cos(mean lat), with
    F = LOCATION_SCALING_FACTOR, dlat/dlon in 1e-7 deg and the mean latitude the int32
    `(lat + lat0) / 2` (truncated). An equirectangular map on a 6378100 m sphere: north is
    ~0.4 % long against WGS84 at mid latitudes, and a parallel is a straight east line.
    """

    lat0_e7: int
    lon0_e7: int

    @property
    def lat0_deg(self) -> float:
        return self.lat0_e7 / 1e7

    @property
    def lon0_deg(self) -> float:
        return self.lon0_e7 / 1e7

    def to_ne_m(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        """(north_m, east_m) of points as ArduPilot's EKF would measure them from its origin."""
        lat_e7 = np.asarray(lat_deg, dtype=np.float64).reshape(-1) * 1e7
        lon_e7 = np.asarray(lon_deg, dtype=np.float64).reshape(-1) * 1e7
        mean = _trunc_half_e7(np.rint(lat_e7), self.lat0_e7)
        north = (lat_e7 - self.lat0_e7) * LOCATION_SCALING_FACTOR
        east = _wrap_e7(lon_e7 - self.lon0_e7) * LOCATION_SCALING_FACTOR * _ardupilot_lon_scale(mean)
        return north, east

    def to_latlon(self, north_m, east_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg) whose `to_ne_m` is (north_m, east_m): the exact inverse, no rounding."""
        n = np.asarray(north_m, dtype=np.float64).reshape(-1)
        e = np.asarray(east_m, dtype=np.float64).reshape(-1)
        lat_e7 = self.lat0_e7 + n / LOCATION_SCALING_FACTOR
        mean = _trunc_half_e7(np.rint(lat_e7), self.lat0_e7)
        lon_e7 = self.lon0_e7 + e / (LOCATION_SCALING_FACTOR * _ardupilot_lon_scale(mean))
        return lat_e7 / 1e7, _wrap_e7(lon_e7) / 1e7

    @staticmethod
    def infer_origin(lat_e7: int, lon_e7: int, north_m: float, east_m: float) -> ArduPilotNed:
        """The origin from which `Location::offset(north, east)` gives (lat_e7, lon_e7).

        ArduPilot reports GLOBAL_POSITION_INT as the EKF origin offset by its NED position:
        dlat = int(north / F), dlon = int64(east / F / longitude_scale(lat0 + dlat / 2)), both
        truncated. Undone exactly (to one 1e-7 deg for float32 positions).
        """
        dlat = int(north_m * LOCATION_SCALING_FACTOR_INV)
        lat0 = int(lat_e7) - dlat
        half = int(dlat / 2)
        dlon = int(east_m * LOCATION_SCALING_FACTOR_INV / float(_ardupilot_lon_scale(lat0 + half)))
        lon0 = int(_wrap_e7(int(lon_e7) - dlon))
        return ArduPilotNed(lat0, lon0)


@dataclass(frozen=True)
class Px4Ned:
    """PX4's azimuthal equidistant projection on a 6371000 m sphere (MapProjection, src/lib/geo)."""

    lat0_deg: float
    lon0_deg: float

    def to_ne_m(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        lat = np.radians(np.asarray(lat_deg, dtype=np.float64).reshape(-1))
        dlon = np.radians(np.asarray(lon_deg, dtype=np.float64).reshape(-1) - self.lon0_deg)
        p0 = np.radians(self.lat0_deg)
        sp0, cp0, sl, cl = np.sin(p0), np.cos(p0), np.sin(lat), np.cos(lat)
        c = np.arccos(np.clip(sp0 * sl + cp0 * cl * np.cos(dlon), -1.0, 1.0))
        k = np.where(c > 0.0, c / np.where(c > 0.0, np.sin(c), 1.0), 1.0)
        north = k * (cp0 * sl - sp0 * cl * np.cos(dlon)) * PX4_RADIUS_M
        east = k * cl * np.sin(dlon) * PX4_RADIUS_M
        return north, east

    def to_latlon(self, north_m, east_m) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(north_m, dtype=np.float64).reshape(-1) / PX4_RADIUS_M
        y = np.asarray(east_m, dtype=np.float64).reshape(-1) / PX4_RADIUS_M
        p0 = np.radians(self.lat0_deg)
        sp0, cp0 = np.sin(p0), np.cos(p0)
        c = np.hypot(x, y)
        sc, cc = np.sin(c), np.cos(c)
        safe = np.where(c > 0.0, c, 1.0)
        lat = np.where(c > 0.0, np.arcsin(np.clip(cc * sp0 + x * sc * cp0 / safe, -1.0, 1.0)), p0)
        lon = np.radians(self.lon0_deg) + np.where(c > 0.0, np.arctan2(y * sc, c * cp0 * cc - x * sp0 * sc), 0.0)
        return np.degrees(lat), wrap_lon_deg(np.degrees(lon))


@dataclass(frozen=True)
class TangentNed:
    """North/east on the WGS84 tangent plane at the origin (`LocalFrame`), for other autopilots."""

    lat0_deg: float
    lon0_deg: float

    def to_ne_m(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        en = LocalFrame(self.lat0_deg, self.lon0_deg).to_en_m(lat_deg, lon_deg)
        return en[:, 1], en[:, 0]

    def to_latlon(self, north_m, east_m) -> tuple[np.ndarray, np.ndarray]:
        n = np.asarray(north_m, dtype=np.float64).reshape(-1)
        e = np.asarray(east_m, dtype=np.float64).reshape(-1)
        return LocalFrame(self.lat0_deg, self.lon0_deg).to_latlon(np.column_stack([e, n]))


def autopilot_ned(convention: str, lat0_e7: int, lon0_e7: int):
    """The NED convention `convention` ("ardupilot" | "px4" | "tangent") about an origin in degE7."""
    if convention == "ardupilot":
        return ArduPilotNed(int(lat0_e7), int(lon0_e7))
    if convention == "px4":
        return Px4Ned(lat0_e7 / 1e7, lon0_e7 / 1e7)
    if convention == "tangent":
        return TangentNed(lat0_e7 / 1e7, lon0_e7 / 1e7)
    raise ValueError(f"autopilot_ned: convention must be one of {AUTOPILOT_CONVENTIONS}, got {convention!r}")


def infer_autopilot_origin(convention: str, lat_e7: int, lon_e7: int, north_m: float, east_m: float):
    """The EKF origin from one position known both ways (GLOBAL_POSITION_INT and
    LOCAL_POSITION_NED of one time_boot_ms), inverting the autopilot's convention.

    ArduPilot's integer offset is undone exactly; the others by fixed-point iteration (the
    origin moved until the point's offset from it is (north, east)), which converges to
    float precision within a few steps below hundreds of km.
    """
    if convention == "ardupilot":
        return ArduPilotNed.infer_origin(lat_e7, lon_e7, north_m, east_m)
    lat, lon = lat_e7 / 1e7, lon_e7 / 1e7
    guess = autopilot_ned(convention, lat_e7, lon_e7)
    for _ in range(INFER_ITERATIONS):
        n, e = guess.to_ne_m(lat, lon)
        olat, olon = guess.to_latlon(n - north_m, e - east_m)
        guess = type(guess)(float(olat[0]), float(olon[0]))
    return guess
