"""The status page: a recording sink that keeps a small picture of the run, and its HTTP server.

`StatusSink` takes the same calls as the recorder (`register_schema`, `record`, `raw`, `close`)
plus `set_link(report)` and `set_vehicle(state)` from the live driver, and keeps a bounded state
in memory: the link and the autopilot, the vehicle (phase, position, last fix), the last cycles
(the summary's per-cycle fields and the forecast error), the last tracks, GPS fixes, current
fields, estimate, waypoints, uploads and warnings. Nothing grows with the length of the run. It
is safe to call from the event loop and the estimation thread at once. Ages are in host time
(`clock_ns`, Unix ns): the time a thing reached the agent, never the vehicle's clock.

`StatusServer` serves it with aiohttp (the optional extra `web`):
- `/` the page (agent/shell/static: HTML, JS, CSS; no resource from the internet), which
  fetches `api/state` every few seconds and draws the map itself in SVG;
- `/api/state` the state as JSON (`link`, `autopilot`, `cycles`, `map`, ...);
- `/api/field?time_s=T` (or `time_ns=`) the last current field recorded at or before T, else
  the last one; 404 while there is none;
- `/register_service` BlueOS's sidebar entry (BlueOS docs, "Extensions", web interface: keys
  name, description, icon, company, version, webpage, api).
All links in the page are relative, so it also works behind BlueOS's `/extension/<name>/` proxy.
"""

from __future__ import annotations

import collections
import importlib.resources
import json
import logging
import math
import threading
import time
from typing import Any, Callable

from agent.core.mavlink import MAGIC_V1, MAGIC_V2, mavlink
from agent.recording import channels, foxglove
from agent.version import package_version

log = logging.getLogger("driftnav.web")

MAX_CYCLES = 200          # rows kept for the table (one per surfacing: days of a mission)
MAX_TRACKS = 30           # cycles whose tracks stay on the map
MAX_FIXES = 600           # GPS fixes on the map (each surfacing sends a few)
MAX_FIELDS = 20           # current fields kept for /api/field?time_s=
MAX_UPLOADS = 20
MAX_LOG_LINES = 30        # warnings and errors shown on the page
FIX_MIN_SPACING_S = 5.0   # thin GPS fixes to one per this many seconds of publish time
REFRESH_S = 3.0           # how often the page asks for the state

