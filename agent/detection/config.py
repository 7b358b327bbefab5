"""DetectorConfig: the surfacing detector's settings, checked on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from agent.core.geo import AUTOPILOT_CONVENTIONS
from agent.core.records import MAX_DRIFT_SPEED_MPS

SPEED_SOURCES = ("auto", "dvl", "throttle", "speed_mps", "nominal")
NED_CONVENTIONS = ("auto", *AUTOPILOT_CONVENTIONS)
SERVO_CHANNELS = 16
_TEXT_FIELDS = ("speed_source", "ned_convention", "throttle_input")
_OPTIONAL_FIELDS = ("speed_mps", "throttle_speed_map")
_ZERO_OK = ("min_satellites", "min_dive_s", "surface_depth_m", "surface_drift_mps")


@dataclass(frozen=True)
class DetectorConfig:
    """Thresholds for fixes and dives, and how to dead-reckon through the water.

    Through-water speed of an own-DR dive (`speed_source = "auto"` picks, per dive, the first
    that applies): "dvl" (VISION_POSITION_DELTA seen during the dive), "throttle" (the
    `throttle_speed_map` rows `[throttle, speed_mps]`, linear between rows, applied to
    `throttle_input`: "vfr_hud" = VFR_HUD.throttle in percent, "servoN" = SERVO_OUTPUT_RAW
    channel N in microseconds), "speed_mps" (the user's speed, when given), else "nominal"
    (`nominal_speed_mps`, flagged so that a speed scale is learned with the field). A named
    source is tried first and falls back in the same order when it has nothing for a dive.
    `ned_convention`: how LOCAL_POSITION_NED measures from the EKF origin; "auto" follows
    HEARTBEAT.autopilot (ArduPilot, PX4; others "tangent").
    """

    min_satellites: int = 6
    max_hdop: float = 3.0
    fix_consistency_m: float = 30.0
    surface_drift_mps: float = 1.0
    confirm_fixes: int = 3
    confirm_timeout_s: float = 10.0
    min_dive_s: float = 60.0
    max_gap_s: float = 30.0
    max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS
    surface_depth_m: float = 0.5
    fix_std_m: float = 3.0
    frozen_timeout_s: float = 5.0
    speed_source: str = "auto"
    speed_mps: float | None = None
    nominal_speed_mps: float = 1.0
    throttle_speed_map: tuple | None = None
    throttle_input: str = "vfr_hud"
    ned_convention: str = "auto"

    def __post_init__(self) -> None:
        if self.speed_source == "vfr_hud":
            raise ValueError("DetectorConfig.speed_source 'vfr_hud' is gone: VFR_HUD.airspeed is a GPS ground speed "
                             "on ArduSub; give a throttle_speed_map, a DVL, or speed_mps")
        if self.speed_source not in SPEED_SOURCES:
            raise ValueError(f"DetectorConfig.speed_source must be one of {SPEED_SOURCES}, got {self.speed_source!r}")
        if self.ned_convention not in NED_CONVENTIONS:
            raise ValueError(f"DetectorConfig.ned_convention must be one of {NED_CONVENTIONS}, "
                             f"got {self.ned_convention!r}")
        if servo_channel(self.throttle_input) is None and self.throttle_input != "vfr_hud":
            raise ValueError(f"DetectorConfig.throttle_input must be 'vfr_hud' or 'servo1'..'servo{SERVO_CHANNELS}', "
                             f"got {self.throttle_input!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _TEXT_FIELDS or (f.name in _OPTIONAL_FIELDS and v is None):
                continue
            if f.name == "throttle_speed_map":
                object.__setattr__(self, f.name, _check_map(v))
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"DetectorConfig.{f.name} must be a finite number, got {v!r}")
            zero_ok = f.name in _ZERO_OK
            if v < 0 or (v == 0 and not zero_ok):
                raise ValueError(f"DetectorConfig.{f.name} must be {'>= 0' if zero_ok else '> 0'}, got {v!r}")
        if self.confirm_fixes != int(self.confirm_fixes):
            raise ValueError(f"DetectorConfig.confirm_fixes must be an integer, got {self.confirm_fixes!r}")
        if self.speed_source == "throttle" and self.throttle_speed_map is None:
            raise ValueError("DetectorConfig.speed_source 'throttle' needs a throttle_speed_map")
        if self.speed_source == "speed_mps" and self.speed_mps is None:
            raise ValueError("DetectorConfig.speed_source 'speed_mps' needs speed_mps")


    @property
    def cruise_speed_mps(self) -> float:
        """The user's through-water speed, else the nominal one (for planning, not for DR)."""
        return float(self.nominal_speed_mps if self.speed_mps is None else self.speed_mps)


def servo_channel(name: str) -> int | None:
    """N for "servoN" (1..16), else None."""
    if isinstance(name, str) and name.startswith("servo") and name[5:].isdigit():
        n = int(name[5:])
        return n if 1 <= n <= SERVO_CHANNELS else None
    return None


def _check_map(rows) -> tuple:
    """Rows [throttle, speed_mps] with increasing throttle and speeds >= 0, as a tuple of pairs."""
    what = "DetectorConfig.throttle_speed_map"
    try:
        pairs = tuple((float(a), float(b)) for a, b in rows)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be rows [throttle, speed_mps], got {rows!r}") from None
    if len(pairs) < 2:
        raise ValueError(f"{what} needs at least 2 rows, got {len(pairs)}")
    for i, (a, b) in enumerate(pairs):
        if not (math.isfinite(a) and math.isfinite(b)) or b < 0:
            raise ValueError(f"{what} row {i} {[a, b]}: expected finite throttle and speed_mps >= 0")
        if i and a <= pairs[i - 1][0]:
            raise ValueError(f"{what} row {i}: throttle {a:g} must be above the previous row's {pairs[i - 1][0]:g}")
    return pairs
