"""Unit strings of glider files (CF/UDUNITS spellings) to SI factors.

Glider files disagree on units for the same quantity (Seaglider `horz_speed` and
`surface_curr_*` are cm/s, its currents m/s), so every reader converts by the variable's own
`units` attribute and fails on a spelling it does not know rather than guess.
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


def unit_text(raw) -> str | None:
    """A `units` attribute as a normalised string (bytes decoded, trimmed, lower case); None if absent."""
    if raw is None:
        return None
    if isinstance(raw, (bytes, np.bytes_)):
        raw = raw.decode("utf-8", "replace")
    if isinstance(raw, np.ndarray):
        raw = raw.item() if raw.size == 1 else "".join(str(x) for x in raw)
        return unit_text(raw)
    text = str(raw).strip().lower()
    return text or None


def si_factor(units, kind: str, *, variable: str) -> float:
    """Factor taking values in `units` to SI (m/s, m) or to degrees (`angle_deg`).

    Raises ValueError naming the variable and the accepted spellings when `units` is unknown.
    """
    table = _KINDS[kind]
    text = unit_text(units)
    if text not in table:
        raise ValueError(f"{variable}: units {units!r} are not a known {kind} unit (expected one of {sorted(table)})")
    return table[text]
