"""Own dead reckoning through the water, outages, surface drift, end of log and quiet rejections,
against constructed truth (`tests.support.detector_stream.Sim`)."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.detection import (
    CycleDropped,
    DetectorConfig,
    FixRejected,
    FixRejections,
    State,
    Surfaced,
    SurfacingDetector,
)
from tests.support.detector_stream import Sim, check_cycle, near, of, run

THROTTLE_MAP = [[0, 0.0], [60, 0.7], [100, 1.2]]


def _drift_error_m(sim, ev, t0=99.8, ts=400.0):
    return float(np.hypot(*(ev.cycle.drift_en_m - sim.expected_drift(t0, ts))))


@pytest.mark.parametrize("source", ["throttle", "dvl", "dvl_speed"])
def test_measured_water_speed_stops_when_unpropelled(source):
    """0.7 m/s through the water, then 40 s rising unpropelled. Only the autopilot's heading is
    known (no LOCAL_POSITION_NED): the throttle map or the DVL gives the speed, zero while
    rising, and the drift is exact to the 0.2 s sampling of the speed."""
    sim = Sim(lpn_on=lambda t: False, speed=0.7, rise_s=40.0)
    if source == "throttle":
        sim.inject = lambda t: [mavlink.MAVLink_vfr_hud_message(0.4, 0.4, 0, 60 if sim.propelled(t) else 0, 0.0, 0.0)]
        config = DetectorConfig(throttle_speed_map=THROTTLE_MAP)
    elif source == "dvl_speed":
        sim.inject = lambda t: [mavlink.MAVLink_vision_speed_estimate_message(
            0, 0.7 if sim.propelled(t) else 0.0, 0.0, 0.0, [0.0] * 9, 0)]
        config, source = DetectorConfig(), "dvl"
    else:
        step_m = 0.7 * 0.2
        sim.inject = lambda t: [mavlink.MAVLink_vision_position_delta_message(
            0, 200_000, [0.0, 0.0, 0.0], [step_m if sim.propelled(t) else 0.0, 0.0, 0.0], 80.0)]
        config = DetectorConfig()        # auto: a DVL seen during the dive is used without a setting
    _, events = run(sim.messages(), SurfacingDetector(config))
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "own" and ev.speed_source == source
    check_cycle(sim, ev, 99.8, 400.0, tol_m=0.7 * 0.2 + 0.01)
    assert f"({source})" in ev.describe()


def test_without_a_speed_measurement_the_nominal_speed_is_flagged():
    """Same dive, nothing measures the speed: nominal 1.0 m/s, flagged, and it runs on while
    the vehicle rises (the error the estimator's learned speed scale must take)."""
    sim = Sim(lpn_on=lambda t: False, speed=0.7, rise_s=40.0)
    _, events = run(sim.messages())
    (ev,) = of(events, Surfaced)
    assert ev.speed_source == "nominal" and ev.speed_mps == pytest.approx(1.0)
    assert _drift_error_m(sim, ev) == pytest.approx(0.3 * 260.0 + 1.0 * 40.0, rel=0.01)


def test_speed_order_dvl_then_throttle_then_speed_mps():
    """With every source present, auto takes the DVL; forced 'speed_mps' takes the user's."""
    sim = Sim(lpn_on=lambda t: False, speed=0.7)
    sim.inject = lambda t: [mavlink.MAVLink_vfr_hud_message(0.4, 0.4, 0, 100, 0.0, 0.0),
                            mavlink.MAVLink_vision_position_delta_message(0, 200_000, [0.0] * 3, [0.14, 0.0, 0.0], 80.0)]
    msgs = sim.messages()
    for config, want, speed in [(DetectorConfig(throttle_speed_map=THROTTLE_MAP, speed_mps=0.9), "dvl", 0.7),
                                (DetectorConfig(throttle_speed_map=THROTTLE_MAP, speed_mps=0.9,
                                                speed_source="throttle"), "throttle", 1.2),
                                (DetectorConfig(speed_mps=0.9, speed_source="speed_mps"), "speed_mps", 0.9)]:
        (ev,) = of(run(msgs, SurfacingDetector(config))[1], Surfaced)
        assert ev.speed_source == want and ev.speed_mps == pytest.approx(speed)


def test_servo_output_as_throttle():
    """A forward thruster's PWM (SERVO_OUTPUT_RAW channel 3) through a map in microseconds."""
    sim = Sim(lpn_on=lambda t: False, speed=0.7, rise_s=40.0)
    pwm = lambda t: 1800 if sim.propelled(t) else 1500
    sim.inject = lambda t: [mavlink.MAVLink_servo_output_raw_message(0, 0, 1500, 1500, pwm(t), 1500, 0, 0, 0, 0)]
    config = DetectorConfig(throttle_speed_map=[[1500, 0.0], [1800, 0.7], [1900, 0.9]], throttle_input="servo3")
    (ev,) = of(run(sim.messages(), SurfacingDetector(config))[1], Surfaced)
    assert ev.speed_source == "throttle"
    check_cycle(sim, ev, 99.8, 400.0, tol_m=0.7 * 0.2 + 0.01)


# ------------------------------------------------------------------ the agent was down
def test_own_dr_bridges_the_agent_being_down():
    """A 2000 s hole in everything (the agent restarted; the boot clock went on) mid-dive with
    own DR: bridged along the last heading, the drift exact on a straight leg."""
    sim = Sim(lpn_on=lambda t: False, dives=((100.0, 2500.0),), end_s=2560.0,
              drop=lambda t, kind: 300.0 <= t < 2300.0)
    _, events = run(sim.messages())
    assert not of(events, CycleDropped)
    (ev,) = of(events, Surfaced)
    assert ev.dr_source == "own"
    check_cycle(sim, ev, 99.8, 2500.0)


def test_resume_feeds_two_runs_to_one_detector():
    """As a resume does it: the recorded messages of the earlier run, then live ones 1600 s of
    boot time later; the dive in progress survives."""
    sim = Sim(lpn_on=lambda t: False, dives=((100.0, 2000.0),), end_s=2060.0)
    msgs = sim.messages()
    det = SurfacingDetector()
    earlier = [m for m in msgs if getattr(m, "time_boot_ms", 0) < 250_000 and m.get_type() != "GPS_RAW_INT"
               or m.get_type() == "GPS_RAW_INT" and m.time_usec < 250e6]
    live = [m for m in msgs if getattr(m, "time_boot_ms", 0) >= 1_850_000 or
            m.get_type() == "GPS_RAW_INT" and m.time_usec >= 1_850e6]
    _, first = run(earlier, det)
    assert det.state is State.DIVING and near(det.dive_start_s, 99.8)
    _, second = run(live, det)
    (ev,) = of(first + second, Surfaced)
    check_cycle(sim, ev, 99.8, 2000.0)
    assert det.dive_start_s is None


def test_own_dr_refuses_an_outage_in_which_the_vehicle_came_up():
    sim = Sim(lpn_on=lambda t: False, dives=((100.0, 1500.0),), end_s=2100.0,
              drop=lambda t, kind: 300.0 <= t < 2000.0)
    _, events = run(sim.messages())
    assert not of(events, Surfaced)
    (d,) = of(events, CycleDropped)
    assert "came up while no message arrived" in d.reason


# ------------------------------------------------------------------ surface drift
@pytest.mark.parametrize("drift_mps,kept", [(1.0, True), (0.0, False)])
def test_sparse_fixes_drifting_at_the_surface_agree(drift_mps, kept):
    """Drifting 0.5 m/s at the surface, a fix every 4 s: consecutive fixes lie 2 m apart, beyond
    a tight fix_consistency_m but within surface drift; the surfacing fix stays the first."""
    sim = Sim(current=(0.4, -0.3), end_s=460.0, lpn_on=lambda t: False)
    sim.gps_patch = lambda t, f: {**f, "fix_type": 1} if t >= 400.0 and round(t * 5) % 20 else f
    config = DetectorConfig(surface_drift_mps=drift_mps, fix_consistency_m=1.0)
    _, events = run(sim.messages(), SurfacingDetector(config))
    (ev,) = of(events, Surfaced)
    if kept:
        assert not any(e.key == "outlier" for e in of(events, FixRejected))
        check_cycle(sim, ev, 99.8, 400.0)
    else:   # without the allowance the first fixes look like outliers
        assert any(e.key == "outlier" for e in of(events, FixRejected))
        assert not near(ev.cycle.time_s[-1], 400.0)


# ------------------------------------------------------------------ end of log
def test_finish_decides_a_surfacing_being_confirmed():
    sim = Sim(end_s=400.2)          # the log ends two fixes after the surfacing
    det, events = run(sim.messages())
    assert det.state is State.CONFIRMING and not of(events, Surfaced)
    (ev,) = of(det.finish(), Surfaced)
    check_cycle(sim, ev, 99.8, 400.0)
    assert det.state is State.SURFACE and det.finish() == []


# ------------------------------------------------------------------ quiet rejections
def test_rejections_are_summarised_once_per_surfacing():
    def patch(t, f):
        if 400.0 <= t < 401.0:
            return {**f, "eph": 9900}
        if near(t, 401.0):
            return {**f, "satellites_visible": 4}
        return f
    sim = Sim(gps_patch=patch)
    _, events = run(sim.messages())
    assert all(e.level == "debug" for e in of(events, FixRejected))
    (summary,) = of(events, FixRejections)
    assert summary.counts == {"hdop": 5, "sats": 1} and summary.level == "info"
    assert "6 fixes rejected" in summary.describe()
    (ev,) = of(events, Surfaced)
    assert ev.rejected_fixes == {"hdop": 5, "sats": 1}
    check_cycle(sim, ev, 99.8, 401.2)
