"""The simulator writes glider logs: missions with known truth, laid out as the vehicles' own files.

`simulate_mission` flies a glider through a known, smooth current: per dive a surface drift
from GPS1 to GPS2, a dive at constant through-water speed and heading, and a surface drift to
the surfacing fix. GPS fixes carry Gaussian noise of `fix_std_m`. The truth kept per dive is
the current's displacement between the GPS2 and GPS times (what a reader's drift must match
to the fix noise). Writers lay the mission out as the vehicles' own files.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.geodesy import TruthFrame


def default_current_en_mps(en_m: np.ndarray, time_s: float) -> np.ndarray:
    """A uniform flow with a gentle shear: (0.12 + 2e-6 n, -0.06 + 1e-6 e) m/s."""
    en = np.atleast_2d(en_m)
    return np.column_stack([0.12 + 2e-6 * en[:, 1], -0.06 + 1e-6 * en[:, 0]])


@dataclass
class SimDive:
    number: int
    gps_time_s: np.ndarray          # GPS1, GPS2, GPS
    gps_true_en_m: np.ndarray       # (3, 2)
    gps_meas_en_m: np.ndarray       # (3, 2) with noise
    sample_time_s: np.ndarray       # dive samples
    true_en_m: np.ndarray           # true position at the samples
    heading_true_deg: np.ndarray
    speed_mps: np.ndarray           # through-water horizontal speed at the samples
    step_en_m: np.ndarray           # per-sample through-water displacement
    depth_m: np.ndarray
    drift_truth_en_m: np.ndarray    # current displacement from GPS2 time to GPS time

    @property
    def duration_s(self) -> float:
        return float(self.gps_time_s[2] - self.gps_time_s[1])


@dataclass
class SimMission:
    frame: TruthFrame
    dives: list[SimDive] = field(default_factory=list)
    magvar_deg: float = 15.0
    fix_std_m: float = 5.0


def simulate_mission(*, n_dives: int = 8, seed: int = 0, lat0: float = 47.6, lon0: float = -125.2,
                     speed_mps: float = 0.25, dive_s: float = 3 * 3600.0, sample_s: float = 20.0,
                     fix_std_m: float = 5.0, current=default_current_en_mps, magvar_deg: float = 15.0,
                     first_dive: int = 1, start_unix_s: float = 1.7e9) -> SimMission:
    """`n_dives` dives of a glider at `speed_mps` through `current(en_m, time_s)` from
    (`lat0`, `lon0`), the first GPS1 fix at `start_unix_s`; every random draw from `seed`."""
    rng = np.random.default_rng(seed)
    frame = TruthFrame(lat0, lon0)
    mission = SimMission(frame=frame, magvar_deg=magvar_deg, fix_std_m=fix_std_m)
    pos = np.zeros(2)
    t = float(start_unix_s)
    surface_before_s, surface_after_s, inner_s = 600.0, 300.0, 5.0

    def drift(p, t0, t1):
        n = max(1, int(np.ceil((t1 - t0) / inner_s)))
        dt = (t1 - t0) / n
        acc = np.zeros(2)
        for k in range(n):
            w = current(p + acc, t0 + k * dt)[0] * dt
            acc = acc + w
        return acc

    for k in range(n_dives):
        heading = (37.0 + 90.0 * k + rng.uniform(-20, 20)) % 360.0
        t_gps1 = t
        p_gps1 = pos.copy()
        pos = pos + drift(pos, t, t + surface_before_s)
        t += surface_before_s
        t_gps2, p_gps2 = t, pos.copy()
        times = t_gps2 + sample_s * np.arange(1, int(dive_s / sample_s) + 1)
        frac = (times - t_gps2) / dive_s
        depth = 500.0 * np.sin(np.pi * frac)
        spd = speed_mps * (1.0 + 0.1 * np.sin(2 * np.pi * frac))
        hdg = heading + 3.0 * np.sin(6 * np.pi * frac)
        true = np.empty((times.size, 2))
        steps = np.empty((times.size, 2))
        prev_t, cur_drift = t_gps2, np.zeros(2)
        p = p_gps2.copy()
        for i, ti in enumerate(times):
            steps[i] = spd[i] * (ti - prev_t) * np.array([np.sin(np.radians(hdg[i])), np.cos(np.radians(hdg[i]))])
            w = drift(p, prev_t, ti)
            cur_drift += w
            p = p + steps[i] + w
            true[i] = p
            prev_t = ti
        t_gps = times[-1] + surface_after_s
        w = drift(p, times[-1], t_gps)
        cur_drift += w
        p = p + w
        gps_true = np.vstack([p_gps1, p_gps2, p])
        mission.dives.append(SimDive(
            number=first_dive + k, gps_time_s=np.array([t_gps1, t_gps2, t_gps]), gps_true_en_m=gps_true,
            gps_meas_en_m=gps_true + rng.normal(0.0, fix_std_m, (3, 2)), sample_time_s=times, true_en_m=true,
            heading_true_deg=hdg, speed_mps=spd, step_en_m=steps, depth_m=depth, drift_truth_en_m=cur_drift))
        pos = p
        t = t_gps + 60.0
    return mission


def write_seaglider_dive(path: Path, mission: SimMission, dive: SimDive, *, displacement: bool = True,
                         horz_speed_units: str = "cm/s", surface_units: str = "cm/s",
                         vehicle: int = 543, netcdf4: bool = False, qc: dict | None = None,
                         gsm_scale: float | None = None, variables_total: int = 0) -> Path:
    """One basestation-style `pSSSDDDD.nc`, variables and units as the basestation writes them.

    NetCDF 3 (scipy) as older basestations wrote, or NetCDF 4 (h5netcdf) as basestation 3 does.
    `qc` adds one-character QC flags (e.g. {"GPSE_qc": "4"}); `gsm_scale` adds glide-slope
    displacements equal to the true steps times that factor. `variables_total` pads the file
    with variables a reader must not need, up to that many in all, in the proportions of a
    real basestation file (SG005's: 63 % scalars, 20 % on the sample grids, 5 % on the
    gc_event grid, 12 % strings).
    """
    frame = mission.frame
    lat, lon = frame.to_latlon(dive.gps_meas_en_m)
    speed_scale = {"cm/s": 100.0, "m/s": 1.0}[horz_speed_units]
    surface_scale = {"cm/s": 100.0, "m/s": 1.0}[surface_units]
    t_gps = dive.gps_time_s
    disp_total = dive.step_en_m.sum(axis=0)
    dac = (dive.gps_meas_en_m[2] - dive.gps_meas_en_m[1] - disp_total) / (t_gps[2] - t_gps[1])
    surf = (dive.gps_meas_en_m[1] - dive.gps_meas_en_m[0]) / (t_gps[1] - t_gps[0])
    epoch = "seconds since 1970-1-1 00:00:00"
    gps, sg, ctd = ("gps_info",), ("sg_data_point",), ("ctd_data_point",)
    variables = {
        "log_gps_time": (gps, t_gps, epoch), "log_gps_lat": (gps, lat, "degrees_north"),
        "log_gps_lon": (gps, lon, "degrees_east"), "log_gps_hpe": (gps, np.full(3, mission.fix_std_m), "meters"),
        "log_gps_magvar": (gps, np.full(3, mission.magvar_deg), "degrees"),
        "time": (sg, dive.sample_time_s, epoch), "depth": (sg, dive.depth_m, "meters"),
        "eng_head": (sg, (dive.heading_true_deg - mission.magvar_deg) % 360.0, "degrees"),
        "ctd_time": (ctd, dive.sample_time_s, epoch),
        "horz_speed": (ctd, dive.speed_mps * speed_scale, horz_speed_units),
        "depth_avg_curr_east": ((), dac[0], "m/s"), "depth_avg_curr_north": ((), dac[1], "m/s"),
        "depth_avg_curr_error": ((), 2 * mission.fix_std_m / (t_gps[2] - t_gps[1]), "m/s"),
        "surface_curr_east": ((), surf[0] * surface_scale, surface_units),
        "surface_curr_north": ((), surf[1] * surface_scale, surface_units),
    }
    if displacement:
        variables["east_displacement"] = (ctd, dive.step_en_m[:, 0], "meters")
        variables["north_displacement"] = (ctd, dive.step_en_m[:, 1], "meters")
    if gsm_scale is not None:
        variables["east_displacement_gsm"] = (ctd, dive.step_en_m[:, 0] * gsm_scale, "meters")
        variables["north_displacement_gsm"] = (ctd, dive.step_en_m[:, 1] * gsm_scale, "meters")
    dims = {"gps_info": 3, "sg_data_point": dive.sample_time_s.size, "ctd_data_point": dive.sample_time_s.size,
            "string_1": 1}
    flags = dict(qc or {})
    attrs = {"dive_number": dive.number, "glider": vehicle, "platform_id": f"SG{vehicle:03d}"}
    strings = _pad_variables(variables, dims, variables_total - len(variables) - len(flags), dive)
    if netcdf4:
        import h5netcdf

        with h5netcdf.File(path, "w") as nc:
            nc.attrs.update(attrs)
            nc.dimensions.update(dims)
            for name, (d, values, units) in variables.items():
                v = nc.create_variable(name, d, "f8")
                v[...] = values
                v.attrs["units"] = units
            for name, flag in flags.items():
                nc.create_variable(name, ("string_1",), "S1")[...] = np.array([flag.encode()])
            for name, text in strings.items():
                if f"string_{len(text)}" not in nc.dimensions:
                    nc.dimensions[f"string_{len(text)}"] = len(text)
                nc.create_variable(name, (f"string_{len(text)}",), "S1")[...] = np.array(list(text.encode()), "S1")
        return path
    from scipy.io import netcdf_file

    with netcdf_file(path, "w", version=2) as nc:
        for key, value in attrs.items():
            setattr(nc, key, value)
        for name, size in dims.items():
            nc.createDimension(name, size)
        for name, (d, values, units) in variables.items():
            v = nc.createVariable(name, "d", d)
            v[...] = values
            v.units = units
        for name, flag in flags.items():
            nc.createVariable(name, "c", ("string_1",))[:] = np.array([flag.encode()], dtype="S1")
        for name, text in strings.items():
            if f"string_{len(text)}" not in nc.dimensions:
                nc.createDimension(f"string_{len(text)}", len(text))
            nc.createVariable(name, "c", (f"string_{len(text)}",))[:] = np.array(list(text.encode()), dtype="S1")
    return path


def _pad_variables(variables: dict, dims: dict, n: int, dive: SimDive) -> dict:
    """Add `n` filler variables to `variables` (and a gc_event dimension to `dims`); returns the
    string ones (name -> text), which the writers store as character arrays."""
    if n <= 0:
        return {}
    rng = np.random.default_rng(dive.number)
    n_strings, n_events, n_samples = int(0.12 * n), int(0.05 * n), int(0.20 * n)
    dims.setdefault("gc_event", 60)
    for i in range(n - n_strings - n_events - n_samples):
        variables[f"log_PAD{i:03d}"] = ((), float(rng.normal()), "1")
    for i in range(n_samples):
        grid = ("sg_data_point",) if i % 3 else ("ctd_data_point",)
        variables[f"eng_pad{i:03d}"] = (grid, rng.normal(size=dive.sample_time_s.size), "1")
    for i in range(n_events):
        variables[f"gc_pad{i:03d}"] = (("gc_event",), rng.normal(size=60), "1")
    return {f"log_TEXT{i:03d}": f"filler text {i} " + "x" * (i % 40) for i in range(n_strings)}


def write_seaglider_mission(folder: Path, mission: SimMission, **kw) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    # Written in reverse so a reader that trusts directory order, not content, gets it wrong.
    return [write_seaglider_dive(folder / f"p543{d.number:04d}.nc", mission, d, **kw)
            for d in reversed(mission.dives)]


UNIX_EPOCH = datetime.datetime(1970, 1, 1, tzinfo=datetime.timezone.utc)
TIME_UNIT_S = {"seconds": 1.0, "minutes": 60.0, "hours": 3600.0, "days": 86400.0}


def write_ioos_profiles(folder: Path, mission: SimMission, *, profiles_per_dive: int = 2, units: str = "m s-1",
                        netcdf3: bool = False, time_unit: str = "seconds",
                        epoch: datetime.datetime = UNIX_EPOCH, epoch_text: str | None = None,
                        calendar: str | None = None) -> list[Path]:
    """IOOS Glider DAC profile files: each dive's DAC repeated on its down and up profile.

    NetCDF 4 (h5netcdf) as the Glider DAC serves them, or NetCDF 3 (scipy) as older
    converters wrote. Times are `<time_unit> since <epoch>`, the values computed here with
    Python's datetime (not cftime, which the reader uses); `epoch_text` spells the epoch in the
    units attribute (default ISO 8601 with a Z); `calendar` adds that attribute.
    """
    folder.mkdir(parents=True, exist_ok=True)
    frame = mission.frame
    scale = {"m s-1": 1.0, "cm s-1": 100.0}[units]
    t_units = f"{time_unit} since {epoch_text or epoch.strftime('%Y-%m-%dT%H:%M:%SZ')}"
    offset_s = (epoch - UNIX_EPOCH).total_seconds()

    def encode(unix_s):
        return (np.asarray(unix_s, dtype=np.float64) - offset_s) / TIME_UNIT_S[time_unit]

    paths = []
    for d in mission.dives:
        dac = d.drift_truth_en_m / d.duration_s
        mid = 0.5 * (d.gps_true_en_m[1] + d.gps_true_en_m[2])
        lat_uv, lon_uv = frame.to_latlon(mid)
        scalars = (("time_uv", encode(0.5 * (d.gps_time_s[1] + d.gps_time_s[2])), t_units),
                   ("lat_uv", lat_uv[0], "degrees_north"), ("lon_uv", lon_uv[0], "degrees_east"),
                   ("u", dac[0] * scale, units), ("v", dac[1] * scale, units))
        for j in range(profiles_per_dive):
            path = folder / f"sg543-{int(d.gps_time_s[1])}-{j}.nc"
            paths.append(path)
            if netcdf3:
                from scipy.io import netcdf_file

                with netcdf_file(path, "w", version=1) as nc:
                    nc.platform_type = "Slocum Glider"
                    nc.createDimension("time", 3)
                    t = nc.createVariable("time", "d", ("time",))
                    t[:] = encode(d.gps_time_s)
                    t.units = t_units
                    for name, value, unit in scalars:
                        v = nc.createVariable(name, "d", ())
                        v[...] = value
                        v.units = unit
                        v._FillValue = -999.0
                        if calendar and name == "time_uv":
                            v.calendar = calendar
                    nc.createVariable("profile_id", "i", ())[...] = d.number * 10 + j
                continue
            import h5netcdf

            with h5netcdf.File(path, "w") as nc:
                nc.attrs["platform_type"] = "Slocum Glider"
                nc.dimensions["time"] = 3
                t = nc.create_variable("time", ("time",), "f8")
                t[:] = encode(d.gps_time_s)
                t.attrs["units"] = t_units
                for name, value, unit in scalars:
                    v = nc.create_variable(name, (), "f8", fillvalue=-999.0)
                    v[...] = value
                    v.attrs["units"] = unit
                    if calendar and name == "time_uv":
                        v.attrs["calendar"] = calendar
                pid = nc.create_variable("profile_id", (), "i4")
                pid[...] = d.number * 10 + j
    return paths
