"""What the agent records besides raw MAVLink: topics, their JSON schemas, and pure builders.

Foxglove well-known schemas (foxglove.LocationFix, foxglove.GeoJSON, foxglove.Log) come from
`agent.recording.foxglove`; the plain channels below are for Foxglove's Plot panel and for tools.
"""

from __future__ import annotations

import math

import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import Cycle

TOPIC_GPS = "/gps/fix"                 # foxglove.LocationFix, every 3-D GPS fix
TOPIC_DR = "/dr/position"              # foxglove.LocationFix, the autopilot's dead-reckoned position
TOPIC_FIELD = "/current/field"         # foxglove.GeoJSON, arrows of the estimated current
TOPIC_TRACKS = "/cycle/tracks"         # foxglove.GeoJSON, dead-reckoned and corrected track, fixes
TOPIC_WAYPOINTS = "/mission/waypoints"  # foxglove.GeoJSON, intended and compensated together (older files)
TOPIC_INTENDED = "/mission/intended"   # foxglove.GeoJSON, the operator's waypoints
TOPIC_TIMING = "/driftnav/timing"        # driftnav.Timing, what the host measured (differs between replays)
TOPIC_COMPENSATED = "/mission/compensated"  # foxglove.GeoJSON, the aim points sent, each tied to its target
TOPIC_LOG = "/log"                     # foxglove.Log
TOPIC_CYCLE = "/driftnav/cycle"        # driftnav.Cycle
TOPIC_ESTIMATE = "/driftnav/estimate"  # driftnav.Estimate
TOPIC_UPLOAD = "/driftnav/upload"      # driftnav.Upload
TOPIC_FLEET = "/driftnav/fleet"        # driftnav.FleetDive, another vehicle's dive taken into the estimate

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}


def _object(title: str, props: dict, required: list[str] | None = None) -> dict:
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": title, "type": "object",
            "properties": props, "required": required or list(props)}


CYCLE_SCHEMA = _object("driftnav.Cycle", {
    "index": _INT, "dive_time_s": _NUM, "surface_time_s": _NUM, "duration_s": _NUM,
    "gps_lat": _NUM, "gps_lon": _NUM, "dr_lat": _NUM, "dr_lon": _NUM,
    "drift_east_m": _NUM, "drift_north_m": _NUM,
    "predicted_drift_east_m": _NUM, "predicted_drift_north_m": _NUM,
    "predicted_drift_std_m": _NUM,
    "predicted_drift_cov_m2": {"type": "array", "items": {"type": "array", "items": _NUM}},
    "weights": {"type": "object", "additionalProperties": _NUM},
    "em_iterations": _INT, "dr_source": _STR, "speed_source": _STR,
    "surface_unix_s": {"type": ["number", "null"]},
    "hyperparameters": {"type": "object", "additionalProperties": _NUM},
    "track": _object("driftnav.CycleTrack", {
        "time_s": {"type": "array", "items": _NUM}, "east_m": {"type": "array", "items": _NUM},
        "north_m": {"type": "array", "items": _NUM}, "fix_east_m": _NUM, "fix_north_m": _NUM,
        "start_std_m": _NUM, "fix_std_m": _NUM}),
}, ["index", "dive_time_s", "surface_time_s", "duration_s", "gps_lat", "gps_lon", "dr_lat", "dr_lon",
    "drift_east_m", "drift_north_m", "predicted_drift_east_m", "predicted_drift_north_m", "predicted_drift_std_m",
    "predicted_drift_cov_m2", "weights", "em_iterations", "dr_source", "hyperparameters", "track"])
