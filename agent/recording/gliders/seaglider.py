"""Seaglider basestation per-dive NetCDF (`pSSSDDDD.nc`) to driftnav dives.

NetCDF 3 (older basestations; read with scipy) or NetCDF 4 (basestation 3; needs h5py). Only
the variables below are read (NEEDED), not the ~570 a basestation file holds.

What the basestation writes (MakeDiveProfiles.py and BaseNetCDF.py of the UW basestation3):
- `log_gps_time/lat/lon` (dimension `gps_info`, 3 rows, decimal degrees, CF times): row 0
  is GPS1 (first surface fix before the dive), row 1 GPS2 (the last fix before the dive,
  where the flight model's displacement starts), row 2 GPS (the first fix after the dive).
  `log_gps_hpe` is each fix's horizontal position error in metres (0 when unknown).
- `east_displacement`/`north_displacement` (metres, on the CTD results grid, time `ctd_time`)
  are *per-sample* through-water displacements from the hydrodynamic model
  (`compute_displacements`: `cm2m * horz_speed * cos/sin(true heading) * delta_time`); the
  `_gsm` variants come from the glide-slope model. The basestation's own depth-averaged
  current is `(GPS - GPS2 - sum(displacement)) / flight-and-surface-manoeuvre time`, so its
  through-water track starts at GPS2 and its drift ends at the GPS fix.
- `horz_speed` is in **cm/s**, `eng_head` the magnetic heading (degrees, on the `time`
  grid), `log_gps_magvar` the magnetic variation (degrees, positive east).
- `depth_avg_curr_east/north` (m/s) with `depth_avg_curr_error` (m/s); `surface_curr_east/
  north` in **cm/s** (drift between GPS1 and GPS2).
- QC flags are one character each (`1` good ... `4` bad): a dive whose `GPS2_qc` or `GPSE_qc`
  is bad is skipped; with `hdm_qc` bad the glide-slope displacements are preferred.
Units are taken from each variable's `units` attribute (times by their CF units and calendar);
the spellings above are only the fallback when a file lacks the attribute (and that is
recorded as an assumption). The displacements are along true east/north where the glider is:
the track is laid out in GPS2's own tangent plane and then taken to the mission's frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.recording.exceptions import NoDives
from agent.recording.gliders.mission import GliderDive, GliderMission, displaced_en_m
from agent.recording.gliders.netcdf import netcdf_files, open_netcdf, variable_names
from agent.recording.gliders.units import si_factor, unit_text, unix_time_s

GPS1_ROW, GPS2_ROW, GPS_ROW = 0, 1, 2
QC_BAD = 4  # basestation QC.py: "untrustworthy and irreparable"
DEFAULT_FIX_STD_M = 10.0  # when log_gps_hpe is 0/absent: a typical modern GPS fix (the Cycle default)
# The basestation's documented units, used only when a variable has no `units` attribute.
DOCUMENTED_UNITS = {"horz_speed": "cm/s", "surface_curr_east": "cm/s", "surface_curr_north": "cm/s",
                    "depth_avg_curr_east": "m/s", "depth_avg_curr_north": "m/s", "depth_avg_curr_error": "m/s",
                    "east_displacement": "meters", "north_displacement": "meters",
                    "east_displacement_gsm": "meters", "north_displacement_gsm": "meters",
                    "eng_head": "degrees", "log_gps_magvar": "degrees", "log_gps_hpe": "meters"}
DOCUMENTED_TIME_UNITS = "seconds since 1970-1-1 00:00:00"
DISPLACEMENT_SOURCES = (("east_displacement", "north_displacement", "hydrodynamic model"),
                        ("east_displacement_gsm", "north_displacement_gsm", "glide-slope model"))
GPS_VARIABLES = ("log_gps_time", "log_gps_lat", "log_gps_lon")
TIME_VARIABLES = ("ctd_time", "time")
QC_FLAGS = ("GPS2_qc", "GPSE_qc", "hdm_qc")
# The per-sample variables the track is built from; each needs the time of its grid.
SAMPLED = ("east_displacement", "north_displacement", "east_displacement_gsm", "north_displacement_gsm",
           "horz_speed", "eng_head")
# Everything the reader uses: the only variables it reads of the ~570 a basestation file holds.
NEEDED = GPS_VARIABLES + TIME_VARIABLES + QC_FLAGS + tuple(DOCUMENTED_UNITS) + ("eng_head",)
GLOBAL_ATTRIBUTES = ("dive_number", "platform_id", "glider")


class _Dive:
    """The variables a dive file holds of NEEDED (read once, the file closed again), times in
    Unix seconds by their CF units, and the time of every sample grid the track uses."""

    def __init__(self, path: Path, notes: list[str]):
        self.path = path
        self.notes = notes
        self.vars: dict = {}
        self._times: dict = {}
        with open_netcdf(path) as nc:
            for name in NEEDED:
                if name in nc.names:
                    self.vars[name] = self._decoded(name, nc.read(name), nc.dims(name), nc.attrs(name))
            self.globals = {a: nc.global_attr(a) for a in GLOBAL_ATTRIBUTES}
            for dims in {self.vars[n][1] for n in SAMPLED if n in self.vars}:
                self._times[dims] = self._grid_time(nc, dims)

    def _decoded(self, name: str, data, dims: tuple, attrs: dict) -> tuple:
        """(data, dims, attrs), a time variable's data turned into Unix seconds by its units."""
        if name not in TIME_VARIABLES + GPS_VARIABLES[:1] and " since " not in str(unit_text(attrs.get("units"))):
            return data, dims, attrs
        units = attrs.get("units")
        if units is None:
            units = DOCUMENTED_TIME_UNITS
            note = f"{name} has no units attribute: taken as {units} (basestation convention)"
            if note not in self.notes:
                self.notes.append(note)
        return unix_time_s(data, units, attrs.get("calendar"), variable=f"{self.path.name}:{name}"), dims, attrs

    def _grid_time(self, nc, dims: tuple) -> np.ndarray | None:
        """Unix seconds of the grid `dims`: ctd_time or time, else any variable there whose units
        are a CF time (found from the metadata alone); None when there is none."""
        for name in TIME_VARIABLES:
            if name in self.vars and self.vars[name][1] == dims:
                return self.vars[name][0]
        for name in sorted(nc.names - set(self.vars)):
            attrs = nc.attrs(name)
            if " since " in str(unit_text(attrs.get("units"))) and nc.dims(name) == dims:
                return self._decoded(name, nc.read(name), dims, attrs)[0]
        return None

    def has(self, name: str) -> bool:
        return name in self.vars and isinstance(self.vars[name][0], np.ndarray)

    def qc(self, name: str) -> int | None:
        """A basestation QC flag (stored as one character, e.g. '1' good, '4' bad); None if absent."""
        text = self.vars.get(name, (None,))[0]
        return int(text) if isinstance(text, str) and text.isdigit() else None

    def raw(self, name: str) -> np.ndarray:
        if not self.has(name):
            raise ValueError(f"{self.path}: Seaglider variable {name!r} is missing")
        return self.vars[name][0]

    def si(self, name: str, kind: str) -> np.ndarray:
        """Values of `name` in SI (speeds m/s, lengths m, angles degrees) by its `units` attribute."""
        units = unit_text(self.vars[name][2].get("units")) if self.has(name) else None
        if units is None:
            units = DOCUMENTED_UNITS[name]
            note = f"{name} has no units attribute: taken as {units} (basestation convention)"
            if note not in self.notes:
                self.notes.append(note)
        return self.raw(name) * si_factor(units, kind, variable=f"{self.path.name}:{name}")

    def time_for(self, name: str) -> np.ndarray:
        """Unix seconds of the grid `name` lives on (a time variable of the same dimension)."""
        dims = self.vars[name][1]
        if self._times.get(dims) is None:
            raise ValueError(f"{self.path}: no time variable on the dimension {dims} of {name!r}")
        return self._times[dims]

    def attr(self, name: str):
        value = self.globals.get(name)
        return value.strip() if isinstance(value, str) else value


