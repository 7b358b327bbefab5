"""Unit strings of glider files (CF/UDUNITS spellings) to SI factors, and CF times to Unix seconds.

Glider files disagree on units for the same quantity (Seaglider `horz_speed` and
`surface_curr_*` are cm/s, its currents m/s), so every reader converts by the variable's own
`units` attribute and fails on a spelling it does not know rather than guess. Times are CF
`<unit> since <reference>` with a `calendar` (CF 1.x, section 4.4), decoded with cftime, so
any epoch (`seconds since 1990-01-01T00:00:00Z`, `days since 1950-01-01`, ...) works.
"""

from __future__ import annotations

import numpy as np

_SPEED = {"m/s": 1.0, "m s-1": 1.0, "m.s-1": 1.0, "meters/s": 1.0, "meter/s": 1.0, "meters/second": 1.0,
          "m/sec": 1.0, "mps": 1.0, "cm/s": 0.01, "cm s-1": 0.01, "cm.s-1": 0.01, "cm/sec": 0.01,
          "centimeters/s": 0.01, "mm/s": 0.001, "knots": 1852.0 / 3600.0, "knot": 1852.0 / 3600.0, "kt": 1852.0 / 3600.0}
_LENGTH = {"m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0, "cm": 0.01,
           "centimeters": 0.01, "km": 1000.0}
_ANGLE = {"degrees": 1.0, "degree": 1.0, "deg": 1.0, "degrees_true": 1.0, "degrees_north": 1.0,
          "degrees_east": 1.0, "radians": float(np.degrees(1.0)), "rad": float(np.degrees(1.0))}
_KINDS = {"speed": _SPEED, "length": _LENGTH, "angle_deg": _ANGLE}


def unit_text(raw, *, lower: bool = True) -> str | None:
    """A `units` attribute as a normalised string (bytes decoded, trimmed, lower case unless
    `lower` is False); None if absent."""
    if raw is None:
        return None
    if isinstance(raw, (bytes, np.bytes_)):
        raw = raw.decode("utf-8", "replace")
    if isinstance(raw, np.ndarray):
        raw = raw.item() if raw.size == 1 else "".join(str(x) for x in raw)
        return unit_text(raw, lower=lower)
    text = str(raw).strip()
    return (text.lower() if lower else text) or None


def si_factor(units, kind: str, *, variable: str) -> float:
    """Factor taking values in `units` to SI (m/s, m) or to degrees (`angle_deg`).

    Raises ValueError naming the variable and the accepted spellings when `units` is unknown.
    """
    table = _KINDS[kind]
    text = unit_text(units)
    if text not in table:
        raise ValueError(f"{variable}: units {units!r} are not a known {kind} unit (expected one of {sorted(table)})")
    return table[text]


UNIX_UNITS = "seconds since 1970-01-01T00:00:00Z"
# Calendars whose dates are real-world dates (CF 1.x, 4.4.1); Unix seconds mean nothing in the others.
REAL_CALENDARS = ("standard", "gregorian", "proleptic_gregorian")


def unix_time_s(values, units, calendar=None, *, variable: str) -> np.ndarray:
    """Unix seconds (float64, NaN kept) of CF times `values` in `units` ('<unit> since <date>')
    on `calendar` (default 'standard').

    The reference is decoded at the first finite value and the rest follow linearly (exact in
    the real-world calendars beyond a calendar switch). ValueError naming `variable` for
    units that are not a CF time, or a model calendar (noleap, 360_day, ...).
    """
    import cftime

    cal = unit_text(calendar) or "standard"
    if cal not in REAL_CALENDARS:
        raise ValueError(f"{variable}: calendar {calendar!r} has no real-world dates (expected one of {REAL_CALENDARS})")
    text = unit_text(units, lower=False)   # the date may hold an upper-case 'T' or 'Z'
    if text is None or " since " not in text.lower():
        raise ValueError(f"{variable}: units {units!r} are not a CF time (expected '<unit> since <date>')")
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    ref = float(finite.reshape(-1)[0]) if finite.size else 0.0
    try:
        dates = cftime.num2date([ref, ref + 1.0], text, calendar=cal)
        unix = np.asarray(cftime.date2num(dates, UNIX_UNITS, calendar=cal), dtype=np.float64)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ValueError(f"{variable}: units {units!r} are not a CF time ({exc})") from None
    return unix[0] + (v - ref) * (unix[1] - unix[0])
