"""A constructed vehicle and the MAVLink stream its autopilot would send, for detector tests.

`Sim` writes the stream at 5 Hz (1 Hz for SYSTEM_TIME, EKF status and heartbeat). The true
position is `x(t) = start + w t + U TW(t)`, TW the integral of the heading's unit vector while
submerged and propelled. The autopilot's estimate follows GPS at the surface and dead-reckons
through water from the last fused fix underwater, so every cycle's drift is exactly
`w * (t_surface_fix - t_start_fix)`. LOCAL_POSITION_NED follows the autopilot's convention,
written here from ArduPilot's and PX4's sources independently of the agent's code.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.geo import LocalFrame
from agent.detection import SurfacingDetector

UNIX0_US = 1_700_000_000_000_000
AIDED = 0x3F          # attitude, velocities, horizontal rel/abs, vertical abs
CONST_POS = 0xA1      # attitude, vertical abs, const-pos mode
TICK_MS = 200


def near(a: float, b: float) -> bool:
    return abs(a - b) < 1e-9


def ardupilot_ne(origin_deg, lat_deg, lon_deg):
    """North/east of a point from the EKF origin as ArduPilot's Location::get_distance_NE has
    it: 1e-7 deg of latitude is 0.011131884502145034 m (a 6378100 m sphere), longitude scaled
    by the cosine of the int32 mean latitude (lat + lat0) / 2, truncated."""
    scale_m = 0.011131884502145034
    lat0, lon0 = round(origin_deg[0] * 1e7), round(origin_deg[1] * 1e7)
    lat, lon = float(np.ravel(lat_deg)[0]) * 1e7, float(np.ravel(lon_deg)[0]) * 1e7
    mean = math.trunc((round(lat) + lat0) / 2)
    return (lat - lat0) * scale_m, (lon - lon0) * scale_m * max(math.cos(math.radians(mean * 1e-7)), 0.01)


def ardupilot_offset_e7(origin_deg, north_m, east_m):
    """Location::offset: the origin moved by north/east metres, as int32 degE7 (truncated)."""
    lat0, lon0 = round(origin_deg[0] * 1e7), round(origin_deg[1] * 1e7)
    dlat = math.trunc(north_m / 0.011131884502145034)
    scale = max(math.cos(math.radians((lat0 + math.trunc(dlat / 2)) * 1e-7)), 0.01)
    return lat0 + dlat, lon0 + math.trunc(east_m / 0.011131884502145034 / scale)


def px4_ne(origin_deg, lat_deg, lon_deg):
    """PX4's MapProjection::project: azimuthal equidistant on a 6371000 m sphere (Snyder 1987)."""
    p0, lam0 = math.radians(origin_deg[0]), math.radians(origin_deg[1])
    p, lam = math.radians(float(np.ravel(lat_deg)[0])), math.radians(float(np.ravel(lon_deg)[0]))
    c = math.acos(max(-1.0, min(1.0, math.sin(p0) * math.sin(p) + math.cos(p0) * math.cos(p) * math.cos(lam - lam0))))
    k = c / math.sin(c) if c > 0 else 1.0
    north = k * (math.cos(p0) * math.sin(p) - math.sin(p0) * math.cos(p) * math.cos(lam - lam0)) * 6371000.0
    return north, k * math.cos(p) * math.sin(lam - lam0) * 6371000.0


MAV_AUTOPILOT = {"ardupilot": 3, "px4": 12}


