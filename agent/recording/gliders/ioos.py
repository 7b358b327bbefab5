"""IOOS U.S. Glider DAC profile NetCDF (NetCDF 4) to time-stamped depth-averaged currents.

The Glider DAC profile template (NGDAC v2) stores, per profile file, scalars `time_uv`
(seconds since 1970-01-01T00:00:00Z), `lat_uv`, `lon_uv` (degrees) and `u`, `v` (m s-1): the
depth-averaged current over the underwater segment the profile belongs to, "calculated over
the entire underwater segment, which may consist of 1 or more dives". Every profile of a
segment repeats the same values, so they are kept once per (time_uv, u, v). Fill values
(`_FillValue`, usually -999 or NaN) mark segments without an estimate; they are dropped.
No drift integral is formed: each value is one current measurement at (time, place).

Needs the optional extra `ioos` (h5netcdf).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.core.geo import LocalFrame
from agent.recording.gliders.mission import CurrentMeasurements, GliderMission
from agent.recording.gliders.netcdf import h5netcdf as _h5netcdf, magic, variable_names
from agent.recording.gliders.units import si_factor, unit_text

UV_VARIABLES = ("time_uv", "lat_uv", "lon_uv", "u", "v")
UNIX_EPOCH_UNITS = ("seconds since 1970-01-01", "seconds since 1970-1-1")
DUPLICATE_DECIMALS = 6  # u, v equal to 1 µm/s (and time_uv to 1 µs) are the same segment's value


def is_ioos(path) -> bool:
    """True for a NetCDF 4 file with the IOOS depth-averaged current variables.

    Without the `ioos` extra the variables cannot be checked: any HDF5 file then counts, and
    opening it says which extra is missing.
    """
    if magic(path) != "hdf5":
        return False
    try:
        names = variable_names(path)
    except ImportError:
        return True
    return names is not None and set(UV_VARIABLES) <= names


def ioos_files(path) -> list[Path]:
    if isinstance(path, (list, tuple)):
        return [f for p in path for f in ioos_files(p)]
    p = Path(path)
    if p.is_dir():
        return [f for f in sorted(p.iterdir()) if f.is_file() and is_ioos(f)]
    return [p]


def _values(nc, name: str, path: Path) -> np.ndarray:
    var = nc.variables[name]
    data = np.asarray(var[...], dtype=np.float64).reshape(-1)
    fill = var.attrs.get("_FillValue")
    if fill is not None:
        data = np.where(data == float(np.asarray(fill).reshape(-1)[0]), np.nan, data)
    return data


def read_ioos(path) -> GliderMission:
    """All depth-averaged currents under `path` (a profile file, a folder of them, or a list)."""
    h5netcdf = _h5netcdf()
    files = ioos_files(path)
    if not files:
        raise ValueError(f"{path}: no IOOS glider profile files (NetCDF 4 with {', '.join(UV_VARIABLES)}) found")
    rows, vehicle = [], None
    for f in files:
        with h5netcdf.File(f, "r") as nc:
            missing = [v for v in UV_VARIABLES if v not in nc.variables]
            if missing:
                raise ValueError(f"{f}: not an IOOS glider profile file (missing {', '.join(missing)})")
            t_units = unit_text(nc.variables["time_uv"].attrs.get("units"))
            if t_units is None or not t_units.startswith(UNIX_EPOCH_UNITS):
                raise ValueError(f"{f}: time_uv units {t_units!r}, expected 'seconds since 1970-01-01...'")
            uv = [_values(nc, v, f) * si_factor(nc.variables[v].attrs.get("units"), "speed", variable=f"{f.name}:{v}")
                  for v in ("u", "v")]
            cols = [_values(nc, v, f) for v in ("time_uv", "lat_uv", "lon_uv")] + uv
            n = max(c.size for c in cols)
            rows.append(np.column_stack([np.broadcast_to(c, (n,)) for c in cols]))
            if vehicle is None:
                for key in ("platform_id", "glider", "id"):
                    if key in nc.attrs:
                        vehicle = str(nc.attrs[key])
                        break
    table = np.vstack(rows)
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
