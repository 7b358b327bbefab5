"""agent.detection against constructed truth: a vehicle with a known current, heading and speed
(`tests.support.detector_stream.Sim`)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.core.machine import ANY, ProtocolError
from agent.detection.machine import TABLE, TRANSITIONS
from agent.detection import (
    CycleDropped,
    DetectorConfig,
    DetectorError,
    DiveStarted,
    DrSourceChanged,
    Event,
    FixRejected,
    OriginSet,
    Rebooted,
    State,
    Surfaced,
    SurfacingDetector,
    Transition,
    Trigger,
)
from tests.support.detector_stream import (
    AIDED,
    CONST_POS,
    UNIX0_US,
    Sim,
    check_cycle,
    near,
    of,
    run,
)


# ------------------------------------------------------------------ straight dive, both DR sources
@pytest.mark.parametrize("lpn", [True, False])
def test_straight_dive_gives_the_exact_drift(lpn):
    sim = Sim(lpn_on=lambda t: lpn)
    det, events = run(sim.messages())
    assert of(events, OriginSet)[0].source == "ekf_origin"
    dives = of(events, DiveStarted)
    assert len(dives) == 1 and near(dives[0].time_s, 99.8)
    assert np.allclose(dives[0].start_en_m, sim.x(99.8), atol=0.02)
    (ev,) = of(events, Surfaced)
    assert not of(events, CycleDropped)
    assert ev.dr_source == dives[0].dr_source == ("autopilot" if lpn else "own")
    check_cycle(sim, ev, 99.8, 400.0)
    lat, lon = sim.frame.to_latlon(sim.x(400.0))
    assert ev.fix_lat_deg == pytest.approx(lat[0], abs=1e-7) and ev.fix_lon_deg == pytest.approx(lon[0], abs=1e-7)
    lat, lon = sim.frame.to_latlon(sim.dr(99.8, 400.0))
    assert ev.dr_lat_deg == pytest.approx(lat[0], abs=2e-7) and ev.dr_lon_deg == pytest.approx(lon[0], abs=2e-7)
    assert ev.hdop == pytest.approx(1.2) and ev.satellites == 10
    assert det.state is State.SURFACE
    assert det.frame == LocalFrame(-33.8, 151.3)


def test_drift_in_a_strong_current_is_kept():
    """1 m/s of current over 300 s: large but below max_drift_speed_mps, so the cycle stands."""
    sim = Sim(current=(0.8, 0.6))
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)


# ------------------------------------------------------------------ fix quality
def test_outlier_first_fix_is_rejected_and_the_next_used():
    sim = Sim()
    sim.gps_patch = lambda t, f: ({**f, **dict(zip(("lat", "lon"), sim.latlon_e7(sim.x(t) + [60.0, 50.0])))}
                                  if near(t, 400.0) else f)
    _, events = run(sim.messages())
    rejected = [e for e in of(events, FixRejected) if "outlier first fix" in e.reason]
    assert len(rejected) == 1 and near(rejected[0].time_s, 400.0)
    (ev,) = of(events, Surfaced)
    # the autopilot has fused GPS after 400.0: the track stops there and is carried to 400.2
    check_cycle(sim, ev, 99.8, 400.2)


@pytest.mark.parametrize("surface_s,outlier,lpn", [(0.6, True, True), (0.4, False, True), (0.4, False, False)])
def test_brief_surfacing_then_straight_back_down(surface_s, outlier, lpn):
    """Only 3 (or 2) fixes before diving again: decide with them, restart DR from the last kept."""
    back = 400.0 + surface_s
    sim = Sim(dives=((100.0, 400.0), (back, 700.0)), end_s=760.0, lpn_on=lambda t: lpn)
    if outlier:
        sim.gps_patch = lambda t, f: ({**f, **dict(zip(("lat", "lon"), sim.latlon_e7(sim.x(t) + [0.0, 90.0])))}
                                      if near(t, 400.0) else f)
    _, events = run(sim.messages())
    first, second = of(events, Surfaced)
    check_cycle(sim, first, 99.8, 400.2 if outlier else 400.0)
    check_cycle(sim, second, back - 0.2, 700.0)
    assert [near(d.time_s, back - 0.2) for d in of(events, DiveStarted)] == [False, True]


def test_zero_zero_and_hdop_99_are_rejected():
    sim = Sim(ekf_origin=None, start_en=(-0.6, 0.35))     # at the sim's origin at 5 s, the first good fix
    bad = {"zero": lambda f: {**f, "lat": 0, "lon": 0}, "hdop": lambda f: {**f, "eph": 9900},
           "sats": lambda f: {**f, "satellites_visible": 4}, "2d": lambda f: {**f, "fix_type": 2}}

    def patch(t, f):
        if t < 5.0:
            return bad["zero"](f)
        if near(t, 400.0) or near(t, 400.2):
            return bad["hdop"](f)
        if near(t, 400.4):
            return bad["sats"](f)
        if near(t, 400.6):
            return bad["2d"](f)
        return f
    sim.gps_patch = patch
    det, events = run(sim.messages())
    reasons = [e.reason for e in of(events, FixRejected)]
    assert sum("(0, 0)" in r for r in reasons) == 1          # repeats of one reason reported once
    assert sum("HDOP 99.00" in r for r in reasons) == 1
    assert sum("satellites 4" in r for r in reasons) == 1
    (origin,) = of(events, OriginSet)
    assert origin.source == "first_fix"
    lat, lon = sim.frame.to_latlon(sim.x(5.0))            # the first good fix, not (0, 0)
    assert (origin.lat_deg, origin.lon_deg) == pytest.approx((lat[0], lon[0]), abs=1e-7)
    assert det.frame == LocalFrame(origin.lat_deg, origin.lon_deg)
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.8)


def test_fix_type_flapping_at_the_surface_yields_no_cycle():
    def patch(t, f):
        if 20.0 <= t < 100.0 and round(t * 5) % 2:
            return {**f, "fix_type": 2}                        # every other fix lost: no dive at all
        if 100.0 <= t < 190.0 and (t - 100.0) % 8.0 >= 1.0:
            return {**f, "fix_type": 1}                        # 7 s without fix, 1 s with
        return f
    sim = Sim(dives=((200.0, 500.0),), end_s=560.0, gps_patch=patch)
    _, events = run(sim.messages())
    starts = of(events, DiveStarted)
    assert all(100.0 <= d.time_s for d in starts)
    flaps = [d for d in starts if d.time_s < 190.0]
    assert len(flaps) >= 5
    dropped = of(events, CycleDropped)
    assert len(dropped) == len(flaps) and all("shorter than min_dive_s" in d.reason for d in dropped)
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 199.8, 500.0)


def test_fix_while_depth_says_submerged_is_ignored():
    sim = Sim(gps_patch=lambda t, f: {**f, "fix_type": 3} if 200.0 <= t < 201.0 else f)
    _, events = run(sim.messages())
    assert any("submerged" in e.reason and near(e.time_s, 200.0) for e in of(events, FixRejected))
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)


# ------------------------------------------------------------------ clocks
@pytest.mark.parametrize("mode,lag", [("boot", 2), ("unix", 2), ("unix_nomap", 0)])
def test_unix_and_boot_gps_time(mode, lag):
    """GPS messages arrive `lag` ticks late; their own stamps (boot, or Unix mapped) give the time.

    Own DR (no LOCAL_POSITION_NED): the sim's autopilot would fuse GPS without the lag.
    """
    sim = Sim(gps_time=mode, gps_lag_ticks=lag, lpn_on=lambda t: False)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    # with a lag the fixes at 99.6 and 99.8 arrive after the depth went down and are refused
    t0 = 99.4 if lag else 99.8
    check_cycle(sim, ev, t0, 400.0)


def test_unix_time_without_mapping_takes_the_clock():
    """Unix stamps with no SYSTEM_TIME mapping are timed by the boot clock of the latest message."""
    sim = Sim(gps_time="unix_nomap", gps_stamp_offset_s=-3.0)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)


def test_reboot_mid_dive_then_next_dive_fine():
    dives = ((100.0, 400.0), (500.0, 700.0))
    a = Sim(dives=dives, end_s=250.0)
    b = Sim(dives=dives, start_s=250.2, end_s=760.0, boot_zero_s=249.7, origin_at_s=250.2,
            lpn_on=lambda t: t >= 400.0)
    _, events = run(a.messages() + b.messages())
    kinds = [type(e) for e in events]
    assert kinds.count(Rebooted) == 1
    reboot = of(events, Rebooted)[0]
    assert near(reboot.time_s, 0.5)
    first_dive = kinds.index(DiveStarted)
    assert kinds.index(Rebooted) > first_dive
    assert not of(events, CycleDropped)
    (ev,) = of(events, Surfaced)          # only the dive after the reboot
    check_cycle(b, ev, 499.8, 700.0)
    assert ev.dr_source == "autopilot"


def test_a_dive_under_way_when_the_detector_starts_is_dropped_with_its_reason():
    """Started while the vehicle is already under water (ArduSub SITL, an agent started mid-dive):
    that dive has no fix before it, so it is no cycle; it is dropped, saying so, at its surfacing
    fix, and the next dive is a cycle as usual. Started at the surface, nothing is dropped."""
    dives = ((100.0, 400.0), (500.0, 700.0))
    late = Sim(dives=dives, start_s=200.0, end_s=760.0)
    _, events = run(late.messages())
    (dropped,) = of(events, CycleDropped)
    assert near(dropped.time_s, 400.0) and "already under way when the agent started" in dropped.reason
    (ev,) = of(events, Surfaced)
    check_cycle(late, ev, 499.8, 700.0)
    _, fresh = run(Sim(dives=dives, start_s=450.0, end_s=760.0).messages())
    assert not of(fresh, CycleDropped) and len(of(fresh, Surfaced)) == 1


def test_late_origin_lpn_missing_at_first():
    """No EKF origin (so no LOCAL_POSITION_NED) for the first dive; it arrives 1.5 km away later."""
    origin = (-33.8, 151.3)
    ekf = LocalFrame(*origin).to_latlon([1000.0, 1100.0])
    sim = Sim(start_en=(0.0, 0.0), ekf_origin=(float(ekf[0][0]), float(ekf[1][0])), origin_at_s=450.0,
              dives=((100.0, 400.0), (500.0, 800.0)), end_s=860.0)
    det, events = run(sim.messages())
    (o,) = of(events, OriginSet)
    assert o.source == "first_fix" and (o.lat_deg, o.lon_deg) == pytest.approx(origin, abs=1e-9)
    first, second = of(events, Surfaced)
    assert first.dr_source == "own" and second.dr_source == "autopilot"
    check_cycle(sim, first, 99.8, 400.0)
    check_cycle(sim, second, 499.8, 800.0)
    assert det.frame == LocalFrame(*origin)


def test_changed_ekf_origin_drops_the_dive_and_restarts():
    moved = tuple(float(v[0]) for v in LocalFrame(-33.8, 151.3).to_latlon([-400.0, 300.0]))
    sim = Sim(origin_change=(250.0, moved), dives=((100.0, 400.0), (500.0, 800.0)), end_s=860.0)
    det, events = run(sim.messages())
    (dropped,) = of(events, CycleDropped)
    assert "EKF origin changed" in dropped.reason and 249.8 <= dropped.time_s <= 250.0
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "autopilot"
    check_cycle(sim, ev, 499.8, 800.0)
    assert det.frame == LocalFrame(-33.8, 151.3)


# ------------------------------------------------------------------ DR source
@pytest.mark.parametrize("fault", ["const_pos", "stops", "frozen"])
def test_autopilot_dr_fails_mid_dive_own_dr_takes_over(fault):
    """Truth: 1.3 m/s (the user's speed_mps) on a turning heading; the autopilot's DR fails at
    300 s. The own DR reproduces the analytic track from the start fix, at the user's speed."""
    frozen = {}

    def lpn_patch(t, vals):
        if t < 300.0:
            return vals
        if fault == "stops":
            return None
        if fault == "frozen":
            frozen.setdefault("xy", vals[:2])
            return (*frozen["xy"], *vals[2:]) if t < 500.0 else vals     # velocity still reported
        return vals
    flags = (lambda t: CONST_POS if 300.0 <= t < 500.0 else AIDED) if fault == "const_pos" else None
    # "stops": nothing says the EKF still aids (a pause while aided is bridged instead)
    sim = Sim(speed=1.3, yaw_rate=0.004, dives=((100.0, 500.0),), end_s=560.0, lpn_patch=lpn_patch,
              ekf_flags=flags, lpn_on=(lambda t: t < 300.0 or t >= 500.0) if fault == "stops" else None,
              drop=lambda t, kind: fault == "stops" and 300.0 <= t < 500.0 and kind == "EKF_STATUS_REPORT")
    _, events = run(sim.messages(), SurfacingDetector(DetectorConfig(speed_mps=1.3)))
    (dive,) = of(events, DiveStarted)
    assert dive.dr_source == "autopilot"
    (change,) = of(events, DrSourceChanged)
    assert change.source == "own" and 300.0 <= change.time_s <= 306.0
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "own" and ev.speed_source == "speed_mps" and ev.speed_mps == pytest.approx(1.3)
    check_cycle(sim, ev, 99.8, 500.0, tol_m=0.05)


def test_own_dr_never_takes_a_ground_speed():
    """The autopilot's aided samples report 1.3 m/s over the ground; nothing measures the speed
    through the water, so the own DR runs at the nominal speed and says so."""
    sim = Sim(speed=1.3, dives=((100.0, 500.0),), end_s=560.0, lpn_on=lambda t: t < 300.0 or t >= 500.0)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "own" and ev.speed_source == "nominal" and ev.speed_mps == pytest.approx(1.0)
    err = np.hypot(*(ev.cycle.drift_en_m - sim.expected_drift(99.8, 500.0)))
    assert err == pytest.approx(0.3 * 400.0, rel=0.01)
    assert "(nominal)" in ev.describe()


def test_dive_without_any_depth_reading():
    """No depth at all: the dive shows only as fixes stopping; own DR counts from the last fix.

    The vehicle left the surface somewhere between the last fix (99.8) and the next GPS tick
    (100.0), so the own DR may be up to speed * 0.2 s = 0.2 m ahead of the truth.
    """
    sim = Sim(yaw_rate=0.003, lpn_on=lambda t: False, drop=lambda t, kind: kind == "GLOBAL_POSITION_INT")
    _, events = run(sim.messages())
    (dive,) = of(events, DiveStarted)
    assert near(dive.time_s, 99.8) and dive.dr_source == "own"
    (ev,) = of(events, Surfaced)
    assert near(ev.cycle.time_s[0], 99.8) and near(ev.cycle.time_s[-1], 400.0)
    assert np.allclose(ev.cycle.drift_en_m, sim.w * (400.0 - 99.8), atol=0.25)
    truth = np.array([sim.dr(99.8, t) for t in ev.cycle.time_s])
    assert np.max(np.hypot(*(ev.cycle.dr_en_m - truth).T)) < 0.25


def test_stale_autopilot_sample_before_the_dive_means_own_dr():
    """LOCAL_POSITION_NED (the only depth here) paused for 31 s at the surface, back as the dive starts."""
    sim = Sim(lpn_on=lambda t: not 69.0 <= t < 100.0, drop=lambda t, kind: kind == "GLOBAL_POSITION_INT")
    _, events = run(sim.messages())
    (dive,) = of(events, DiveStarted)
    assert dive.dr_source == "own"
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)


