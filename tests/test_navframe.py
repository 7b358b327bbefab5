"""The simulator's geodesy (WGS84 truth) and the autopilots' local frames, against hand-worked truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.geo import LocalFrame
from sim.config import SimConfig
from sim.geodesy import WGS84_A_M, TruthFrame, ecef_m
from sim.navframe import (LOCATION_SCALING_FACTOR, ArduPilotFrame, Px4Frame, deg_to_e7,
                          nav_frame)

ORIGIN = (-33.80, 151.40)


# ---------------------------------------------------------------- WGS84 truth


def test_truth_frame_round_trip_to_float_precision_at_100_km():
    frame = TruthFrame(*ORIGIN)
    rng = np.random.default_rng(3)
    en = rng.uniform(-100e3, 100e3, size=(200, 2))
    lat, lon = frame.to_latlon(en)
    np.testing.assert_allclose(frame.to_en_m(lat, lon), en, atol=1e-6)


def test_truth_frame_points_lie_on_the_ellipsoid_and_project_onto_the_plane():
    frame = TruthFrame(*ORIGIN)
    en = np.array([[30e3, 0.0], [-12e3, 45e3]])
    lat, lon = frame.to_latlon(en)
    x = ecef_m(lat, lon)
    b = WGS84_A_M * (1 - 1 / 298.257223563)
    np.testing.assert_allclose((x[:, 0] ** 2 + x[:, 1] ** 2) / WGS84_A_M**2 + x[:, 2] ** 2 / b**2, 1.0,
                               atol=1e-14)
    # projection by hand: east axis (-sin lon0, cos lon0, 0)
    d = x - ecef_m(*ORIGIN)
    lam = math.radians(ORIGIN[1])
    np.testing.assert_allclose(d @ np.array([-math.sin(lam), math.cos(lam), 0.0]), en[:, 0], atol=1e-6)


def test_truth_frame_agrees_with_the_agents_independent_tangent_plane():
    frame, other = TruthFrame(*ORIGIN), LocalFrame(*ORIGIN)
    en = np.array([[30e3, 0.0], [-80e3, 60e3], [1.0, -2.0]])
    lat, lon = frame.to_latlon(en)
    np.testing.assert_allclose(other.to_en_m(lat, lon), en, atol=1e-4)


def test_truth_frame_rejects_bad_origin():
    with pytest.raises(ValueError, match="origin"):
        TruthFrame(95.0, 0.0)


# ---------------------------------------------------------------- ArduPilot


def test_ardupilot_distance_ne_by_hand():
    """Numbers worked from Location::get_distance_NE: integer mid-latitude, cos scale."""
    lat0, lon0 = -338000000, 1514000000
    frame = ArduPilotFrame(lat0, lon0)
    lat, lon = -337000001, 1517000000          # ~11 km north, ~28 km east
    mid = -337500000                             # (lat0 + lat) / 2 truncated toward zero: -337500000.5 -> -337500000
    north = (lat - lat0) * 0.011131884502145034
    east = (lon - lon0) * 0.011131884502145034 * math.cos(math.radians(mid * 1e-7))
    np.testing.assert_allclose(frame.to_ne_m(lat, lon)[0], [north, east], rtol=0, atol=1e-9)
    assert north == pytest.approx(999999 * 0.011131884502145034, abs=1e-9) and 11131.87 < north < 11131.88


def test_ardupilot_offset_inverts_distance_to_a_degE7_step():
    frame = ArduPilotFrame(-338000000, 1514000000)
    rng = np.random.default_rng(0)
    ne = rng.uniform(-40e3, 40e3, size=(100, 2))
    lat, lon = frame.to_e7(ne)
    back = frame.to_ne_m(lat, lon)
    # truncation loses < 1e-7 deg per axis: ~1.1 cm north, ~0.9 cm east
    assert np.all(np.abs(back - ne) < 0.012)


def test_ardupilot_30_km_east_far_from_origin_differs_from_wgs84_by_tens_of_metres():
    """A point 30 km east on the origin's parallel: ArduPilot puts it due east (north 0); the
    WGS84 tangent plane puts it ~44 m poleward, and the scales differ by ~0.4 %."""
    truth = TruthFrame(*ORIGIN)
    ap = nav_frame("ardupilot", *ORIGIN)
    lat0_e7, lon0_e7 = deg_to_e7(ORIGIN[0]), deg_to_e7(ORIGIN[1])
    lon = lon0_e7 + int(round(30e3 / (LOCATION_SCALING_FACTOR * math.cos(math.radians(ORIGIN[0])))))
    ne = ap.to_ne_m(lat0_e7, lon)[0]
    assert ne[0] == 0.0 and ne[1] == pytest.approx(30e3, abs=0.01)
    en_true = truth.to_en_m(ORIGIN[0], lon / 1e7)[0]
    poleward = -en_true[1]                       # south is poleward at 33.8 S
    expected = 30e3**2 / (2 * 6.38e6) * math.tan(math.radians(abs(ORIGIN[0])))
    assert poleward == pytest.approx(expected, rel=0.02) and 40.0 < poleward < 50.0
    # north scale: 1e-7 deg of latitude is 1.1132 cm in ArduPilot, ~1.1090 cm on WGS84 here
    n_true = truth.to_en_m(ORIGIN[0] + 0.1, ORIGIN[1])[0][1]
    n_ap = ap.to_ne_m(lat0_e7 + 1000000, lon0_e7)[0][0]
    assert n_ap / n_true - 1 == pytest.approx(0.0038, abs=0.0005)


def test_ardupilot_wraps_longitude_at_the_antimeridian():
    frame = ArduPilotFrame(0, 1799999000)
    ne = frame.to_ne_m(0, -1799999000)[0]
    assert ne[1] == pytest.approx(2000 * LOCATION_SCALING_FACTOR, rel=1e-12)
    lat, lon = frame.to_e7([[0.0, 2000 * LOCATION_SCALING_FACTOR + 1e-4]])
    assert lon[0] == -1799999000


# ---------------------------------------------------------------- PX4


def test_px4_projection_round_trip_and_equidistance():
    frame = Px4Frame(int(deg_to_e7(ORIGIN[0])), int(deg_to_e7(ORIGIN[1])))
    rng = np.random.default_rng(1)
    ne = rng.uniform(-50e3, 50e3, size=(100, 2))
    lat, lon = frame.to_e7(ne)
    assert np.all(np.abs(frame.to_ne_m(lat, lon) - ne) < 0.01)
    # azimuthal equidistant: distance from the origin is the great-circle distance on 6371 km
    phi0, lam0 = np.radians(ORIGIN[0]), np.radians(ORIGIN[1])
    phi, lam = np.radians(lat / 1e7), np.radians(lon / 1e7)
    hav = np.sin((phi - phi0) / 2) ** 2 + np.cos(phi0) * np.cos(phi) * np.sin((lam - lam0) / 2) ** 2
    gc = 2 * 6371000.0 * np.arcsin(np.sqrt(hav))
    np.testing.assert_allclose(np.hypot(ne[:, 0], ne[:, 1]), gc, atol=0.02)


def test_px4_due_north_is_the_meridian_arc():
    frame = Px4Frame(0, 0)
    ne = frame.to_ne_m(1000000, 0)[0]           # 0.1 deg north of the equator
    assert ne[0] == pytest.approx(6371000.0 * math.radians(0.1), rel=1e-12) and ne[1] == 0.0


def test_nav_frame_names():
    assert isinstance(nav_frame("px4", 0, 0), Px4Frame)
    with pytest.raises(ValueError, match="autopilot"):
        nav_frame("inav", 0, 0)
    with pytest.raises(ValueError, match="autopilot"):
        SimConfig(autopilot="inav")


def test_scalar_paths_match_the_vectorised_ones():
    truth = TruthFrame(*ORIGIN)
    for frame in (nav_frame("ardupilot", *ORIGIN), nav_frame("px4", *ORIGIN)):
        for en in ([30e3, -4e3], [-1.5, 2.5], [-70e3, 55e3]):
            lat, lon = truth.to_latlon(np.array(en))
            assert truth.latlon_at(*en) == pytest.approx((lat[0], lon[0]), abs=1e-12)
            ne = frame.to_ne_m(lat * 1e7, lon * 1e7)[0]
            np.testing.assert_allclose(frame.ne_at(lat[0], lon[0]), ne, atol=1e-7)