ESTIMATE_SCHEMA = _object("driftnav.Estimate", {
    "cycles": _INT, "time_s": _NUM, "lat": _NUM, "lon": _NUM,
    "east_mps": _NUM, "north_mps": _NUM, "std_east_mps": _NUM, "std_north_mps": _NUM,
    "speed_mps": _NUM,
})
UPLOAD_SCHEMA = _object("driftnav.Upload", {
    "time_s": _NUM, "ok": {"type": "boolean"}, "count": _INT, "next_seq": _INT, "reason": _STR,
    "aims": {"type": "array", "items": _object("driftnav.Aim", {
        "seq": _INT, "target_lat": _NUM, "target_lon": _NUM, "aim_lat": _NUM, "aim_lon": _NUM,
        "predicted_drift_east_m": _NUM, "predicted_drift_north_m": _NUM,
        "arrival_std_east_m": _NUM, "arrival_std_north_m": _NUM, "duration_s": _NUM, "limit": _STR},
        ["seq", "target_lat", "target_lon", "aim_lat", "aim_lon", "predicted_drift_east_m",
         "predicted_drift_north_m", "arrival_std_east_m", "arrival_std_north_m", "duration_s"])},
}, ["time_s", "ok", "count", "next_seq", "reason", "aims"])
_ARRAY = {"type": "array", "items": _NUM}
FLEET_SCHEMA = _object("driftnav.FleetDive", {
    "vehicle": _STR, "unix_s": _ARRAY, "dr_lat_deg": _ARRAY, "dr_lon_deg": _ARRAY, "fix_lat_deg": _NUM,
    "fix_lon_deg": _NUM, "start_std_m": _NUM, "fix_std_m": _NUM})
# What the host measured (durations of estimation jobs): the one channel whose content differs
# between two replays of one log, so it has a topic of its own ending in /timing.
TIMING_SCHEMA_NAME = "driftnav.Timing"
TIMING_SCHEMA = _object("driftnav.Timing", {
    "job": _STR, "index": _INT, "elapsed_ms": {"type": ["number", "null"]}, "update_ms": _NUM,
}, ["job", "index", "elapsed_ms"])
SUMMARY_CYCLE_KEYS = ("index", "dive_time_s", "surface_time_s", "duration_s", "gps_lat", "gps_lon", "dr_lat",
                      "dr_lon", "drift_east_m", "drift_north_m", "predicted_drift_east_m",
                      "predicted_drift_north_m", "predicted_drift_std_m", "predicted_drift_cov_m2", "weights",
                      "em_iterations", "update_ms", "dr_source")
WEIGHT_PREFIX = "weight_"   # hyperparameters named so are an ensemble's model weights
ORIGIN_METADATA_NAME = "driftnav.origin"
SCHEMAS = {"driftnav.Cycle": CYCLE_SCHEMA, "driftnav.Estimate": ESTIMATE_SCHEMA, "driftnav.Upload": UPLOAD_SCHEMA,
           TIMING_SCHEMA_NAME: TIMING_SCHEMA, "driftnav.FleetDive": FLEET_SCHEMA}


def cycle_record(index: int, surfaced, result, hyperparameters: dict, unix_offset_s: float | None = None) -> dict:
    """driftnav.Cycle from a detector `Surfaced` event and the estimator's CycleResult.
    `speed_source` is kept because it changes the estimate: a dive dead-reckoned at a nominal
    speed turns on learning the speed scale, and a rebuild from these records must do the same.
    `unix_offset_s`: Unix minus the cycle's clock when known; it gives `surface_unix_s` (else
    None), which ties the estimator's time axis to UTC for tools that read the recording."""
    c = surfaced.cycle
    cov = np.asarray(result.predicted_drift_cov_m2)
    return {
        "index": index, "dive_time_s": c.dive_time_s, "surface_time_s": c.surface_time_s,
        "duration_s": c.duration_s, "gps_lat": surfaced.fix_lat_deg, "gps_lon": surfaced.fix_lon_deg,
        "dr_lat": surfaced.dr_lat_deg, "dr_lon": surfaced.dr_lon_deg,
        "drift_east_m": float(c.drift_en_m[0]), "drift_north_m": float(c.drift_en_m[1]),
        "predicted_drift_east_m": float(result.predicted_drift_en_m[0]),
        "predicted_drift_north_m": float(result.predicted_drift_en_m[1]),
        "predicted_drift_std_m": float(math.sqrt(max(0.5 * np.trace(cov), 0.0))),
        "predicted_drift_cov_m2": [[float(x) for x in row] for row in cov],
        "weights": model_weights(hyperparameters),
        "em_iterations": int(result.em_iterations),
        "dr_source": surfaced.dr_source, "speed_source": surfaced.speed_source,
        "surface_unix_s": None if unix_offset_s is None else float(c.surface_time_s + unix_offset_s),
        "hyperparameters": {k: float(v) for k, v in hyperparameters.items()},
        "track": track_record(c),
    }


