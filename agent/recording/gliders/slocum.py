"""Slocum `.dbd/.sbd/.tbd/.ebd/.mbd/.nbd` logs (read through dbdreader) to driftnav dives.

Variables used (Teledyne Webb masterdata names):
- `m_present_time` (Unix s) is every sample's time; dbdreader returns each parameter on the
  cycles it was updated.
- `m_gps_lat/lon`: fixes, `m_lat/lon`: the onboard dead-reckoned position, both NMEA
  DDMM.MMMM (converted here; values beyond +-9000/+-18000, e.g. the 69696969 "no fix"
  sentinel, are dropped).
- `m_depth` (m) or `x_dr_state` (0 mission_start, 1 underwater, 2 awaiting_fix,
  3 awaiting_postfix, 4 awaiting_dive) tells underwater from surface.
- `m_water_vx/vy` (m/s): the glider's own depth-averaged current estimate, in its local
  mission coordinates, whose axes are the UTM grid's: rotated to true east/north here by the
  grid convergence at the fix.
- `u_use_current_correction`: when non-zero the onboard dead reckoning adds `m_water_v` to the
  through-water velocity, so `m_lat/lon` already contains the current in force. It is removed
  here (the track must be through-water). Real-time `.sbd` files often lack the flag:
  `current_correction="auto"` then infers it from how `m_water_v` evolves (with correction on
  each new estimate is the old one plus drift/T, off it is drift/T alone).

A dive runs from the last valid fix before the vehicle goes under to the first valid fix after
it comes back; a Slocum "segment" with several yos between surfacings is one dive.
Needs the optional extra `slocum` (dbdreader).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import lz4.block
import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.recording.gliders.mission import GliderDive, GliderMission

EXTRA_HINT = "reading Slocum .dbd/.sbd files needs the optional extra: pip install 'driftnav[slocum]' (dbdreader)"
DBD_LABEL = b"dbd_label:"
COMPRESSED_BLOCK_BYTES = 32 * 1024  # dbdreader's Decompressor.CHUNKSIZE
SLOCUM_SUFFIXES = (".dbd", ".sbd", ".tbd", ".ebd", ".mbd", ".nbd", ".dcd", ".scd", ".tcd", ".ecd", ".mcd", ".ncd")
PARAMETERS = ("m_gps_lat", "m_gps_lon", "m_lat", "m_lon", "m_depth", "x_dr_state",
              "m_water_vx", "m_water_vy", "u_use_current_correction", "x_lmc_utm_zone_digit")
DR_STATE_UNDERWATER = 1
UNDERWATER_DEPTH_M = 2.0  # below this the glider is flying (at the surface m_depth reads < 1 m)
NMEA_LAT_LIMIT, NMEA_LON_LIMIT = 9000.0, 18000.0
FIX_STD_M = 10.0  # Slocum logs no per-fix error estimate: a typical GPS fix
UTM_ZONE_WIDTH_DEG = 6.0
CORRECTION_MODES = ("on", "off", "auto")


def nmea_to_deg(value) -> np.ndarray:
    """Decimal degrees from NMEA DDMM.MMMM (DDDMM.MMMM for longitude); sign kept."""
    v = np.asarray(value, dtype=np.float64)
    a = np.abs(v)
    whole = np.floor(a / 100.0)
    return np.sign(v) * (whole + (a - 100.0 * whole) / 60.0)


def _nmea_ok(lat, lon) -> np.ndarray:
    lat, lon = np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
    minutes_ok = (np.abs(lat) % 100.0 < 60.0) & (np.abs(lon) % 100.0 < 60.0)
    return np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= NMEA_LAT_LIMIT) & (np.abs(lon) <= NMEA_LON_LIMIT) & minutes_ok


def utm_central_meridian_deg(lon_deg) -> np.ndarray:
    """Central meridian of the standard 6-degree UTM zone holding `lon_deg` (no Norway/Svalbard exceptions)."""
    zone = np.floor((np.asarray(lon_deg, dtype=np.float64) + 180.0) / UTM_ZONE_WIDTH_DEG) % 60 + 1
    return zone * UTM_ZONE_WIDTH_DEG - 183.0


def grid_convergence_deg(lat_deg, lon_deg, central_meridian_deg=None) -> np.ndarray:
    """Angle from true north to UTM grid north, positive when grid north lies east of true north.

    Transverse Mercator on the sphere: tan(gamma) = tan(lon - lon0) sin(lat) (Snyder, Map
    Projections: A Working Manual, USGS PP 1395, 1987, ch. 8); the ellipsoid's correction is
    below 0.01 deg inside a zone. `central_meridian_deg` (lon0) defaults to that of the zone
    holding each point; a glider keeps one zone for a whole mission, so pass the mission's.
    """
    lon0 = utm_central_meridian_deg(lon_deg) if central_meridian_deg is None else central_meridian_deg
    dlon = np.radians(np.asarray(lon_deg, dtype=np.float64) - lon0)
    return np.degrees(np.arctan(np.tan(dlon) * np.sin(np.radians(lat_deg))))


def grid_to_true_en(v_grid_en, convergence_deg) -> np.ndarray:
    """East/north vectors from UTM grid axes to true axes: rotate clockwise by the convergence."""
    v = np.asarray(v_grid_en, dtype=np.float64).reshape(-1, 2)
    g = np.radians(np.asarray(convergence_deg, dtype=np.float64)).reshape(-1)
    c, s = np.cos(g), np.sin(g)
    return np.column_stack([v[:, 0] * c + v[:, 1] * s, -v[:, 0] * s + v[:, 1] * c])


@dataclass(frozen=True)
class SlocumSeries:
    """Each parameter's samples as (time_s, values) on its own update times; absent ones omitted."""

    series: dict
    vehicle: str = "slocum"

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        pair = self.series.get(name)
        if pair is None or len(pair[0]) == 0:
            return None
        t, v = (np.asarray(x, dtype=np.float64).reshape(-1) for x in pair)
        t, first = np.unique(t, return_index=True)  # a .dbd and its .sbd repeat the same cycles
        return t, v[first]


