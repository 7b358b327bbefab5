"""Drift error of one long leg flown far from the EKF origin, by how LOCAL_POSITION_NED is read.

An ArduPilot-style autopilot with an aided EKF dead-reckons a straight leg in its own NED
(ArduPilot's `Location` convention, written out here from its source); GPS finds it moved by
the current. The drift the detector measures is compared with the true one: the distance
between where the autopilot thought it was and where GPS found it, in WGS84 local metres.
Rows: leg length and distance from the origin; columns: the autopilot's convention (what the
detector does) and the old tangent-plane reading.

    python -m bench.detector_geometry --json bench/results/detector_geometry.json
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.detection import DetectorConfig, Surfaced, SurfacingDetector
from bench.report import write_json

LSF = 0.011131884502145034            # ArduPilot LOCATION_SCALING_FACTOR (m per 1e-7 deg)
WGS84_A, WGS84_E2 = 6378137.0, 0.0066943799901413165
ORIGIN_E7 = (-320_000_000, 1_510_000_000)
SPEED_MPS, CURRENT_NE = 2.0, (-0.03, 0.05)
AIDED = 0x3F


def ap_latlon(north_m, east_m):
    lat_e7 = ORIGIN_E7[0] + north_m / LSF
    mean = math.trunc((round(lat_e7) + ORIGIN_E7[0]) / 2)
    return lat_e7 / 1e7, (ORIGIN_E7[1] + east_m / (LSF * math.cos(math.radians(mean * 1e-7)))) / 1e7


def local_m(lat1, lon1, lat2, lon2):
    phi = math.radians(0.5 * (lat1 + lat2))
    w = 1 - WGS84_E2 * math.sin(phi) ** 2
    return np.array([WGS84_A / math.sqrt(w) * math.cos(phi) * math.radians(lon2 - lon1),
                     WGS84_A * (1 - WGS84_E2) / w**1.5 * math.radians(lat2 - lat1)])


def leg(start_ne, leg_m, heading_deg=60.0, tick_s=2.0):
    dive_s = leg_m / SPEED_MPS
    h = math.radians(heading_deg)
    v, w = SPEED_MPS * np.array([math.cos(h), math.sin(h)]), np.asarray(CURRENT_NE)
    start = np.asarray(start_ne, float)
    msgs = []
    for k in range(int((20.0 + dive_s + 8.0) / tick_s) + 1):
        t = k * tick_s
        ms = round(t * 1000)
        sub = 20.0 < t < 20.0 + dive_s
        tau = min(max(t - 20.0, 0.0), dive_s)
        true_ne = start + (v + w) * tau
        est_ne = start + v * tau if t < 20.0 + dive_s else true_ne
        depth = 10.0 if sub else 0.0
        lat, lon = ap_latlon(*true_ne)
        msgs += [mavlink.MAVLink_gps_global_origin_message(*ORIGIN_E7, 0, 0),
                 mavlink.MAVLink_heartbeat_message(12, 3, 81, 19, 4, 3),
                 mavlink.MAVLink_ekf_status_report_message(AIDED, 0.1, 0.1, 0.1, 0.1, 0.0),
                 mavlink.MAVLink_local_position_ned_message(ms, *est_ne, depth, *(v if sub else (0, 0)), 0.0),
                 mavlink.MAVLink_global_position_int_message(ms, 0, 0, 0, round(-depth * 1000), 0, 0, 0, 0),
                 mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, h, 0.0, 0.0, 0.0),
                 mavlink.MAVLink_gps_raw_int_message(ms * 1000, 1 if sub else 3, round(lat * 1e7), round(lon * 1e7),
                                                     0, 90, 65535, 0, 0, 12)]
    dr_end = ap_latlon(*(start + v * dive_s))
    fix = ap_latlon(*(start + (v + w) * dive_s))
    fix = (round(fix[0] * 1e7) / 1e7, round(fix[1] * 1e7) / 1e7)
    return msgs, dr_end, fix


def drift_error_m(msgs, dr_end, fix, convention):
    det = SurfacingDetector(DetectorConfig(ned_convention=convention, max_gap_s=30.0))
    ev = next(e for m in msgs for e in det.handle(m) if isinstance(e, Surfaced))
    got, want = ev.cycle.drift_en_m, local_m(*dr_end, *fix)
    # the agent's frame is a plane about the origin: far away its axes turn by the meridian convergence
    g = math.radians(0.5 * (dr_end[1] + fix[1]) - ORIGIN_E7[1] / 1e7) * math.sin(math.radians(0.5 * (dr_end[0] + fix[0])))
    turned = np.array([[math.cos(g), -math.sin(g)], [math.sin(g), math.cos(g)]]) @ want
    return float(np.hypot(*(got - turned))), float(np.hypot(*want))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the table here")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'leg km':>7} {'from origin km':>15} {'drift m':>8} {'ardupilot err m':>16} {'tangent err m':>14}")
    for leg_km, off_km in [(5, 10), (15, 10), (30, 10), (30, 50), (30, 100)]:
        start = (off_km * 1e3 * 0.6, off_km * 1e3 * 0.8)
        msgs, dr_end, fix = leg(start, leg_km * 1e3)
        err_ap, drift = drift_error_m(msgs, dr_end, fix, "auto")
        err_tan, _ = drift_error_m(msgs, dr_end, fix, "tangent")
        rows.append({"leg_km": leg_km, "start_from_origin_km": off_km, "drift_m": round(drift, 2),
                     "error_ardupilot_m": round(err_ap, 3), "error_tangent_m": round(err_tan, 2)})
        print(f"{leg_km:7.0f} {off_km:15.0f} {drift:8.1f} {err_ap:16.3f} {err_tan:14.1f}")
    write_json(args.json, {"origin_e7": ORIGIN_E7, "speed_mps": SPEED_MPS, "current_ne_mps": CURRENT_NE,
                           "rows": rows}, indent=2)


if __name__ == "__main__":
    main()
