"""Mission items and files: hand-written files, round trips, the wire form, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pymavlink import mavwp
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.shell.files import load_mission, save_mission
from agent.core.plans import (
    MissionItem, build_mission, format_plan, format_wpl, home_item, item_from_msg, item_to_msg,
    parse_mission, parse_plan, parse_wpl, waypoints,
)

# The example of https://mavlink.io/en/file_formats/ (tab separated).
DOCS_WPL = (
    "QGC WPL 110\n"
    "0\t1\t0\t16\t0.149999999999999994\t0\t0\t0\t8.54800000000000004\t47.3759999999999977\t550\t1\n"
    "1\t0\t0\t16\t0.149999999999999994\t0\t0\t0\t8.54800000000000004\t47.3759999999999977\t550\t1\n"
    "2\t0\t0\t16\t0.149999999999999994\t0\t0\t0\t8.54800000000000004\t47.3759999999999977\t550\t1\n"
)

# A dive plan as Mission Planner would write it (spaces, a comment, a DO_CHANGE_SPEED).
DIVE_WPL = """QGC WPL 110
# home
0 1 0 16 0 0 0 0 -35.363262 149.165237 584.09 1
1 0 3 16 5 0 0 0 -35.361354 149.163117 -10 1

2 0 3 178 1 0.8 -1 0 0 0 0 1
3 0 3 16 0 2 0 0 -35.36482 149.1645 -20.5 0
"""

# The mission example of the QGroundControl dev guide, "Plan File Format".
QGC_DOCS_PLAN = """{
  "fileType": "Plan",
  "geoFence": {"circles": [], "polygons": [], "version": 2},
  "groundStation": "QGroundControl",
  "mission": {
    "cruiseSpeed": 15,
    "firmwareType": 12,
    "globalPlanAltitudeMode": 1,
    "hoverSpeed": 5,
    "items": [
      {
        "AMSLAltAboveTerrain": null,
        "Altitude": 50,
        "AltitudeMode": 0,
        "autoContinue": true,
        "command": 22,
        "doJumpId": 1,
        "frame": 3,
        "params": [15, 0, 0, null, 47.3985099, 8.5451002, 50],
        "type": "SimpleItem"
      }
    ],
    "plannedHomePosition": [47.3977419, 8.545594, 487.989],
    "vehicleType": 2,
    "version": 2
  },
  "rallyPoints": {"points": [], "version": 2},
  "version": 1
}
"""


def _same(a: MissionItem, b: MissionItem) -> bool:
    """Field-wise equality with NaN == NaN."""
    for x, y in zip(a.__dict__.values(), b.__dict__.values()):
        if isinstance(x, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def _random_mission(rng: np.random.Generator, n: int) -> list[MissionItem]:
    items = [home_item(rng.uniform(-89, 89), rng.uniform(-179, 179), rng.uniform(-50, 50))]
    for k in range(1, n):
        p = rng.normal(size=4) * 10.0 ** rng.integers(-3, 4, size=4)
        if k % 3 == 0:
            p[3] = math.nan
        items.append(MissionItem(k, int(rng.choice([0, 3, 6, 10])), int(rng.choice([16, 19, 178])),
                                 0, int(rng.integers(0, 2)), *map(float, p),
                                 rng.uniform(-89, 89), rng.uniform(-179, 179), rng.uniform(-500, 10)))
    return items


# --------------------------------------------------------------------------- WPL


def test_docs_wpl_parses_to_the_documented_values():
    items = parse_wpl(DOCS_WPL)
    assert [it.seq for it in items] == [0, 1, 2]
    assert [it.current for it in items] == [1, 0, 0]
    for it in items:
        assert (it.frame, it.command, it.autocontinue) == (0, 16, 1)
        assert it.param1 == 0.15 and (it.param2, it.param3, it.param4) == (0, 0, 0)
        assert (it.lat_deg, it.lon_deg, it.alt_m) == (8.548, 47.376, 550.0)


def test_dive_wpl_home_waypoints_and_commands():
    items = parse_wpl(DIVE_WPL)
    assert len(items) == 4
    home = items[0]
    assert (home.lat_deg, home.lon_deg, home.alt_m, home.frame) == (-35.363262, 149.165237, 584.09, 0)
    speed = items[2]
    assert (speed.command, speed.param1, speed.param2, speed.param3) == (178, 1.0, 0.8, -1.0)
    last = items[3]
    assert (last.frame, last.param2, last.alt_m, last.autocontinue) == (3, 2.0, -20.5, 0)
    assert [w.seq for w in waypoints(items)] == [1, 3]


def test_wpl_round_trip_is_exact():
    items = _random_mission(np.random.default_rng(1), 12)
    back = parse_wpl(format_wpl(items))
    assert len(back) == len(items) and all(_same(a, b) for a, b in zip(items, back))


def test_pymavlink_reads_our_wpl_and_we_read_its():
    """pymavlink's own loader is an independent WPL parser/writer."""
    items = parse_wpl(DIVE_WPL)
    loader = mavwp.MAVWPLoader()
    import tempfile, os
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "m.txt")
        with open(path, "w") as f:
            f.write(format_wpl(items))
        assert loader.load(path) == len(items)
        for it in items:
            w = loader.wp(it.seq)
            assert (w.seq, w.current, w.frame, w.command, w.autocontinue) == (
                it.seq, it.current, it.frame, it.command, it.autocontinue)
            np.testing.assert_array_equal(
                [w.param1, w.param2, w.param3, w.param4, w.x, w.y, w.z], it.params)
        path2 = os.path.join(d, "m2.txt")
        loader.save(path2)          # writes %f (6 decimals)
        with open(path2) as f:
            again = parse_wpl(f.read())
    for a, b in zip(items, again):
        np.testing.assert_allclose(b.params, a.params, atol=5e-7, rtol=0)