def _last_before(pair, t: float):
    """The last value of `pair` at or before `t` (None when there is none)."""
    if pair is None:
        return None
    i = np.searchsorted(pair[0], t, side="right") - 1
    return pair[1][i] if i >= 0 else None


def _last_within(pair, t0: float, t1: float):
    """The last value of `pair` in (t0, t1), None when there is none."""
    if pair is None:
        return None
    i = np.searchsorted(pair[0], t1, side="left") - 1
    return pair[1][i] if i >= 0 and pair[0][i] > t0 else None


def _underwater_runs(s: SlocumSeries) -> tuple[list[tuple[float, float]], str]:
    """(start, end) times of each underwater stretch, and what decided it."""
    state = s.get("x_dr_state")
    if state is not None:
        t, under, what = state[0], state[1] == DR_STATE_UNDERWATER, "x_dr_state == underwater"
    else:
        depth = s.get("m_depth")
        if depth is None:
            raise ValueError(f"{s.vehicle}: neither x_dr_state nor m_depth in the log: cannot tell dives apart")
        t, under, what = depth[0], depth[1] > UNDERWATER_DEPTH_M, f"m_depth > {UNDERWATER_DEPTH_M} m"
    edges = np.flatnonzero(np.diff(np.concatenate([[0], under.astype(np.int8), [0]])))
    return [(float(t[a]), float(t[b - 1])) for a, b in zip(edges[::2], edges[1::2])], what


def _correction_in_force(mode: str, s: SlocumSeries, t_down: float) -> bool | None:
    if mode == "on":
        return True
    if mode == "off":
        return False
    flag = _last_before(s.get("u_use_current_correction"), t_down)
    return None if flag is None else bool(flag)


@dataclass(frozen=True)
class _Stretch:
    """One dive before the correction is decided: fix indices, times and the recorded track."""

    i0: int
    i1: int
    t0: float
    t1: float
    t_down: float
    t_up: float
    time_s: np.ndarray
    dr_en_m: np.ndarray
    used_en_mps: np.ndarray | None
    new_en_mps: np.ndarray | None


def _fixes(s: SlocumSeries) -> np.ndarray:
    """(N, 3) valid fixes: time, lat, lon in degrees."""
    lat, lon = s.get("m_gps_lat"), s.get("m_gps_lon")
    if lat is None or lon is None:
        raise ValueError(f"{s.vehicle}: no m_gps_lat/m_gps_lon in the log")
    same_times = lat[0].size == lon[0].size and np.array_equal(lat[0], lon[0])
    fixes = np.column_stack([lat[0], lat[1], lon[1] if same_times else np.interp(lat[0], lon[0], lon[1])])
    fixes = fixes[_nmea_ok(fixes[:, 1], fixes[:, 2])]
    if not fixes.size:
        raise ValueError(f"{s.vehicle}: no valid GPS fix in the log")
    fixes[:, 1], fixes[:, 2] = nmea_to_deg(fixes[:, 1]), nmea_to_deg(fixes[:, 2])
    return fixes


