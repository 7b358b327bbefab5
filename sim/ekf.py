"""The autopilot's navigation filter as the agent sees it: origin, aiding, flags, estimate.

Two behaviours (`nav`):
- "dr": the estimate is the vehicle's water-relative dead reckoning, always aided once the
  origin is set (an EKF fed by a speed log), velocity = through-water velocity underwater.
- "ardusub": what ArduSub 4.7 without velocity aiding does (measured on its SITL): aided with
  GPS, velocity over the ground; after the last fix the flags degrade (0x33F -> 0x027) within
  `ARDUSUB_DEGRADE_S` while the position still streams with the last aided (ground) velocity;
  at `ARDUSUB_AIDING_TIMEOUT_S` it "stopped aiding" (flags 0x025): LOCAL_POSITION_NED stops and
  GLOBAL_POSITION_INT freezes for the rest of the dive; `ARDUSUB_SNAP_S` after the next first
  fix it is aided again and the position snaps to the GPS.
The estimate is a physical position (truth-frame metres); what is reported is derived from it
with the autopilot's own frame convention (`sim.navframe`).
"""

from __future__ import annotations

import math

import numpy as np

from sim.events import Event
from sim.gps import TIME_EPS_S, GpsReceiver

# EKF_STATUS_REPORT flags as ArduSub 4.7 SITL reports them (measured).
EKF_AIDED = 0x33F            # attitude, velocities, horizontal rel/abs, vertical, predicted
EKF_DEGRADED = 0x027         # attitude, velocities, vertical: no horizontal position
EKF_STOPPED_AIDING = 0x025   # after "EKF3 IMU0 stopped aiding": no horizontal velocity either
EKF_CONST_POS = 0x0A7        # constant-position mode (before the origin is set)
EKF_GPS_GLITCH = 0x8000

ARDUSUB_DEGRADE_S = 5.0
ARDUSUB_AIDING_TIMEOUT_S = 15.0
ARDUSUB_SNAP_S = 0.5


class Ekf:
    """Origin, aiding state, status flags and the reported estimate (module docstring)."""

    def __init__(self, nav: str, origin_delay_s: float):
        self.nav = nav
        self.origin_delay_s = float(origin_delay_s)
        self.origin_set = False
        self.aided = False
        self.flags = EKF_CONST_POS
        self.stopped_at_s: float | None = None
        self.est_en_m = np.zeros(2)
        self.est_v = np.zeros(2)
        self.aided_ground_v = np.zeros(2)   # the last GPS-aided ground velocity (frozen underwater)

    def reboot(self) -> None:
        self.origin_set = False
        self.aided = False
        self.stopped_at_s = None
        self.flags = EKF_CONST_POS

    def update(self, time_s: float, boot_s: float, gps: GpsReceiver, dr_en_m: np.ndarray,
               water_v: np.ndarray) -> list[Event]:
        """One physics step: origin, aiding transitions, flags and the estimate."""
        ev: list[Event] = []
        t = time_s
        fix = gps.fix
        if not self.origin_set:
            if fix is not None and t - boot_s >= self.origin_delay_s - TIME_EPS_S:
                self.origin_set = True
                self.aided = True
                ev.append(Event("origin", t, "EKF3 IMU0 origin set"))
                ev.append(Event("aiding", t, "EKF3 IMU0 is using GPS"))
            else:
                self.flags = EKF_CONST_POS
                self.est_en_m = dr_en_m
                self.est_v = np.zeros(2)
                return ev
        since_fix = math.inf if gps.last_fix is None else t - gps.last_fix.time_s
        if self.nav == "dr":
            self.aided = True
            self.est_en_m = dr_en_m
        else:
            if self.aided and fix is None and since_fix >= ARDUSUB_AIDING_TIMEOUT_S - TIME_EPS_S:
                self.aided = False
                self.stopped_at_s = t
                ev.append(Event("aiding_lost", t, "EKF3 IMU0 stopped aiding"))
            elif not self.aided and fix is not None and \
                    t - gps.first_fix_time_s >= ARDUSUB_SNAP_S - TIME_EPS_S:
                self.aided = True
                self.stopped_at_s = None
                ev.append(Event("aiding", t, "EKF3 IMU0 is using GPS"))
            if self.aided:
                self.est_en_m = dr_en_m
        if fix is not None:
            self.aided_ground_v = gps.velocity_en_mps.copy()
        if not self.aided:
            self.flags = EKF_STOPPED_AIDING
            self.est_v = np.zeros(2)
        elif fix is not None:
            self.flags = EKF_AIDED
            self.est_v = gps.velocity_en_mps
        elif self.nav == "dr":
            self.flags = EKF_AIDED
            self.est_v = np.asarray(water_v, dtype=np.float64).copy()
        else:
            self.flags = EKF_DEGRADED if since_fix >= ARDUSUB_DEGRADE_S - TIME_EPS_S else EKF_AIDED
            self.est_v = self.aided_ground_v.copy()
        if fix is not None and fix.glitch:
            self.flags |= EKF_GPS_GLITCH
        return ev