def upload_record(frame: LocalFrame, plan, time_s: float, ok: bool, reason: str, attempt: int,
                  gave_up: bool) -> dict:
    """driftnav.Upload of one upload attempt of a compensated `plan` (a SteeringPlan)."""
    aims = []
    for s, a in zip(plan.moved_seqs, plan.aims):
        tlat, tlon = frame.to_latlon(a.target_en_m)
        alat, alon = frame.to_latlon(a.aim_en_m)
        std = np.ravel(a.arrival_std_m)
        aims.append({"seq": s, "target_lat": _first(tlat), "target_lon": _first(tlon),
                     "aim_lat": _first(alat), "aim_lon": _first(alon),
                     "predicted_drift_east_m": float(a.predicted_drift_en_m[0]),
                     "predicted_drift_north_m": float(a.predicted_drift_en_m[1]),
                     "arrival_std_east_m": float(std[0]), "arrival_std_north_m": float(std[1]),
                     "duration_s": float(a.duration_s), "limit": a.limit})
    return {"time_s": time_s, "ok": ok, "count": len(plan.items), "next_seq": plan.next_seq, "reason": reason,
            "attempt": attempt, "gave_up": gave_up, "aims": aims}


def estimate_record(index: int, frame: LocalFrame, cycle: Cycle, mean_mps, std_mps) -> dict:
    """driftnav.Estimate after cycle `index`: the current (and its sigma) at the cycle's fix."""
    lat, lon = frame.to_latlon(cycle.fix_en_m)
    return {"cycles": index + 1, "time_s": cycle.surface_time_s, "lat": _first(lat), "lon": _first(lon),
            "east_mps": float(mean_mps[0]), "north_mps": float(mean_mps[1]), "std_east_mps": float(std_mps[0]),
            "std_north_mps": float(std_mps[1]), "speed_mps": float(math.hypot(*mean_mps))}


def _first(a) -> float:
    return float(np.ravel(a)[0])


def model_weights(hyperparameters: dict) -> dict:
    """{member: weight} of an ensemble's hyperparameters (`weight_<member>`); {} for one prior."""
    return {k[len(WEIGHT_PREFIX):]: float(v) for k, v in hyperparameters.items() if k.startswith(WEIGHT_PREFIX)}


def track_record(cycle) -> dict:
    """The cycle itself (local frame, see the "driftnav.origin" metadata): enough to rebuild the
    estimate from a recording without decoding its MAVLink again (`cycle_from_record`)."""
    return {"time_s": cycle.time_s.tolist(), "east_m": cycle.dr_en_m[:, 0].tolist(),
            "north_m": cycle.dr_en_m[:, 1].tolist(), "fix_east_m": float(cycle.fix_en_m[0]),
            "fix_north_m": float(cycle.fix_en_m[1]), "start_std_m": float(cycle.start_std_m),
            "fix_std_m": float(cycle.fix_std_m)}


def cycle_from_record(track: dict) -> Cycle:
    """The Cycle a `track_record` was made from."""
    return Cycle(np.asarray(track["time_s"], float), np.column_stack([track["east_m"], track["north_m"]]),
                 np.array([track["fix_east_m"], track["fix_north_m"]]), float(track["start_std_m"]),
                 float(track["fix_std_m"]))


