"""The simulator's ground truth geodesy: WGS84 lat/lon <-> local ENU metres about the origin.

The physics runs in the local tangent plane of the WGS84 ellipsoid at the origin: a surface
point (height 0) is taken to Earth-centred, Earth-fixed (ECEF) coordinates and projected onto
the plane spanned by the origin's east and north unit vectors. The inverse walks along the
plane's normal from the point (e, n) until it meets the ellipsoid, a quadratic in the height
above the plane, solved in the numerically stable form. Round trips are exact to float
precision at any distance the simulator uses.

This is the simulator's own code: what an autopilot reports is derived from this truth with
the autopilot's own (different) conventions (`sim.navframe`), so an agent that mixes them up
shows it against the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

WGS84_A_M = 6378137.0                   # semi-major axis
WGS84_INV_F = 298.257223563             # inverse flattening
WGS84_F = 1.0 / WGS84_INV_F
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)  # semi-minor axis
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)     # first eccentricity squared


def ecef_m(lat_deg, lon_deg) -> np.ndarray:
    """ECEF coordinates (..., 3) of surface points (ellipsoidal height 0)."""
    phi = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lam = np.radians(np.asarray(lon_deg, dtype=np.float64))
    s = np.sin(phi)
    nu = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)   # prime-vertical radius
    ring = nu * np.cos(phi)
    return np.stack([ring * np.cos(lam), ring * np.sin(lam), nu * (1.0 - WGS84_E2) * s], axis=-1)


def geodetic_deg(xyz_m) -> tuple[np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg) of ECEF points lying on the ellipsoid (Bowring's parametric latitude)."""
    p = np.asarray(xyz_m, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.hypot(x, y)
    lon = np.arctan2(y, x)
    # on the surface, tan(lat) = z / ((1 - e2) r) exactly
    lat = np.arctan2(z, (1.0 - WGS84_E2) * r)
    return np.degrees(lat), np.degrees(lon)


@dataclass(frozen=True)
class TruthFrame:
    """WGS84 tangent plane about (lat0_deg, lon0_deg): `_en_m` arrays are (east_m, north_m)."""

    lat0_deg: float
    lon0_deg: float
    _origin: np.ndarray = field(init=False, repr=False, compare=False)
    _axes: np.ndarray = field(init=False, repr=False, compare=False)   # rows: east, north, up
    _origin_xyz: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat0, lon0 = float(self.lat0_deg), float(self.lon0_deg)
        if not (math.isfinite(lat0) and math.isfinite(lon0)) or abs(lat0) > 90.0:
            raise ValueError(f"origin ({self.lat0_deg!r}, {self.lon0_deg!r}) is not a latitude "
                             "in [-90, 90] and a finite longitude")
        object.__setattr__(self, "lat0_deg", lat0)
        object.__setattr__(self, "lon0_deg", lon0)
        phi, lam = math.radians(lat0), math.radians(lon0)
        sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        axes = np.array([[-sl, cl, 0.0],
                         [-sp * cl, -sp * sl, cp],
                         [cp * cl, cp * sl, sp]])
        object.__setattr__(self, "_origin", ecef_m(lat0, lon0))
        object.__setattr__(self, "_axes", axes)
        object.__setattr__(self, "_origin_xyz", tuple(float(v) for v in self._origin))

    def to_en_m(self, lat_deg, lon_deg) -> np.ndarray:
        """(N, 2) east/north metres of surface points given in degrees (scalars or arrays)."""
        d = ecef_m(np.atleast_1d(lat_deg), np.atleast_1d(lon_deg)) - self._origin
        return d @ self._axes[:2].T

    def latlon_at(self, east_m: float, north_m: float) -> tuple[float, float]:
        """`to_latlon` of one point on Python floats (for per-message use: no numpy overhead)."""
        ax = self._axes
        ox, oy, oz = self._origin_xyz
        bx = ox + east_m * ax[0][0] + north_m * ax[1][0]
        by = oy + east_m * ax[0][1] + north_m * ax[1][1]
        bz = oz + east_m * ax[0][2] + north_m * ax[1][2]
        ux, uy, uz = ax[2]
        wa, wb = 1.0 / WGS84_A_M**2, 1.0 / WGS84_B_M**2
        qa = wa * (ux * ux + uy * uy) + wb * uz * uz
        qb = wa * (bx * ux + by * uy) + wb * bz * uz
        qc = wa * (bx * bx + by * by) + wb * bz * bz - 1.0
        u = -qc / (qb + math.sqrt(qb * qb - qa * qc))
        x, y, z = bx + u * ux, by + u * uy, bz + u * uz
        lat = math.atan2(z, (1.0 - WGS84_E2) * math.hypot(x, y))
        return math.degrees(lat), math.degrees(math.atan2(y, x))

    def to_latlon(self, en_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg) arrays of the surface points whose tangent-plane projection is en_m."""
        p = np.asarray(en_m, dtype=np.float64)
        if p.shape[-1:] != (2,):
            raise ValueError(f"en_m must have shape (2,) or (N, 2), got {p.shape}")
        p = p.reshape(-1, 2)
        base = self._origin + p @ self._axes[:2]          # the point in the plane
        up = self._axes[2]
        # |D (base + u up)|^2 = 1 with D = diag(1/a, 1/a, 1/b): qa u^2 + 2 qb u + qc = 0
        w = np.array([1.0 / WGS84_A_M**2, 1.0 / WGS84_A_M**2, 1.0 / WGS84_B_M**2])
        qa = float(np.sum(w * up * up))
        qb = base @ (w * up)
        qc = (base * base) @ w - 1.0
        disc = np.sqrt(qb * qb - qa * qc)
        # the root near 0: u = -qc / (qb + disc) avoids cancellation
        u = -qc / (qb + disc)
        return geodetic_deg(base + u[:, None] * up)