@pytest.mark.parametrize("stamp_offset_s", [0.0, 0.1])
def test_dr_samples_from_the_fix_time_on_are_never_used(stamp_offset_s):
    """From the first fix on, the autopilot's estimate jumps 500 m (it fused GPS).

    Offset 0: the sample stamped with the fix time has already jumped. Offset 0.1: the fix
    time falls between samples, the next one has jumped.
    """
    def lpn_patch(t, vals):
        return (vals[0] + 500.0, vals[1] - 500.0, *vals[2:]) if t >= 400.0 + stamp_offset_s else vals
    sim = Sim(lpn_patch=lpn_patch, gps_stamp_offset_s=stamp_offset_s)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert near(ev.cycle.time_s[0], 99.8 + stamp_offset_s) and near(ev.cycle.time_s[-1], 400.0 + stamp_offset_s)
    assert np.allclose(ev.cycle.drift_en_m, sim.w * (400.0 - 99.8), atol=0.03)


# ------------------------------------------------------------------ drops
def test_too_short_dive_is_dropped():
    sim = Sim(dives=((100.0, 140.0),), end_s=200.0)
    _, events = run(sim.messages())
    (d,) = of(events, CycleDropped)
    assert "shorter than min_dive_s" in d.reason and near(d.time_s, 140.0)
    assert not of(events, Surfaced)