class Sim:
    """A vehicle and its autopilot's message stream; see the module docstring."""

    def __init__(self, *, origin=(-33.8, 151.3), ekf_origin="same", origin_at_s=0.0, origin_change=None,
                 start_en=(100.0, -50.0), current=(0.12, -0.07), speed=1.0, yaw0=0.6, yaw_rate=0.0,
                 dives=((100.0, 400.0),), start_s=0.0, end_s=460.0, boot_zero_s=0.0,
                 gps_time="boot", gps_lag_ticks=0, gps_stamp_offset_s=0.0,
                 gps_patch=None, lpn_patch=None, lpn_on=None, ekf_flags=None, drop=None, inject=None,
                 autopilot="ardupilot", announce_origin=True, gpi_latlon=False, rise_s=0.0):
        self.frame = LocalFrame(*origin)
        self.ekf_origin = origin if ekf_origin == "same" else ekf_origin
        self.origin_at_s, self.origin_change = origin_at_s, origin_change
        self.start = np.asarray(start_en, float)
        self.w = np.asarray(current, float)
        self.speed, self.yaw0, self.yaw_rate = speed, yaw0, yaw_rate
        self.dives = [tuple(d) for d in dives]
        self.start_s, self.end_s, self.boot_zero_s = start_s, end_s, boot_zero_s
        self.gps_time, self.gps_lag_ticks, self.gps_stamp_offset_s = gps_time, gps_lag_ticks, gps_stamp_offset_s
        self.gps_patch, self.lpn_patch = gps_patch, lpn_patch
        self.lpn_on = lpn_on or (lambda t: True)
        self.ekf_flags = ekf_flags or (lambda t: AIDED)
        self.drop = drop or (lambda t, kind: False)
        self.inject = inject or (lambda t: [])
        self.autopilot, self.announce_origin, self.gpi_latlon = autopilot, announce_origin, gpi_latlon
        self.rise_s = rise_s          # the last rise_s of each dive: rising unpropelled

    # ---- truth
    def yaw(self, t):
        return self.yaw0 + self.yaw_rate * t

    def submerged(self, t):
        return any(a <= t < b for a, b in self.dives)

    def propelled(self, t):
        return any(a <= t < b - self.rise_s for a, b in self.dives)

    def tw(self, t):
        """Integral of (sin yaw, cos yaw) over the submerged time before t."""
        total = np.zeros(2)
        for a, b in self.dives:
            if t <= a:
                continue
            up = min(t, b - self.rise_s)
            if self.yaw_rate == 0.0:
                total += (up - a) * np.array([math.sin(self.yaw0), math.cos(self.yaw0)])
            else:
                ya, yb = self.yaw(a), self.yaw(up)
                total += np.array([math.cos(ya) - math.cos(yb), math.sin(yb) - math.sin(ya)]) / self.yaw_rate
        return total

    def x(self, t):
        return self.start + self.w * t + self.speed * self.tw(t)

    def dr(self, t0, t):
        """Through-water dead reckoning restarted at the true position at t0."""
        return self.x(t0) + self.speed * (self.tw(t) - self.tw(t0))

    def expected_drift(self, t0, ts):
        return self.x(ts) - self.dr(t0, ts)

    def latlon_e7(self, en):
        lat, lon = self.frame.to_latlon(en)
        return round(lat[0] * 1e7), round(lon[0] * 1e7)

    # ---- stream
    def ekf_origin_at(self, t):
        if self.origin_change is not None and t >= self.origin_change[0]:
            return self.origin_change[1]
        return self.ekf_origin

    def messages(self):
        out, pending = [], []
        last_origin_sent, sent_origin = None, None
        t_fused, prev_fused = None, False
        k0, k1 = round(self.start_s * 1000 / TICK_MS), round(self.end_s * 1000 / TICK_MS)
        for k in range(k0, k1 + 1):
            ms = k * TICK_MS
            t = ms / 1000.0
            boot_ms = ms - round(self.boot_zero_s * 1000)
            sub = self.submerged(t)
            depth = 10.0 if sub else 0.0
            tick = []
            origin = self.ekf_origin_at(t) if t >= self.origin_at_s else None
            if origin is not None and (origin != sent_origin or t - last_origin_sent >= 30.0):
                if self.announce_origin:
                    tick.append(mavlink.MAVLink_gps_global_origin_message(
                        round(origin[0] * 1e7), round(origin[1] * 1e7), 0, 0))
                last_origin_sent, sent_origin = t, origin
            if k % 5 == 0:
                unix = UNIX0_US + ms * 1000 if self.gps_time != "unix_nomap" else 0
                tick.append(mavlink.MAVLink_system_time_message(unix, boot_ms))
            gpi = [boot_ms, 0, 0, 0, round(-depth * 1000), 0, 0, 0, 0]
            if sent_origin is not None and self.lpn_on(t):
                if not sub and prev_fused:
                    est, vel = self.x(t), self.w
                else:
                    est = self.x(t) if t_fused is None else self.dr(t_fused, t)
                    vel = (self.speed * np.array([math.sin(self.yaw(t)), math.cos(self.yaw(t))])
                           if self.propelled(t) else np.zeros(2))
                to_ne = ardupilot_ne if self.autopilot == "ardupilot" else px4_ne
                north, east = to_ne(sent_origin, *self.frame.to_latlon(est))
                if self.gpi_latlon:
                    gpi[1:3] = ardupilot_offset_e7(sent_origin, float(np.float32(north)), float(np.float32(east)))
                vals = (north, east, depth, vel[1], vel[0])
                if self.lpn_patch is not None:
                    vals = self.lpn_patch(t, vals)
                if vals is not None:
                    tick.append(mavlink.MAVLink_local_position_ned_message(boot_ms, *vals[:3], *vals[3:], 0.0))
            tick.append(mavlink.MAVLink_global_position_int_message(*gpi))
            yaw = (self.yaw(t) + math.pi) % (2 * math.pi) - math.pi
            tick.append(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0))
            if k % 5 == 0:
                tick.append(mavlink.MAVLink_ekf_status_report_message(self.ekf_flags(t), 0.1, 0.1, 0.1, 0.1, 0.0))
                tick.append(mavlink.MAVLink_heartbeat_message(12, MAV_AUTOPILOT[self.autopilot], 81, 19, 4, 3))
            offset_ms = round(self.gps_stamp_offset_s * 1000)
            time_usec = (boot_ms + offset_ms) * 1000 if self.gps_time == "boot" else UNIX0_US + (ms + offset_ms) * 1000
            lat, lon = self.latlon_e7(self.x(t))
            fields = {"time_usec": time_usec, "fix_type": 1 if sub else 3, "lat": lat, "lon": lon,
                          "eph": 120, "satellites_visible": 10}
            if self.gps_patch is not None:
                fields = self.gps_patch(t, fields)
            fused = fields["fix_type"] >= 3 and not sub
            pending.append(mavlink.MAVLink_gps_raw_int_message(
                fields["time_usec"], fields["fix_type"], fields["lat"], fields["lon"], 0, fields["eph"], 65535,
                0, 0, fields["satellites_visible"]))
            if len(pending) > self.gps_lag_ticks:
                tick.append(pending.pop(0))
            if fused:
                t_fused = t
            prev_fused = fused
            tick.extend(self.inject(t))
            out.extend(m for m in tick if not self.drop(t, m.get_type()))
        return out

    def frame_origin(self):
        return (self.frame.lat0_deg, self.frame.lon0_deg)

    def boot(self, t):
        return t - self.boot_zero_s


def run(messages, detector=None):
    det = detector or SurfacingDetector()
    events = []
    for m in messages:
        out = det.handle(m)
        assert isinstance(out, list)
        events.extend(out)
    return det, events


def of(events, kind):
    return [e for e in events if isinstance(e, kind)]


def check_cycle(sim, ev, t0, ts, tol_m=0.03):
    """The cycle starts at the fix at t0, ends at the fix at ts, and its drift and track are the truth."""
    cyc = ev.cycle
    assert near(cyc.time_s[0], sim.boot(t0)) and near(cyc.time_s[-1], sim.boot(ts))
    assert np.all(np.diff(cyc.time_s) > 0)
    assert np.allclose(cyc.drift_en_m, sim.w * (ts - t0), atol=tol_m)
    assert np.allclose(cyc.fix_en_m, sim.x(ts), atol=0.02)
    truth = np.array([sim.dr(t0, t + sim.boot_zero_s) for t in cyc.time_s])
    assert np.max(np.hypot(*(cyc.dr_en_m - truth).T)) < tol_m
    assert cyc.start_std_m == 3.0 and cyc.fix_std_m == 3.0