def _dead_reckoning(s: SlocumSeries, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray]:
    dlat, dlon = s.get("m_lat"), s.get("m_lon")
    if dlat is None or dlon is None:
        raise ValueError(f"{s.vehicle}: no m_lat/m_lon (onboard dead reckoning) in the log")
    if not (dlat[0].size == dlon[0].size and np.array_equal(dlat[0], dlon[0])):
        raise ValueError(f"{s.vehicle}: m_lat and m_lon have different update times")
    good = _nmea_ok(dlat[1], dlon[1])
    return dlat[0][good], frame.to_en_m(nmea_to_deg(dlat[1][good]), nmea_to_deg(dlon[1][good]))


def _zone_meridian(s: SlocumSeries, fixes: np.ndarray) -> tuple[float, str]:
    """The mission's UTM central meridian: its local coordinates keep the zone they started in."""
    zone = s.get("x_lmc_utm_zone_digit")
    if zone is not None and 1 <= zone[1][-1] <= 60:
        return float(zone[1][-1]) * UTM_ZONE_WIDTH_DEG - 183.0, "x_lmc_utm_zone_digit"
    return float(utm_central_meridian_deg(fixes[0, 2])), "the first fix"


def _group_by_fixes(runs, fix_times: np.ndarray, notes: list[str]) -> dict[tuple[int, int], list[float]]:
    """Underwater stretches keyed by the fixes around them; stretches with no fix between them
    (a yo that came near the surface) merge into one dive."""
    groups: dict[tuple[int, int], list[float]] = {}
    for t_down, t_up in runs:
        i0 = int(np.searchsorted(fix_times, t_down, side="left")) - 1
        i1 = int(np.searchsorted(fix_times, t_up, side="right"))
        if i0 < 0 or i1 >= fix_times.size:
            notes.append(f"underwater stretch {t_down:.0f}-{t_up:.0f} s skipped: no fix before or after it")
            continue
        span = groups.setdefault((i0, i1), [t_down, t_up])
        span[0], span[1] = min(span[0], t_down), max(span[1], t_up)
    return dict(sorted(groups.items()))


def _stretches(s: SlocumSeries, fixes, fix_en, dr_t, dr_en, lon0, notes) -> list[_Stretch]:
    runs, _ = _underwater_runs(s)
    groups = _group_by_fixes(runs, fixes[:, 0], notes)
    keys = list(groups)
    vx, vy = s.get("m_water_vx"), s.get("m_water_vy")
    out, extended = [], []
    for n, (i0, i1) in enumerate(keys):
        t_down, t_up = groups[(i0, i1)]
        t0, t1 = fixes[i0, 0], fixes[i1, 0]
        inside = (dr_t > t0) & (dr_t < t1)
        if not inside.any():
            notes.append(f"dive at {t_down:.0f} s skipped: no m_lat/m_lon inside it")
            continue
        # The onboard track restarts on the start fix; where a dead-reckoned sample of this
        # surface interval (after the previous dive) shows it elsewhere, shift the track onto the fix.
        k0 = int(np.searchsorted(dr_t, t0, side="right")) - 1
        prev_up = groups[keys[n - 1]][1] if n > 0 else -np.inf
        offset = fix_en[i0] - dr_en[k0] if k0 >= 0 and dr_t[k0] > prev_up else np.zeros(2)
        t_dr, dr = dr_t[inside], dr_en[inside] + offset
        if t_down < t_dr[-1] < t_up:
            # Sparse logs (.sbd) may stop dead reckoning samples before surfacing: carry the
            # track on to the surfacing at the dive's mean dead-reckoned velocity so far.
            v = (dr[-1] - fix_en[i0]) / (t_dr[-1] - t_down)
            extended.append(t_up - t_dr[-1])
            t_dr, dr = np.append(t_dr, t_up), np.vstack([dr, dr[-1] + v * (t_up - t_dr[-1])])
        conv = float(grid_convergence_deg(fixes[i0, 1], fixes[i0, 2], lon0))
        next_down = groups[keys[n + 1]][0] if n + 1 < len(keys) else np.inf
        used = new = None
        if vx is not None and vy is not None:
            w = (_last_before(vx, t_down), _last_before(vy, t_down))
            used = None if None in w else grid_to_true_en([w], conv)[0]
            # The glider revises its estimate with later fixes (initial, then final): keep the last.
            w = (_last_within(vx, t_up, next_down), _last_within(vy, t_up, next_down))
            new = None if None in w else grid_to_true_en([w], conv)[0]
        out.append(_Stretch(i0, i1, t0, t1, t_down, t_up, t_dr, dr, used, new))
    if extended:
        notes.append(f"{len(extended)} dives' dead reckoning ended before surfacing (sparse log): extended to "
                     f"the surfacing at the dive's mean dead-reckoned velocity (up to {max(extended):.0f} s)")
    return out