@pytest.mark.parametrize("hole_s,kept", [(40.0, False), (20.0, True)])
def test_gap_in_the_dr_track(hole_s, kept):
    """ATTITUDE and LOCAL_POSITION_NED stop, and nothing says the EKF still aids: own DR, whose
    hole drops the dive when longer than max_gap_s."""
    drop = ("ATTITUDE", "LOCAL_POSITION_NED", "EKF_STATUS_REPORT")
    sim = Sim(drop=lambda t, kind: 200.0 <= t < 200.0 + hole_s and kind in drop)
    _, events = run(sim.messages())
    assert of(events, DrSourceChanged)[0].reason == "LOCAL_POSITION_NED stopped"
    if kept:
        (ev,) = of(events, Surfaced)
        assert ev.dr_source == "own"
        check_cycle(sim, ev, 99.8, 400.0)      # straight line: the hole is bridged exactly
    else:
        (d,) = of(events, CycleDropped)
        assert "gap of 40.2 s" in d.reason and not of(events, Surfaced)


@pytest.mark.parametrize("hole_s", [40.0, 150.0])
def test_paused_position_stream_while_aided_keeps_the_autopilot_track(hole_s):
    """LOCAL_POSITION_NED (and ATTITUDE) pause and resume while EKF_STATUS_REPORT keeps saying
    horizontal position is aided: the autopilot track is bridged, the drift exact."""
    sim = Sim(drop=lambda t, kind: 200.0 <= t < 200.0 + hole_s and kind in ("ATTITUDE", "LOCAL_POSITION_NED"))
    _, events = run(sim.messages())
    assert not of(events, DrSourceChanged) and not of(events, CycleDropped)
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "autopilot"
    check_cycle(sim, ev, 99.8, 400.0)


