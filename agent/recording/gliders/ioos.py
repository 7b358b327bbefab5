"""IOOS U.S. Glider DAC profile NetCDF (NetCDF 4 or 3) to time-stamped depth-averaged currents.

The Glider DAC profile template (NGDAC v2) stores, per profile file, scalars `time_uv` (a CF
time: `seconds since 1970-01-01T00:00:00Z` in the template, any CF epoch and calendar here),
`lat_uv`, `lon_uv` (degrees) and `u`, `v` (m s-1): the depth-averaged current over the
underwater segment the profile belongs to, "calculated over the entire underwater segment,
which may consist of 1 or more dives". Every profile of a segment repeats the same values, so
they are kept once per (time_uv, u, v). Fill values (`_FillValue`, usually -999 or NaN) mark
segments without an estimate; they are dropped. No drift integral is formed: each value is one
current measurement at (time, place).

NetCDF 3 needs nothing beyond scipy; NetCDF 4 needs the optional extra `netcdf4` (h5py).
"""

from __future__ import annotations

import numpy as np

from agent.core.geo import LocalFrame
from agent.recording.gliders.mission import CurrentMeasurements, GliderMission
from agent.recording.gliders.netcdf import netcdf_files, open_netcdf, variable_names
from agent.recording.gliders.units import si_factor, unix_time_s

UV_VARIABLES = ("time_uv", "lat_uv", "lon_uv", "u", "v")
DUPLICATE_DECIMALS = 6  # u, v equal to 1 µm/s (and time_uv to 1 µs) are the same segment's value
VEHICLE_ATTRIBUTES = ("platform_id", "glider", "id")


def is_ioos(path) -> bool:
    """True for a NetCDF (4 or 3) file with the IOOS depth-averaged current variables
    (NetCDF4Unreadable for NetCDF 4 without h5py)."""
    names = variable_names(path)
    return names is not None and set(UV_VARIABLES) <= names


def _profile(f) -> tuple[np.ndarray, str | None]:
    """One profile file's rows (time_uv in Unix s, lat_uv, lon_uv, u, v in m/s) and its vehicle."""
    with open_netcdf(f) as nc:
        missing = [v for v in UV_VARIABLES if v not in nc.names]
        if missing:
            raise ValueError(f"{f}: not an IOOS glider profile file (missing {', '.join(missing)})")
        attrs = {v: nc.attrs(v) for v in UV_VARIABLES}
        t = attrs["time_uv"]
        cols = [unix_time_s(np.asarray(nc.read("time_uv")).reshape(-1), t.get("units"), t.get("calendar"),
                            variable=f"{f.name}:time_uv")]
        cols += [np.asarray(nc.read(v)).reshape(-1) for v in ("lat_uv", "lon_uv")]
        cols += [np.asarray(nc.read(v)).reshape(-1) * si_factor(attrs[v].get("units"), "speed", variable=f"{f.name}:{v}")
                 for v in ("u", "v")]
        vehicle = next((str(a) for a in map(nc.global_attr, VEHICLE_ATTRIBUTES) if a is not None), None)
    n = max(c.size for c in cols)
    return np.column_stack([np.broadcast_to(c, (n,)) for c in cols]), vehicle


# The IOOS archive gives no error for its depth-averaged currents; a glider's DAC comes from its
# flight model and two fixes, good to a few cm/s (Seaglider basestations report 1-3 cm/s).
DAC_STD_MPS = 0.03


def read_ioos(path) -> GliderMission:
    """All depth-averaged currents under `path` (a profile file, a folder of them, or a list)."""
    files = netcdf_files(path, is_ioos)
    if not files:
        raise ValueError(f"{path}: no IOOS glider profile files (NetCDF with {', '.join(UV_VARIABLES)}) found")
    profiles = [_profile(f) for f in files]
    vehicle = next((v for _, v in profiles if v), None)
    table = np.vstack([rows for rows, _ in profiles])
    ok = np.all(np.isfinite(table), axis=1)
    table = table[ok]
    if not table.size:
        raise ValueError(f"{path}: no finite depth-averaged current (time_uv, lat_uv, lon_uv, u, v) in {len(files)} files")
    _, first = np.unique(np.round(table[:, [0, 3, 4]], DUPLICATE_DECIMALS), axis=0, return_index=True)
    table = table[np.sort(first)]
    table = table[np.argsort(table[:, 0], kind="stable")]
    frame = LocalFrame(table[0, 1], table[0, 2])
    meas = CurrentMeasurements(time_s=table[:, 0], lat_deg=table[:, 1], lon_deg=table[:, 2],
                               en_m=frame.to_en_m(table[:, 1], table[:, 2]), current_en_mps=table[:, 3:5])
    notes = (f"{len(meas)} depth-averaged currents from {len(files)} profile files "
             f"({int((~ok).sum())} fill rows dropped, repeats of one segment kept once)",
             "each current is a point measurement at (time_uv, lat_uv, lon_uv); no drift integral")
    return GliderMission(format="ioos", vehicle=vehicle or "glider", frame=frame, measurements=meas, assumptions=notes)
