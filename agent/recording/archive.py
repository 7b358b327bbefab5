"""The reprocessed archive as one xarray Dataset: every mission's surfacings, CF-1.8 and ACDD-1.3.

One row per surfacing (dimension `surfacing`), missions one after another, each in time order:
a CF discrete-sampling-geometry point collection (`featureType = "point"`, coordinates `time lat
lon` at the surfacing fix). Per row: the measured drift, the vehicle's own depth-averaged
current where its format logs one, driftnav's current at the fix after the dive and its
standard error, the next-dive forecast made before the fix with its predicted std and its
error, persistence's forecast and error, each ensemble member's weight, and a QC flag.
`VARIABLES` is the one table of names, units and meanings; docs/archive.md explains them.

Pure: tables in, a Dataset out (xarray, the `archive` extra, is imported on first use); the
creation time comes in as an argument.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass, field

import numpy as np

from agent.recording.skill import RADIUS_95

UNIX_EPOCH_UNITS = "seconds since 1970-01-01T00:00:00+00:00"   # as xarray writes it
# QC flag, after the QARTOD convention (1 pass, 2 not evaluated, 3 suspect, 4 fail).
QC_PASS, QC_NOT_EVALUATED, QC_SUSPECT, QC_FAIL = 1, 2, 3, 4
QC_MEANINGS = "pass not_evaluated suspect fail"
WEIGHT_VARIABLE_PREFIX = "weight_"
_VEL, _MEASURE, _MODEL, _QUALITY, _AUX = ("eastward_sea_water_velocity", "physicalMeasurement", "modelResult",
                                          "qualityInformation", "auxiliaryInformation")

_NORTH = "northward_sea_water_velocity"
# name -> (units or None, long_name, standard_name or None, coverage_content_type)
VARIABLES: dict[str, tuple[str | None, str, str | None, str]] = {
    "time": (UNIX_EPOCH_UNITS, "time of the surfacing GPS fix", "time", "coordinate"),
    "lat": ("degrees_north", "latitude of the surfacing GPS fix", "latitude", "coordinate"),
    "lon": ("degrees_east", "longitude of the surfacing GPS fix", "longitude", "coordinate"),
    "mission": (None, "mission (deployment) the surfacing belongs to", None, _AUX),
    "vehicle": (None, "vehicle name as its log gives it", "platform_name", _AUX),
    "dive": (None, "the vehicle's own name for the dive (dive number, Slocum segment; else the cycle index)", None,
             _AUX),
    "log_format": (None, "format of the mission's log: seaglider, slocum, ioos or mavlink", None, _AUX),
    "dive_start_time": (UNIX_EPOCH_UNITS, "start of the dive (the last fix before it): the reference time of the "
                                          "dive's forecasts, made from the dives before it",
                        "forecast_reference_time", _AUX),
    "drift_current_east": ("m s-1", "depth-averaged current east from the measured drift: (surfacing fix minus "
                                    "the dead-reckoned end of the dive) / dive duration", _VEL, _MEASURE),
    "drift_current_north": ("m s-1", "depth-averaged current north from the measured drift: (surfacing fix minus "
                                     "the dead-reckoned end of the dive) / dive duration", _NORTH, _MEASURE),
    "vehicle_current_east": ("m s-1", "the vehicle's own depth-averaged current east for this dive", _VEL, _MEASURE),
    "vehicle_current_north": ("m s-1", "the vehicle's own depth-averaged current north for this dive", _NORTH,
                              _MEASURE),
    "current_east": ("m s-1", "driftnav's depth-averaged current east at the fix, after this dive", _VEL, _MODEL),
    "current_north": ("m s-1", "driftnav's depth-averaged current north at the fix, after this dive", _NORTH,
                      _MODEL),
    "current_east_std": ("m s-1", "standard error of current_east", f"{_VEL} standard_error", _QUALITY),
    "current_north_std": ("m s-1", "standard error of current_north", f"{_NORTH} standard_error", _QUALITY),
    "forecast_current_east": ("m s-1", "driftnav's forecast of this dive's depth-averaged current east, made before "
                                       "its fix (forecast drift / dive duration)", _VEL, _MODEL),
    "forecast_current_north": ("m s-1", "driftnav's forecast of this dive's depth-averaged current north, made "
                                        "before its fix (forecast drift / dive duration)", _NORTH, _MODEL),
    "forecast_current_east_std": ("m s-1", "predicted standard error of forecast_current_east",
                                  f"{_VEL} standard_error", _QUALITY),
    "forecast_current_north_std": ("m s-1", "predicted standard error of forecast_current_north",
                                   f"{_NORTH} standard_error", _QUALITY),
    "forecast_error": ("m", "distance between driftnav's forecast of the dive's drift and the measured drift", None,
                       _QUALITY),
    "persistence_current_east": ("m s-1", "persistence forecast east: the previous dive's drift_current_east", _VEL,
                                 _MODEL),
    "persistence_current_north": ("m s-1", "persistence forecast north: the previous dive's drift_current_north",
                                  _NORTH, _MODEL),
    "persistence_error": ("m", "distance between the persistence forecast of the dive's drift (the previous dive's "
                               "drift current times this dive's duration) and the measured drift", None, _QUALITY),
    "qc_flag": (None, "quality flag of the surfacing's estimate", "aggregate_quality_flag", _QUALITY),
}
STRINGS = ("mission", "vehicle", "dive", "log_format")
TIMES = ("time", "dive_start_time")
COORDINATES = ("time", "lat", "lon")
# the per-row numbers a mission's table holds (the strings are one per mission)
NUMBERS = tuple(n for n in VARIABLES if n not in STRINGS and n != "qc_flag")
QC_PARENTS = ("current_east", "current_north", "forecast_current_east", "forecast_current_north")


@dataclass
class SurfacingTable:
    """One mission's surfacings: `columns` holds every name of NUMBERS (Unix seconds for the
    times), `dives` the vehicle's names, `accepted` whether the estimator took the dive,
    `weights` each ensemble member's weight (NaN where not accepted)."""

    mission: str
    vehicle: str
    log_format: str
    method: str
    columns: dict[str, np.ndarray]    # NUMBERS
    dives: list[str]
    accepted: np.ndarray
    weights: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.dives)


