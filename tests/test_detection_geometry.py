"""The autopilot's geometry in the detector: LOCAL_POSITION_NED read in the autopilot's own
convention, the frame taken from the EKF origin (told or inferred), and a 30 km leg flown far
from the origin. Truth is built with ArduPilot's formulas written out here, and measured with
WGS84 radii of curvature, independently of the agent's code."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.geo import LocalFrame
from agent.detection import (
    CycleDropped,
    DetectorConfig,
    OriginSet,
    Surfaced,
    SurfacingDetector,
)
from tests.support.detector_stream import AIDED, Sim, check_cycle, near, of, run

LSF = 0.011131884502145034       # ArduPilot LOCATION_SCALING_FACTOR: m per 1e-7 deg on a 6378100 m sphere
WGS84_A, WGS84_E2 = 6378137.0, 0.0066943799901413165


def ap_latlon(origin_e7, north_m, east_m):
    """The float lat/lon whose ArduPilot get_distance_NE from the origin is (north, east)."""
    lat_e7 = origin_e7[0] + north_m / LSF
    mean = math.trunc((round(lat_e7) + origin_e7[0]) / 2)
    lon_e7 = origin_e7[1] + east_m / (LSF * max(math.cos(math.radians(mean * 1e-7)), 0.01))
    return lat_e7 / 1e7, lon_e7 / 1e7


def local_m(lat1, lon1, lat2, lon2):
    """East/north metres from point 1 to point 2 with the WGS84 radii at the mid latitude."""
    phi = math.radians(0.5 * (lat1 + lat2))
    w = 1 - WGS84_E2 * math.sin(phi) ** 2
    m_radius, n_radius = WGS84_A * (1 - WGS84_E2) / w**1.5, WGS84_A / math.sqrt(w)
    return np.array([n_radius * math.cos(phi) * math.radians(lon2 - lon1), m_radius * math.radians(lat2 - lat1)])


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_lpn_read_in_the_autopilot_convention(autopilot):
    sim = Sim(autopilot=autopilot)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "autopilot"
    check_cycle(sim, ev, 99.8, 400.0)
    wrong = "px4" if autopilot == "ardupilot" else "ardupilot"
    (bad,) = of(run(sim.messages(), SurfacingDetector(DetectorConfig(ned_convention=wrong)))[1], Surfaced)
    assert np.hypot(*(bad.cycle.drift_en_m - ev.cycle.drift_en_m)) > 0.3


def test_frame_from_the_ekf_origin_even_when_a_fix_comes_first():
    ekf = LocalFrame(-33.8, 151.3).to_latlon([[700.0, -900.0]])
    origin = (float(ekf[0][0]), float(ekf[1][0]))
    sim = Sim(ekf_origin=origin, origin_at_s=50.0)
    det, events = run(sim.messages())
    (o,) = of(events, OriginSet)
    assert o.source == "ekf_origin" and (o.lat_deg, o.lon_deg) == pytest.approx(origin, abs=1e-7)
    assert det.frame == LocalFrame(o.lat_deg, o.lon_deg)
    (ev,) = of(events, Surfaced)
    assert np.allclose(ev.cycle.drift_en_m, sim.w * (400.0 - 99.8), atol=0.03)
    assert np.allclose(det.frame.to_en_m(ev.fix_lat_deg, ev.fix_lon_deg)[0], ev.cycle.fix_en_m, atol=1e-6)


def test_origin_inferred_from_a_position_pair():
    """No GPS_GLOBAL_ORIGIN ever: GLOBAL_POSITION_INT (the origin offset ArduPilot's way) and
    LOCAL_POSITION_NED of one time_boot_ms give it; a later told origin that matches is quiet."""
    ekf = LocalFrame(-33.8, 151.3).to_latlon([[1500.0, 800.0]])
    origin = (round(ekf[0][0] * 1e7) / 1e7, round(ekf[1][0] * 1e7) / 1e7)
    tell = mavlink.MAVLink_gps_global_origin_message(round(origin[0] * 1e7), round(origin[1] * 1e7), 0, 0)
    sim = Sim(ekf_origin=origin, announce_origin=False, gpi_latlon=True,
              inject=lambda t: [tell] if near(t, 250.0) else [])
    _, events = run(sim.messages())
    (o,) = of(events, OriginSet)
    assert o.source == "ekf_inferred"
    assert o.lat_deg == pytest.approx(origin[0], abs=1.5e-7) and o.lon_deg == pytest.approx(origin[1], abs=1.5e-7)
    assert not of(events, CycleDropped)
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "autopilot"
    assert np.allclose(ev.cycle.drift_en_m, sim.w * (400.0 - 99.8), atol=0.03)


def _leg_stream(origin_e7, start_ne, heading_rad, speed_mps, current_ne, dive_s, tick_s=1.0):
    """An ArduPilot with a DVL-aided EKF flies one straight leg underwater: its NED dead
    reckoning is start + v t; truly it is at start + (v + w) t (both in its own NED)."""
    v = speed_mps * np.array([math.cos(heading_rad), math.sin(heading_rad)])
    w = np.asarray(current_ne, float)
    t_dive, t_up = 20.0, 20.0 + dive_s
    msgs, truth = [], {}
    for k in range(int((t_up + 6.0) / tick_s) + 1):
        t = k * tick_s
        ms = round(t * 1000)
        sub = t_dive < t < t_up
        tau = min(max(t - t_dive, 0.0), dive_s)
        true_ne = np.asarray(start_ne, float) + (v + w) * tau
        est_ne = np.asarray(start_ne, float) + v * tau if t < t_up else true_ne
        if k % 10 == 0:
            msgs.append(mavlink.MAVLink_gps_global_origin_message(*origin_e7, 0, 0))
        msgs.append(mavlink.MAVLink_heartbeat_message(12, 3, 81, 19, 4, 3))
        msgs.append(mavlink.MAVLink_ekf_status_report_message(AIDED, 0.1, 0.1, 0.1, 0.1, 0.0))
        depth = 10.0 if sub else 0.0
        vel = v if sub else np.zeros(2)
        msgs.append(mavlink.MAVLink_local_position_ned_message(ms, *est_ne, depth, *vel, 0.0))
        msgs.append(mavlink.MAVLink_global_position_int_message(ms, 0, 0, 0, round(-depth * 1000), 0, 0, 0, 0))
        msgs.append(mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, heading_rad, 0.0, 0.0, 0.0))
        lat, lon = ap_latlon(origin_e7, *true_ne)
        msgs.append(mavlink.MAVLink_gps_raw_int_message(ms * 1000, 1 if sub else 3, round(lat * 1e7), round(lon * 1e7),
                                                        0, 90, 65535, 0, 0, 12))
        if near(t, t_dive):
            truth["start_s"] = t
        if near(t, t_up):
            truth["dr_end"] = ap_latlon(origin_e7, *(np.asarray(start_ne, float) + v * dive_s))
            truth["fix"] = (round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7)
    return msgs, truth


def test_30_km_leg_far_from_the_ekf_origin():
    """72-100 km from the EKF origin at 32 S, a 30 km leg at 2 m/s in a 0.058 m/s current: the
    drift comes out within a few metres of the truth (the distance between where the autopilot
    thought it was and where GPS found it). Read as a tangent plane the same stream is off by
    tens of metres."""
    origin_e7 = (-320_000_000, 1_510_000_000)
    msgs, truth = _leg_stream(origin_e7, (40_000.0, 60_000.0), math.radians(60.0), 2.0, (-0.03, 0.05), 15_000.0)
    want = local_m(*truth["dr_end"], *truth["fix"])
    results = {}
    for convention in ("auto", "tangent"):
        _, events = run(msgs, SurfacingDetector(DetectorConfig(ned_convention=convention)))
        (ev,) = of(events, Surfaced)
        assert ev.dr_source == "autopilot" and near(ev.cycle.time_s[0], truth["start_s"])
        results[convention] = ev.cycle.drift_en_m
    got = results["auto"]
    assert abs(np.hypot(*got) - np.hypot(*want)) < 1.0
    # The agent's frame is a plane about the origin: ~100 km away its north axis is turned from
    # the local meridian by the meridian convergence (lon - lon0) sin(lat) (~8 mrad here).
    lat, lon = np.mean([truth["dr_end"], truth["fix"]], axis=0)
    g = math.radians(lon - origin_e7[1] / 1e7) * math.sin(math.radians(lat))
    turned = np.array([[math.cos(g), -math.sin(g)], [math.sin(g), math.cos(g)]]) @ want
    assert np.hypot(*(got - turned)) < 1.0
    assert np.hypot(*(results["tangent"] - want)) > 30.0