@pytest.mark.parametrize("text, where", [
    ("QGC WPL 120\n0 1 0 16 0 0 0 0 1 2 3 1\n", "line 1"),
    ("", "line 1"),
    ("QGC WPL 110\n0 1 0 16 0 0 0 0 1 2 3 1\n1 0 3 16 0 0 0 0 1 2 3\n", "line 3: expected 12 fields, got 11"),
    ("QGC WPL 110\n0 1 0 16 0 0 0 0 1 2 3 1\n1 0 3 16 abc 0 0 0 1 2 3 1\n", "line 3 field 5 (param1)"),
    ("QGC WPL 110\n0 1 0 16 0 0 0 0 1 2 3 1\n1 0 3.5 16 0 0 0 0 1 2 3 1\n", "line 3 field 3 (frame)"),
    ("QGC WPL 110\n0 1 0 16 0 0 0 0 1 2 3 1\n2 0 3 16 0 0 0 0 1 2 3 1\n", "line 3 field 1 (index): 2, expected 1"),
])
def test_bad_wpl_names_line_and_field(text, where):
    with pytest.raises(ValueError, match=r"WPL " + where.replace("(", r"\(").replace(")", r"\)")):
        parse_wpl(text)


# --------------------------------------------------------------------------- .plan


def test_qgc_docs_plan_parses_to_the_documented_values():
    items = parse_plan(QGC_DOCS_PLAN)
    assert len(items) == 2
    home, takeoff = items
    assert (home.seq, home.command, home.frame) == (0, 16, 0)
    assert (home.lat_deg, home.lon_deg, home.alt_m) == (47.3977419, 8.545594, 487.989)
    assert (takeoff.seq, takeoff.command, takeoff.frame, takeoff.autocontinue) == (1, 22, 3, 1)
    assert (takeoff.param1, takeoff.param2, takeoff.param3) == (15.0, 0.0, 0.0)
    assert math.isnan(takeoff.param4)   # JSON null is QGC's NaN
    assert (takeoff.lat_deg, takeoff.lon_deg, takeoff.alt_m) == (47.3985099, 8.5451002, 50.0)


def test_plan_round_trip_and_qgc_shape():
    items = _random_mission(np.random.default_rng(2), 9)
    text = format_plan(items)
    back = parse_plan(text)
    assert len(back) == len(items) and all(_same(a, b) for a, b in zip(items, back))
    doc = json.loads(text)
    assert doc["fileType"] == "Plan" and doc["mission"]["version"] == 2
    first = doc["mission"]["items"][0]
    assert first["type"] == "SimpleItem" and first["doJumpId"] == 1 and len(first["params"]) == 7
    assert doc["mission"]["plannedHomePosition"] == [items[0].lat_deg, items[0].lon_deg, items[0].alt_m]
    assert doc["mission"]["items"][2]["params"][3] is None      # NaN written as null
    # explicit home: items are then the ones after home
    assert parse_plan(format_plan(items[1:], home=items[0]))[3] == back[3]


@pytest.mark.parametrize("mutate, where", [
    (lambda d: d.update(fileType="Mission"), "fileType"),
    (lambda d: d["mission"].pop("plannedHomePosition"), "mission.plannedHomePosition"),
    (lambda d: d["mission"]["items"][0].pop("params"), r"mission.items\[0\].params: missing"),
    (lambda d: d["mission"]["items"][0].update(params=[1, 2, 3]), r"mission.items\[0\].params"),
    (lambda d: d["mission"]["items"][0]["params"].__setitem__(4, "north"), r"mission.items\[0\].params\[4\]"),
    (lambda d: d["mission"]["items"].append({"type": "ComplexItem", "complexItemType": "survey"}),
     r"mission.items\[1\].type: 'survey'"),
    (lambda d: d["mission"]["items"][0].update(command="22"), r"mission.items\[0\].command"),
])
def test_bad_plan_names_field(mutate, where):
    doc = json.loads(QGC_DOCS_PLAN)
    mutate(doc)
    with pytest.raises(ValueError, match=where):
        parse_plan(json.dumps(doc))


def test_bad_plan_json_names_line():
    with pytest.raises(ValueError, match="line 3"):
        parse_plan('{\n "fileType": "Plan",\n "mission": {,}\n}')