def test_paused_position_stream_that_never_resumes_falls_back_to_own_dr():
    sim = Sim(lpn_on=lambda t: not 200.0 <= t < 400.0)
    _, events = run(sim.messages(), SurfacingDetector(DetectorConfig(speed_mps=1.0)))
    (change,) = of(events, DrSourceChanged)
    assert "did not come back" in change.reason
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "own" and ev.speed_source == "speed_mps"
    check_cycle(sim, ev, 99.8, 400.0)


def test_non_increasing_time_stamps_drop_the_cycle():
    def inject(t):
        if near(t, 250.0):
            return [mavlink.MAVLink_local_position_ned_message(249500, 1.0, 2.0, 10.0, 0.0, 0.0, 0.0)]
        return []
    _, events = run(Sim(inject=inject).messages())
    (d,) = of(events, CycleDropped)
    assert "non-increasing time stamps in LOCAL_POSITION_NED" in d.reason


def test_implausible_drift_is_dropped():
    sim = Sim()
    sim.gps_patch = lambda t, f: ({**f, **dict(zip(("lat", "lon"), sim.latlon_e7(sim.x(t) + [2000.0, 0.0])))}
                                  if t >= 400.0 else f)
    _, events = run(sim.messages())
    (d,) = of(events, CycleDropped)
    assert "max_drift_speed_mps" in d.reason


