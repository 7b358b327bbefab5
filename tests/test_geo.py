"""agent.core.geo against independent geodesy: Vincenty's inverse formula and textbook radii."""

import math

import numpy as np
import pytest

from agent.core.geo import (
    ArduPilotNed,
    LocalFrame,
    Px4Ned,
    TangentNed,
    autopilot_ned,
    infer_autopilot_origin,
    wrap_lon_deg,
)

WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563


def vincenty_m(lat1, lon1, lat2, lon2):
    """Geodesic distance on WGS84 (Vincenty 1975, inverse), written out independently."""
    a, f = WGS84_A, WGS84_F
    b = a * (1 - f)
    u1 = math.atan((1 - f) * math.tan(math.radians(lat1)))
    u2 = math.atan((1 - f) * math.tan(math.radians(lat2)))
    big_l = math.radians(((lon2 - lon1 + 180.0) % 360.0) - 180.0)
    lam = big_l
    su1, cu1, su2, cu2 = math.sin(u1), math.cos(u1), math.sin(u2), math.cos(u2)
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        ss = math.hypot(cu2 * sl, cu1 * su2 - su1 * cu2 * cl)
        if ss == 0.0:
            return 0.0
        cs = su1 * su2 + cu1 * cu2 * cl
        sigma = math.atan2(ss, cs)
        sa = cu1 * cu2 * sl / ss
        c2a = 1 - sa * sa
        c2sm = cs - 2 * su1 * su2 / c2a if c2a != 0 else 0.0
        c = f / 16 * c2a * (4 + f * (4 - 3 * c2a))
        lam_prev = lam
        lam = big_l + (1 - c) * f * sa * (sigma + c * ss * (c2sm + c * cs * (-1 + 2 * c2sm * c2sm)))
        if abs(lam - lam_prev) < 1e-13:
            break
    u_sq = c2a * (a * a - b * b) / (b * b)
    big_a = 1 + u_sq / 16384 * (4096 + u_sq * (-768 + u_sq * (320 - 175 * u_sq)))
    big_b = u_sq / 1024 * (256 + u_sq * (-128 + u_sq * (74 - 47 * u_sq)))
    ds = big_b * ss * (c2sm + big_b / 4 * (cs * (-1 + 2 * c2sm * c2sm)
                                          - big_b / 6 * c2sm * (-3 + 4 * ss * ss) * (-3 + 4 * c2sm * c2sm)))
    return b * big_a * (sigma - ds)


def test_vincenty_reference_itself():
    # One degree of longitude on the equator is a * pi / 180 exactly on the ellipsoid.
    assert vincenty_m(0.0, 0.0, 0.0, 1.0) == pytest.approx(WGS84_A * math.pi / 180, rel=1e-12)
    # Published value: Flinders Peak -> Buninyong (Vincenty 1975 / Geoscience Australia): 54972.271 m.
    d = vincenty_m(-(37 + 57 / 60 + 3.72030 / 3600), 144 + 25 / 60 + 29.52440 / 3600,
                   -(37 + 39 / 60 + 10.15610 / 3600), 143 + 55 / 60 + 35.38390 / 3600)
    assert d == pytest.approx(54972.271, abs=1e-3)


ORIGINS = [(0.0, 10.0), (45.0, -63.5), (70.0, 20.0), (-70.0, 170.0), (-33.9, 151.2)]
BEARINGS = np.radians(np.arange(0.0, 360.0, 10.0))


@pytest.mark.parametrize("lat0,lon0", ORIGINS)
def test_round_trip_below_1cm_at_100km(lat0, lon0):
    frame = LocalFrame(lat0, lon0)
    en = 100e3 * np.column_stack([np.sin(BEARINGS), np.cos(BEARINGS)])
    lat, lon = frame.to_latlon(en)
    back = frame.to_en_m(lat, lon)
    assert np.max(np.hypot(*(back - en).T)) < 0.01
    # and the other way round, starting from lat/lon
    lat2, lon2 = frame.to_latlon(frame.to_en_m(lat, lon))
    assert np.max(np.abs(lat2 - lat)) < 1e-9 and np.max(np.abs(wrap_lon_deg(lon2 - lon))) < 1e-9


@pytest.mark.parametrize("lat0,lon0", ORIGINS)
def test_distances_match_vincenty_at_50km(lat0, lon0):
    frame = LocalFrame(lat0, lon0)
    en = 50e3 * np.column_stack([np.sin(BEARINGS), np.cos(BEARINGS)])
    lat, lon = frame.to_latlon(en)
    for la, lo in zip(lat, lon):
        assert vincenty_m(lat0, lon0, la, lo) == pytest.approx(50e3, rel=2e-3)
    # between two points that are not the origin (opposite corners of a 50 km box)
    corners = np.array([[-25e3, -25e3], [25e3, 25e3], [-25e3, 25e3], [25e3, -25e3]])
    la, lo = frame.to_latlon(corners)
    for i, j in [(0, 1), (2, 3), (0, 2)]:
        plane = float(np.hypot(*(corners[i] - corners[j])))
        assert vincenty_m(la[i], lo[i], la[j], lo[j]) == pytest.approx(plane, rel=2e-3)


