"""Map layers (agent.recording.channels): arrows with heads, uncertainty ellipses, speed colours,
separate intended and compensated waypoint layers, checked against geometry worked out by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.core.geo import LocalFrame
from agent.recording import channels
from agent.recording.readers import iter_mcap_json

FRAME = LocalFrame(-33.8, 151.2)


def rotated_cov(a: float, b: float, theta: float) -> np.ndarray:
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    return r @ np.diag([a * a, b * b]) @ r.T


def test_ellipse_vertices_lie_on_the_sigma_contour():
    cov = rotated_cov(300.0, 80.0, 0.7)
    c = np.array([1000.0, -500.0])
    ring = channels.ellipse_en_m(c, cov, sigma=2.0, n=40)
    assert ring.shape == (41, 2) and np.array_equal(ring[0], ring[-1])
    d = ring - c
    mahal2 = np.einsum("ki,ki->k", d, np.linalg.solve(cov, d.T).T)
    assert mahal2 == pytest.approx(np.full(41, 4.0), rel=1e-9)
    assert np.max(np.hypot(*d.T)) == pytest.approx(2.0 * 300.0, rel=1e-2)   # the long axis
    batch = channels.ellipse_en_m(np.stack([c, c]), np.stack([cov, cov]), sigma=2.0, n=40)
    assert np.allclose(batch[1], ring)


def test_arrow_head_geometry():
    tail, vec = np.array([10.0, 20.0]), np.array([30.0, 40.0])   # length 50
    shaft, head = channels.arrow_en_m(tail, vec)
    tip = tail + vec
    assert np.allclose(shaft, [tail, tip]) and np.allclose(head[1], tip)
    for barb in (head[0], head[2]):
        back = barb - tip
        assert np.hypot(*back) == pytest.approx(channels.ARROW_HEAD_FRACTION * 50.0)
        cos = np.dot(back, -vec) / (np.hypot(*back) * 50.0)
        assert math.degrees(math.acos(cos)) == pytest.approx(channels.ARROW_HEAD_HALF_ANGLE_DEG)
    cross = lambda u, v: u[0] * v[1] - u[1] * v[0]  # noqa: E731
    assert cross(head[0] - tip, -vec) * cross(head[2] - tip, -vec) < 0   # one barb each side
    _, still = channels.arrow_en_m(tail, np.zeros(2))
    assert np.allclose(still, tail)


def test_field_layer():
    grid = channels.field_grid_en_m(np.array([[0.0, 0.0], [20e3, 10e3]]), n=5)
    mean = np.column_stack([np.linspace(0.0, 0.4, len(grid)), np.full(len(grid), -0.1)])
    cov = np.stack([rotated_cov(0.02, 0.01, k) for k in range(len(grid))])
    fc = channels.field_geojson(FRAME, grid, mean, cov)
    arrows = [f for f in fc["features"] if f["properties"]["kind"] == "current"]
    ellipses = [f for f in fc["features"] if f["properties"]["kind"] == "uncertainty"]
    assert len(arrows) == len(ellipses) == len(grid)
    assert fc["features"][: len(grid)] == ellipses   # drawn first, under the arrows
    scale = arrows[0]["properties"]["arrow_scale_s"]
    spacing = min(np.ptp(grid, axis=0)) / 4
    speeds = np.hypot(mean[:, 0], mean[:, 1])
    assert speeds.max() * scale == pytest.approx(channels.ARROW_CELL_FRACTION * spacing)
    for f, p, w, s in zip(arrows, grid, mean, speeds):
        shaft_ll, head_ll = f["geometry"]["coordinates"]
        lon, lat = np.array(shaft_ll).T
        shaft = FRAME.to_en_m(lat, lon)
        assert np.allclose(shaft[0], p, atol=0.05) and np.allclose(shaft[1], p + w * scale, atol=0.05)
        assert len(head_ll) == 3 and head_ll[1] == shaft_ll[1]
        assert f["properties"]["speed_mps"] == pytest.approx(s)
    ramp = [channels.SPEED_COLORS.index(f["properties"]["style"]["color"]) for f in arrows]
    order = np.argsort(speeds)
    assert list(np.array(ramp)[order]) == sorted(ramp)          # faster never gets an earlier colour
    assert ramp[int(order[-1])] == len(channels.SPEED_COLORS) - 1
    assert ramp[int(order[0])] == round(speeds.min() / speeds.max() * (len(channels.SPEED_COLORS) - 1))
    ring_ll = np.array(ellipses[3]["geometry"]["coordinates"][0])
    ring = FRAME.to_en_m(ring_ll[:, 1], ring_ll[:, 0])
    d = ring - (grid[3] + mean[3] * scale)
    mahal2 = np.einsum("ki,ki->k", d, np.linalg.solve(cov[3] * scale**2, d.T).T)
    assert mahal2 == pytest.approx(np.ones(len(ring)), rel=1e-3)   # 1 sigma, to the 1 cm rounding
    json.dumps(fc, allow_nan=False)


def test_speed_color_ramp():
    assert channels.speed_color(0.0, 1.0) == channels.SPEED_COLORS[0]
    assert channels.speed_color(1.0, 1.0) == channels.SPEED_COLORS[-1]
    assert channels.speed_color(5.0, 1.0) == channels.SPEED_COLORS[-1]
    assert channels.speed_color(0.3, 0.0) == channels.SPEED_COLORS[0]


def test_waypoint_layers_are_apart_and_styled_apart():
    intended = [(-33.80, 151.20), (-33.81, 151.21), (-33.82, 151.20)]
    aims = [(-33.801, 151.199), (-33.812, 151.208)]
    i = channels.intended_waypoints_geojson(intended)
    c = channels.compensated_waypoints_geojson(intended, aims)
    assert {f["properties"]["kind"] for f in i["features"]} == {"intended"}
    assert {f["properties"]["kind"] for f in c["features"]} == {"compensated"}
    points_i = [f for f in i["features"] if f["geometry"]["type"] == "Point"]
    points_c = [f for f in c["features"] if f["geometry"]["type"] == "Point"]
    assert [f["geometry"]["coordinates"] for f in points_i] == [[lon, lat] for lat, lon in intended]
    assert [f["geometry"]["coordinates"] for f in points_c] == [[lon, lat] for lat, lon in aims]
    assert points_i[0]["properties"]["style"] != points_c[0]["properties"]["style"]
    offsets = [f["geometry"]["coordinates"] for f in c["features"] if f["geometry"]["type"] == "LineString"]
    assert offsets == [[[lon, lat], [alon, alat]] for (lat, lon), (alat, alon) in zip(intended, aims)]
    both = channels.waypoints_geojson(intended, aims)
    assert both["features"] == i["features"] + c["features"]


def test_tracks_in_a_real_recording(sim_recording):
    cycles = {rec["index"]: rec for _, rec in iter_mcap_json(sim_recording["mcap"], channels.TOPIC_CYCLE)}
    tracks = [json.loads(rec["geojson"]) for _, rec in iter_mcap_json(sim_recording["mcap"], channels.TOPIC_TRACKS)]
    assert len(tracks) == len(cycles) > 0
    for fc in tracks:
        by_kind = {f["properties"]["kind"]: f for f in fc["features"]}
        assert set(by_kind) == {"dead-reckoned", "corrected", "drift", "start fix", "surfacing fix"}
        rec = cycles[by_kind["drift"]["properties"]["cycle"]]
        (lon0, lat0), (lon1, lat1) = by_kind["drift"]["geometry"]["coordinates"]
        assert (lat0, lon0) == pytest.approx((rec["dr_lat"], rec["dr_lon"]), abs=1e-6)
        assert (lat1, lon1) == pytest.approx((rec["gps_lat"], rec["gps_lon"]), abs=1e-6)
        assert by_kind["dead-reckoned"]["properties"]["style"]["dashArray"]
