"""GPS fix checks: is one fix valid, and do several agree (allowing for drift at the surface).

A fix from GPS_RAW_INT is valid with fix_type >= 3, finite lat/lon in range and not (0, 0),
a time after the previous fix, satellites >= min_satellites (255 = unknown) and HDOP =
eph/100 <= max_hdop (65535 = unknown). Fixes taken at the surface minutes apart are
consistent when they lie within `fix_consistency_m` plus `surface_drift_mps` times the time
between them: a vehicle (a glider most of all) drifts at the surface between fixes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

HDOP_UNKNOWN_EPH = 65535
SATS_UNKNOWN = 255


@dataclass(frozen=True, eq=False)
class Fix:
    """An accepted GPS fix; `en_m` in the detector's working frame."""

    time_s: float
    en_m: np.ndarray
    lat_deg: float
    lon_deg: float
    hdop: float
    satellites: int


class Problem(NamedTuple):
    """Why a fix is refused: a short `key` (counted per surfacing) and a sentence."""

    key: str
    reason: str


def position_problem(t: float | None, lat_e7: float, lon_e7: float, last_fix_s: float | None) -> Problem | None:
    """Time and position checks. `Problem("repeat", ...)` is the same fix sent again (ignore it)."""
    if t is None:
        return Problem("time", "no boot clock yet to time the fix")
    if not (math.isfinite(lat_e7) and math.isfinite(lon_e7)):
        return Problem("nan", f"non-finite lat/lon ({lat_e7}, {lon_e7})")
    if lat_e7 == 0 and lon_e7 == 0:
        return Problem("zero", "lat/lon is (0, 0)")
    if abs(lat_e7) > 90e7 or abs(lon_e7) > 180e7:
        return Problem("range", f"lat/lon ({lat_e7:.0f}, {lon_e7:.0f}) degE7 out of range")
    if last_fix_s is not None and t == last_fix_s:
        return Problem("repeat", "the same fix again")
    if last_fix_s is not None and t < last_fix_s:
        return Problem("order", f"fix time {t:.3f} s before the previous fix at {last_fix_s:.3f} s")
    return None


def quality_problem(eph: float, sats: float, min_satellites: int, max_hdop: float) -> Problem | None:
    """Satellite count and HDOP checks."""
    if not math.isfinite(sats) or sats == SATS_UNKNOWN or sats < min_satellites:
        return Problem("sats", f"satellites {sats:g} < min_satellites {min_satellites}")
    if not math.isfinite(eph) or eph >= HDOP_UNKNOWN_EPH or eph < 0:
        return Problem("hdop", f"HDOP unknown (eph {eph:g})")
    if eph / 100.0 > max_hdop:
        return Problem("hdop", f"HDOP {eph / 100.0:.2f} > max_hdop {max_hdop:g}")
    return None


def excess_m(a: Fix, b: Fix, drift_mps: float) -> float:
    """How far apart two fixes are beyond what surface drift explains in the time between them."""
    return math.hypot(*(a.en_m - b.en_m)) - drift_mps * abs(a.time_s - b.time_s)


def consistent(fixes: list[Fix], threshold_m: float, drift_mps: float) -> tuple[list[int], list[tuple[int, float]]]:
    """Indices kept and (index, excess metres) rejected, worst first.

    A fix's excess is its distance from the median of the others less the drift allowed over
    the median time to them. Of two that disagree the earlier goes (the later is nearer to
    what the vehicle does next).
    """
    points = np.array([f.en_m for f in fixes]).reshape(-1, 2)
    times = np.array([f.time_s for f in fixes])
    keep = list(range(len(fixes)))
    rejected: list[tuple[int, float]] = []
    while len(keep) >= 3:
        d = []
        for i in keep:
            others = [j for j in keep if j != i]
            off = float(np.hypot(*(points[i] - np.median(points[others], axis=0))))
            d.append(off - drift_mps * float(np.median(np.abs(times[others] - times[i]))))
        worst = int(np.argmax(d))
        if d[worst] <= threshold_m:
            break
        rejected.append((keep.pop(worst), d[worst]))
    if len(keep) == 2:
        d2 = excess_m(fixes[keep[0]], fixes[keep[1]], drift_mps)
        if d2 > threshold_m:
            rejected.append((keep.pop(0), d2))
    return keep, rejected
