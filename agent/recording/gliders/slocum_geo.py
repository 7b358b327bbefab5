"""Slocum positions and axes: NMEA DDMM.MMMM to degrees, and the UTM grid the glider navigates in.

A Slocum logs positions as NMEA `DDMM.MMMM` (`DDDMM.MMMM` for longitude); values beyond
+-9000/+-18000 (the 69696969 "no fix" sentinel) or with minutes >= 60 are not positions. Its
local mission coordinates, and so its currents `m_water_vx/vy`, are along the UTM grid of the
zone it started in, whose north differs from true north by the grid convergence.
"""

from __future__ import annotations

import numpy as np

NMEA_LAT_LIMIT, NMEA_LON_LIMIT = 9000.0, 18000.0
UTM_ZONE_WIDTH_DEG = 6.0


def nmea_to_deg(value) -> np.ndarray:
    """Decimal degrees from NMEA DDMM.MMMM (DDDMM.MMMM for longitude); sign kept."""
    v = np.asarray(value, dtype=np.float64)
    a = np.abs(v)
    whole = np.floor(a / 100.0)
    return np.sign(v) * (whole + (a - 100.0 * whole) / 60.0)


def nmea_ok(lat, lon) -> np.ndarray:
    """Which (lat, lon) pairs are NMEA positions (finite, in range, minutes below 60)."""
    lat, lon = np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
    minutes_ok = (np.abs(lat) % 100.0 < 60.0) & (np.abs(lon) % 100.0 < 60.0)
    return np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= NMEA_LAT_LIMIT) & (np.abs(lon) <= NMEA_LON_LIMIT) & minutes_ok


def utm_central_meridian_deg(lon_deg) -> np.ndarray:
    """Central meridian of the standard 6-degree UTM zone holding `lon_deg` (no Norway/Svalbard exceptions)."""
    zone = np.floor((np.asarray(lon_deg, dtype=np.float64) + 180.0) / UTM_ZONE_WIDTH_DEG) % 60 + 1
    return zone * UTM_ZONE_WIDTH_DEG - 183.0


def grid_convergence_deg(lat_deg, lon_deg, central_meridian_deg=None) -> np.ndarray:
    """Angle from true north to UTM grid north, positive when grid north lies east of true north.

    Transverse Mercator on the sphere: tan(gamma) = tan(lon - lon0) sin(lat) (Snyder, Map
    Projections: A Working Manual, USGS PP 1395, 1987, ch. 8); the ellipsoid's correction is
    below 0.01 deg inside a zone. `central_meridian_deg` (lon0) defaults to that of the zone
    holding each point; a glider keeps one zone for a whole mission, so pass the mission's.
    """
    lon0 = utm_central_meridian_deg(lon_deg) if central_meridian_deg is None else central_meridian_deg
    dlon = np.radians(np.asarray(lon_deg, dtype=np.float64) - lon0)
    return np.degrees(np.arctan(np.tan(dlon) * np.sin(np.radians(lat_deg))))


def grid_to_true_en(v_grid_en, convergence_deg) -> np.ndarray:
    """East/north vectors from UTM grid axes to true axes: rotate clockwise by the convergence."""
    v = np.asarray(v_grid_en, dtype=np.float64).reshape(-1, 2)
    g = np.radians(np.asarray(convergence_deg, dtype=np.float64)).reshape(-1)
    c, s = np.cos(g), np.sin(g)
    return np.column_stack([v[:, 0] * c + v[:, 1] * s, -v[:, 0] * s + v[:, 1] * c])
