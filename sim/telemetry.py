"""The autopilot's telemetry: one encoder per MAVLink message, stream rates and groups.

Positions: the truth and the filter's estimate are truth-frame metres (`sim.geodesy`). GPS_RAW_INT
reports the fix's WGS84 lat/lon as a receiver does; LOCAL_POSITION_NED is the estimate in the
autopilot's own local frame (`sim.navframe`: ArduPilot's `Location` offsets or PX4's
projection) and GLOBAL_POSITION_INT is that NE offset turned back into lat/lon the autopilot's
way, so an agent that converts with another convention disagrees with the truth. Velocities
are reported as east/north components without the (second-order) rotation between frames.

VFR_HUD: with `nav="dr"` airspeed is the through-water speed (a speed log); with
`nav="ardusub"` airspeed and groundspeed are the last GPS-aided ground speed, frozen
underwater, as a real ArduSub reports. `throttle` is the forward throttle in percent under a
quadratic-drag model, `speed = FULL_THROTTLE_SPEED_MPS * sqrt(throttle / 100)`, 0 when the
vehicle is not propelled (rising or drifting).

With `dvl=True` a DVL driver on the companion sends VISION_POSITION_DELTA (as the BlueOS Water
Linked and Nortek DVL extensions do to feed ArduSub's EKF): `position_delta` is the body-frame
(forward, right, down) displacement through the water since the previous message, i.e. a
water track, `time_delta_usec` the interval, `confidence` in percent; it comes from
component `DVL_COMPONENT` of the vehicle's system, not from the autopilot.
"""

from __future__ import annotations

import math

import numpy as np

from agent.core.mavlink import mavlink
from sim.config import FIRMWARE_VERSION, GUIDED_LIKE_MODES, MODE_AUTO
from sim.navframe import deg_to_e7

STREAM_DEFAULT_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "LOCAL_POSITION_NED": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 2.0,
    "MISSION_CURRENT": 1.0,
    "EKF_STATUS_REPORT": 1.0,
    "GPS_GLOBAL_ORIGIN": 0.0,   # on request and when the origin is set (as ArduSub)
    "HOME_POSITION": 0.0,
    "VISION_POSITION_DELTA": 0.0,  # the DVL's; 5 Hz with dvl=True
}
DVL_HZ = 5.0
DVL_COMPONENT = mavlink.MAV_COMP_ID_PERIPHERAL
DVL_CONFIDENCE_PCT = 100.0
FAST_STREAMS = {"GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE"}
# REQUEST_DATA_STREAM groups (ArduPilot's stream mapping, reduced to what we send).
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "MISSION_CURRENT"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "EKF_STATUS_REPORT"),
}
FULL_THROTTLE_SPEED_MPS = 2.0
PITCH_RAD = 0.35                # nose down diving, up rising
VZ_DEADBAND_MPS = 0.01
HACC_MM_PER_M_HDOP = 1000
BATTERY_S_PER_PCT = 8640.0      # ~1 % per 2.4 h of sim
EKF_HORIZ_GROWTH_PER_S = 2e-5

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
HEARTBEAT_AUTOPILOT = {"ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                       "px4": mavlink.MAV_AUTOPILOT_PX4}


def throttle_pct(water_speed_mps: float) -> int:
    """Forward throttle (percent) for a through-water speed (module docstring)."""
    return int(min(100, round(100.0 * (water_speed_mps / FULL_THROTTLE_SPEED_MPS) ** 2)))


def i32(x: float) -> int:
    return int(max(-2**31, min(2**31 - 1, round(x))))


def i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_INFO):
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