# ------------------------------------------------------------------ robustness
def test_nan_fields_do_not_crash():
    nan = float("nan")

    def inject(t):
        ms = round(t * 1000)
        if not (near(t, 50.0) or near(t, 250.0) or near(t, 400.2)):
            return []
        return [
            mavlink.MAVLink_local_position_ned_message(ms, nan, nan, nan, nan, nan, nan),
            mavlink.MAVLink_attitude_message(ms, nan, nan, nan, nan, nan, nan),
            mavlink.MAVLink_gps_raw_int_message(nan, 3, nan, nan, 0, nan, 0, 0, 0, nan),
            mavlink.MAVLink_gps_raw_int_message(ms * 1000, nan, 1, 1, 0, 100, 0, 0, 0, 10),
            mavlink.MAVLink_global_position_int_message(ms, 0, 0, 0, nan, 0, 0, 0, 0),
            mavlink.MAVLink_ekf_status_report_message(nan, nan, nan, nan, nan, nan),
            mavlink.MAVLink_system_time_message(nan, nan),
            mavlink.MAVLink_gps_global_origin_message(nan, nan, 0, 0),
            mavlink.MAVLink_attitude_message(nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            mavlink.MAVLink_gps_raw_int_message(ms * 1000, 3, None, "x", 0, 100, 0, 0, 0, 10),
        ]
    sim = Sim(inject=inject)
    _, events = run(sim.messages())
    assert any("non-finite lat/lon" in e.reason for e in of(events, FixRejected))
    (ev,) = of(events, Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)


def test_errors_name_the_input_and_state():
    det = SurfacingDetector()
    with pytest.raises(TypeError, match="WAITING"):
        det.handle(object())
    with pytest.raises(DetectorError, match=r"surfacing detector: event 'decided' has no transition from state WAITING"):
        TABLE.step(State.WAITING, Trigger.DECIDED)
    with pytest.raises(ValueError, match="max_hdop"):
        DetectorConfig(max_hdop=-1.0)
    with pytest.raises(ValueError, match="confirm_fixes"):
        DetectorConfig(confirm_fixes=2.5)
    with pytest.raises(TypeError):
        SurfacingDetector(config={"min_satellites": 6})
    assert det.handle(mavlink.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6)) == []


def test_the_transition_table_has_named_rows_and_refuses_the_rest():
    """Every row is a named Transition to one state, run by a method of the detector; a (state,
    trigger) pair without a row raises, naming both (a ProtocolError, as every machine's)."""
    assert all(isinstance(row, Transition) and callable(getattr(SurfacingDetector, row.action))
               and len(row.targets) == 1 and row.targets[0] in State for row in TRANSITIONS)
    pairs = {(row.state, row.event) for row in TRANSITIONS}
    assert len(pairs) == len(TRANSITIONS)              # one row per pair: the table decides alone
    for state in State:
        for trigger in Trigger:
            if (state, trigger) in pairs or (ANY, trigger) in pairs:
                assert TABLE.step(state, trigger).targets[0] in State
            else:
                with pytest.raises(ProtocolError, match=f"'{trigger.value}'.*{state.name}"):
                    TABLE.step(state, trigger)


