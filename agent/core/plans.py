"""Mission items and mission files: one record, its MAVLink form, and two file formats.

A mission is a list of `MissionItem` in sequence order where **item 0 is home** (the
ArduPilot convention: ArduPilot reports the vehicle's home as seq 0 on download and ignores
the home uploaded at seq 0). The file formats map onto that list as follows:

- QGC WPL 110 (plain text, https://mavlink.io/en/file_formats/): the line with index 0 is
  home and every line is one item, in order. Mission Planner and QGroundControl both write
  home there.
- QGroundControl `.plan` (JSON, QGC dev guide "Plan File Format"): `mission.plannedHomePosition`
  `[lat, lon, AMSL alt]` becomes item 0 (NAV_WAYPOINT, MAV_FRAME_GLOBAL); `mission.items[i]`
  (SimpleItem only) becomes item i + 1. QGC writes NaN parameters as JSON `null`.

Positions: `lat_deg`, `lon_deg`, `alt_m` are MAVLink param5/6/7 (x, y, z). On the wire
(MISSION_ITEM_INT) x and y are degrees * 1e7 for every command except the few whose x/y are
not a position (`NON_LOCATION_COMMANDS`, the same list as ArduPilot's AP_Mission conversion);
for those the fields hold the raw param5/param6 values. `alt_m` is in the item's frame
(relative-to-home frames: negative is below home, i.e. depth for a submarine).

Pure: reading and writing files is `agent.shell.files` (`load_mission`, `save_mission`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAV_CMD_NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
MAV_FRAME_GLOBAL = mavlink.MAV_FRAME_GLOBAL
MAV_FRAME_MISSION = mavlink.MAV_FRAME_MISSION
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

# Commands whose param5/param6 are not latitude/longitude, so they are sent unscaled
# (ArduPilot AP_Mission::convert_MISSION_ITEM_to_MISSION_ITEM_INT uses this list).
NON_LOCATION_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_DO_DIGICAM_CONTROL,
        mavlink.MAV_CMD_DO_DIGICAM_CONFIGURE,
        mavlink.MAV_CMD_NAV_ATTITUDE_TIME,
        mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    }
)

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
WPL_HEADER = "QGC WPL 110"
_WPL_FIELDS = (
    "index", "current", "frame", "command", "param1", "param2", "param3", "param4",
    "x/latitude", "y/longitude", "z/altitude", "autocontinue",
)


@dataclass(frozen=True)
class MissionItem:
    """One mission item (a MAV_CMD with its seven parameters), as stored on the vehicle."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    mission_type: int = 0

    @property
    def params(self) -> tuple[float, float, float, float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4,
                self.lat_deg, self.lon_deg, self.alt_m)


def home_item(lat_deg: float, lon_deg: float, alt_m: float, mission_type: int = 0) -> MissionItem:
    """Item 0 as ArduPilot reports it: a NAV_WAYPOINT at home, AMSL altitude."""
    return MissionItem(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                       float(lat_deg), float(lon_deg), float(alt_m), mission_type)


def waypoint_item(seq: int, lat_deg: float, lon_deg: float, alt_m: float, *,
                  hold_s: float = 0.0, frame: int = MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                  mission_type: int = 0) -> MissionItem:
    """A NAV_WAYPOINT (param1 = hold time, param4 = NaN yaw: keep the vehicle's choice)."""
    return MissionItem(seq, frame, MAV_CMD_NAV_WAYPOINT, 0, 1, float(hold_s), 0.0, 0.0,
                       math.nan, float(lat_deg), float(lon_deg), float(alt_m), mission_type)


def build_mission(home: MissionItem, points_lat_lon_alt, **waypoint_kwargs) -> list[MissionItem]:
    """Home plus one NAV_WAYPOINT per (lat_deg, lon_deg, alt_m) row, numbered from 1."""
    items = [replace(home, seq=0)]
    for k, (lat, lon, alt) in enumerate(points_lat_lon_alt, start=1):
        items.append(waypoint_item(k, lat, lon, alt, **waypoint_kwargs))
    return items