def _correction_mode(requested: str, s: SlocumSeries, stretches, fix_en, notes) -> str:
    if requested != "auto":
        notes.append(f"current correction forced {requested}")
        return requested
    if s.get("u_use_current_correction") is not None:
        notes.append("current correction read per dive from u_use_current_correction")
        return "auto"
    inferred = infer_current_correction([fix_en[r.i1] - r.dr_en_m[-1] for r in stretches],
                                        [r.t1 - r.t0 for r in stretches], [r.used_en_mps for r in stretches],
                                        [r.new_en_mps for r in stretches])
    mode = "on" if inferred else "off"
    notes.append(f"u_use_current_correction absent: inferred {mode} from how m_water_vx/vy evolve"
                 if inferred is not None else
                 "u_use_current_correction absent and not inferable (no dive with a prior current estimate): taken as off")
    return mode


def slocum_mission(s: SlocumSeries, *, current_correction: str = "auto") -> GliderMission:
    """Dives of a Slocum log given as parameter series (what `read_slocum` gets from dbdreader)."""
    if current_correction not in CORRECTION_MODES:
        raise ValueError(f"current_correction {current_correction!r}: expected one of {CORRECTION_MODES}")
    fixes = _fixes(s)
    frame = LocalFrame(fixes[0, 1], fixes[0, 2])
    fix_en = frame.to_en_m(fixes[:, 1], fixes[:, 2])
    dr_t, dr_en = _dead_reckoning(s, frame)
    lon0, zone_from = _zone_meridian(s, fixes)
    notes = [f"underwater: {_underwater_runs(s)[1]}; a dive runs from the last fix before it to the first fix after it",
             "m_water_vx/vy rotated from UTM grid axes to true east/north by the grid convergence at the fix "
             f"(zone central meridian {lon0:g} deg, from {zone_from})"]
    stretches = _stretches(s, fixes, fix_en, dr_t, dr_en, lon0, notes)
    mode = _correction_mode(current_correction, s, stretches, fix_en, notes)
    dives, removed = [], 0
    for n, r in enumerate(stretches):
        t = np.concatenate([[r.t0], r.time_s, [r.t1]])
        dr = np.vstack([fix_en[r.i0], r.dr_en_m, r.dr_en_m[-1]])
        note = "current correction off: onboard dead reckoning used as recorded"
        if _correction_in_force(mode, s, r.t_down) and r.used_en_mps is not None:
            elapsed = np.clip(t, r.t_down, r.t_up) - r.t_down
            dr = dr - elapsed[:, None] * r.used_en_mps[None, :]
            removed += 1
            note = (f"current correction on: removed ({r.used_en_mps[0]:.3f}, {r.used_en_mps[1]:.3f}) m/s "
                    f"x {r.t_up - r.t_down:.0f} s underwater from the dead reckoning")
        cycle = Cycle(time_s=t, dr_en_m=dr, fix_en_m=fix_en[r.i1], start_std_m=FIX_STD_M, fix_std_m=FIX_STD_M)
        tlat, tlon = frame.to_latlon(dr)
        dives.append(GliderDive(
            dive=n + 1, cycle=cycle, start_latlon_deg=(float(fixes[r.i0, 1]), float(fixes[r.i0, 2])),
            fix_latlon_deg=(float(fixes[r.i1, 1]), float(fixes[r.i1, 2])),
            track_latlon_deg=np.column_stack([tlat, tlon]), onboard_forecast_en_mps=r.used_en_mps,
            onboard_dac_en_mps=r.new_en_mps, notes=(note,)))
    if removed:
        notes.append(f"onboard current correction removed from the dead reckoning of {removed} dives")
    return GliderMission(format="slocum", vehicle=s.vehicle, frame=frame, dives=tuple(dives), assumptions=tuple(notes))