def test_describe_is_one_line():
    cyc = Cycle(time_s=[0.0, 100.0], dr_en_m=[[0.0, 0.0], [100.0, 0.0]], fix_en_m=[110.0, 5.0])
    events = [OriginSet(1.0, 2.0, "first_fix"), DiveStarted(3.0, np.array([1.0, 2.0]), "own"),
              Surfaced(cyc, "autopilot", 1.0, 2.0, 1.0, 2.0, 1.1, 9), CycleDropped(4.0, "gap"),
              FixRejected(float("nan"), "HDOP"), Rebooted(0.5), DrSourceChanged(5.0, "own", "stopped")]
    for e in events:
        s = e.describe()
        assert isinstance(s, str) and s and "\n" not in s
    assert "E +10.0 N +5.0" in events[2].describe()


# ------------------------------------------------------------------ fuzz
FUZZ_CONFIG = DetectorConfig(min_dive_s=1.0, confirm_fixes=2, frozen_timeout_s=1.0, max_gap_s=5.0,
                             confirm_timeout_s=1.0, throttle_speed_map=[[0, 0.0], [100, 1.5]])
weird = st.sampled_from([float("nan"), float("inf"), -float("inf"), 0.0, -1.0, 1e300])
small_f = st.one_of(st.floats(-50, 50), weird)
time_ms = st.one_of(st.integers(0, 40_000), st.sampled_from([2**32 - 1, 2**40]), weird)


def _gps(d):
    return mavlink.MAVLink_gps_raw_int_message(
        d["tu"], d["ft"], d["lat"], d["lon"], 0, d["eph"], 0, 0, 0, d["sats"])


messages = st.one_of(
    st.builds(lambda d: _gps(d), st.fixed_dictionaries(dict(
        tu=st.one_of(st.integers(0, 50_000_000), st.just(UNIX0_US + 10_000_000), weird),
        ft=st.one_of(st.integers(0, 6), weird),
        lat=st.one_of(st.integers(-338_010_000, -337_990_000), st.sampled_from([0, 2**31 - 1, -2**31]), weird),
        lon=st.one_of(st.integers(1_512_990_000, 1_513_010_000), st.sampled_from([0, 1_800_000_000]), weird),
        eph=st.one_of(st.sampled_from([50, 120, 9900, 65535]), weird),
        sats=st.one_of(st.sampled_from([0, 5, 10, 255]), weird)))),
    st.builds(mavlink.MAVLink_local_position_ned_message, time_ms, small_f, small_f,
              st.one_of(st.sampled_from([0.0, 10.0]), weird), small_f, small_f, small_f),
    st.builds(mavlink.MAVLink_global_position_int_message, time_ms, st.just(0), st.just(0), st.just(0),
              st.one_of(st.sampled_from([0, -10_000]), weird), st.just(0), st.just(0), st.just(0), st.just(0)),
    st.builds(mavlink.MAVLink_gps_global_origin_message,
              st.one_of(st.sampled_from([-338_000_000, -338_001_000, 0, 900_000_001]), weird),
              st.one_of(st.sampled_from([1_513_000_000, 0]), weird), st.just(0), st.just(0)),
    st.builds(mavlink.MAVLink_system_time_message,
              st.one_of(st.sampled_from([0, UNIX0_US]), weird), time_ms),
    st.builds(mavlink.MAVLink_attitude_message, time_ms, st.just(0.0), st.just(0.0), small_f,
              st.just(0.0), st.just(0.0), st.just(0.0)),
    st.builds(mavlink.MAVLink_ekf_status_report_message,
              st.one_of(st.sampled_from([AIDED, CONST_POS, 0, 2**40]), weird),
              st.just(0.0), st.just(0.0), st.just(0.0), st.just(0.0), st.just(0.0)),
    st.builds(mavlink.MAVLink_heartbeat_message, st.just(12), st.sampled_from([3, 12, 8, 0]), st.just(0), st.just(0),
              st.just(4), st.just(3)),
    st.builds(mavlink.MAVLink_global_position_int_message, time_ms,
              st.one_of(st.integers(-338_010_000, -337_990_000), weird), st.one_of(st.just(1_513_000_000), weird),
              st.just(0), st.just(0), st.just(0), st.just(0), st.just(0), st.just(0)),
    st.builds(mavlink.MAVLink_vfr_hud_message, small_f, small_f, st.just(0), st.sampled_from([0, 60, 100, 65535]),
              small_f, small_f),
    st.builds(lambda dt, d: mavlink.MAVLink_vision_position_delta_message(0, dt, [0.0] * 3, d, 50.0),
              st.one_of(st.integers(0, 10**6), weird), st.lists(small_f, min_size=3, max_size=3)),
)