def waypoints(items: list[MissionItem]) -> list[MissionItem]:
    """The NAV_WAYPOINT items after home (item 0), in mission order."""
    return [it for it in items[1:] if it.command == MAV_CMD_NAV_WAYPOINT]


# --------------------------------------------------------------------------- MAVLink form


def _encode_xy(value: float, scaled: bool, field: str, item: MissionItem) -> int:
    if not math.isfinite(value):
        if item.frame == MAV_FRAME_MISSION:
            return 0
        raise ValueError(f"item seq {item.seq} (command {item.command}): {field} is {value}, "
                         "which MISSION_ITEM_INT cannot carry")
    v = round(value * 1e7) if scaled else round(value)
    if not _INT32_MIN <= v <= _INT32_MAX:
        raise ValueError(f"item seq {item.seq}: {field} = {value} does not fit MISSION_ITEM_INT")
    return int(v)


def item_to_msg(item: MissionItem, target_system: int, target_component: int
                ) -> mavlink.MAVLink_mission_item_int_message:
    """MISSION_ITEM_INT for `item` (x, y in degE7 unless the command carries no position)."""
    scaled = item.command not in NON_LOCATION_COMMANDS
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        _encode_xy(item.lat_deg, scaled, "lat_deg (x)", item),
        _encode_xy(item.lon_deg, scaled, "lon_deg (y)", item),
        item.alt_m, item.mission_type)


def item_from_msg(msg) -> MissionItem:
    """MissionItem from a MISSION_ITEM_INT (x, y degE7) or legacy MISSION_ITEM (float degrees)."""
    kind = msg.get_type()
    if kind == "MISSION_ITEM_INT":
        scale = 1.0 if msg.command in NON_LOCATION_COMMANDS else 1e-7
        x, y = msg.x * scale, msg.y * scale
    elif kind == "MISSION_ITEM":
        x, y = float(msg.x), float(msg.y)
    else:
        raise ValueError(f"item_from_msg: expected MISSION_ITEM_INT or MISSION_ITEM, got {kind}")
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                       int(msg.autocontinue), float(msg.param1), float(msg.param2),
                       float(msg.param3), float(msg.param4), float(x), float(y), float(msg.z),
                       int(getattr(msg, "mission_type", 0)))


# --------------------------------------------------------------------------- QGC WPL 110


def parse_wpl(text: str) -> list[MissionItem]:
    """Items of a QGC WPL 110 file (fields separated by tabs or any whitespace).

    Blank lines and lines starting with '#' are skipped. Indices must run 0, 1, 2, ...
    """
    lines = text.splitlines()
    first = next((k for k, ln in enumerate(lines) if ln.strip()), None)
    if first is None or lines[first].strip() != WPL_HEADER:
        got = "an empty file" if first is None else repr(lines[first].strip())
        raise ValueError(f"WPL line {1 if first is None else first + 1}: expected header "
                         f"{WPL_HEADER!r}, got {got}")
    items: list[MissionItem] = []
    for lineno, raw in enumerate(lines[first + 1:], start=first + 2):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        f = line.split()
        if len(f) != 12:
            raise ValueError(f"WPL line {lineno}: expected 12 fields, got {len(f)}")
        vals = []
        for k, (name, tok) in enumerate(zip(_WPL_FIELDS, f)):
            try:
                vals.append(float(tok) if 4 <= k <= 10 else int(tok))
            except ValueError:
                kind = "a number" if 4 <= k <= 10 else "an integer"
                raise ValueError(f"WPL line {lineno} field {k + 1} ({name}): {tok!r} is not "
                                 f"{kind}") from None
        index, current, frame, command = vals[:4]
        if index != len(items):
            raise ValueError(f"WPL line {lineno} field 1 (index): {index}, expected {len(items)}")
        items.append(MissionItem(index, frame, command, current, vals[11], *vals[4:11]))
    return items