def is_seaglider(path) -> bool:
    """True when `path` is a NetCDF (3 or 4) file holding a Seaglider dive's GPS log
    (NetCDF4Unreadable for NetCDF 4 without h5py)."""
    names = variable_names(path)
    return names is not None and set(GPS_VARIABLES) <= names


def _through_water_en_m(d: _Dive, t_start: float, t_end: float) -> tuple[np.ndarray, np.ndarray, str, np.ndarray]:
    """Sample times in (t_start, t_end), the cumulative through-water east/north there, the source
    used, and the dive's total through-water displacement."""
    sources = DISPLACEMENT_SOURCES
    if d.qc("hdm_qc") == QC_BAD:  # the hydrodynamic model did not converge: prefer glide-slope
        sources = sources[::-1]
    for east, north, what in sources:
        if d.has(east) and d.has(north):
            t = d.time_for(east)
            step = np.column_stack([d.si(east, "length"), d.si(north, "length")])
            source = f"{east}/{north} ({what})"
            break
    else:
        if not (d.has("horz_speed") and d.has("eng_head")):
            raise ValueError(f"{d.path}: no through-water track (need east/north_displacement[_gsm] "
                             "or horz_speed with eng_head)")
        t = d.time_for("horz_speed")
        speed = d.si("horz_speed", "speed")
        head_t = d.time_for("eng_head")
        magvar = d.si("log_gps_magvar", "angle_deg")[GPS2_ROW] if d.has("log_gps_magvar") else 0.0
        if not d.has("log_gps_magvar"):
            d.notes.append(f"{d.path.name}: no log_gps_magvar: eng_head taken as true heading")
        # Heading interpolated on the unit circle so 359 -> 1 deg does not pass through 180.
        h = np.radians(d.si("eng_head", "angle_deg") + (0.0 if np.isnan(magvar) else magvar))
        ok = np.isfinite(h) & np.isfinite(head_t)
        s = np.interp(t, head_t[ok], np.sin(h[ok]))
        c = np.interp(t, head_t[ok], np.cos(h[ok]))
        dt = np.zeros_like(t)
        dt[1:] = np.diff(t)
        step = np.column_stack([s, c]) / np.hypot(s, c)[:, None] * (speed * dt)[:, None]
        source = "horz_speed x eng_head (+ magnetic variation)"
    step = np.nan_to_num(step)  # the basestation counts an unknown speed as no motion
    keep = np.isfinite(t) & (t > t_start) & (t < t_end)
    cum = np.cumsum(np.where(np.isfinite(t)[:, None], step, 0.0), axis=0)
    return t[keep], cum[keep], source, cum[-1] if cum.size else np.zeros(2)