def summary(cycles: list[dict], hyperparameters: dict, *, uploads: list[dict] = (), dropped: list[str] = (),
            partial: bool = False, forecast: dict | None = None, fleet: list[dict] = ()) -> dict:
    """The summary JSON of `run`, `replay` and `demo --summary-json`, one format for all:
    `{"cycles", "hyperparameters", "uploads", "dropped", "partial"}` (+ `forecast` when known, +
    `fleet`: the other vehicles' dives taken in, when there were any), each cycle with exactly
    SUMMARY_CYCLE_KEYS. `partial`: the run was interrupted."""
    out = {"cycles": [{k: c[k] for k in SUMMARY_CYCLE_KEYS} for c in cycles],
           "hyperparameters": {k: float(v) for k, v in hyperparameters.items()},
           "uploads": list(uploads), "dropped": list(dropped), "partial": bool(partial)}
    if forecast is not None:
        out["forecast"] = forecast
    if fleet:
        out["fleet"] = list(fleet)
    return out


def origin_metadata(frame: LocalFrame) -> dict:
    """The "driftnav.origin" metadata record: the local ENU frame every east/north is relative to."""
    return {"lat_deg": float(frame.lat0_deg), "lon_deg": float(frame.lon0_deg)}


def field_grid_en_m(points_en_m: np.ndarray, margin_m: float = 5e3, n: int = 12) -> np.ndarray:
    """An n x n grid over the bounding box of `points_en_m` plus a margin."""
    lo, hi = points_en_m.min(axis=0) - margin_m, points_en_m.max(axis=0) + margin_m
    e, nn = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    return np.column_stack([e.ravel(), nn.ravel()])


# ----------------------------------------------------------------------------- map layers
# Foxglove's Map panel draws GeoJSON with Leaflet and takes each feature's `properties.style` as
# Leaflet path options (color, weight, opacity, fillColor, fillOpacity, dashArray); the status
# page reads the same properties, so one set of layers serves both.

ARROW_CELL_FRACTION = 0.8    # the fastest arrow spans this much of one grid cell
ARROW_HEAD_FRACTION = 0.3    # head length as a fraction of the arrow's length
ARROW_HEAD_HALF_ANGLE_DEG = 25.0
ELLIPSE_SIGMA = 1.0          # uncertainty ellipses at 1 sigma of the current, in arrow scale
ELLIPSE_VERTICES = 16
# Stops of matplotlib's viridis (0, .25, .5, .75, 1): perceptually even, readable by the colour-blind.
SPEED_COLORS = ("#440154", "#3b528b", "#21918c", "#5ec962", "#fde725")
STYLE_INTENDED = {"color": "#000000", "fillColor": "#ffd700", "fillOpacity": 1.0, "weight": 2}
STYLE_COMPENSATED = {"color": "#c2185b", "fillColor": "#c2185b", "fillOpacity": 0.9, "weight": 2}
STYLE_AIM_LINE = {"color": "#c2185b", "weight": 1, "dashArray": "4 4"}


COORD_DECIMALS = 7           # 1e-7 degree ~ 1 cm: finer than any fix, and half the JSON


def _lonlat(frame: LocalFrame, en: np.ndarray) -> list[list[float]]:
    lat, lon = frame.to_latlon(np.asarray(en, float).reshape(-1, 2))
    return np.round(np.column_stack([np.atleast_1d(lon), np.atleast_1d(lat)]), COORD_DECIMALS).tolist()


def speed_color(speed_mps: float, peak_mps: float) -> str:
    """Hex colour of a current speed on the SPEED_COLORS ramp, 0 .. `peak_mps` (nearest stop)."""
    x = 0.0 if peak_mps <= 0 else min(max(speed_mps / peak_mps, 0.0), 1.0)
    return SPEED_COLORS[int(round(x * (len(SPEED_COLORS) - 1)))]