API_VERSION = "1.0.0"
SERVICE_ICON = "mdi-waves-arrow-right"
PROJECT_URL = "https://github.com/driftnav/driftnav"   # the Dockerfile's `links` label says the same
STATIC = "static"
_PAGE_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
_HEARTBEAT_ID = 0
_NON_AUTOPILOT_TYPES = (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


def parse_heartbeat(packet: bytes) -> dict | None:
    """(system, component, type, autopilot, base_mode, system_status) of a raw MAVLink 1/2
    HEARTBEAT frame, None for any other message. MAVLink 2 trims trailing zero bytes of a
    payload, so the missing tail reads as zeros (MAVLink 2 spec, "payload truncation")."""
    if len(packet) < 8:
        return None
    if packet[0] == MAGIC_V2 and len(packet) >= 12:
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16
        sysid, compid, payload = packet[5], packet[6], packet[10:10 + packet[1]]
    elif packet[0] == MAGIC_V1:
        msgid, sysid, compid, payload = packet[5], packet[3], packet[4], packet[6:6 + packet[1]]
    else:
        return None
    if msgid != _HEARTBEAT_ID:
        return None
    payload = bytes(payload).ljust(9, b"\0")   # custom_mode u32, type, autopilot, base_mode, status, version
    return {"system": sysid, "component": compid, "custom_mode": int.from_bytes(payload[0:4], "little"),
            "type": payload[4], "autopilot": payload[5], "base_mode": payload[6], "system_status": payload[7]}


def _cycle_row(rec: dict) -> dict:
    row = {k: rec.get(k) for k in channels.SUMMARY_CYCLE_KEYS}
    row["predicted_drift_std_m"] = rec.get("predicted_drift_std_m")
    try:
        row["forecast_error_m"] = math.hypot(rec["drift_east_m"] - rec["predicted_drift_east_m"],
                                             rec["drift_north_m"] - rec["predicted_drift_north_m"])
        row["drift_m"] = math.hypot(rec["drift_east_m"], rec["drift_north_m"])
    except (KeyError, TypeError):
        row["forecast_error_m"] = row["drift_m"] = None
    return row


def _geo(obj: dict) -> dict | None:
    """The GeoJSON inside a foxglove.GeoJSON message (its `geojson` text), None if unreadable."""
    text = obj.get("geojson") if isinstance(obj, dict) else None
    if isinstance(text, dict):
        return text
    try:
        return json.loads(text) if text is not None else None
    except ValueError:
        return None


class _Lazy:
    """A foxglove.GeoJSON message, parsed on first use."""

    __slots__ = ("obj", "geo")

    def __init__(self, obj: dict) -> None:
        self.obj, self.geo = obj, None

    def get(self) -> dict | None:
        if self.geo is None and self.obj is not None:
            self.geo, self.obj = _geo(self.obj), None
        return self.geo


class StatusSink:
    """A recording sink holding the bounded state the status page shows (see the module doc)."""

    def __init__(self, *, name: str = "driftnav", clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.name = name
        self.clock_ns = clock_ns
        self._lock = threading.Lock()
        self._schemas: dict[str, Any] = {}
        self._link: dict = {"state": "unknown"}
        self._vehicle: dict = {}
        self._autopilot: dict | None = None
        self._last_fix: dict | None = None
        self._cycles: collections.deque = collections.deque(maxlen=MAX_CYCLES)
        self._update_ms: dict[int, float] = {}      # cycle index -> its update job's time (from /driftnav/timing)
        self._tracks: collections.deque = collections.deque(maxlen=MAX_TRACKS)
        self._fixes: collections.deque = collections.deque(maxlen=MAX_FIXES)
        self._fields: collections.deque = collections.deque(maxlen=MAX_FIELDS)
        self._uploads: collections.deque = collections.deque(maxlen=MAX_UPLOADS)
        self._log: collections.deque = collections.deque(maxlen=MAX_LOG_LINES)
        self._position: dict | None = None
        self._estimate: dict | None = None
        self._intended: list = []
        self._compensated: list = []
        self._hyperparameters: dict = {}
        self.records = 0
        self.closed = False

    # ----- the recorder's interface -----
    def register_schema(self, name: str, schema) -> None:
        with self._lock:
            self._schemas[name] = schema

    def raw(self, direction: str, packet: bytes, publish_time_ns: int | None = None) -> None:
        if direction != "in":
            return
        hb = parse_heartbeat(packet)
        with self._lock:
            if (hb is None or hb["autopilot"] == mavlink.MAV_AUTOPILOT_INVALID
                    or hb["type"] in _NON_AUTOPILOT_TYPES):
                return
            self._autopilot = {
                "system": hb["system"], "component": hb["component"],
                "type": _enum_name("MAV_TYPE", hb["type"]), "autopilot": _enum_name("MAV_AUTOPILOT", hb["autopilot"]),
                "armed": bool(hb["base_mode"] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                "system_status": _enum_name("MAV_STATE", hb["system_status"]),
                "custom_mode": hb["custom_mode"]}

    def record(self, topic: str, schema_name: str, obj: dict, publish_time_ns: int | None = None) -> None:
        with self._lock:
            self.records += 1
            if topic == channels.TOPIC_TIMING:
                if obj.get("job") == "update" and obj.get("elapsed_ms") is not None:
                    self._update_ms[obj["index"]] = round(float(obj["elapsed_ms"]), 3)
            elif topic == channels.TOPIC_CYCLE:
                row = _cycle_row(obj)
                row["update_ms"] = self._update_ms.pop(obj.get("index"), row.get("update_ms"))
                self._cycles.append(row)
                self._hyperparameters = dict(obj.get("hyperparameters") or {})
            elif topic == channels.TOPIC_GPS:
                self._add_fix(obj, publish_time_ns)
            elif topic == channels.TOPIC_DR:
                self._position = {"lat": obj.get("latitude"), "lon": obj.get("longitude"), "heard_ns": self.clock_ns()}
            elif topic == channels.TOPIC_ESTIMATE:
                self._estimate = dict(obj)
            elif topic == channels.TOPIC_FIELD:
                # kept as recorded: parsed only when a page asks (the loop has better things to do)
                self._fields.append((publish_time_ns, _Lazy(obj)))
            elif topic == channels.TOPIC_TRACKS:
                self._tracks.append(_Lazy(obj))
            elif topic in (channels.TOPIC_INTENDED, channels.TOPIC_COMPENSATED, channels.TOPIC_WAYPOINTS):
                self._waypoints(topic, _geo(obj))
            elif topic == channels.TOPIC_UPLOAD:
                self._uploads.append({k: obj.get(k) for k in ("time_s", "ok", "count", "next_seq", "reason")}
                                     | {"heard_ns": self.clock_ns()})
            elif topic == channels.TOPIC_LOG and obj.get("level", 0) >= foxglove.LogLevel.WARNING:
                stamp = obj.get("timestamp") or {}
                self._log.append({"level": foxglove.LogLevel(obj["level"]).name, "message": obj.get("message", ""),
                                  "time_ns": int(stamp.get("sec", 0)) * 10**9 + int(stamp.get("nsec", 0))})

    def close(self) -> None:
        self.closed = True

    # ----- the live driver's extras -----
    def set_link(self, report: dict) -> None:
        """The link's report (`Link.report()`: state, host times of the last packet and HEARTBEAT,
        counts) with the connection, target system, signing; shown as given (JSON values)."""
        with self._lock:
            self._link = dict(report)

    def set_vehicle(self, state: dict) -> None:
        """What the core knows beyond its records (`runtime.vehicle_state`: the detector's phase,
        the open dive, the current hyperparameters, the acceptance radius)."""
        with self._lock:
            self._vehicle = dict(state)

    # ----- what the server serves -----
    def state(self) -> dict:
        """The page's JSON: link, autopilot, vehicle, cycles, map layers and the rest (see the
        module doc); `*_age_s` are host seconds since the thing arrived, `now_ns` the host's time."""
        now = self.clock_ns()
        age = lambda ns: None if ns is None else round((now - ns) / 1e9, 1)   # noqa: E731
        with self._lock:
            field = self._fields[-1][1].get() if self._fields else None
            hyper = dict(self._vehicle.get("hyperparameters") or self._hyperparameters)
            link = dict(self._link)
            link["last_packet_age_s"] = age(link.get("last_packet_ns"))
            link["heartbeat_age_s"] = age(link.get("last_heartbeat_ns"))
            # what the autopilot's last handled HEARTBEAT said; its age is the link's (arrival, not handling)
            autopilot = None if self._autopilot is None else \
                dict(self._autopilot, heartbeat_age_s=link["heartbeat_age_s"])
            vehicle = dict(self._vehicle)
            vehicle["position"] = None if self._position is None else \
                dict(self._position, age_s=age(self._position["heard_ns"]))
            vehicle["last_fix"] = None if self._last_fix is None else \
                dict(self._last_fix, age_s=age(self._last_fix["heard_ns"]))
            return {
                "name": self.name,
                "now_ns": now,
                "link": link,
                "autopilot": autopilot,
                "vehicle": vehicle,
                "cycles": list(self._cycles),
                "hyperparameters": hyper,
                "weights": channels.model_weights(hyper),
                "estimate": self._estimate,
                "position": self._position,
                "uploads": list(self._uploads),
                "log": list(self._log),
                "map": {"tracks": [f for lazy in self._tracks for f in (lazy.get() or {}).get("features", [])],
                        "fixes": list(self._fixes), "field": (field or {}).get("features", []),
                        "intended": list(self._intended), "compensated": list(self._compensated),
                        "speed_colors": list(channels.SPEED_COLORS)},
            }

    def field(self, time_ns: int | None = None) -> dict | None:
        """The last current field (GeoJSON) recorded at or before `time_ns`, else the last one;
        None while no field has been recorded."""
        with self._lock:
            if not self._fields:
                return None
            if time_ns is not None:
                for t, lazy in reversed(self._fields):
                    if t is not None and t <= time_ns:
                        return lazy.get()
            return self._fields[-1][1].get()

    # ----- internals (lock held) -----
    def _add_fix(self, obj: dict, publish_time_ns: int | None) -> None:
        fix = {"lat": obj.get("latitude"), "lon": obj.get("longitude"), "time_ns": publish_time_ns}
        self._last_fix = {"lat": fix["lat"], "lon": fix["lon"], "heard_ns": self.clock_ns()}
        if self._fixes and publish_time_ns is not None and self._fixes[-1]["time_ns"] is not None:
            if publish_time_ns - self._fixes[-1]["time_ns"] < FIX_MIN_SPACING_S * 1e9:
                return
        self._fixes.append(fix)

    def _waypoints(self, topic: str, geo: dict | None) -> None:
        feats = (geo or {}).get("features", [])
        kind = lambda f: f.get("properties", {}).get("kind") or f.get("properties", {}).get("name")  # noqa: E731
        if topic in (channels.TOPIC_INTENDED, channels.TOPIC_WAYPOINTS):
            self._intended = [f for f in feats if kind(f) in ("intended", "intended route")] \
                if topic == channels.TOPIC_WAYPOINTS else feats
        if topic in (channels.TOPIC_COMPENSATED, channels.TOPIC_WAYPOINTS):
            self._compensated = [f for f in feats if kind(f) in ("compensated", "aim offset")] \
                if topic == channels.TOPIC_WAYPOINTS else feats


def register_service(version: str) -> dict:
    """BlueOS's `/register_service` answer (BlueOS docs, "Extensions" > "Web Interface")."""
    return {"name": "driftnav", "description": "Learns the ocean current from surfacing drifts and "
            "steers with current-compensated waypoints; live status and current map.",
            "icon": SERVICE_ICON, "company": "driftnav", "version": API_VERSION,
            "webpage": PROJECT_URL, "api": PROJECT_URL + "/blob/main/docs/onboard.md#status-page",
            "new_page": False, "driftnav_version": version}


def _page_file(name: str) -> bytes:
    return importlib.resources.files("agent.shell").joinpath(STATIC, name).read_bytes()


def make_app(status: StatusSink, *, version: str | None = None):
    """The aiohttp application serving `status` (see the module doc)."""
    from aiohttp import web

    if version is None:
        version = package_version()
    index = _page_file("index.html").replace(b"{{REFRESH_MS}}", str(int(REFRESH_S * 1000)).encode())
    files = {name: (_page_file(name), ctype) for name, ctype in _PAGE_FILES.items()}

    def json_response(obj, status_code: int = 200):
        return web.Response(text=foxglove.dumps_strict(obj)[0], status=status_code,
                            content_type="application/json", headers={"Cache-Control": "no-store"})

    async def page(_request):
        return web.Response(body=index, content_type="text/html", charset="utf-8")

    async def static(request):
        name = request.match_info["name"]
        if name not in files:
            raise web.HTTPNotFound()
        body, ctype = files[name]
        return web.Response(body=body, content_type=ctype, charset="utf-8")

    async def api_state(_request):
        return json_response(status.state())

    async def api_field(request):
        q = request.query
        try:
            time_ns = int(q["time_ns"]) if "time_ns" in q else (
                round(float(q["time_s"]) * 1e9) if "time_s" in q else None)
        except ValueError:
            return json_response({"error": f"time_ns/time_s must be numbers, got {dict(q)}"}, 400)
        geo = status.field(time_ns)
        if geo is None:
            return json_response({"error": "no current field yet"}, 404)
        return json_response(geo)

    async def service(_request):
        return json_response(register_service(version))

    app = web.Application()
    app.add_routes([web.get("/", page), web.get("/static/{name}", static), web.get("/api/state", api_state),
                    web.get("/api/field", api_field), web.get("/register_service", service)])
    return app


class StatusServer:
    """The status page on `host:port` inside the running event loop (port 0: any free port,
    then read `port`)."""

    def __init__(self, status: StatusSink, host: str = "0.0.0.0", port: int = 8080) -> None:
        self.status, self.host, self.port = status, host, int(port)
        self._runner = None

    async def start(self) -> None:
        from aiohttp import web

        self._runner = web.AppRunner(make_app(self.status), access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        self.port = int(self._runner.addresses[0][1])
        log.info("status page on http://%s:%d/", self.host, self.port)

    async def close(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
