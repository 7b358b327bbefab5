"""The estimate for the ground station: STATUSTEXT headlines and NAMED_VALUE_FLOAT values.

After each surfacing the agent broadcasts (no target, so ArduPilot's router forwards them to
every link it has heard a system on, its ground stations' included):
- STATUSTEXT, severity INFO: "driftnav: current 0.21 m/s to 045 +-0.03" and, when a
  compensated plan was made, "driftnav: next dive drift 1.4 km +-300 m". QGroundControl lists
  them in its messages, MAVProxy prints them. MAVLink's STATUSTEXT.text is char[50] (longer
  text needs chunks, which not every ground station joins), so each line fits in 50 ASCII
  characters and stands on its own.
- NAMED_VALUE_FLOAT (name char[10], MAVLink common.xml), stamped with the autopilot's boot time
  of the surfacing: DN_CUR_E, DN_CUR_N (current east, north, m/s), DN_CUR_SD (its standard
  deviation, m/s, the RMS of the two components'), DN_DRIFT and DN_DRIFT_SD (the next dive's
  predicted drift and its standard deviation, m). QGroundControl's MAVLink inspector and
  MAVProxy's `graph NAMED_VALUE_FLOAT[DN_CUR_E].value` show them.

At most one report per `MIN_INTERVAL_S` of driver time (later surfacings in between are left
out), none with `quiet_gcs`.
"""

from __future__ import annotations

import math

import numpy as np

from agent.core.mavlink import mavlink

STATUSTEXT_CHARS = 50      # MAVLink STATUSTEXT.text char[50]
NAME_CHARS = 10            # MAVLink NAMED_VALUE_FLOAT.name char[10]
MIN_INTERVAL_S = 5.0
PREFIX = "driftnav: "


def _distance(m: float) -> str:
    return f"{m / 1e3:.1f} km" if m >= 1e3 else f"{m:.0f} m"


def headlines(current_en_mps, std_en_mps, drift_en_m=None, drift_std_m: float | None = None) -> list[str]:
    """The STATUSTEXT lines for a current estimate (and the next dive's predicted drift)."""
    east, north = (float(x) for x in current_en_mps)
    sd = math.sqrt(0.5 * (float(std_en_mps[0]) ** 2 + float(std_en_mps[1]) ** 2))
    toward = math.degrees(math.atan2(east, north)) % 360.0
    lines = [f"{PREFIX}current {math.hypot(east, north):.2f} m/s to {toward:03.0f} +-{sd:.2f}"]
    if drift_en_m is not None:
        d = math.hypot(*(float(x) for x in drift_en_m))
        lines.append(f"{PREFIX}next dive drift {_distance(d)} +-{_distance(float(drift_std_m))}")
    return [line[:STATUSTEXT_CHARS] for line in lines]


def named_values(current_en_mps, std_en_mps, drift_en_m=None, drift_std_m: float | None = None) -> dict:
    """{name: value} of the NAMED_VALUE_FLOAT report (names of at most NAME_CHARS)."""
    values = {"DN_CUR_E": float(current_en_mps[0]), "DN_CUR_N": float(current_en_mps[1]),
              "DN_CUR_SD": math.sqrt(0.5 * (float(std_en_mps[0]) ** 2 + float(std_en_mps[1]) ** 2))}
    if drift_en_m is not None:
        values |= {"DN_DRIFT": float(math.hypot(*(float(x) for x in drift_en_m))), "DN_DRIFT_SD": float(drift_std_m)}
    return values


class GroundStationReport:
    """Rate-limited STATUSTEXT and NAMED_VALUE_FLOAT messages after a surfacing (module docstring)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._last_s = -math.inf

    def reset(self) -> None:
        """Forget the last report's time (the driver's clock changed: a resumed core going live)."""
        self._last_s = -math.inf

    def messages(self, now_s: float, boot_s: float, current_en_mps, current_cov, plan=None) -> list:
        """The messages for one surfacing (empty when off or too soon): `boot_s` the autopilot's
        time of the surfacing, `plan` the compensated plan whose first aim is the next dive's."""
        if not self.enabled or now_s - self._last_s < MIN_INTERVAL_S:
            return []
        self._last_s = now_s
        std = np.sqrt(np.maximum(np.diag(np.asarray(current_cov, float)), 0.0))
        drift = drift_std = None
        if plan is not None and plan.aims:
            aim = plan.aims[0]
            drift = aim.predicted_drift_en_m
            drift_std = float(math.sqrt(0.5 * float(np.sum(np.square(np.ravel(aim.arrival_std_m)[:2])))))
        out = [mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, text.encode("ascii"), 0, 0)
               for text in headlines(current_en_mps, std, drift, drift_std)]
        ms = int(round(boot_s * 1000.0)) & 0xFFFFFFFF
        out += [mavlink.MAVLink_named_value_float_message(ms, name.encode("ascii"), value)
                for name, value in named_values(current_en_mps, std, drift, drift_std).items()]
        return out
