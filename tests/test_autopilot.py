"""The simulated autopilot: pure behaviour (fast, stepped by hand) and the real process on loopback.

Truth used here is independent of the code under test: a uniform current makes the drift
w * T exactly; dead reckoning moves on a straight line at the configured speed; the GPS
error is measured against the physics' own true position; wire messages are decoded by
pymavlink and compared with the truth JSON the process wrote.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import json
from dataclasses import replace
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil, mavwp
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import math

from agent.core.plans import format_wpl, home_item, waypoint_item
from sim.autopilot import (DEFAULT_ORIGIN, EKF_AIDED, EKF_DEGRADED, EKF_GPS_GLITCH,
                           EKF_STOPPED_AIDING, MODE_AUTO, MODE_GUIDED, Autopilot, SimConfig)
from sim.geodesy import TruthFrame

ROOT = Path(__file__).resolve().parents[1]
FRAME = TruthFrame(*DEFAULT_ORIGIN)
A = mavlink
# ArduPilot's Location convention, inverted by hand (1e-7 deg of latitude = this many metres on
# its 6378100 m sphere; east scaled by the cosine of the mean latitude)
LSF_M = 0.011131884502145034
LAT0_E7, LON0_E7 = round(DEFAULT_ORIGIN[0] * 1e7), round(DEFAULT_ORIGIN[1] * 1e7)

# ============================================================================ pure helpers

_PEER = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def peer(msg):
    """`msg` as the autopilot would receive it from a ground station (255:190)."""
    return mavlink.MAVLink(None).parse_buffer(msg.pack(_PEER))[0]


def run(ap: Autopilot, until=lambda ap: False, max_s: float = 1e6):
    """Step one physics step at a time; return [(sim_time_s, msg)] and keep per-step truth."""
    log = []
    while not ap.finished and ap.time_s < max_s and not until(ap):
        out = ap.step(ap.runner.dt_s)
        r = ap.runner
        for m in out:
            log.append((ap.time_s, m, r.depth_m, r.vehicle.true_en_m))
    return log


def of(log, kind):
    return [(t, m, d, tr) for (t, m, d, tr) in log if m.get_type() == kind]


def en_of(msg) -> np.ndarray:
    lat = msg.lat if hasattr(msg, "lat") else msg.latitude
    lon = msg.lon if hasattr(msg, "lon") else msg.longitude
    return FRAME.to_en_m(lat * 1e-7, lon * 1e-7)[0]


def local_en(msg) -> np.ndarray:
    """LOCAL_POSITION_NED (ArduPilot's frame) as truth-frame east/north metres."""
    lat_e7 = LAT0_E7 + msg.x / LSF_M
    mid_rad = math.radians(0.5 * (lat_e7 + LAT0_E7) * 1e-7)
    lon_e7 = LON0_E7 + msg.y / (LSF_M * math.cos(mid_rad))
    return FRAME.to_en_m(lat_e7 * 1e-7, lon_e7 * 1e-7)[0]


def small(**kw) -> SimConfig:
    base = dict(speedup=1000.0, square_m=2000.0, surface_s=60.0, bad_fix_prob=0.0,
                flow="uniform", flow_params=dict(east_mps=0.2, north_mps=0.1), cycles=2, seed=1)
    base.update(kw)
    return SimConfig(**base)


# ============================================================================ pure behaviour


def test_uniform_current_drift_and_straight_dead_reckoning():
    w = np.array([0.2, -0.1])
    ap = Autopilot(small(flow_params=dict(east_mps=w[0], north_mps=w[1])))
    run(ap)
    doc = ap.truth_document()
    assert len(doc["cycles"]) == 2 and all(c["closed"] for c in doc["cycles"])
    for c in doc["cycles"]:
        T = c["first_fix_time_s"] - c["dive_time_s"]
        # uniform current: true displacement - DR displacement = w T, exactly (RK4 is exact here)
        np.testing.assert_allclose(c["current_drift_en_m"], w * T, atol=1e-4)
        start, end = np.array(c["start_dr_en_m"]), np.array(c["arrive_dr_en_m"])
        # DR moves straight at the through-water speed and stops on the acceptance circle
        assert np.linalg.norm(end - start) / (c["arrive_time_s"] - c["dive_time_s"]) == \
            pytest.approx(1.0, rel=1e-7)
        assert np.linalg.norm(end - np.array(c["aim_en_m"])) == pytest.approx(100.0, abs=1e-3)
        assert c["surface_time_s"] > c["arrive_time_s"] and c["first_fix_time_s"] == \
            pytest.approx(c["surface_time_s"] + 5.0, abs=ap.runner.dt_s)


def test_gps_submerged_no_fix_and_surface_noise():
    ap = Autopilot(small(surface_s=1500.0, cycles=1, gps_std_m=3.0))
    log = run(ap)
    errs, submerged = [], 0
    for t, m, depth, true in of(log, "GPS_RAW_INT"):
        if depth > 0.2:
            submerged += 1
            assert (m.fix_type, m.lat, m.lon, m.eph) == (1, 0, 0, 65535)
            assert m.satellites_visible <= 3
        elif m.fix_type == 3:
            errs.append(en_of(m) - true)
            assert 70 <= m.eph <= 120 and m.satellites_visible >= 10
    errs = np.array(errs)
    assert submerged > 50 and len(errs) > 250
    assert np.all(np.abs(errs.mean(axis=0)) < 0.6)
    assert np.all((2.6 < errs.std(axis=0)) & (errs.std(axis=0) < 3.4))


def test_bad_first_fix_then_good_fixes():
    ap = Autopilot(small(bad_fix_prob=1.0))
    log = run(ap)
    gps = of(log, "GPS_RAW_INT")
    for c in ap.truth_document()["cycles"]:
        first, second = c["fixes"][0], c["fixes"][1]
        off = np.linalg.norm(np.subtract(first["fix_en_m"], first["true_en_m"]))
        assert first["bad"] and 30.0 - 10 < off < 300.0 + 15
        assert np.linalg.norm(np.subtract(second["fix_en_m"], second["true_en_m"])) < 15
        wire = [m for t, m, _, _ in gps if abs(t - first["time_s"]) < 1e-6 and m.fix_type == 3]
        assert wire and wire[0].eph >= 300 and np.allclose(en_of(wire[0]), first["fix_en_m"], atol=0.05)
    # the next dive starts from a good fix, not the bad one
    c1 = ap.truth_document()["cycles"][1]
    assert np.linalg.norm(np.subtract(c1["start_dr_en_m"], c1["start_true_en_m"])) < 15


def test_local_position_is_dead_reckoning_and_jumps_to_the_fix():
    ap = Autopilot(small())
    log = run(ap)
    local = [(m.time_boot_ms / 1000.0, local_en(m), true) for _, m, _, true in of(log, "LOCAL_POSITION_NED")]
    for c in ap.truth_document()["cycles"]:
        tf = c["first_fix_time_s"]
        before = [p for t, p, _ in local if t < tf - 2e-3]
        after = [p for t, p, _ in local if t >= tf - 2e-3]
        np.testing.assert_allclose(before[-1], c["dr_at_fix_en_m"], atol=0.01)
        np.testing.assert_allclose(after[0], c["first_fix_en_m"], atol=0.01)
        jump = np.linalg.norm(after[0] - before[-1])
        assert jump > 100 and jump == pytest.approx(np.linalg.norm(c["true_drift_en_m"]), abs=15)
        # in mid-dive LOCAL_POSITION_NED is far from the truth: it is not the truth
        mid = [(p, tr) for t, p, tr in local if c["dive_time_s"] + 600 < t < c["arrive_time_s"]]
        assert mid and all(np.linalg.norm(p - tr) > 50 for p, tr in mid)


def test_no_local_position_before_ekf_origin_and_gps_time_base():
    ap = Autopilot(SimConfig(speedup=1.0, dt_s=0.1, duration_s=40.0, bad_fix_prob=0.0))
    log = run(ap)
    kinds_before = {m.get_type() for t, m, _, _ in log if t < 24.9}
    assert "LOCAL_POSITION_NED" not in kinds_before and "GLOBAL_POSITION_INT" in kinds_before
    assert all(m.lat == 0 and m.lon == 0 for t, m, _, _ in of(log, "GLOBAL_POSITION_INT") if t < 24.9)
    origin = of(log, "GPS_GLOBAL_ORIGIN")
    assert len(origin) == 1 and 24.9 <= origin[0][0] <= 25.2
    assert (origin[0][1].latitude, origin[0][1].longitude) == (round(DEFAULT_ORIGIN[0] * 1e7),
                                                               round(DEFAULT_ORIGIN[1] * 1e7))
    assert min(t for t, *_ in of(log, "LOCAL_POSITION_NED")) == pytest.approx(25.0, abs=0.15)
    gps = of(log, "GPS_RAW_INT")
    early = [m.time_usec for t, m, _, _ in gps if t < 4.9]
    late = [(t, m.time_usec) for t, m, _, _ in gps if t > 6.0]
    assert early and all(u < 10e6 for u in early)            # boot time before any fix
    assert all(abs(u * 1e-6 - (1767225600.0 + t)) < 0.3 for t, u in late)  # then Unix time
    hb = of(log, "HEARTBEAT")[-1][1]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (A.MAV_TYPE_SUBMARINE,
                                                       A.MAV_AUTOPILOT_ARDUPILOTMEGA, MODE_AUTO)
    assert hb.base_mode & A.MAV_MODE_FLAG_SAFETY_ARMED


def test_ardusub_nav_stops_aiding_15_s_after_gps_loss():
    cfg = SimConfig(speedup=1.0, dt_s=0.1, nav="ardusub", square_m=400.0, surface_s=20.0,
                    bad_fix_prob=0.0, cycles=1, flow="uniform",
                    flow_params=dict(east_mps=0.1, north_mps=0.1))
    ap = Autopilot(cfg)
    log = run(ap)
    c = ap.truth_document()["cycles"][0]
    gps = of(log, "GPS_RAW_INT")
    t_lost = max(t for t, m, _, _ in gps if m.fix_type == 3 and t <= c["dive_time_s"] + 1e-6)
    t_back = min(t for t, m, _, _ in gps if m.fix_type == 3 and t > c["dive_time_s"])
    assert all(m.fix_type == 1 for t, m, d, _ in gps if d > 0.2)
    text = [(t, m.text) for t, m, _, _ in of(log, "STATUSTEXT")]
    stop = [t for t, s in text if s == "EKF3 IMU0 stopped aiding"]
    assert len(stop) == 1 and stop[0] == pytest.approx(t_lost + 15.0, abs=0.15)
    local = [(t, m) for t, m, _, _ in of(log, "LOCAL_POSITION_NED")]
    assert not [t for t, _ in local if t_lost + 15.0 + 0.1 < t < t_back]
    assert max(t for t, _ in local if t < t_back) == pytest.approx(t_lost + 15.0, abs=0.3)
    t_res, m_res = min((t, m) for t, m in local if t > t_back)
    assert t_res - t_back <= 0.5 + 0.3
    true_at = [tr for t, m, _, tr in of(log, "LOCAL_POSITION_NED") if t == t_res][0]
    frozen = [m for t, m, _, _ in of(log, "GLOBAL_POSITION_INT") if t_lost + 16 < t < t_back][-1]
    assert np.linalg.norm(local_en(m_res) - true_at) < 12                # snaps to GPS ...
    assert np.linalg.norm(local_en(m_res) - en_of(frozen)) > 50          # ... in one step
    flags = [m.flags for t, m, _, _ in of(log, "EKF_STATUS_REPORT") if t > 25.5]
    seq = [f for k, f in enumerate(flags) if k == 0 or f != flags[k - 1]]
    assert seq == [EKF_AIDED, EKF_DEGRADED, EKF_STOPPED_AIDING, EKF_AIDED]
    reports = [(t, m.flags) for t, m, _, _ in of(log, "EKF_STATUS_REPORT")]
    t_degraded = min(t for t, f in reports if f == EKF_DEGRADED)
    assert t_lost < t_degraded <= t_lost + 7.0                       # flags degrade within ~7 s
    # VFR_HUD.airspeed: the last GPS-aided ground speed, frozen for the whole dive
    w = np.array([0.1, 0.1])
    hud = [(t, m, d) for t, m, d, _ in of(log, "VFR_HUD")]
    last_aided = [m for t, m, d in hud if t <= t_lost][-1]
    under = [m for t, m, d in hud if d > 0.2]
    assert under and {round(m.airspeed, 6) for m in under} == {round(last_aided.airspeed, 6)}
    assert all(m.airspeed == m.groundspeed for m in under)
    assert last_aided.airspeed == pytest.approx(np.linalg.norm(w), abs=1e-6)  # at rest in the current
    transit = [m for t, m, d in hud if d > 5 and t < c["arrive_time_s"]]
    assert transit and all(m.throttle == 25 for m in transit)       # 1 m/s: 100 (1/2)^2 %
    rising = [m for t, m, d in hud if t > c["arrive_time_s"] + 1 and d > 0.2]
    assert rising and all(m.throttle == 0 for m in rising)          # unpropelled on the way up
    # LOCAL_POSITION_NED velocity is over the ground while aided at the surface
    surf = [m for t, m, d, _ in of(log, "LOCAL_POSITION_NED") if d == 0.0 and t > t_res]
    assert surf and all(np.allclose([m.vy, m.vx], w, atol=1e-6) for m in surf)
    gpi = [(m, d) for t, m, d, _ in of(log, "GLOBAL_POSITION_INT") if t_lost + 16 < t < t_back]
    assert len({(m.lat, m.lon) for m, _ in gpi}) == 1               # frozen lat/lon ...
    assert all(abs(m.relative_alt + d * 1000) <= 1 for m, d in gpi)  # ... depth still right
    assert max(d for _, d in gpi) > 25
    unaided = [m.get_type() for t, m, _, _ in log if t_lost + 16 < t < t_back]
    assert unaided.count("ATTITUDE") > 100 and unaided.count("VFR_HUD") > 50


def test_same_seed_same_truth_other_seed_differs():
    def doc(seed):
        ap = Autopilot(small(seed=seed, flow="random", flow_params={}, cycles=1, bad_fix_prob=0.3))
        run(ap)
        return json.dumps(ap.truth_document())
    a, b, c = doc(4), doc(4), doc(5)
    assert a == b and a != c


def test_commands_acks_and_intervals():
    ap = Autopilot(SimConfig(speedup=1.0, dt_s=0.1, autostart="off"))

    def cmd(command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return ap.handle(peer(A.MAVLink_command_long_message(1, 1, command, 0, *p)))

    out = cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert [m.get_type() for m in out] == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    caps = out[0].capabilities
    assert caps & A.MAV_PROTOCOL_CAPABILITY_MISSION_INT and caps & A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert (out[1].result, out[1].target_system, out[1].target_component) == (A.MAV_RESULT_ACCEPTED, 255, 190)
    assert cmd(31010)[0].result == A.MAV_RESULT_UNSUPPORTED
    ci = ap.handle(peer(A.MAVLink_command_int_message(1, 1, 0, 31011, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert (ci[0].command, ci[0].result) == (31011, A.MAV_RESULT_UNSUPPORTED)
    assert cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)[0].result == \
        A.MAV_RESULT_TEMPORARILY_REJECTED
    assert cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == A.MAV_RESULT_FAILED  # no origin yet
    assert cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_GPS_RAW_INT, 10e6)[0].result == \
        A.MAV_RESULT_ACCEPTED
    assert cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_VFR_HUD, -1)[0].result == A.MAV_RESULT_ACCEPTED
    log = run(ap, max_s=100.0)
    fix_event = [t for t, m, _, _ in of(log, "STATUSTEXT") if m.text.startswith("GPS: 3D fix")]
    streamed = [t for t, *_ in of(log, "GPS_RAW_INT") if t not in fix_event]
    assert len(streamed) == 11 and np.allclose(np.diff(streamed)[1:], 10.0, atol=0.11)
    assert not of(log, "VFR_HUD")
    assert len(of(log, "HEARTBEAT")) == pytest.approx(100, abs=2)
    out = cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert out[0].get_type() == "GPS_GLOBAL_ORIGIN" and out[0].latitude == round(DEFAULT_ORIGIN[0] * 1e7)
    assert cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == A.MAV_RESULT_ACCEPTED
    assert cmd(A.MAV_CMD_DO_SET_MODE, A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED)[0].result == \
        A.MAV_RESULT_ACCEPTED
    assert cmd(A.MAV_CMD_DO_SET_MODE, A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)[0].result == A.MAV_RESULT_FAILED
    hb = of(run(ap, max_s=102.0), "HEARTBEAT")[-1][1]
    assert hb.custom_mode == MODE_GUIDED and hb.base_mode & A.MAV_MODE_FLAG_SAFETY_ARMED


def test_params_list_read_set_and_radius_takes_effect():
    ap = Autopilot(small(cycles=1))
    out = ap.handle(peer(A.MAVLink_param_request_list_message(1, 1)))
    names = [m.param_id for m in out]
    assert len(out) == out[0].param_count and sorted(m.param_index for m in out) == list(range(len(out)))
    assert {"WPNAV_RADIUS", "WPNAV_SPEED", "SYSID_THISMAV"} <= set(names)
    radius = out[names.index("WPNAV_RADIUS")]
    assert radius.param_value == pytest.approx(100.0 * 100)   # cm, as ArduSub
    by_index = ap.handle(peer(A.MAVLink_param_request_read_message(1, 1, b"", radius.param_index)))
    assert by_index[0].param_id == "WPNAV_RADIUS"
    assert ap.handle(peer(A.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))) == []
    out = ap.handle(peer(A.MAVLink_param_set_message(1, 1, b"WPNAV_RADIUS", 40000.0,
                                                     A.MAV_PARAM_TYPE_REAL32)))
    assert out[0].param_id == "WPNAV_RADIUS" and out[0].param_value == 40000.0
    run(ap)
    c = ap.truth_document()["cycles"][0]
    assert np.linalg.norm(np.subtract(c["arrive_dr_en_m"], c["aim_en_m"])) == pytest.approx(400.0, abs=1e-3)


def test_mission_uploaded_mid_dive_counts_from_the_next_dive():
    ap = Autopilot(small(cycles=2))
    run(ap, until=lambda ap: ap.runner.phase == "transit" and ap.time_s > ap.runner.leg_start_s + 100)
    new_en = np.array([700.0, 900.0])
    lat, lon = FRAME.to_latlon(new_en)
    items = [home_item(0, 0, 0), waypoint_item(1, float(lat[0]), float(lon[0]), -20.0)]
    out = ap.handle(peer(A.MAVLink_mission_count_message(1, 1, 2, 0)), wall_s=1.0)
    from agent.core.plans import item_to_msg
    for k in range(2):
        assert [m.get_type() for m in out] == ["MISSION_REQUEST"] and out[0].seq == k  # legacy, as ArduSub
        out = ap.handle(peer(item_to_msg(items[k], 1, 1)), wall_s=1.0 + 0.01 * k)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == A.MAV_MISSION_ACCEPTED
    assert any(m.get_type() == "STATUSTEXT" and "Mission accepted" in m.text for m in out)
    first_aim = ap.runner.aim_en_m.copy()
    run(ap)
    c0, c1 = ap.truth_document()["cycles"][:2]
    np.testing.assert_allclose(c0["aim_en_m"], first_aim)           # this dive unchanged
    np.testing.assert_allclose(c1["aim_en_m"], new_en, atol=0.01)    # next dive: the new mission
    assert c1["depth_m"] == 20.0                                     # waypoint alt -20 = depth


def test_reboot_restarts_boot_time_and_origin_and_mission_goes_on():
    ap = Autopilot(small(reboot_at_s=(800.0,), cycles=2))
    log = run(ap)
    boot = [(t, m.time_boot_ms) for t, m, _, _ in of(log, "SYSTEM_TIME")]
    after = [(t, b) for t, b in boot if t >= 800.0]
    assert after[0][1] < 10_000 and all(b < t * 1000 - 790_000 for t, b in after)
    doc = ap.truth_document()
    assert doc["reboots_s"] and doc["cycles"][0]["reboot_s"] == pytest.approx(800.0, abs=2.0)
    origins = [t for t, m, _, _ in of(log, "GPS_GLOBAL_ORIGIN")]
    surf = doc["cycles"][0]["surface_time_s"]
    assert len(origins) == 2 and origins[1] >= surf
    assert not [t for t, *_ in of(log, "LOCAL_POSITION_NED") if 801.0 < t < origins[1] - 1e-6]
    depth = [d for t, m, d, _ in of(log, "GLOBAL_POSITION_INT") if 802.0 < t < surf]
    assert depth[-1] < depth[0]                    # disarmed: floats up
    assert len(doc["cycles"]) >= 2 and doc["cycles"][1]["seq"] == doc["cycles"][0]["seq"]


def test_gps_glitch_flagged_and_not_used_for_dead_reckoning():
    ap = Autopilot(small(gps_glitch_prob=1.0, cycles=1))
    log = run(ap)
    c = ap.truth_document()["cycles"][0]
    assert all(f["glitch"] for f in c["fixes"][1:]) and not c["fixes"][0]["glitch"]
    flags = [m.flags for t, m, d, _ in of(log, "EKF_STATUS_REPORT") if d == 0 and t > c["first_fix_time_s"] + 3]
    assert flags and all(f & EKF_GPS_GLITCH for f in flags)
    # the DR keeps the first (good) fix; a glitch never moves it
    local = [local_en(m) for t, m, _, _ in of(log, "LOCAL_POSITION_NED")
             if c["first_fix_time_s"] + 1 < t]
    assert all(np.allclose(p, c["first_fix_en_m"], atol=0.01) for p in local)


def test_modes_mid_dive_and_autostart_on_heartbeat():
    ap = Autopilot(small(autostart="heartbeat", cycles=None, duration_s=1e5))
    run(ap, max_s=400.0)
    assert not ap.runner.armed and ap.runner.origin_set      # no peer yet: waits at the surface
    ap.handle(peer(A.MAVLink_heartbeat_message(A.MAV_TYPE_GCS, A.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)))
    run(ap, until=lambda ap: ap.runner.phase == "transit" and ap.runner.depth_m >= 30.0)
    seq = ap.runner.leg_seq

    def mode(m):
        out = ap.handle(peer(A.MAVLink_command_long_message(
            1, 1, A.MAV_CMD_DO_SET_MODE, 0, A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, m, 0, 0, 0, 0, 0)))
        assert out[0].result == A.MAV_RESULT_ACCEPTED

    mode(MODE_GUIDED)                                         # hold: no way through the water
    dr0, tr0, t0 = ap.runner.vehicle.dr_en_m, ap.runner.vehicle.true_en_m, ap.time_s
    run(ap, max_s=t0 + 200.0)
    assert np.allclose(ap.runner.vehicle.dr_en_m, dr0) and ap.runner.depth_m == 30.0
    np.testing.assert_allclose(ap.runner.vehicle.true_en_m - tr0, [0.2 * 200, 0.1 * 200], atol=2.5)
    mode(9)                                                   # SURFACE: ascend, then GPS again
    run(ap, until=lambda ap: ap.runner.fix is not None)
    assert ap.runner.depth_m == 0.0 and ap.runner.phase == "hold"
    mode(MODE_AUTO)                                           # resumes: dives again to the same item
    run(ap, until=lambda ap: ap.runner.phase == "transit")
    assert ap.runner.leg_seq == seq and len(ap.truth_document()["cycles"]) == 2


def test_hostile_input_never_raises():
    ap = Autopilot(small(cycles=None, duration_s=1e5))
    run(ap, max_s=100.0)
    nan = float("nan")
    commands = [A.MAV_CMD_REQUEST_MESSAGE, A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAV_CMD_GET_MESSAGE_INTERVAL,
                A.MAV_CMD_DO_SET_MODE, A.MAV_CMD_COMPONENT_ARM_DISARM, A.MAV_CMD_MISSION_START,
                A.MAV_CMD_DO_SET_MISSION_CURRENT, A.MAV_CMD_DO_CHANGE_SPEED,
                A.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 65535]
    for c in commands:
        for v in (nan, float("inf"), -1e30, 1e30, -1.0):
            out = ap.handle(peer(A.MAVLink_command_long_message(1, 1, c, 0, v, v, v, v, v, v, v)))
            assert out and all(m.get_type() in ("COMMAND_ACK", "STATUSTEXT", "MISSION_CURRENT")
                               for m in out)
    ap.handle(peer(A.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", nan, A.MAV_PARAM_TYPE_REAL32)))
    ap.handle(peer(A.MAVLink_param_request_read_message(1, 1, b"\xff\xfe", 9999)))
    ap.handle(peer(A.MAVLink_set_mode_message(1, 0, 4)))
    ap.handle(peer(A.MAVLink_request_data_stream_message(1, 1, 0, 0, 1)))
    assert ap.runner.vehicle.config.speed_mps == 1.0 and ap.runner.armed
    run(ap, max_s=300.0)


# ============================================================================ real processes


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sim:
    """`python -m sim` feeding a pymavlink peer (255:190) that listens on a free UDP port."""

    def __init__(self, *args, key: bytes | None = None):
        self.port = free_udp_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=255,
                                               source_component=190, dialect="ardupilotmega")
        # the statistics below count what the simulator sent: the test's reader must lose nothing
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 2**20)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{self.port}", *args],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.msgs: list = []   # (wall_s, msg)

    def recv(self, timeout: float = 0.2):
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is not None:
            self.msgs.append((time.monotonic(), m))
        return m

    def wait(self, pred, timeout: float = 10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.recv(0.1)
            if m is not None and pred(m):
                return m
        return None

    def until_exit(self, timeout: float = 60.0) -> int:
        end = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < end:
            self.recv(0.1)
        for _ in range(200):
            if self.recv(0.02) is None:
                break
        assert self.proc.poll() is not None, "simulator did not stop in time"
        return self.proc.returncode

    def send(self, msg) -> None:
        self.conn.mav.send(msg)

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        self.conn.close()
        return err

    def of(self, kind):
        return [m for _, m in self.msgs if m.get_type() == kind]


@pytest.fixture
def sims():
    started = []

    def start(*args, **kw):
        s = Sim(*args, **kw)
        started.append(s)
        return s

    yield start
    for s in started:
        s.close()


def _interp_track(track, t):
    tr = np.asarray(track)
    return np.array([np.interp(t, tr[:, 0], tr[:, 1]), np.interp(t, tr[:, 0], tr[:, 2])])


@pytest.mark.slow
def test_wire_at_1000x_against_truth_json(sims, tmp_path):
    truth = tmp_path / "truth.json"
    s = sims("--speedup", "1000", "--square-km", "2", "--surface-s", "60", "--cycles", "2",
             "--bad-fix-prob", "0", "--flow", "uniform", "--flow-east-mps", "0.2",
             "--flow-north-mps", "0.1", "--truth", str(truth), "--seed", "3")
    assert s.until_exit(40) == 0
    doc = json.loads(truth.read_text())
    assert doc["finished"] and len(doc["cycles"]) == 2
    hbs = s.of("HEARTBEAT")
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in hbs} == {(1, 1)}
    assert all(m.get_msgbuf()[0] == 0xFD for m in hbs)                        # MAVLink 2
    assert {m.type for m in hbs} == {A.MAV_TYPE_SUBMARINE} and {m.autopilot for m in hbs} == {3}
    assert any(m.custom_mode == MODE_AUTO and m.base_mode & A.MAV_MODE_FLAG_SAFETY_ARMED for m in hbs)
    # pacing: simulated boot time runs 1000x the wall clock
    sys_t = [(w, m.time_boot_ms / 1000.0) for w, m in s.msgs if m.get_type() == "SYSTEM_TIME"]
    rate = (sys_t[-1][1] - sys_t[0][1]) / (sys_t[-1][0] - sys_t[0][0])
    assert 850 < rate < 1100
    gps = s.of("GPS_RAW_INT")
    nofix = [m for m in gps if m.fix_type == 1]
    fixes = [m for m in gps if m.fix_type == 3]
    assert nofix and all((m.lat, m.lon, m.eph) == (0, 0, 65535) for m in nofix)
    assert fixes and all(m.eph < 200 and m.satellites_visible >= 10 for m in fixes)
    texts = [m.text for m in s.of("STATUSTEXT")]
    for needle in ("Diving to WP 1", "Surfaced", "GPS: 3D fix", "EKF3 IMU0 origin set"):
        assert any(needle in t for t in texts), needle
    assert [m.seq for m in s.of("MISSION_ITEM_REACHED")] == [1, 2]
    local = [(m.time_boot_ms / 1000.0, local_en(m), m.z) for m in s.of("LOCAL_POSITION_NED")]
    for c in doc["cycles"]:
        dive = [(t, p, z) for t, p, z in local if c["dive_time_s"] < t < c["first_fix_time_s"] - 2e-3]
        assert len(dive) > 100
        steps = np.diff([t for t, _, _ in dive])
        assert steps.max() <= 10.0                                         # a DR sample >= every 10 s
        err_dr = [np.linalg.norm(p - _interp_track(c["dr_track"], t)) for t, p, _ in dive]
        err_true = [np.linalg.norm(p - _interp_track(c["true_track"], t)) for t, p, _ in dive]
        assert max(err_dr) < 0.05                                          # LOCAL_POSITION_NED is DR ...
        assert err_true[-1] > 100                                          # ... not the truth
        assert max(z for _, _, z in dive) == pytest.approx(c["depth_m"], abs=0.01)
        after = [p for t, p, _ in local if t >= c["first_fix_time_s"] - 2e-3]
        np.testing.assert_allclose(dive[-1][1], c["dr_at_fix_en_m"], atol=0.01)
        np.testing.assert_allclose(after[0], c["first_fix_en_m"], atol=0.01)  # the reset jump
    gpi = s.of("GLOBAL_POSITION_INT")
    assert all(m.relative_alt <= 0 for m in gpi) and min(m.relative_alt for m in gpi) == -30000


@pytest.mark.slow
def test_commands_params_and_mission_protocol_over_udp(sims, tmp_path):
    s = sims("--speedup", "1000", "--autostart", "off", "--duration-s", "1e6")
    assert s.wait(lambda m: m.get_type() == "HEARTBEAT", 10)
    tgt = (1, 1)

    def command(cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        s.send(A.MAVLink_command_long_message(*tgt, cmd, 0, *p))
        return s.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 3)

    ack = command(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack is not None and ack.result == A.MAV_RESULT_ACCEPTED
    ver = s.of("AUTOPILOT_VERSION")[-1]
    assert ver.capabilities & A.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert ver.capabilities & A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert command(31010).result == A.MAV_RESULT_UNSUPPORTED
    assert command(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_VFR_HUD, -1).result == \
        A.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        s.recv(0.05)
    assert not [m for w, m in s.msgs if w > t0 + 0.05 and m.get_type() == "VFR_HUD"]
    s.send(A.MAVLink_param_set_message(*tgt, b"WPNAV_SPEED", 150.0, A.MAV_PARAM_TYPE_REAL32))
    pv = s.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "WPNAV_SPEED", 3)
    assert pv is not None and pv.param_value == 150.0

    # upload with pymavlink's own mission tools: a WPL file, MAVWPLoader, legacy MISSION_ITEM
    pts = [(-33.81, 151.39, -20.0), (-33.81, 151.41, -20.0), (-33.79, 151.41, -25.0)]
    items = [home_item(-30.0, 150.0, 0.0)] + [waypoint_item(k, *p) for k, p in enumerate(pts, 1)]
    path = tmp_path / "m.waypoints"
    path.write_text(format_wpl(items))
    wp = mavwp.MAVWPLoader(target_system=1, target_component=1)
    assert wp.load(str(path)) == 4
    s.conn.waypoint_count_send(wp.count())
    requested = []
    while True:
        m = s.wait(lambda m: m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"), 3)
        assert m is not None
        if m.get_type() == "MISSION_ACK":
            break
        requested.append((m.get_type(), m.seq))
        item = wp.wp(m.seq)
        item.target_system, item.target_component = tgt
        s.send(item)
    assert m.type == A.MAV_MISSION_ACCEPTED
    assert requested == [("MISSION_REQUEST", k) for k in range(4)]       # legacy, as ArduSub
    assert s.wait(lambda m: m.get_type() == "STATUSTEXT" and "Mission accepted" in m.text, 2)

    def download():
        s.conn.waypoint_request_list_send()
        count = s.wait(lambda m: m.get_type() == "MISSION_COUNT", 3).count
        got = []
        for k in range(count):
            s.conn.waypoint_request_send(k)   # legacy MISSION_REQUEST; answered with ITEM_INT
            got.append(s.wait(lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == k, 3))
        s.send(A.MAVLink_mission_ack_message(*tgt, A.MAV_MISSION_ACCEPTED, 0))
        return got

    got = download()
    assert len(got) == 4
    assert (got[0].x, got[0].y) == (round(DEFAULT_ORIGIN[0] * 1e7), round(DEFAULT_ORIGIN[1] * 1e7))
    for m, (lat, lon, alt) in zip(got[1:], pts):
        # legacy MISSION_ITEM carries float32 degrees: ~4e-6 deg of rounding at 34 deg
        assert abs(m.x - lat * 1e7) < 40 and abs(m.y - lon * 1e7) < 40
        assert (m.z, m.command) == (alt, 16)
    s.send(A.MAVLink_mission_clear_all_message(*tgt, 0))
    assert s.wait(lambda m: m.get_type() == "MISSION_ACK", 3).type == A.MAV_MISSION_ACCEPTED
    assert len(download()) == 1                                            # home only

    # a silent peer: count sent, no items; the server re-requests 5 times then gives up
    s.conn.waypoint_count_send(3)
    t0 = time.monotonic()
    reqs = []
    while time.monotonic() - t0 < 3.0:
        m = s.recv(0.05)
        if m is not None and m.get_type() == "MISSION_REQUEST":
            reqs.append(time.monotonic())
        if m is not None and m.get_type() == "MISSION_ACK":
            break
    assert m is not None and m.get_type() == "MISSION_ACK"
    assert m.type == A.MAV_MISSION_OPERATION_CANCELLED and len(reqs) == 6
    # one re-request every 0.25 s of wall time; this process reads each when the scheduler lets
    # it (on a busy machine two can come in one read), so the spacing is judged over all five
    assert 0.15 < (reqs[-1] - reqs[0]) / (len(reqs) - 1) < 0.5, np.diff(reqs)


@pytest.mark.slow
def test_ardusub_nav_on_the_wire(sims):
    s = sims("--speedup", "200", "--max-wall-hz", "400", "--nav", "ardusub", "--square-km", "1",
             "--surface-s", "20", "--cycles", "1", "--bad-fix-prob", "0", "--speed-mps", "2")
    assert s.until_exit(30) == 0
    texts = [(m.text, m) for m in s.of("STATUSTEXT")]
    assert any(t == "EKF3 IMU0 stopped aiding" for t, _ in texts)
    gps = [(m.time_usec, m) for m in s.of("GPS_RAW_INT")]
    boot = [m.time_boot_ms / 1000.0 for m in s.of("SYSTEM_TIME")]
    local_t = [m.time_boot_ms / 1000.0 for m in s.of("LOCAL_POSITION_NED")]
    gpi = [(m.time_boot_ms / 1000.0, m) for m in s.of("GLOBAL_POSITION_INT")]
    flags = [m.flags for m in s.of("EKF_STATUS_REPORT")]
    dedup = [f for k, f in enumerate(flags) if k == 0 or f != flags[k - 1]]
    assert dedup[-4:] == [EKF_AIDED, EKF_DEGRADED, EKF_STOPPED_AIDING, EKF_AIDED]
    # lost/back times from GPS fix_type on the wire (time_usec is Unix: map with SYSTEM_TIME)
    st = s.of("SYSTEM_TIME")[-1]
    to_boot = lambda us: (us - st.time_unix_usec) / 1e6 + st.time_boot_ms / 1000.0  # noqa: E731
    fix_t = [to_boot(u) for u, m in gps if m.fix_type == 3]
    gaps = np.diff(fix_t)
    k = int(np.argmax(gaps))
    t_lost, t_back = fix_t[k], fix_t[k + 1]
    assert t_back - t_lost > 300
    silent = [t for t in local_t if t_lost + 15.0 + 1.0 < t < t_back]
    assert not silent and max(t for t in local_t if t < t_back) == pytest.approx(t_lost + 15, abs=1.1)
    assert min(t for t in local_t if t > t_back) - t_back < 0.5 + 1.1
    frozen = [m for t, m in gpi if t_lost + 17 < t < t_back - 1]
    assert len({(m.lat, m.lon) for m in frozen}) == 1 and len({m.relative_alt for m in frozen}) > 10
    assert max(boot) > t_back


def _aeqd_ne(lat0, lon0, lat, lon, radius_m=6371000.0):
    """Azimuthal equidistant (north, east) by hand: great-circle distance along the initial bearing."""
    p0, l0, p1, l1 = map(math.radians, (lat0, lon0, lat, lon))
    hav = math.sin((p1 - p0) / 2) ** 2 + math.cos(p0) * math.cos(p1) * math.sin((l1 - l0) / 2) ** 2
    d = 2 * radius_m * math.asin(math.sqrt(hav))
    b = math.atan2(math.sin(l1 - l0) * math.cos(p1),
                   math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(l1 - l0))
    return np.array([d * math.cos(b), d * math.sin(b)])


@pytest.mark.slow
def test_px4_geometry_and_dvl_water_track_on_the_wire(sims):
    s = sims("--speedup", "200", "--max-wall-hz", "400", "--autopilot", "px4", "--dvl",
             "--square-km", "1", "--surface-s", "20", "--cycles", "1", "--bad-fix-prob", "0",
             "--speed-mps", "2", "--flow", "uniform")
    assert s.until_exit(30) == 0
    assert {m.autopilot for m in s.of("HEARTBEAT")} == {A.MAV_AUTOPILOT_PX4}
    # LOCAL_POSITION_NED is PX4's projection of the position GLOBAL_POSITION_INT reports
    gpi = {m.time_boot_ms: m for m in s.of("GLOBAL_POSITION_INT")}
    pairs = [(m, gpi[m.time_boot_ms]) for m in s.of("LOCAL_POSITION_NED") if m.time_boot_ms in gpi]
    assert len(pairs) > 20
    far = max(pairs, key=lambda p: math.hypot(p[0].x, p[0].y))
    assert math.hypot(far[0].x, far[0].y) > 400
    for loc, glob in pairs:
        ne = _aeqd_ne(DEFAULT_ORIGIN[0], DEFAULT_ORIGIN[1], glob.lat * 1e-7, glob.lon * 1e-7)
        assert np.allclose([loc.x, loc.y], ne, atol=0.02), (loc, glob)
    # the DVL: body-frame water track from the peripheral component, forward = speed x dt
    dvl = s.of("VISION_POSITION_DELTA")
    assert len(dvl) > 50
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in dvl} == {(1, A.MAV_COMP_ID_PERIPHERAL)}
    moving = [m for m in dvl if m.position_delta[0] > 0]
    speeds = [m.position_delta[0] / (m.time_delta_usec * 1e-6) for m in moving]
    assert moving and np.allclose(speeds, 2.0, rtol=1e-4)
    assert all(m.position_delta[1] == 0 and m.confidence == 100 for m in dvl)


def test_30_km_leg_far_from_the_origin_reports_ardupilots_frame():
    """At the end of a 30 km leg LOCAL_POSITION_NED is the DR position in ArduPilot's Location
    frame (decoded by hand); read as a tangent plane it would be off by tens of metres."""
    ap = Autopilot(small(square_m=60e3, cycles=1, speedup=5000.0, flow_params=dict(east_mps=0.0, north_mps=0.0)))
    last = dr = None
    while ap.runner.phase != "ascend":
        for m in ap.step(ap.runner.dt_s):
            if m.get_type() == "LOCAL_POSITION_NED":
                last, dr = m, ap.runner.vehicle.dr_en_m
    assert np.linalg.norm(dr) > 40e3
    np.testing.assert_allclose(local_en(last), dr, atol=0.05)
    assert np.linalg.norm(np.array([last.y, last.x]) - dr) > 40.0


@pytest.mark.slow
def test_truth_json_identical_for_a_seed(sims, tmp_path):
    args = ("--speedup", "5000", "--square-km", "2", "--cycles", "2", "--flow", "random",
            "--seed", "11", "--surface-s", "60", "--bad-fix-prob", "0.5")
    a, b = sims(*args, "--truth", str(tmp_path / "a.json")), sims(*args, "--truth", str(tmp_path / "b.json"))
    assert a.until_exit(30) == 0 and b.until_exit(30) == 0
    ta, tb = (tmp_path / "a.json").read_text(), (tmp_path / "b.json").read_text()
    assert ta == tb and len(json.loads(ta)["cycles"]) == 2


@pytest.mark.slow
def test_eight_cycles_of_25_km_legs_finish_fast(tmp_path):
    # 8 legs of ~25 km at 1 m/s are ~205 000 s of simulated time: 205 s of wall time at 1000x
    # (pacing), so the 25 km benchmark runs at 25000x; what is checked is the cost of the
    # physics and telemetry, which is what a large speedup exercises.
    truth = tmp_path / "t.json"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{free_udp_port()}",
                           "--speedup", "25000", "--cycles", "8", "--truth", str(truth)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(truth.read_text())
    assert doc["cycles_done"] == 8 and sum(c["closed"] for c in doc["cycles"]) == 8
    aims = {tuple(c["aim_en_m"]) for c in doc["cycles"]}
    assert aims == {(-12500.0, -12500.0), (12500.0, -12500.0), (12500.0, 12500.0), (-12500.0, 12500.0)}
    legs = [np.linalg.norm(np.subtract(c["arrive_dr_en_m"], c["start_dr_en_m"])) for c in doc["cycles"]]
    assert min(legs[1:]) > 15e3 and sum(legs) > 170e3   # surfacing off target shortens or stretches a leg
    assert doc["sim_time_s"] > 190e3 and wall < 30.0, wall


@pytest.mark.slow
def test_signing_rejects_unsigned_and_key_file_rules(sims, tmp_path):
    key = bytes(range(32))
    kf = tmp_path / "key.hex"
    kf.write_text(key.hex() + "\n")
    kf.chmod(0o644)
    bad = subprocess.run([sys.executable, "-m", "sim", "--signing-key", str(kf), "--duration-s", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "chmod 600" in bad.stderr
    kf.chmod(0o600)
    s = sims("--speedup", "1000", "--duration-s", "1e6", "--signing-key", str(kf), key=key)
    hb = s.wait(lambda m: m.get_type() == "HEARTBEAT", 10)
    assert hb is not None and hb.get_signed()
    req = A.MAVLink_command_long_message(1, 1, A.MAV_CMD_REQUEST_MESSAGE, 0,
                                         A.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    s.conn.mav.signing.sign_outgoing = False
    s.send(req)
    assert s.wait(lambda m: m.get_type() == "COMMAND_ACK", 1.0) is None      # unsigned: ignored
    s.conn.mav.signing.sign_outgoing = True
    s.send(req)
    ack = s.wait(lambda m: m.get_type() == "COMMAND_ACK", 3.0)
    assert ack is not None and ack.result == A.MAV_RESULT_ACCEPTED


@pytest.mark.slow
def test_link_faults_loss_duplicate_corrupt(sims):
    s = sims("--speedup", "1000", "--duration-s", "1e6", "--loss", "0.3", "--duplicate", "0.2")
    c = sims("--speedup", "1000", "--duration-s", "1e6", "--corrupt", "0.2")
    assert s.wait(lambda m: True, 20) and c.wait(lambda m: True, 20)   # both up (slow start under load)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 15.0 and (len(s.msgs) < 1500 or len(c.msgs) < 1500):
        s.recv(0.01)
        c.recv(0.01)
    seqs = [m.get_seq() for _, m in s.msgs]
    # sequence numbers count every packet the autopilot meant to send (mod 256)
    sent = 1 + sum((b - a) % 256 or 256 for a, b in zip(seqs, seqs[1:]) if a != b)
    distinct = sum(1 for a, b in zip(seqs, seqs[1:]) if a != b) + 1
    dups = sum(1 for a, b in zip(seqs, seqs[1:]) if a == b)
    assert sent > 1000
    assert distinct / sent == pytest.approx(0.7, abs=0.06)
    assert dups / distinct == pytest.approx(0.2, abs=0.05)
    good = sum(1 for _, m in c.msgs if m.get_type() != "BAD_DATA")
    bad = sum(1 for _, m in c.msgs if m.get_type() == "BAD_DATA")
    assert good > 500 and 0.05 < bad / (good + bad) < 0.35
    assert c.proc.poll() is None and s.proc.poll() is None


# ============================================================================ link and mission faults


def _listener():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.5)
    return sock, sock.getsockname()[1]


def _drain(sock) -> list[bytes]:
    out = []
    sock.settimeout(0.2)
    try:
        while True:
            out.append(sock.recv(65535))
    except socket.timeout:
        return out


def test_wire_reorder_holds_packets_back_by_one_to_three_and_silence_drops_everything():
    from sim.wire import Faults, Transport

    sock, port = _listener()
    tr = Transport([f"udpout:127.0.0.1:{port}"], faults=Faults(reorder=0.3), seed=2)
    try:
        msgs = [A.MAVLink_system_time_message(0, k) for k in range(300)]
        got = []
        for k in range(0, 300, 50):      # in batches: the receiver's socket buffer is small
            tr.send(msgs[k:k + 50])
            got += [A.MAVLink(None).parse_buffer(d)[0].time_boot_ms for d in _drain(sock)]
        assert len(got) == len(set(got)) and len(got) >= 297         # the last held ones may still wait
        late = [(k, v) for k, v in enumerate(got) if v < max(got[:k] or [-1])]
        assert 0.15 * len(got) < len(late) < 0.45 * len(got)
        assert max(k - v for k, v in enumerate(got)) <= 10            # held back briefly, never lost
        tr.silent = True
        tr.send(msgs[:10])
        assert _drain(sock) == [] and tr.receive() == []
    finally:
        tr.close()
        sock.close()


def test_silence_windows_mission_faults_and_their_cli():
    from sim.__main__ import build_parser, config_from_args

    cfg = config_from_args(build_parser().parse_args(
        ["--silence-at", "1000", "--silence-at", "5000", "--silence-s", "300", "--mission-nack", "0.4",
         "--mission-wrong-seq", "0.2", "--mission-ignore", "1", "--reorder", "0.1"]))
    assert cfg.silence_at_s == (1000.0, 5000.0) and cfg.silence_s == 300.0
    ap = Autopilot(replace(cfg, speedup=1000.0, dt_s=2.0))
    assert (ap.server.faults.nack, ap.server.faults.wrong_seq, ap.server.faults.ignore) == (0.4, 0.2, 1.0)
    silent = []
    while ap.time_s < 5500:
        ap.step(2.0)
        silent.append((ap.time_s, ap.in_silence()))
    down = [t for t, s in silent if s]
    assert min(down) >= 1000 and max(down) < 5300 and 1296 <= max(t for t in down if t < 2000) < 1300
    assert ap.truth_document()["silences_s"] == [[1000.0, 1300.0], [5000.0, 5300.0]]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--mission-nack", "2"])