def _check_events(det, events):
    for e in events:
        assert isinstance(e, Event)
        assert isinstance(e.describe(), str)
        if isinstance(e, Surfaced):
            c = e.cycle
            assert np.all(np.diff(c.time_s) > 0) and c.duration_s >= det.config.min_dive_s
            assert np.all(np.isfinite(c.dr_en_m)) and np.all(np.isfinite(c.fix_en_m))
    assert det.state in State


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(messages, max_size=80))
def test_fuzz_random_messages_never_raise(seq):
    det = SurfacingDetector(FUZZ_CONFIG)
    _check_events(det, run(seq, det)[1])


def _timed_stream(items):
    """Messages on a clock that mostly moves forward (sometimes stalls, jumps or steps back)."""
    t_ms, out = 10_000, []
    for dt_ms, kind, u, odd in items:
        t_ms = max(0, t_ms + dt_ms)
        if kind == "gps":
            tu = UNIX0_US + t_ms * 1000 if u < 0.2 else t_ms * 1000
            f = [tu, 3 if u < 0.8 else int(u * 10) % 3, -338_000_000 + int(u * 3000), 1_513_000_000 - int(u * 2000),
                 0, 9900 if u > 0.95 else 120, 0, 0, 0, 10]
            cls = mavlink.MAVLink_gps_raw_int_message
        elif kind == "lpn":
            f = [t_ms, 30.0 * u, -20.0 * u, 10.0 if u > 0.5 else 0.0, 1.0, 0.5, 0.0]
            cls = mavlink.MAVLink_local_position_ned_message
        elif kind == "gpi":
            f = [t_ms, 0, 0, 0, -10_000 if u > 0.5 else 0, 0, 0, 0, 0]
            cls = mavlink.MAVLink_global_position_int_message
        elif kind == "att":
            f = [t_ms, 0.0, 0.0, 6.0 * u - 3.0, 0.0, 0.0, 0.0]
            cls = mavlink.MAVLink_attitude_message
        elif kind == "sys":
            f = [UNIX0_US + t_ms * 1000 if u < 0.8 else 0, t_ms]
            cls = mavlink.MAVLink_system_time_message
        elif kind == "ekf":
            f = [AIDED if u < 0.7 else CONST_POS, 0.0, 0.0, 0.0, 0.0, 0.0]
            cls = mavlink.MAVLink_ekf_status_report_message
        else:
            f = [-338_000_000 if u < 0.9 else -338_001_000, 1_513_000_000, 0, 0]
            cls = mavlink.MAVLink_gps_global_origin_message
        if odd is not None:
            f[int(u * 1e6) % len(f)] = odd
        out.append(cls(*f))
    return out


timed_items = st.lists(st.tuples(
    st.sampled_from([200] * 12 + [0, 1000, 3000, 8000, -300, -5000]),
    st.sampled_from(["gps", "gps", "lpn", "gpi", "att", "att", "sys", "ekf", "origin"]),
    st.floats(0.0, 1.0),
    st.one_of(st.none(), st.none(), st.none(), weird)), max_size=300)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(timed_items)
def test_fuzz_timed_streams_never_raise(items):
    det = SurfacingDetector(FUZZ_CONFIG)
    _check_events(det, run(_timed_stream(items), det)[1])


_BASE = Sim(dives=((20.0, 90.0),), start_en=(0.0, 0.0), end_s=100.0).messages()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(_BASE) - 1), st.sampled_from(["drop", "dup", "nan", "swap"])),
                max_size=40))
def test_fuzz_mutated_stream_never_raises(edits):
    seq = list(_BASE)
    nan = float("nan")
    for i, op in edits:
        if op == "drop":
            seq[i] = mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3)
        elif op == "dup":
            seq.insert(i, seq[i])
        elif op == "swap" and i + 1 < len(seq):
            seq[i], seq[i + 1] = seq[i + 1], seq[i]
        elif op == "nan":
            m = seq[i] = copy.copy(seq[i])
            for name in m.get_fieldnames():
                if name not in ("time_boot_ms",):
                    setattr(m, name, nan)
    det = SurfacingDetector()
    _check_events(det, run(seq, det)[1])


