"""How the agent core's decisions are written down: its records, map layers and metadata (pure).

`AgentCore` decides what happened (a cycle's estimate, an upload attempt, a GPS fix worth
keeping, the field after measurements or another vehicle's dive); this module builds what the
recording, the status page and Foxglove get of it, from the schemas and builders of
`agent.recording.channels` and `agent.recording.foxglove`. The core wraps each entry as its
driver's action (`Record(*entry)`, `AddMetadata(*metadata)`) and never builds a record itself.

An entry is `(topic, schema name, record)` or, for a record stamped with the autopilot's time,
`(topic, schema name, record, publish_ns)`: the arguments of `Recorder.record`, in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.recording import channels, foxglove
from agent.recording.channels import summary  # noqa: F401 (the summary JSON is built here too)

AUTOPILOT_METADATA_NAME = "driftnav.autopilot"


@dataclass(frozen=True)
class CycleShown:
    """What one estimated cycle becomes: the summary's row for it (without the ~100 kB track,
    which goes to the recording only), the operator's line, and the records in order."""

    row: dict
    text: str
    entries: list


def origin(frame) -> tuple[str, dict]:
    """The frame origin's metadata (name, data)."""
    return channels.ORIGIN_METADATA_NAME, channels.origin_metadata(frame)


def autopilot(identity) -> tuple[str, dict]:
    """The autopilot's identity as metadata (name, data)."""
    return AUTOPILOT_METADATA_NAME, identity.to_metadata()


def timing(job: str, index: int, elapsed_ms: float | None, **extra) -> tuple:
    """What the host measured of one estimation job (the /timing channel)."""
    obj = {"job": job, "index": index, "elapsed_ms": float(elapsed_ms) if elapsed_ms is not None else None}
    return channels.TOPIC_TIMING, channels.TIMING_SCHEMA_NAME, obj | extra


def cycle(index: int, up, frame, unix_offset_s: float | None, elapsed_ms: float | None) -> CycleShown:
    """One accepted cycle's update (`UpdateResult` `up`): its timing record, and with a frame its
    Cycle and Estimate records, the field and the cycle's tracks."""
    c = up.surfaced.cycle
    rec = channels.cycle_record(index, up.surfaced, up.result, up.hyperparameters, unix_offset_s)
    spent = elapsed_ms if elapsed_ms is not None else up.result.update_ms
    row = {k: v for k, v in rec.items() if k != "track"} | {"update_ms": round(float(spent), 3)}
    std = np.sqrt(np.maximum(np.diag(up.current_cov), 0.0))
    mean = up.current_mean
    pred_err = math.hypot(*(up.result.predicted_drift_en_m - c.drift_en_m))
    weights = rec["weights"]
    models = ("; models " + ", ".join(f"{m} {w:.2f}" for m, w in weights.items())) if weights else ""
    text = (f"estimate updated (cycle {index}): current at vehicle E {mean[0]:+.3f} N {mean[1]:+.3f} m/s "
            f"(± {std[0]:.3f}, {std[1]:.3f}); drift {math.hypot(*c.drift_en_m):.0f} m, forecast off by "
            f"{pred_err:.0f} m (± {rec['predicted_drift_std_m']:.0f}); EM {up.result.em_iterations} it{models}")
    entries = [timing("update", index, elapsed_ms, update_ms=float(up.result.update_ms))]
    if frame is not None:
        entries.append((channels.TOPIC_CYCLE, "driftnav.Cycle", rec))
        estimate = channels.estimate_record(index, frame, c, mean, std)
        entries.append((channels.TOPIC_ESTIMATE, "driftnav.Estimate", estimate))
        entries.append(field(frame, up.grid_en_m, up.grid_mean, up.grid_cov))
        tracks = channels.tracks_geojson(frame, c, up.result)
        entries.append((channels.TOPIC_TRACKS, foxglove.GEOJSON, foxglove.geojson(tracks)))
    return CycleShown(row, text, entries)


def field(frame, grid_en_m, mean, cov) -> tuple:
    """The current estimated on a grid, as the map's arrows and ellipses."""
    return channels.TOPIC_FIELD, foxglove.GEOJSON, foxglove.geojson(channels.field_geojson(frame, grid_en_m, mean, cov))


def upload(frame, outcome, intended_latlon: list[tuple[float, float]]) -> tuple[dict, list]:
    """One attempt at landing a compensated plan (the scheduler's `UploadOutcome`): its Upload
    record, and the map's intended and compensated waypoints."""
    rec = channels.upload_record(frame, outcome.plan, float(outcome.time_s), outcome.ok, outcome.reason,
                                 int(outcome.attempt), bool(outcome.gave_up))
    aims = rec["aims"]
    return rec, [(channels.TOPIC_UPLOAD, "driftnav.Upload", rec),
                 (channels.TOPIC_INTENDED, foxglove.GEOJSON, foxglove.geojson(
                     channels.intended_waypoints_geojson(intended_latlon))),
                 (channels.TOPIC_COMPENSATED, foxglove.GEOJSON, foxglove.geojson(
                     channels.compensated_waypoints_geojson([(a["target_lat"], a["target_lon"]) for a in aims],
                                                            [(a["aim_lat"], a["aim_lon"]) for a in aims])))]


def fleet_dive(dive) -> tuple:
    """Another vehicle's dive as it was taken in (a replay feeds it at the same point)."""
    return channels.TOPIC_FLEET, "driftnav.FleetDive", dive.to_dict()


def gps_fix(stamp_ns: int, lat_deg: float, lon_deg: float, alt_m: float, std_m: float | None,
            publish_ns: int | None) -> tuple:
    """A 3-D GPS fix as a LocationFix, stamped with the autopilot's time."""
    return (channels.TOPIC_GPS, foxglove.LOCATION_FIX,
            foxglove.location_fix(stamp_ns, lat_deg, lon_deg, alt_m, "gps", std_m, std_m), publish_ns)


def dr_position(stamp_ns: int, lat_deg: float, lon_deg: float, alt_m: float, publish_ns: int | None) -> tuple:
    """The autopilot's dead-reckoned position as a LocationFix, stamped with the autopilot's time."""
    return (channels.TOPIC_DR, foxglove.LOCATION_FIX,
            foxglove.location_fix(stamp_ns, lat_deg, lon_deg, alt_m, "dead_reckoning", None, None), publish_ns)