def format_wpl(items: list[MissionItem]) -> str:
    """QGC WPL 110 text for `items` (item 0 = home); floats written to round-trip exactly."""
    out = [WPL_HEADER]
    for k, it in enumerate(items):
        nums = "\t".join(repr(float(v)) for v in it.params)
        out.append(f"{k}\t{it.current}\t{it.frame}\t{it.command}\t{nums}\t{it.autocontinue}")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- QGC .plan


def _plan_number(value, where: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"plan {where}: {value!r} is not a number or null")
    return float(value)


def parse_plan(text: str) -> list[MissionItem]:
    """Items of a QGroundControl .plan: plannedHomePosition as item 0, then mission.items."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"plan: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        got = doc.get("fileType") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"plan fileType: {got!r}, expected 'Plan'")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise ValueError("plan mission: missing or not an object")
    home = mission.get("plannedHomePosition")
    if not isinstance(home, list) or len(home) != 3:
        raise ValueError(f"plan mission.plannedHomePosition: {home!r}, expected [lat, lon, alt]")
    lat, lon, alt = (_plan_number(v, f"mission.plannedHomePosition[{k}]") for k, v in enumerate(home))
    items = [home_item(lat, lon, alt)]
    raw_items = mission.get("items")
    if not isinstance(raw_items, list):
        raise ValueError("plan mission.items: missing or not a list")
    for k, raw in enumerate(raw_items):
        where = f"mission.items[{k}]"
        if not isinstance(raw, dict):
            raise ValueError(f"plan {where}: not an object")
        if raw.get("type") != "SimpleItem":
            kind = raw.get("complexItemType", raw.get("type"))
            raise ValueError(f"plan {where}.type: {kind!r} not supported (SimpleItem only)")
        for key in ("command", "frame", "params"):
            if key not in raw:
                raise ValueError(f"plan {where}.{key}: missing")
        params = raw["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise ValueError(f"plan {where}.params: expected a list of 7, got {params!r}")
        p = [_plan_number(v, f"{where}.params[{j}]") for j, v in enumerate(params)]
        for key in ("command", "frame"):
            if isinstance(raw[key], bool) or not isinstance(raw[key], int):
                raise ValueError(f"plan {where}.{key}: {raw[key]!r} is not an integer")
        auto = raw.get("autoContinue", True)
        if not isinstance(auto, bool):
            raise ValueError(f"plan {where}.autoContinue: {auto!r} is not true/false")
        items.append(MissionItem(k + 1, raw["frame"], raw["command"], 0, int(auto), *p))
    return items


def _json_number(v: float):
    return None if math.isnan(v) else v


def format_plan(items: list[MissionItem], home: MissionItem | None = None) -> str:
    """QGroundControl .plan JSON.

    With `home=None`, `items[0]` is home and `items[1:]` the mission (our usual list); with
    `home` given, `items` are the mission items after home.
    """
    if home is None:
        if not items:
            raise ValueError("format_plan: no items and no home")
        home, items = items[0], items[1:]
    plan_items = [
        {
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": k + 1,
            "frame": int(it.frame),
            "params": [_json_number(float(v)) for v in it.params],
            "type": "SimpleItem",
        }
        for k, it in enumerate(items)
    ]
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "driftnav",
        "mission": {
            "cruiseSpeed": 1.0,
            "firmwareType": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": 1.0,
            "items": plan_items,
            "plannedHomePosition": [home.lat_deg, home.lon_deg, home.alt_m],
            "vehicleType": mavlink.MAV_TYPE_SUBMARINE,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"


# --------------------------------------------------------------------------- either format


def parse_mission(text: str) -> list[MissionItem]:
    """Items from WPL or .plan text, chosen by content."""
    head = text.lstrip()
    if head.startswith("{"):
        return parse_plan(text)
    if head.startswith("QGC WPL"):
        return parse_wpl(text)
    raise ValueError(f"mission text: neither a QGC WPL file nor a .plan (starts {head[:20]!r})")