def arrow_scale_s(grid_en_m: np.ndarray, mean: np.ndarray) -> float:
    """Seconds of flow one arrow shows (metres per m/s): the fastest arrow spans
    ARROW_CELL_FRACTION of a grid cell, so arrows never overlap their neighbours."""
    grid_en_m = np.asarray(grid_en_m, float)
    side = max(1, int(math.sqrt(len(grid_en_m))) - 1)
    spacing = float(np.min(np.ptp(grid_en_m, axis=0)) / side) if len(grid_en_m) > 1 else 1.0
    peak = float(np.max(np.hypot(mean[:, 0], mean[:, 1]))) if len(mean) else 0.0
    return ARROW_CELL_FRACTION * (spacing or 1.0) / (peak or 1.0)


def _rot(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def arrow_en_m(tail_en_m: np.ndarray, vec_en_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The shaft (tail, tip) and head (left barb, tip, right barb) of arrows, in ENU metres:
    (..., 2) tails and vectors give (..., 2, 2) shafts and (..., 3, 2) heads. The barbs are
    the vector turned back by +-ARROW_HEAD_HALF_ANGLE_DEG, ARROW_HEAD_FRACTION of its length."""
    tail = np.asarray(tail_en_m, float)
    vec = np.asarray(vec_en_m, float)
    tip = tail + vec
    back = -ARROW_HEAD_FRACTION * vec
    a = math.radians(ARROW_HEAD_HALF_ANGLE_DEG)
    left, right = tip + back @ _rot(a).T, tip + back @ _rot(-a).T
    return np.stack([tail, tip], axis=-2), np.stack([left, tip, right], axis=-2)


def ellipse_en_m(center_en_m: np.ndarray, cov_m2: np.ndarray, sigma: float = ELLIPSE_SIGMA,
                 n: int = ELLIPSE_VERTICES) -> np.ndarray:
    """Closed rings (..., n+1, 2) of the `sigma` ellipses of (..., 2, 2) covariances about
    (..., 2) centres: the unit circle stretched by sigma*sqrt(eigenvalue) along each eigenvector."""
    cov = np.asarray(cov_m2, float)
    w, v = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    t = np.linspace(0.0, 2 * math.pi, n + 1)
    unit = np.column_stack([np.cos(t), np.sin(t)])
    ring = np.asarray(center_en_m, float)[..., None, :] + sigma * np.einsum(
        "kj,...j,...ij->...ki", unit, np.sqrt(np.maximum(w, 0.0)), v)
    ring[..., -1, :] = ring[..., 0, :]
    return ring


def field_geojson(frame: LocalFrame, grid_en_m: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> dict:
    """The current on a grid: per point an arrow (shaft + head, MultiLineString) coloured by speed,
    and under it the ELLIPSE_SIGMA uncertainty ellipse of the current in the same arrow scale
    (a shaded Polygon; `kind` "uncertainty"). Properties carry the numbers and the style."""
    grid_en_m, mean, cov = np.asarray(grid_en_m, float), np.asarray(mean, float), np.asarray(cov, float)
    n = len(grid_en_m)
    scale_s = arrow_scale_s(grid_en_m, mean)
    speed = np.hypot(mean[:, 0], mean[:, 1])
    peak = float(speed.max()) if n else 0.0
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    shafts, heads = arrow_en_m(grid_en_m, mean * scale_s)
    rings = ellipse_en_m(grid_en_m + mean * scale_s, cov * scale_s**2)
    # one conversion to lon/lat for every vertex: (n, 2 + 3 + ring, 2)
    ll = np.asarray(_lonlat(frame, np.concatenate([shafts, heads, rings], axis=1).reshape(-1, 2))).reshape(n, -1, 2)
    ll = ll.tolist()
    ellipses, arrows = [], []
    for k in range(n):
        props = {"east_mps": float(mean[k, 0]), "north_mps": float(mean[k, 1]), "speed_mps": float(speed[k]),
                 "std_east_mps": float(std[k, 0]), "std_north_mps": float(std[k, 1]), "arrow_scale_s": scale_s}
        ellipses.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ll[k][5:]]},
                         "properties": props | {"kind": "uncertainty", "sigma": ELLIPSE_SIGMA, "style": {
                             "color": "#607d8b", "weight": 0.5, "opacity": 0.5,
                             "fillColor": "#607d8b", "fillOpacity": 0.15}}})
        arrows.append({"type": "Feature", "geometry": {"type": "MultiLineString", "coordinates": [ll[k][:2], ll[k][2:5]]},
                       "properties": props | {"kind": "current", "style": {
                           "color": speed_color(float(speed[k]), peak), "weight": 2, "opacity": 0.9}}})
    return {"type": "FeatureCollection", "features": ellipses + arrows}


def tracks_geojson(frame: LocalFrame, cycle, result) -> dict:
    """One cycle's dead-reckoned track (dashed grey), corrected EM track (blue), the drift from
    the dead-reckoned surfacing to the GPS fix (red), and the start and surfacing fixes."""
    index = int(result.index)

    def line(en, name, style):
        return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": _lonlat(frame, en)},
                "properties": {"name": name, "kind": name, "cycle": index, "style": style}}

    def point(en, name, style):
        return {"type": "Feature", "geometry": {"type": "Point", "coordinates": _lonlat(frame, en)[0]},
                "properties": {"name": name, "kind": name, "cycle": index, "style": style}}

    step = max(1, len(cycle.dr_en_m) // 200)
    dr = np.vstack([cycle.dr_en_m[::step], cycle.dr_en_m[-1:]])
    return {"type": "FeatureCollection", "features": [
        line(dr, "dead-reckoned", {"color": "#888888", "weight": 1, "dashArray": "4 3"}),
        line(result.trajectory_en_m, "corrected", {"color": "#1f77b4", "weight": 2}),
        line(np.vstack([cycle.dr_en_m[-1], cycle.fix_en_m]), "drift", {"color": "#d62728", "weight": 2}),
        point(cycle.dr_en_m[0], "start fix", {"color": "#2ca02c", "fillColor": "#2ca02c", "fillOpacity": 1.0}),
        point(cycle.fix_en_m, "surfacing fix", {"color": "#d62728", "fillColor": "#d62728", "fillOpacity": 1.0})]}


def intended_waypoints_geojson(intended_latlon: list[tuple[float, float]]) -> dict:
    """The operator's waypoints: Points joined by the planned route (STYLE_INTENDED)."""
    feats = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
              "properties": {"name": "intended", "kind": "intended", "index": i, "style": STYLE_INTENDED}}
             for i, (lat, lon) in enumerate(intended_latlon)]
    if len(intended_latlon) > 1:
        feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                      "coordinates": [[lon, lat] for lat, lon in intended_latlon]},
                      "properties": {"name": "intended route", "kind": "intended",
                                     "style": {"color": "#000000", "weight": 1, "opacity": 0.6}}})
    return {"type": "FeatureCollection", "features": feats}