class TelemetryEncoders:
    """Message builders of `sim.autopilot.Autopilot` (reads its runner, frames and config)."""

    # ------------------------------------------------------------------ geometry

    def _truth_e7(self, en) -> tuple[int, int]:
        lat, lon = self.frame.latlon_at(float(en[0]), float(en[1]))
        return round(lat * 1e7), round(lon * 1e7)

    def nav_ne_m(self, en) -> tuple[float, float]:
        """A truth-frame position as the autopilot's local (north, east) offset from its origin."""
        return self.nav.ne_at(*self.frame.latlon_at(float(en[0]), float(en[1])))

    def _estimate_e7(self, en) -> tuple[int, int]:
        lat, lon = self.nav.to_e7([self.nav_ne_m(en)])
        return int(lat[0]), int(lon[0])

    def _unix_us(self, t_s: float) -> int:
        return int(round((self.config.epoch_unix_s + t_s) * 1e6))

    # ------------------------------------------------------------------ messages

    def _heartbeat(self):
        r = self.runner
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if r.mode in GUIDED_LIKE_MODES:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if r.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if r.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE,
                                                 HEARTBEAT_AUTOPILOT[self.config.autopilot], base,
                                                 r.mode, state, 3)

    def _sys_status(self):
        r = self.runner
        health = SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE  # no fence, never breached (ArduPilot)
        if r.fix is None:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not r.aided:
            health &= ~mavlink.MAV_SYS_STATUS_AHRS
        remaining = max(5, 100 - int(self.time_s / BATTERY_S_PER_PCT))
        return mavlink.MAVLink_sys_status_message(SENSORS, SENSORS, health, 250, 16000, 120,
                                                  remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def _system_time(self):
        unix = self._unix_us(self.time_s) if self.runner.gps.fix_since_boot else 0
        return mavlink.MAVLink_system_time_message(unix, self.boot_ms)

    def _gps_raw_int(self):
        r = self.runner
        f = r.fix
        if f is not None:
            lat, lon = self._truth_e7(f.en_m)
            gv = r.gps.velocity_en_mps
            vel = int(min(65534, round(math.hypot(gv[0], gv[1]) * 100)))
            cog = int(round(math.degrees(math.atan2(gv[0], gv[1])) % 360.0 * 100)) % 36000
            h_acc = int(round(self.config.gps_std_m * f.hdop * HACC_MM_PER_M_HDOP))
            return mavlink.MAVLink_gps_raw_int_message(
                self._unix_us(f.time_s), mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, 0,
                int(round(f.hdop * 100)), int(round(f.hdop * 150)), vel, cog, f.sats,
                0, h_acc, 2 * h_acc, 300, 0, 0)
        # no fix: zeros as a receiver without a solution; in ardusub mode the last solution's
        # lat/lon linger, as measured - only fix_type is to be trusted
        lat = lon = 0
        if self.config.nav == "ardusub" and r.last_fix is not None:
            lat, lon = self._truth_e7(r.last_fix.en_m)
        sats = 0 if r.submerged else 3
        t_us = self._unix_us(self.time_s) if r.gps.fix_since_boot else int(round(r.boot_time_s * 1e6))
        return mavlink.MAVLink_gps_raw_int_message(
            t_us, mavlink.GPS_FIX_TYPE_NO_FIX, lat, lon, 0, 65535, 65535, 0, 0, sats,
            0, 0, 0, 0, 0, 0)

    def _global_position_int(self):
        r = self.runner
        lat, lon = self._estimate_e7(r.est_en_m) if r.origin_set else (0, 0)
        depth_mm = i32(r.depth_m * 1000)
        vn, ve = r.est_v[1], r.est_v[0]
        hdg = int(round(math.degrees(r.heading_rad) % 360.0 * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.boot_ms, lat, lon, -depth_mm, -depth_mm, i16(vn * 100), i16(ve * 100),
            i16(r.vz_mps * 100), hdg)

    def _local_position_ned(self):
        r = self.runner
        if not r.origin_set or not r.aided:
            return None
        return self._local_ned(self.boot_ms, r.est_en_m, r.est_v)

    def _local_ned(self, boot_ms: int, en, v):
        r = self.runner
        ne = self.nav_ne_m(en)
        return mavlink.MAVLink_local_position_ned_message(
            boot_ms, float(ne[0]), float(ne[1]), float(r.depth_m), float(v[1]), float(v[0]),
            float(r.vz_mps))

    def _attitude(self):
        r = self.runner
        pitch = -PITCH_RAD if r.vz_mps > VZ_DEADBAND_MPS else (PITCH_RAD if r.vz_mps < -VZ_DEADBAND_MPS else 0.0)
        yaw = math.atan2(math.sin(r.heading_rad), math.cos(r.heading_rad))
        return mavlink.MAVLink_attitude_message(self.boot_ms, 0.0, pitch, yaw, 0.0, 0.0, 0.0)

    def _vfr_hud(self):
        r = self.runner
        water = float(np.hypot(*r.water_v))
        if self.config.nav == "ardusub":
            air = ground = float(np.hypot(*r.ekf.aided_ground_v))
        else:
            air, ground = water, float(np.hypot(*r.est_v))
        heading = int(round(math.degrees(r.heading_rad))) % 360
        return mavlink.MAVLink_vfr_hud_message(air, ground, heading, throttle_pct(water),
                                               -float(r.depth_m), -float(r.vz_mps))

    def _vision_position_delta(self):
        """The DVL's water track since the previous one (module docstring)."""
        r = self.runner
        if not self.config.dvl:
            return None
        prev_t, prev_heading = self._dvl_last
        dt = self.time_s - prev_t
        self._dvl_last = (self.time_s, r.heading_rad)
        if dt <= 0 or not r.submerged:
            return None
        forward = float(np.hypot(*r.water_v)) * dt
        dyaw = math.atan2(math.sin(r.heading_rad - prev_heading), math.cos(r.heading_rad - prev_heading))
        msg = mavlink.MAVLink_vision_position_delta_message(
            int(round(r.boot_time_s * 1e6)), int(round(dt * 1e6)), [0.0, 0.0, dyaw],
            [forward, 0.0, float(r.vz_mps) * dt], DVL_CONFIDENCE_PCT)
        msg.source_ids = (self.SYSTEM_ID, DVL_COMPONENT)
        return msg

    def _mission_current(self):
        r = self.runner
        total = len(self.server.items) - 1
        if total <= 0:
            state = mavlink.MISSION_STATE_NO_MISSION
        else:
            state = {"not_started": mavlink.MISSION_STATE_NOT_STARTED,
                     "active": mavlink.MISSION_STATE_ACTIVE,
                     "paused": mavlink.MISSION_STATE_PAUSED,
                     "complete": mavlink.MISSION_STATE_COMPLETE}[r.mission_state]
        mode = 1 if r.mode == MODE_AUTO else 2
        return mavlink.MAVLink_mission_current_message(self.server.current_seq, total, state, mode)

    def _ekf_status_report(self):
        r = self.runner
        horiz = 0.02
        if r.submerged and r.dive_time_s is not None:
            horiz = min(1.0, 0.02 + EKF_HORIZ_GROWTH_PER_S * (self.time_s - r.dive_time_s))
        if not r.aided:
            horiz = 1.0
        return mavlink.MAVLink_ekf_status_report_message(r.ekf.flags, 0.02, horiz, 0.01, 0.03,
                                                         0.0, 0.0)

    def _gps_global_origin(self):
        if not self.runner.origin_set:
            return None
        return mavlink.MAVLink_gps_global_origin_message(
            self.nav.origin_lat_e7, self.nav.origin_lon_e7, 0, self._unix_us(self.time_s))

    def _home_position(self):
        if not self.runner.origin_set:
            return None
        home = self.server.items[0]
        ne = self.nav.to_ne_m(deg_to_e7(home.lat_deg), deg_to_e7(home.lon_deg))[0]
        return mavlink.MAVLink_home_position_message(
            i32(home.lat_deg * 1e7), i32(home.lon_deg * 1e7), i32(home.alt_m * 1000),
            float(ne[0]), float(ne[1]), 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            self._unix_us(self.time_s))

    def _autopilot_version(self):
        major, minor, patch = FIRMWARE_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        custom = list(b"d1f7na5e")
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, sw, 0, 0, 0, custom, [0] * 8, [0] * 8, 0, 0,   # no USB ids, as ArduPilot SITL
            0x00D1F7_0000_0001 + int(self.config.seed) % 1000, [0] * 18)

    def _simstate(self):
        """SIMSTATE, ArduPilot SITL's ground truth (attitude, true position): what a simulator
        answers when asked for it (agent.core.identity), never streamed."""
        r = self.runner
        lat, lon = self._truth_e7(r.vehicle.true_en_m)
        yaw = math.atan2(math.sin(r.heading_rad), math.cos(r.heading_rad))
        return mavlink.MAVLink_simstate_message(0.0, 0.0, yaw, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, lat, lon)
