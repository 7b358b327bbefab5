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
TOPIC_WAYPOINTS = "/mission/waypoints"  # foxglove.GeoJSON, intended and compensated waypoints
TOPIC_LOG = "/log"                     # foxglove.Log
TOPIC_CYCLE = "/driftnav/cycle"        # driftnav.Cycle
TOPIC_ESTIMATE = "/driftnav/estimate"  # driftnav.Estimate
TOPIC_UPLOAD = "/driftnav/upload"      # driftnav.Upload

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
    "predicted_drift_std_m": _NUM, "em_iterations": _INT, "dr_source": _STR,
    "hyperparameters": {"type": "object", "additionalProperties": _NUM},
    "track": _object("driftnav.CycleTrack", {
        "time_s": {"type": "array", "items": _NUM}, "east_m": {"type": "array", "items": _NUM},
        "north_m": {"type": "array", "items": _NUM}, "fix_east_m": _NUM, "fix_north_m": _NUM,
        "start_std_m": _NUM, "fix_std_m": _NUM}),
})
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
# What the host measured (durations of estimation jobs): the one channel whose content differs
# between two replays of one log, so it has a topic of its own ending in /timing.
TIMING_SCHEMA_NAME = "driftnav.Timing"
TIMING_SCHEMA = _object("driftnav.Timing", {
    "job": _STR, "index": _INT, "elapsed_ms": {"type": ["number", "null"]}, "update_ms": _NUM,
}, ["job", "index", "elapsed_ms"])
SUMMARY_CYCLE_KEYS = ("index", "dive_time_s", "surface_time_s", "duration_s", "gps_lat", "gps_lon", "dr_lat",
                      "dr_lon", "drift_east_m", "drift_north_m", "predicted_drift_east_m",
                      "predicted_drift_north_m", "predicted_drift_std_m", "em_iterations", "update_ms", "dr_source")
ORIGIN_METADATA_NAME = "driftnav.origin"
SCHEMAS = {"driftnav.Cycle": CYCLE_SCHEMA, "driftnav.Estimate": ESTIMATE_SCHEMA, "driftnav.Upload": UPLOAD_SCHEMA,
           TIMING_SCHEMA_NAME: TIMING_SCHEMA}


def cycle_record(index: int, surfaced, result, hyperparameters: dict) -> dict:
    """driftnav.Cycle from a detector `Surfaced` event and the estimator's CycleResult."""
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
        "em_iterations": int(result.em_iterations),
        "dr_source": surfaced.dr_source, "hyperparameters": {k: float(v) for k, v in hyperparameters.items()},
        "track": track_record(c),
    }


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
            partial: bool = False, forecast: dict | None = None) -> dict:
    """The summary JSON of `run`, `replay` and `demo --summary-json`, one format for all:
    `{"cycles", "hyperparameters", "uploads", "dropped", "partial"}` (+ `forecast` when known),
    each cycle with exactly SUMMARY_CYCLE_KEYS. `partial`: the run was interrupted."""
    out = {"cycles": [{k: c[k] for k in SUMMARY_CYCLE_KEYS} for c in cycles],
           "hyperparameters": {k: float(v) for k, v in hyperparameters.items()},
           "uploads": list(uploads), "dropped": list(dropped), "partial": bool(partial)}
    if forecast is not None:
        out["forecast"] = forecast
    return out


def origin_metadata(frame: LocalFrame) -> dict:
    """The "driftnav.origin" metadata record: the local ENU frame every east/north is relative to."""
    return {"lat_deg": float(frame.lat0_deg), "lon_deg": float(frame.lon0_deg)}


def field_grid_en_m(points_en_m: np.ndarray, margin_m: float = 5e3, n: int = 12) -> np.ndarray:
    """An n x n grid over the bounding box of `points_en_m` plus a margin."""
    lo, hi = points_en_m.min(axis=0) - margin_m, points_en_m.max(axis=0) + margin_m
    e, nn = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    return np.column_stack([e.ravel(), nn.ravel()])


def _lonlat(frame: LocalFrame, en: np.ndarray) -> list[list[float]]:
    lat, lon = frame.to_latlon(np.asarray(en, float).reshape(-1, 2))
    return [[float(a), float(b)] for a, b in zip(np.atleast_1d(lon), np.atleast_1d(lat))]


def field_geojson(frame: LocalFrame, grid_en_m: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> dict:
    """Arrows of the current on a grid: each a LineString from the point, scaled so the longest
    arrow spans ~0.8 grid cells, with the current and its std in the feature's properties."""
    spacing = float(np.min(np.ptp(grid_en_m, axis=0)) / max(1, int(math.sqrt(len(grid_en_m))) - 1)) or 1.0
    peak = float(np.max(np.hypot(mean[:, 0], mean[:, 1]))) or 1.0
    scale_s = 0.8 * spacing / peak
    features = []
    for p, w, c in zip(grid_en_m, mean, cov):
        std = np.sqrt(np.maximum(np.diag(c), 0.0))
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": _lonlat(frame, np.array([p, p + w * scale_s]))},
                         "properties": {"east_mps": float(w[0]), "north_mps": float(w[1]),
                                        "speed_mps": float(np.hypot(*w)), "std_east_mps": float(std[0]),
                                        "std_north_mps": float(std[1]), "arrow_scale_s": scale_s}})
    return {"type": "FeatureCollection", "features": features}


def tracks_geojson(frame: LocalFrame, cycle, result) -> dict:
    """One cycle's dead-reckoned track, corrected (EM) track, start and surfacing fixes."""
    def line(en, name, color):
        return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": _lonlat(frame, en)},
                "properties": {"name": name, "cycle": int(result.index), "style": {"color": color}}}

    def point(en, name):
        return {"type": "Feature", "geometry": {"type": "Point", "coordinates": _lonlat(frame, en)[0]},
                "properties": {"name": name, "cycle": int(result.index)}}

    step = max(1, len(cycle.dr_en_m) // 200)
    dr = np.vstack([cycle.dr_en_m[::step], cycle.dr_en_m[-1:]])
    return {"type": "FeatureCollection", "features": [
        line(dr, "dead-reckoned", "#888888"), line(result.trajectory_en_m, "corrected", "#1f77b4"),
        point(cycle.dr_en_m[0], "start fix"), point(cycle.fix_en_m, "surfacing fix")]}


def waypoints_geojson(intended_latlon: list[tuple[float, float]], aims: list[tuple[float, float]]) -> dict:
    """Intended waypoints and the compensated aim points sent to the autopilot."""
    feats = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
              "properties": {"name": "intended", "index": i}} for i, (lat, lon) in enumerate(intended_latlon)]
    feats += [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
               "properties": {"name": "compensated", "index": i}} for i, (lat, lon) in enumerate(aims)]
    return {"type": "FeatureCollection", "features": feats}