def compensated_waypoints_geojson(intended_latlon: list[tuple[float, float]],
                                  aims: list[tuple[float, float]]) -> dict:
    """The compensated aim points sent to the autopilot (STYLE_COMPENSATED), each with a dashed
    line to the intended waypoint it stands for (pairs by index; extra aims stand alone)."""
    feats = []
    for i, (lat, lon) in enumerate(aims):
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
                      "properties": {"name": "compensated", "kind": "compensated", "index": i,
                                     "style": STYLE_COMPENSATED}})
        if i < len(intended_latlon):
            tlat, tlon = intended_latlon[i]
            feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                          "coordinates": [[tlon, tlat], [lon, lat]]},
                          "properties": {"name": "aim offset", "kind": "compensated", "index": i,
                                         "style": STYLE_AIM_LINE}})
    return {"type": "FeatureCollection", "features": feats}


def waypoints_geojson(intended_latlon: list[tuple[float, float]], aims: list[tuple[float, float]]) -> dict:
    """Both waypoint layers in one collection (the TOPIC_WAYPOINTS layout): intended, then compensated."""
    return {"type": "FeatureCollection",
            "features": intended_waypoints_geojson(intended_latlon)["features"]
            + compensated_waypoints_geojson(intended_latlon, aims)["features"]}