# --------------------------------------------------------------------------- files


def test_load_mission_picks_format_by_content(tmp_path):
    (tmp_path / "a.txt").write_text(QGC_DOCS_PLAN)
    (tmp_path / "b.plan").write_text(DIVE_WPL)
    assert load_mission(tmp_path / "a.txt")[1].command == 22
    assert len(load_mission(tmp_path / "b.plan")) == 4
    (tmp_path / "c.waypoints").write_text("hello\n")
    with pytest.raises(ValueError, match="c.waypoints"):
        load_mission(tmp_path / "c.waypoints")
    with pytest.raises(ValueError):
        parse_mission("")


def test_save_mission_round_trips_both_formats(tmp_path):
    items = build_mission(home_item(10.5, -20.25, 3.0), [(10.51, -20.24, -5.0), (10.52, -20.26, -7.5)],
                          hold_s=30.0)
    for name in ("m.plan", "m.waypoints"):
        save_mission(tmp_path / name, items)
        back = load_mission(tmp_path / name)
        assert all(_same(a, b) for a, b in zip(items, back)) and len(back) == 3
    assert (tmp_path / "m.plan").read_text().lstrip().startswith("{")
    assert [(w.lat_deg, w.lon_deg, w.alt_m, w.param1) for w in waypoints(items)] == [
        (10.51, -20.24, -5.0, 30.0), (10.52, -20.26, -7.5, 30.0)]


# --------------------------------------------------------------------------- MAVLink form


def _wire(msg):
    """Serialise with a real MAVLink 2 encoder and parse it back."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(enc)))
    assert out is not None and len(out) == 1
    return out[0]


def test_item_int_encodes_degE7_and_survives_the_wire():
    it = MissionItem(4, 6, 16, 0, 1, 5.0, 0.5, 0.0, math.nan, -35.3632621, 149.1652374, -12.25, 0)
    msg = item_to_msg(it, 1, 2)
    assert (msg.x, msg.y) == (-353632621, 1491652374)      # degrees * 1e7
    assert (msg.target_system, msg.target_component, msg.seq, msg.frame) == (1, 2, 4, 6)
    back = item_from_msg(_wire(msg))
    assert back.lat_deg == pytest.approx(-35.3632621, abs=1e-12)
    assert back.lon_deg == pytest.approx(149.1652374, abs=1e-12)
    assert (back.param1, back.param2, back.alt_m) == (5.0, 0.5, -12.25) and math.isnan(back.param4)
    assert (back.seq, back.frame, back.command, back.autocontinue) == (4, 6, 16, 1)


def test_item_int_lat_lon_resolution_is_1e7_degree():
    for lat in np.random.default_rng(3).uniform(-90, 90, 50):
        it = MissionItem(1, 6, 16, 0, 1, 0, 0, 0, 0, float(lat), float(lat) * 1.9, 0.0)
        back = item_from_msg(_wire(item_to_msg(it, 1, 1)))
        assert abs(back.lat_deg - lat) <= 0.5e-7 + 1e-15
        assert abs(back.lon_deg - lat * 1.9) <= 0.5e-7 + 1e-15


def test_legacy_mission_item_is_float_degrees_and_non_location_commands_unscaled():
    legacy = mavlink.MAVLink_mission_item_message(1, 1, 2, 3, 16, 0, 1, 0, 0, 0, 0, -35.5, 149.25, -3.0, 0)
    it = item_from_msg(_wire(legacy))
    assert (it.lat_deg, it.lon_deg, it.alt_m, it.seq) == (-35.5, 149.25, -3.0, 2)
    cam = MissionItem(3, 2, mavlink.MAV_CMD_DO_DIGICAM_CONTROL, 0, 1, 0, 0, 0, 0, 1.0, 7.0, 0.0)
    msg = item_to_msg(cam, 1, 1)
    assert (msg.x, msg.y) == (1, 7)
    assert (item_from_msg(_wire(msg)).lat_deg, item_from_msg(_wire(msg)).lon_deg) == (1.0, 7.0)


def test_item_to_msg_rejects_what_int32_cannot_carry():
    with pytest.raises(ValueError, match="seq 1.*lon_deg"):
        item_to_msg(MissionItem(1, 6, 16, 0, 1, 0, 0, 0, 0, 10.0, 215.0, 0.0), 1, 1)
    with pytest.raises(ValueError, match="lat_deg"):
        item_to_msg(MissionItem(1, 6, 16, 0, 1, 0, 0, 0, 0, math.nan, 1.0, 0.0), 1, 1)
    # NaN position of a frame-less item goes out as 0
    msg = item_to_msg(MissionItem(2, 2, 178, 0, 1, 1, 2, -1, 0, math.nan, math.nan, 0.0), 1, 1)
    assert (msg.x, msg.y) == (0, 0)
    with pytest.raises(ValueError, match="MISSION_ITEM_INT or MISSION_ITEM"):
        item_from_msg(mavlink.MAVLink_mission_count_message(1, 1, 3))