# ------------------------------------------------------------------ thinned telemetry
@pytest.mark.parametrize("period_s", [8, 12])
def test_thinned_stream_gives_one_dive_per_surfacing(period_s):
    """Every stream at one message per `period_s` (a slow radio, a fast simulator), slower than
    `frozen_timeout_s`: the surface is not mistaken for dives and the autopilot DR is kept."""
    keep = lambda t: round(t * 1000) % (period_s * 1000) == 0
    sim = Sim(dives=((100.0, 400.0),), end_s=520.0, drop=lambda t, kind: not keep(t))
    _, events = run(sim.messages())
    dives = of(events, DiveStarted)
    assert len(dives) == 1 and dives[0].dr_source == "autopilot"
    assert not of(events, CycleDropped) and not of(events, DrSourceChanged)
    (ev,) = of(events, Surfaced)
    grid = np.arange(0.0, 520.0, period_s)
    t0, ts = grid[grid < 100.0].max(), grid[grid >= 400.0].min()
    cyc = ev.cycle
    assert near(cyc.time_s[0], t0) and near(cyc.time_s[-1], ts)
    # The autopilot fused its last fix at 99.8 s, unseen: its DR carries the current until then.
    # It broke the surface at 400 s, known only to within a sample period.
    true_drift = sim.x(ts) - sim.dr(99.8, ts)
    assert np.hypot(*(cyc.drift_en_m - true_drift)) <= sim.speed * period_s + 0.03
    assert np.allclose(cyc.fix_en_m, sim.x(ts), atol=0.02)


def test_speed_source_is_checked():
    with pytest.raises(ValueError, match="speed_source"):
        DetectorConfig(speed_source="vfr_hud")      # a ground speed on ArduSub: not a choice
    with pytest.raises(ValueError, match="throttle_speed_map"):
        DetectorConfig(speed_source="throttle")
    with pytest.raises(ValueError, match="row 1"):
        DetectorConfig(throttle_speed_map=[[0, 0.0], [0, 0.5]])
    with pytest.raises(ValueError, match="throttle_input"):
        DetectorConfig(throttle_input="servo17")
    with pytest.raises(ValueError, match="ned_convention"):
        DetectorConfig(ned_convention="wgs84")


@pytest.mark.parametrize("lpn", [True, False])
def test_link_outage_mid_dive(lpn):
    """Nothing at all arrives for 100 s mid-dive (the link or the agent was down). The
    autopilot kept dead reckoning, so its track is bridged; the own DR holds the last heading
    across the hole. On a straight leg both give the exact drift."""
    sim = Sim(lpn_on=lambda t: lpn, drop=lambda t, kind: 200.0 <= t < 300.0)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == ("autopilot" if lpn else "own") and not of(events, DrSourceChanged)
    check_cycle(sim, ev, 99.8, 400.0)


@pytest.mark.parametrize("glitch_at", [[99.8], [99.6, 99.8]])
def test_gps_glitch_just_before_the_dive(glitch_at):
    """The last fix(es) before the dive jump 200 m: a glitch, held back and never the DR
    restart point; the dive starts at the last good fix and its drift is exact."""
    sim = Sim()
    bad = lambda t: any(near(t, g) for g in glitch_at)
    sim.gps_patch = lambda t, f: ({**f, **dict(zip(("lat", "lon"), sim.latlon_e7(sim.x(t) + [160.0, 120.0])))}
                                  if bad(t) else f)
    _, events = run(sim.messages())
    if len(glitch_at) == 1:
        assert any("held until another agrees" in e.reason for e in of(events, FixRejected))
        t0 = 99.6
    else:   # two glitched fixes agree: the detector cannot tell them from a real move
        t0 = 99.8
    (dive,) = of(events, DiveStarted)
    assert near(dive.time_s, t0)
    (ev,) = of(events, Surfaced)
    if len(glitch_at) == 1:
        check_cycle(sim, ev, t0, 400.0)


def test_waiting_long_at_the_surface_for_a_fix_keeps_the_cycle():
    """No valid fix for 60 s after surfacing (> max_gap_s): the DR track ended at the surface,
    so the wait is no hole in it."""
    sim = Sim()
    sim.gps_patch = lambda t, f: {**f, "fix_type": 1} if 400.0 <= t < 460.0 else f
    sim.end_s = 520.0
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert not of(events, CycleDropped)
    assert near(ev.cycle.time_s[-1], 460.0)
    assert np.allclose(ev.cycle.drift_en_m, sim.expected_drift(99.8, 460.0), atol=0.05)