def test_first_order_is_m_and_n_radii():
    """Small offsets scale by the textbook meridional and prime-vertical radii."""
    e2 = WGS84_F * (2 - WGS84_F)
    for lat0 in (0.0, 45.0, 70.0):
        s = math.sin(math.radians(lat0))
        m = WGS84_A * (1 - e2) / (1 - e2 * s * s) ** 1.5
        n = WGS84_A / math.sqrt(1 - e2 * s * s)
        frame = LocalFrame(lat0, 5.0)
        d = 1e-5  # degrees, about a metre
        north = frame.to_en_m(lat0 + d, 5.0)[0]
        east = frame.to_en_m(lat0, 5.0 + d)[0]
        assert north[1] == pytest.approx(m * math.radians(d), rel=1e-6)
        assert abs(north[0]) < 1e-6
        assert east[0] == pytest.approx(n * math.cos(math.radians(lat0)) * math.radians(d), rel=1e-6)
        assert frame.meridional_radius_m == pytest.approx(m, rel=1e-12)
        assert frame.prime_vertical_radius_m == pytest.approx(n, rel=1e-12)


@pytest.mark.parametrize("lat0", [0.0, 45.0, -60.0])
def test_enu_axes_point_the_right_way(lat0):
    frame = LocalFrame(lat0, 30.0)
    north = frame.to_en_m(lat0 + 0.01, 30.0)[0]
    south = frame.to_en_m(lat0 - 0.01, 30.0)[0]
    east = frame.to_en_m(lat0, 30.01)[0]
    west = frame.to_en_m(lat0, 29.99)[0]
    assert north[1] > 1000 and abs(north[0]) < 1e-6
    assert south[1] < -1000
    assert east[0] > 500 and abs(east[1]) < 1.0   # the parallel curves away from the plane
    assert west[0] < -500
    lat, lon = frame.to_latlon([[1000.0, 0.0], [0.0, 1000.0]])
    assert lon[0] > 30.0 and lat[0] == pytest.approx(lat0, abs=1e-4)
    assert lat[1] > lat0 and lon[1] == pytest.approx(30.0, abs=1e-9)


def test_antimeridian_wrap():
    frame = LocalFrame(10.0, 179.95)
    across = frame.to_en_m(10.0, -179.95)[0]
    expected = vincenty_m(10.0, 179.95, 10.0, -179.95)
    assert across[0] > 0 and math.hypot(*across) == pytest.approx(expected, rel=1e-6)
    same = frame.to_en_m(10.0, 180.05)[0]        # the same meridian spelled past +180
    assert np.allclose(same, across, atol=1e-6)
    lat, lon = frame.to_latlon([[20e3, 0.0], [-20e3, 0.0]])
    assert -180.0 <= lon[0] < -179.0 and 179.0 < lon[1] <= 180.0
    assert np.allclose(frame.to_en_m(lat, lon), [[20e3, 0.0], [-20e3, 0.0]], atol=1e-6)
    assert wrap_lon_deg(180.0) == -180.0 and wrap_lon_deg(-190.0) == 170.0


def test_scalar_and_array_shapes():
    frame = LocalFrame(45.0, 7.0)
    assert frame.to_en_m(45.0, 7.0).shape == (1, 2)
    assert np.allclose(frame.to_en_m(45.0, 7.0), 0.0, atol=1e-9)
    assert frame.to_en_m(np.full(5, 45.1), np.full(5, 7.1)).shape == (5, 2)
    lat, lon = frame.to_latlon([0.0, 0.0])
    assert lat.shape == (1,) and lat[0] == pytest.approx(45.0, abs=1e-12)
    with pytest.raises(ValueError):
        frame.to_en_m([45.0, 45.1], [7.0])
    with pytest.raises(ValueError):
        frame.to_latlon([[2e7, 0.0]])
    with pytest.raises(ValueError):
        LocalFrame(float("nan"), 0.0)


# ---------------------------------------------------------------- autopilot conventions
def test_ardupilot_ne_worked_by_hand():
    """Location::get_distance_NE from (-32.0, 115.0) to (-31.991, 115.01), by hand:
    north = 90000 * 0.011131884502145034 = 1001.8696051930531 m; the int32 mean latitude is
    (-319910000 - 320000000) / 2 = -319955000, so east = 100000 * 0.011131884502145034 *
    cos(31.9955 deg) = 944.0836735940474 m."""
    ned = ArduPilotNed(-320_000_000, 1_150_000_000)
    north, east = ned.to_ne_m(-31.991, 115.01)
    assert north[0] == pytest.approx(1001.8696051930531, abs=1e-6)
    assert east[0] == pytest.approx(944.0836735940474, abs=1e-6)
    lat, lon = ned.to_latlon(north, east)
    assert lat[0] == pytest.approx(-31.991, abs=1e-12) and lon[0] == pytest.approx(115.01, abs=1e-12)
    assert 6378100.0 * math.pi / 180.0 / 1e7 == pytest.approx(0.011131884502145034, rel=1e-15)