def qc_flags(accepted, columns: dict) -> np.ndarray:
    """The QC flag of each row: fail where the estimator refused the dive (no estimate), not
    evaluated where there was no forecast to check the drift against (a mission's first dive),
    suspect where the drift lies outside the forecast's 95 % region (RADIUS_95 x its per-axis
    std sqrt(trace(cov) / 2): the drift, or the model, is off), else pass."""
    err = np.asarray(columns["forecast_error"], dtype=np.float64)
    duration_s = np.asarray(columns["time"], dtype=np.float64) - columns["dive_start_time"]
    std = duration_s * np.sqrt(0.5 * (np.square(columns["forecast_current_east_std"])
                                      + np.square(columns["forecast_current_north_std"])))
    flags = np.full(err.shape, QC_PASS, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        flags[err > RADIUS_95 * std] = QC_SUSPECT
    flags[~np.isfinite(err)] = QC_NOT_EVALUATED
    flags[~np.asarray(accepted, dtype=bool)] = QC_FAIL
    return flags


def weight_variable(member: str) -> str:
    """The variable name of an ensemble member's weight (CF names take no '-')."""
    return WEIGHT_VARIABLE_PREFIX + member.replace("-", "_")


def _iso(unix_s: float) -> str:
    return datetime.datetime.fromtimestamp(unix_s, datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _duration(seconds: float) -> str:
    """ISO 8601 duration, to the second (P1DT2H3M4S)."""
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    clock = "".join(f"{v}{u}" for v, u in ((h, "H"), (m, "M"), (s, "S")) if v)
    return "P" + (f"{d}D" if d else "") + (f"T{clock}" if clock else "" if d else "T0S")


DEFAULT_ATTRS = {
    "title": "Ocean currents from glider and AUV surfacing drifts, reprocessed by driftnav",
    "summary": ("Per surfacing of each mission: the drift measured between the vehicle's dead reckoning and its "
                "GPS fix, the vehicle's own depth-averaged current where its log has one, driftnav's estimate of "
                "the depth-averaged current at the fix with its standard error, and the next-dive drift forecast "
                "made before the fix, scored against the measured drift and against persistence."),
    "keywords": ("ocean currents, depth-averaged current, sea water velocity, underwater glider, AUV, dead "
                 "reckoning, GPS, Gaussian process, forecast skill"),
    "keywords_vocabulary": "none: free text",
    "standard_name_vocabulary": "CF Standard Name Table v93",   # the names are checked against it
    "Conventions": "CF-1.8, ACDD-1.3",
    "featureType": "point",
    "cdm_data_type": "Point",
    "processing_level": "L2: surfacing drifts from vehicle logs, currents estimated by driftnav",
    "source": "vehicle logs (glider logs, MAVLink recordings) replayed through driftnav",
    "references": ("Lee et al., Online Estimation of Ocean Current from Sparse GPS Data for Underwater Vehicles, "
                   "ICRA 2019"),
    "comment": ("Made by driftnav reprocess: each mission replayed through driftnav's estimator (see method); "
                "positions and times are the surfacing fixes, at the sea surface; the currents are averages over "
                "each dive's depth range, which the archive does not carry."),
    "license": "the input missions' licences apply (see each mission's provenance)",
    "platform": "underwater glider or AUV",
    "platform_vocabulary": "none: free text",
    "instrument": "GPS receiver; vehicle dead reckoning",
    "instrument_vocabulary": "none: free text",
    "geospatial_lat_units": "degrees_north",
    "geospatial_lon_units": "degrees_east",
    "geospatial_bounds_crs": "EPSG:4326",
}
# What only the publisher of an archive can say (ACDD recommends them): given with --attr.
PUBLISHER_ATTRS = ("id", "naming_authority", "creator_name", "creator_email", "creator_url", "institution",
                   "project", "publisher_name", "publisher_email", "publisher_url", "acknowledgement")


def archive_dataset(tables: list[SurfacingTable], *, created_unix_s: float, history: str = "",
                    failed: dict[str, str] | None = None, attrs: dict | None = None):
    """One xarray Dataset of every table's rows (module docstring). `failed`: mission -> reason,
    kept in the `failed_missions` attribute; `attrs` override the global attributes (ACDD's
    creator, institution, license, ...). ValueError when the tables hold no surfacing."""
    import xarray as xr

    tables = [t for t in tables if len(t)]
    if not tables:
        raise ValueError("no surfacing in any mission: nothing to archive")
    cols = {n: np.concatenate([np.asarray(t.columns[n], dtype=np.float64) for t in tables]) for n in NUMBERS}
    members = list(dict.fromkeys(m for t in tables for m in t.weights))
    accepted = np.concatenate([np.asarray(t.accepted, dtype=bool) for t in tables])
    sizes = [len(t) for t in tables]
    data: dict = {name: np.repeat(np.array([getattr(t, name) for t in tables], dtype=object), sizes)
                  for name in ("mission", "vehicle", "log_format")}
    data["dive"] = np.array([d for t in tables for d in t.dives], dtype=object)
    data |= cols
    data["qc_flag"] = qc_flags(accepted, cols)
    order = np.argsort(cols["time"], kind="stable")      # one time axis for the collection
    data = {k: np.asarray(v)[order] for k, v in data.items()}
    ds = xr.Dataset()
    for name, values in data.items():
        units, long_name, standard_name, content = VARIABLES[name]
        va = {"long_name": long_name, "coverage_content_type": content}
        if standard_name:
            va["standard_name"] = standard_name
        if name in TIMES:
            values = (np.asarray(values) * 1e9).astype("datetime64[ns]")
        elif units:
            va["units"] = units
        ds[name] = xr.Variable(("surfacing",), values, va)
    for m in members:
        w = np.concatenate([np.asarray(t.weights.get(m, np.full(len(t), np.nan)), dtype=np.float64)
                            for t in tables])[order]
        ds[weight_variable(m)] = xr.Variable(("surfacing",), w, {
            "long_name": f"weight of the ensemble member {m!r} after this dive was scored (the next dive's forecast "
                         f"uses it)", "units": "1", "coverage_content_type": _MODEL, "ensemble_member": m,
            "valid_min": 0.0, "valid_max": 1.0})
    qc = ds["qc_flag"]
    qc.attrs.update({"flag_values": np.array([QC_PASS, QC_NOT_EVALUATED, QC_SUSPECT, QC_FAIL], dtype=np.int8),
                     "flag_meanings": QC_MEANINGS, "valid_min": np.int8(QC_PASS), "valid_max": np.int8(QC_FAIL),
                     "comment": (f"fail: the estimator refused the dive (no estimate); not_evaluated: no forecast "
                                 f"to check it against (a mission's first dive); suspect: the measured drift is "
                                 f"more than {RADIUS_95} predicted stds (per axis, sqrt(trace(cov) / 2)) from the "
                                 f"forecast: outside its 95 % region; pass otherwise")})
    for name in QC_PARENTS:
        ds[name].attrs["ancillary_variables"] = "qc_flag"
    for name in ("current_east", "current_north"):
        ds[name].attrs["ancillary_variables"] = f"{name}_std qc_flag"
    for name in TIMES:
        ds[name].encoding.update({"units": UNIX_EPOCH_UNITS, "calendar": "standard", "dtype": "float64"})
    for name in ds.data_vars:
        if ds[name].dtype.kind == "f":
            ds[name].encoding["_FillValue"] = np.nan
    ds = ds.set_coords(list(COORDINATES))
    ds.attrs = _global_attrs(tables, cols, created_unix_s, history, failed or {}) | dict(attrs or {})
    return ds


def _global_attrs(tables, cols: dict, created_unix_s: float, history: str, failed: dict) -> dict:
    lat, lon, t = cols["lat"], cols["lon"], cols["time"]
    lat0, lat1, lon0, lon1 = (float(np.nanmin(lat)), float(np.nanmax(lat)), float(np.nanmin(lon)),
                              float(np.nanmax(lon)))
    t0, t1 = float(np.nanmin(t)), float(np.nanmax(t))
    methods = list(dict.fromkeys(tb.method for tb in tables))
    created = _iso(created_unix_s)
    out = dict(DEFAULT_ATTRS)
    out.update({
        "method": "; ".join(methods),
        "date_created": created, "date_modified": created, "date_issued": created, "date_metadata_modified": created,
        "history": f"{created} {history}".strip(),
        "time_coverage_start": _iso(t0), "time_coverage_end": _iso(t1), "time_coverage_duration": _duration(t1 - t0),
        "time_coverage_resolution": _duration(_median_interval_s(tables)),
        "geospatial_lat_min": lat0, "geospatial_lat_max": lat1, "geospatial_lon_min": lon0, "geospatial_lon_max": lon1,
        "geospatial_bounds": _bounds_wkt(lat0, lat1, lon0, lon1),
        "missions": ", ".join(tb.mission for tb in tables),
        "failed_missions": "; ".join(f"{m}: {why}" for m, why in failed.items()),
    })
    return out


def _median_interval_s(tables) -> float:
    """The median time between one surfacing and the next of the same mission (0 with one each)."""
    gaps = np.concatenate([np.diff(np.sort(np.asarray(t.columns["time"], dtype=np.float64))) for t in tables])
    return float(np.median(gaps)) if gaps.size else 0.0


def _bounds_wkt(lat0: float, lat1: float, lon0: float, lon1: float) -> str:
    """The bounding box as WKT (ACDD geospatial_bounds; EPSG:4326 order: latitude, longitude)."""
    if math.isclose(lat0, lat1) and math.isclose(lon0, lon1):
        return f"POINT ({lat0:.6f} {lon0:.6f})"
    ring = ((lat0, lon0), (lat1, lon0), (lat1, lon1), (lat0, lon1), (lat0, lon0))
    return "POLYGON ((" + ", ".join(f"{a:.6f} {b:.6f}" for a, b in ring) + "))"
