"""`python -m agent fuse`: several vehicles' missions into one field, read as a user gives them."""

import json

import numpy as np
import pytest

from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from tests.support.cli import error_lines, run_cli
from sim.gliderlogs import simulate_mission, write_seaglider_mission

ORIGIN = (47.6, -125.2)
TRUTH = LocalFrame(*ORIGIN)   # the true current is defined in this frame


def current_en_mps(en_m, time_s):
    """A sheared flow with a slow oscillation, the same water whichever frame a mission keeps."""
    en = np.atleast_2d(en_m)
    s = np.sin(2 * np.pi * time_s / (30 * 3600.0))
    return np.column_stack([0.10 + 3e-6 * en[:, 1] + 0.04 * s, -0.05 + 2e-6 * en[:, 0]])


def in_frame(frame: LocalFrame):
    """The true current for a mission keeping positions in `frame`."""
    def current(en_m, time_s):
        lat, lon = frame.to_latlon(np.atleast_2d(en_m))
        return current_en_mps(TRUTH.to_en_m(lat, lon), time_s)
    return current


@pytest.fixture(scope="module")
def two_gliders(tmp_path_factory):
    """Two Seagliders 12 km apart in the same water at the same time, each with its own origin."""
    root = tmp_path_factory.mktemp("fleet")
    folders = []
    for k, (lat0, lon0) in enumerate([ORIGIN, (ORIGIN[0] + 0.1, ORIGIN[1] + 0.08)]):
        frame = LocalFrame(lat0, lon0)
        mission = simulate_mission(n_dives=7, seed=k, lat0=lat0, lon0=lon0, current=in_frame(frame))
        write_seaglider_mission(root / f"sg{k}", mission, vehicle=540 + k)
        folders.append(root / f"sg{k}")
    return folders


def test_a_fleet_dive_keeps_its_track_through_lat_lon_and_unix_time():
    a, b = LocalFrame(47.6, -125.2), LocalFrame(47.9, -124.8)
    cycle = Cycle(np.array([0.0, 600.0, 7200.0]), np.array([[0.0, 0.0], [300.0, 50.0], [2000.0, -800.0]]),
                  np.array([2100.0, -700.0]), 4.0, 6.0)
    dive = FleetDive.from_cycle(cycle, a, 1.7e9, "sg1")
    again = FleetDive.from_dict(json.loads(json.dumps(dive.to_dict()))).to_cycle(b, 1.7e9 - 30.0)
    assert again.vehicle == "sg1" and again.start_std_m == 4.0 and again.fix_std_m == 6.0
    np.testing.assert_allclose(again.time_s, cycle.time_s + 30.0)
    # the same points on the Earth: back in frame a they are where they were (to the frames' round trip)
    lat, lon = b.to_latlon(again.dr_en_m)
    np.testing.assert_allclose(a.to_en_m(lat, lon), cycle.dr_en_m, atol=1e-6)
    # the drift is as long in either frame: to the tangent planes' scale error 45 km out, (d / R)^2 / 2
    assert np.hypot(*again.drift_en_m) == pytest.approx(np.hypot(*cycle.drift_en_m), rel=5e-5)
    with pytest.raises(ValueError, match="missing or malformed"):
        FleetDive.from_dict({"vehicle": "x"})


def test_fuse_two_gliders_into_one_field_with_a_summary_and_a_field_export(two_gliders, tmp_path):
    summary, field = tmp_path / "fused.json", tmp_path / "field.json"
    grid = f"{ORIGIN[0]},{ORIGIN[0] + 0.1},{ORIGIN[1]},{ORIGIN[1] + 0.1},3,3"
    proc = run_cli("fuse", *two_gliders, "--json", summary, "--grid", grid, "--field-json", field, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(summary.read_text())
    assert set(doc["vehicles"]) == {"SG540", "SG541"} and doc["dives"] == 14
    for v in doc["vehicles"].values():
        assert v["scored_dives"] == 6
        assert all(v["rms_m"][k] > 0 for k in ("fused", "alone", "persistence"))
        assert 0.7 < v["errors"]["speed_scale"] < 1.3
    assert "SG540" in proc.stdout and "fused/alone" in proc.stdout
    out = json.loads(field.read_text())
    assert len(out["points"]) == 9 and out["time_utc"].endswith("Z")
    lat = np.array([p["lat"] for p in out["points"]])
    lon = np.array([p["lon"] for p in out["points"]])
    truth = current_en_mps(TRUTH.to_en_m(lat, lon), out["time_s"])
    got = np.array([[p["east_mps"], p["north_mps"]] for p in out["points"]])
    assert np.sqrt(np.mean(np.sum((got - truth) ** 2, axis=1))) < 0.04, (got, truth)


def test_one_mission_fused_alone_is_its_replay(two_gliders, tmp_path):
    summary = tmp_path / "one.json"
    proc = run_cli("fuse", two_gliders[0], "--json", summary, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    v = json.loads(summary.read_text())["vehicles"]["SG540"]
    assert v["fused_over_alone"] == pytest.approx(1.0, abs=1e-6)


def test_bad_missions_are_one_line_and_exit_2(tmp_path):
    junk = tmp_path / "notes.txt"
    junk.write_text("not a recording\n")
    proc = run_cli("fuse", junk, tmp_path / "missing")
    assert proc.returncode == 2 and len(error_lines(proc)) == 1 and "missing" in proc.stderr
    proc = run_cli("fuse", junk)
    assert proc.returncode == 2 and len(error_lines(proc)) == 1 and "notes.txt" in proc.stderr
    proc = run_cli("fuse", junk, "--time", "+1h")
    assert proc.returncode == 2 and "--grid or --points" in proc.stderr