def test_ardupilot_differs_from_the_tangent_plane_as_expected():
    """30 km east of the origin on its parallel at 32 S: ArduPilot says due east; the tangent
    plane puts the point x^2 tan(lat) / 2N poleward (~44 m); north scales differ by ~0.4 %."""
    lat0, lon0 = -32.0, 151.0
    ned = ArduPilotNed(round(lat0 * 1e7), round(lon0 * 1e7))
    lat, lon = ned.to_latlon([0.0], [30_000.0])
    assert lat[0] == pytest.approx(lat0, abs=1e-12)
    en = LocalFrame(lat0, lon0).to_en_m(lat, lon)[0]
    n_radius = 6378137.0 / math.sqrt(1 - WGS84_F * (2 - WGS84_F) * math.sin(math.radians(lat0)) ** 2)
    assert en[1] == pytest.approx(-30_000.0**2 * math.tan(math.radians(32.0)) / (2 * n_radius), rel=0.01)
    assert 40.0 < -en[1] < 48.0
    north, _ = ned.to_ne_m(LocalFrame(lat0, lon0).to_latlon([[0.0, 10_000.0]])[0], lon0)
    assert north[0] / 10_000.0 - 1.0 == pytest.approx(0.0041, abs=0.0005)


@pytest.mark.parametrize("lat0_e7,lon0_e7", [(-320_000_000, 1_150_000_000), (431_234_567, -1_799_990_000),
                                             (-700_000_001, 100)])
def test_ardupilot_origin_is_recovered_exactly(lat0_e7, lon0_e7):
    """GLOBAL_POSITION_INT = the origin offset by the float32 NED position (Location::offset,
    truncating): inverting it gives the origin back to one 1e-7 deg."""
    rng = np.random.default_rng(lat0_e7 % 97)
    for north, east in rng.uniform(-60_000.0, 60_000.0, size=(20, 2)).astype(np.float32):
        dlat = math.trunc(float(north) / 0.011131884502145034)
        scale = max(math.cos(math.radians((lat0_e7 + math.trunc(dlat / 2)) * 1e-7)), 0.01)
        lon = lon0_e7 + math.trunc(float(east) / 0.011131884502145034 / scale)
        lon = (lon + 1_800_000_000) % 3_600_000_000 - 1_800_000_000
        got = infer_autopilot_origin("ardupilot", lat0_e7 + dlat, lon, float(north), float(east))
        assert abs(got.lat0_e7 - lat0_e7) <= 1
        assert abs((got.lon0_e7 - lon0_e7 + 1_800_000_000) % 3_600_000_000 - 1_800_000_000) <= 1


def test_px4_is_azimuthal_equidistant_on_its_sphere():
    """A point at great-circle distance d and azimuth a from the origin on a 6371000 m sphere
    (spherical direct formula) projects to (d cos a, d sin a), and back."""
    r = 6371000.0
    lat0, lon0 = 47.4, 8.5
    ned = Px4Ned(lat0, lon0)
    for d, az in [(1_000.0, 0.3), (30_000.0, 2.0), (150_000.0, -2.5)]:
        p1, delta = math.radians(lat0), d / r
        p2 = math.asin(math.sin(p1) * math.cos(delta) + math.cos(p1) * math.sin(delta) * math.cos(az))
        l2 = math.radians(lon0) + math.atan2(math.sin(az) * math.sin(delta) * math.cos(p1),
                                             math.cos(delta) - math.sin(p1) * math.sin(p2))
        north, east = ned.to_ne_m(math.degrees(p2), math.degrees(l2))
        assert north[0] == pytest.approx(d * math.cos(az), abs=1e-4)
        assert east[0] == pytest.approx(d * math.sin(az), abs=1e-4)
        lat, lon = ned.to_latlon(north, east)
        assert lat[0] == pytest.approx(math.degrees(p2), abs=1e-11)
        assert lon[0] == pytest.approx(math.degrees(l2), abs=1e-11)


@pytest.mark.parametrize("convention", ["px4", "tangent"])
def test_iterated_origin_inference(convention):
    origin = autopilot_ned(convention, -338_000_000, 1_513_000_000)
    lat, lon = origin.to_latlon([42_000.0], [-25_000.0])
    got = infer_autopilot_origin(convention, round(lat[0] * 1e7), round(lon[0] * 1e7), 42_000.0, -25_000.0)
    assert type(got) is {"px4": Px4Ned, "tangent": TangentNed}[convention]
    # the position came as degE7: the origin is right to that rounding (0.5e-7 deg)
    assert got.lat0_deg == pytest.approx(-33.8, abs=1e-7) and got.lon0_deg == pytest.approx(151.3, abs=1e-7)


def test_unknown_convention_is_named():
    with pytest.raises(ValueError, match="'utm'"):
        autopilot_ned("utm", 0, 0)