def _fix_std_m(d: _Dive, row: int) -> float:
    if d.has("log_gps_hpe"):
        hpe = d.si("log_gps_hpe", "length")[row]
        if np.isfinite(hpe) and hpe > 0.0:
            return float(hpe)
    return DEFAULT_FIX_STD_M


def _pair(d: _Dive, east: str, north: str, kind: str = "speed") -> np.ndarray | None:
    if not (d.has(east) and d.has(north)):
        return None
    v = np.array([d.si(east, kind).reshape(-1)[0], d.si(north, kind).reshape(-1)[0]])
    return v if np.all(np.isfinite(v)) else None


def read_seaglider(path) -> GliderMission:
    """Every dive under `path` (a file, a folder, or a list of either) as a GliderDive, in dive
    order (by GPS2 time), in one frame. ValueError when no file holds a usable dive."""
    files = netcdf_files(path, is_seaglider)
    if not files:
        raise ValueError(f"{path}: no Seaglider dive files (NetCDF with {', '.join(GPS_VARIABLES)}) found")
    notes: list[str] = []
    dives = [_Dive(f, notes) for f in files]
    for d in dives:
        for v in ("log_gps_time", "log_gps_lat", "log_gps_lon"):
            if d.raw(v).size < 3:
                raise ValueError(f"{d.path}: {v} has {d.raw(v).size} rows, expected 3 (GPS1, GPS2, GPS)")
    dives.sort(key=lambda d: d.raw("log_gps_time")[GPS2_ROW])
    all_fixes = np.concatenate([np.column_stack([d.raw("log_gps_time"), d.raw("log_gps_lat"), d.raw("log_gps_lon")])
                                for d in dives])
    all_fixes = all_fixes[np.all(np.isfinite(all_fixes), axis=1)]
    if not all_fixes.size:
        raise ValueError(f"{path}: no finite GPS fix in any dive")
    first = all_fixes[np.argmin(all_fixes[:, 0])]
    frame = LocalFrame(first[1], first[2])
    out: list[GliderDive] = []
    previous_dac = None
    sources = set()
    for i, d in enumerate(dives):
        number = d.attr("dive_number")
        number = int(number) if number is not None else i + 1
        t_gps, lat, lon = d.raw("log_gps_time"), d.raw("log_gps_lat"), d.raw("log_gps_lon")
        rows = [GPS2_ROW, GPS_ROW]
        if not np.all(np.isfinite(np.concatenate([t_gps[rows], lat[rows], lon[rows]]))) or t_gps[GPS_ROW] <= t_gps[GPS2_ROW]:
            notes.append(f"dive {number} ({d.path.name}) skipped: GPS2/GPS fix missing or out of order")
            previous_dac = None
            continue
        bad = [name for name in ("GPS2_qc", "GPSE_qc") if d.qc(name) == QC_BAD]
        if bad:
            notes.append(f"dive {number} ({d.path.name}) skipped: the basestation marks {', '.join(bad)} bad")
            previous_dac = None
            continue
        t_mid, cum, source, total = _through_water_en_m(d, t_gps[GPS2_ROW], t_gps[GPS_ROW])
        sources.add(source)
        time_s = np.concatenate([[t_gps[GPS2_ROW]], t_mid, [t_gps[GPS_ROW]]])
        # The flight model's displacements are along true east/north at the glider: laid out in
        # GPS2's own tangent plane, then taken to the mission's frame.
        dr, track_lat, track_lon = displaced_en_m(frame, (lat[GPS2_ROW], lon[GPS2_ROW]),
                                                  np.vstack([np.zeros((1, 2)), cum, total[None, :]]))
        cycle = Cycle(time_s=time_s, dr_en_m=dr, fix_en_m=frame.to_en_m(lat[GPS_ROW], lon[GPS_ROW])[0],
                      start_std_m=_fix_std_m(d, GPS2_ROW), fix_std_m=_fix_std_m(d, GPS_ROW))
        dac = _pair(d, "depth_avg_curr_east", "depth_avg_curr_north")
        err = d.si("depth_avg_curr_error", "speed").reshape(-1)[0] if d.has("depth_avg_curr_error") else None
        out.append(GliderDive(
            dive=number, cycle=cycle,
            start_latlon_deg=(float(lat[GPS2_ROW]), float(lon[GPS2_ROW])),
            fix_latlon_deg=(float(lat[GPS_ROW]), float(lon[GPS_ROW])),
            track_latlon_deg=np.column_stack([track_lat, track_lon]),
            onboard_forecast_en_mps=previous_dac, onboard_dac_en_mps=dac,
            onboard_dac_error_mps=None if err is None or not np.isfinite(err) else float(err),
            surface_current_en_mps=_pair(d, "surface_curr_east", "surface_curr_north"),
            notes=(f"track: {source}",)))
        previous_dac = dac
    if not out:
        raise NoDives(f"{path}: no dive found in {len(files)} Seaglider files: " + "; ".join(notes))
    vehicle = dives[0].attr("platform_id") or (f"SG{int(dives[0].attr('glider')):03d}" if dives[0].attr("glider") is not None else "seaglider")
    notes.insert(0, "through-water track: " + "; ".join(sorted(sources)) + ", from GPS2; drift = GPS - its end")
    notes.insert(1, "onboard forecast for dive k = basestation depth-averaged current of dive k-1")
    return GliderMission(format="seaglider", vehicle=str(vehicle), frame=frame, dives=tuple(out),
                         assumptions=tuple(notes))