def infer_current_correction(drifts_en_m, durations_s, used_en_mps, new_en_mps) -> bool | None:
    """Was the onboard current correction on? From dives whose prior and next estimates are known.

    `drifts_en_m` are measured against the *recorded* dead reckoning. With correction on the
    glider's next estimate is `used + drift / T`; off it is `drift / T`. The hypothesis with the
    smaller total squared misfit wins; None when no dive had a non-zero prior estimate (then
    the two agree and the answer does not matter).
    """
    on_cost = off_cost = 0.0
    informative = 0
    for d, T, u, w in zip(drifts_en_m, durations_s, used_en_mps, new_en_mps):
        if u is None or w is None or T <= 0 or not np.any(np.asarray(u) != 0.0):
            continue
        informative += 1
        rate = np.asarray(d, dtype=np.float64) / T
        on_cost += float(np.sum((np.asarray(w) - np.asarray(u) - rate) ** 2))
        off_cost += float(np.sum((np.asarray(w) - rate) ** 2))
    if not informative:
        return None
    return on_cost < off_cost


def is_slocum(path) -> bool:
    """True for a Slocum binary file: its ASCII header starts `dbd_label:`, either as is or
    inside the first lz4 block of a compressed file (`.dcd`, `.scd`, ...: a 2-byte big-endian
    block length, then an lz4 block of at most 32 KiB, as dbdreader's decompressor reads them)."""
    try:
        with open(path, "rb") as f:
            head = f.read(COMPRESSED_BLOCK_BYTES + 2)
    except OSError:
        return False
    if head.startswith(DBD_LABEL):
        return True
    if len(head) < 2:
        return False
    size = int.from_bytes(head[:2], "big")
    if not 0 < size <= len(head) - 2:
        return False
    try:
        block = lz4.block.decompress(head[2:2 + size], uncompressed_size=COMPRESSED_BLOCK_BYTES)
    except Exception:  # lz4 raises its own LZ4BlockError for anything that is not a block
        return False
    return block.startswith(DBD_LABEL)


def slocum_files(path) -> list[Path]:
    if isinstance(path, (list, tuple)):
        return [f for p in path for f in slocum_files(p)]
    p = Path(path)
    if p.is_dir():
        return [f for f in sorted(p.iterdir()) if f.is_file() and is_slocum(f)]
    return [p]


def _dbdreader():
    try:
        import dbdreader
    except ImportError as exc:
        raise ImportError(EXTRA_HINT) from exc
    return dbdreader


def read_slocum(path, *, current_correction: str = "auto", cache_dir=None) -> GliderMission:
    """Dives of the Slocum files under `path` (files, a folder, or a list), via dbdreader.

    `cache_dir` is where the sensor-list cache files (`.cac`) live; default: beside the
    first file if it holds any, else dbdreader's own default.
    """
    dbdreader = _dbdreader()
    files = slocum_files(path)
    if not files:
        raise ValueError(f"{path}: no Slocum files (header 'dbd_label:') found")
    if cache_dir is None:
        here = files[0].parent
        cache_dir = here if any(here.glob("*.cac")) or any(here.glob("*.CAC")) else None
    series, vehicle, skipped = {}, "slocum", []
    for f in files:
        try:
            dbd = dbdreader.DBD(str(f), cacheDir=None if cache_dir is None else str(cache_dir))
        except dbdreader.DbdError as exc:
            if dbdreader.MultiDBD.isScienceDataFile(str(f)):  # science files hold no navigation
                skipped.append(f.name)
                continue
            raise ValueError(f"{f}: dbdreader cannot open it ({str(exc).strip()}); if its .cac cache "
                             "file lives elsewhere, pass --cache-dir") from exc
        try:
            if vehicle == "slocum":
                vehicle = str(dbd.headerInfo.get("full_filename", "slocum")).split("-")[0] or "slocum"
            names = [p for p in PARAMETERS if p in dbd.parameterNames]
            if not names:
                continue
            got = dbd.get(*names, decimalLatLon=False, discardBadLatLon=True)
            got = [got] if len(names) == 1 else got
            for name, (t, v) in zip(names, got):
                old = series.get(name, (np.empty(0), np.empty(0)))
                series[name] = (np.concatenate([old[0], t]), np.concatenate([old[1], v]))
        finally:
            dbd.close()
    mission = slocum_mission(SlocumSeries(series=series, vehicle=vehicle), current_correction=current_correction)
    if skipped:
        mission = replace(mission, assumptions=mission.assumptions + (
            f"{len(skipped)} science files dbdreader could not open were skipped: {', '.join(skipped)}",))
    return mission
