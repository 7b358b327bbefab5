"""WGS84 local tangent plane (ENU metres about an origin) and MAVLink unit helpers.

The frame is the true tangent plane at the origin: a point on the ellipsoid is taken to
Earth-centred coordinates and projected onto the plane spanned by the local east and north
axes. To first order `east = N cos(lat0) dlon` and `north = M dlat`, with M and N the
meridional and prime-vertical radii of curvature at the origin latitude. The exact projection
keeps distances from the origin within about 1e-5 of the geodesic at 50 km at any latitude;
the first-order (equirectangular) form alone is off by 0.15 % at 45 deg and 0.4 % at 70 deg.
The inverse intersects the plane's normal line with the ellipsoid (a quadratic), so round
trips are exact to float precision. Longitude wrap at +-180 comes out of the trigonometry.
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


def ned_to_en(ned) -> np.ndarray:
    """(N, 2) east/north from MAVLink NED rows (x = north, y = east, optional z = down)."""
    a = np.atleast_2d(np.asarray(ned, dtype=np.float64))
    if a.shape[-1] not in (2, 3):
        raise ValueError(f"ned_to_en: rows must have 2 or 3 columns, got shape {a.shape}")
    return a[:, [1, 0]].copy()


def en_to_ned(en_m, down_m=0.0) -> np.ndarray:
    """(N, 3) MAVLink north/east/down from east/north rows and a depth (down > 0 underwater)."""
    en = np.asarray(en_m, dtype=np.float64).reshape(-1, 2)
    down = np.broadcast_to(np.asarray(down_m, dtype=np.float64), (en.shape[0],))
    return np.column_stack([en[:, 1], en[:, 0], down])


def from_degE7(value):
    """Degrees from MAVLink's integer 1e-7 degrees (float for a scalar, array for arrays)."""
    a = np.asarray(value, dtype=np.float64) / 1e7
    return float(a) if a.ndim == 0 else a


def to_degE7(deg):
    """MAVLink's integer 1e-7 degrees, rounded to nearest (int for a scalar)."""
    a = np.asarray(deg, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"to_degE7: non-finite degrees {deg!r}")
    r = np.rint(a * 1e7).astype(np.int64)
    return int(r) if r.ndim == 0 else r
