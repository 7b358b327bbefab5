"""Slocum `.dbd/.sbd/.tbd/.ebd/.mbd/.nbd` logs (read through dbdreader) to driftnav dives.

Variables used (Teledyne Webb masterdata names); dbdreader returns each on the cycles it was
updated, stamped with `m_present_time` (Unix s):
- `m_depth` (m): underwater is deeper than 2 m. Every log has it; `x_dr_state` (1 underwater)
  is used only when it has not, since a real-time `.sbd` may hold a handful of its samples.
- `m_gps_lat/lon`: fixes, `m_lat/lon`: the onboard dead-reckoned position, "updated with each
  new GPS fix" (at the surface it holds the latest fix, it does not dead-reckon there); both
  NMEA (`slocum_geo`). A fix counts where `m_gps_status` (0 = valid fix) says so, when logged.
- `m_water_vx/vy` (m/s): the glider's own depth-averaged current estimate, in its local
  mission coordinates, whose axes are the UTM grid's: rotated to true east/north here by the
  grid convergence at the fix.
- `u_use_current_correction`: when non-zero the onboard dead reckoning adds `m_water_v` to the
  through-water velocity, so `m_lat/lon` already contains the current in force. It is removed
  here (the track must be through-water). Real-time `.sbd` files often lack the flag:
  `current_correction="auto"` then infers it from how `m_water_v` evolves (with correction on
  each new estimate is the old one plus drift/T, off it is drift/T alone).

A dive runs from the glider's last surface position before it goes under to the first surface
fix after it comes back; underwater stretches with no surface fix between them (yos that turn
near the surface) are one dive, and every surface fix ends one dive and may start the next.
Real-time logs stamp some fixes while `m_depth` is already 3-26 m (an earlier fix logged late):
those are not surface fixes and are dropped. Where the glider took fixes at the surface that
the log does not hold (the sparse `.sbd` keeps a few), its `m_lat/lon` at the surface shows the
newest one, and the dive starts there. A dive whose start or end lies more than
MAX_SURFACE_WAIT_S at the surface from its nearest fix is skipped: its drift would hold that
much wind-driven surface drift. Needs the optional extra `slocum` (dbdreader).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import lz4.block
import numpy as np

from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.recording.exceptions import NoDives
from agent.recording.gliders.mission import GliderDive, GliderMission, displaced_en_m
from agent.recording.gliders.slocum_geo import (grid_convergence_deg, grid_to_true_en, nmea_ok, nmea_to_deg,
                                                utm_central_meridian_deg, UTM_ZONE_WIDTH_DEG)

__all__ = ["CORRECTION_MODES", "EXTRA_HINT", "SlocumSeries", "UNDERWATER_DEPTH_M", "grid_convergence_deg",
           "grid_to_true_en", "infer_current_correction", "is_slocum", "nmea_to_deg", "read_slocum",
           "slocum_files", "slocum_mission", "utm_central_meridian_deg"]

EXTRA_HINT = "reading Slocum .dbd/.sbd files needs the optional extra: pip install 'driftnav[slocum]' (dbdreader)"
DBD_LABEL = b"dbd_label:"
COMPRESSED_BLOCK_BYTES = 32 * 1024  # dbdreader's Decompressor.CHUNKSIZE
PARAMETERS = ("m_gps_lat", "m_gps_lon", "m_gps_status", "m_lat", "m_lon", "m_depth", "x_dr_state",
              "m_water_vx", "m_water_vy", "u_use_current_correction", "x_lmc_utm_zone_digit")
DR_STATE_UNDERWATER = 1
GPS_STATUS_VALID = 0
UNDERWATER_DEPTH_M = 2.0  # below this the glider is flying (at the surface m_depth reads < 1 m)
MIN_UNDERWATER_S = 60.0   # a shorter stretch below 2 m between two surface fixes is a wave, not a dive
MAX_SURFACE_WAIT_S = 600.0  # at 0.2-0.5 m/s of surface drift: 120-300 m the dive's drift would carry
NEW_FIX_M = 1.0           # position changes below this are the same fix
FLY_MPS = 1.0             # no glider flies this fast through the water (Slocums ~0.3-0.4 m/s)
SURFACE_DRIFT_MPS = 0.3   # for the error of a start whose fix time is known only within a window
FIX_STD_M = 10.0  # Slocum logs no per-fix error estimate: a typical GPS fix
CORRECTION_MODES = ("on", "off", "auto")
# Slocum file names: <glider>-<year>-<year day>-<mission>-<segment>, e.g. usf-bass-2016-252-1-3.
SEGMENT_NAME = re.compile(r"^(?P<vehicle>.+)-(?P<segment>\d{4}-\d{1,3}-\d+-\d+)$")


@dataclass(frozen=True)
class SlocumSeries:
    """Each parameter's samples as (time_s, values) on its own update times; absent ones omitted.
    `segments`: (first_s, last_s, name) of each file read, for naming dives; `files`: how many."""

    series: dict
    vehicle: str = "slocum"
    segments: tuple = ()
    files: int = 0

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        pair = self.series.get(name)
        if pair is None or len(pair[0]) == 0:
            return None
        t, v = (np.asarray(x, dtype=np.float64).reshape(-1) for x in pair)
        t, first = np.unique(t, return_index=True)  # a .dbd and its .sbd repeat the same cycles
        return t, v[first]

    def segment_at(self, t: float) -> str | None:
        """The name of the file that logged time `t` (the latest to start before it)."""
        names = [name for first, _, name in sorted(self.segments) if first <= t]
        return names[-1] if names else None


def _last_before(pair, t):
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


@dataclass(frozen=True)
class _Depths:
    """What tells underwater from surface: m_depth (else x_dr_state) samples."""

    time_s: np.ndarray
    under: np.ndarray
    depth_m: np.ndarray | None
    what: str

    def submerged(self, t) -> np.ndarray:
        """Underwater at times `t`: depth interpolated between its samples, or the state in force."""
        t = np.asarray(t, dtype=np.float64)
        if self.depth_m is not None:
            return np.interp(t, self.time_s, self.depth_m) > UNDERWATER_DEPTH_M
        i = np.searchsorted(self.time_s, t, side="right") - 1
        return np.where(i >= 0, self.under[np.clip(i, 0, None)], False)

    def runs(self) -> list[tuple[float, float]]:
        """(first, last) sample times of each underwater stretch."""
        edges = np.flatnonzero(np.diff(np.concatenate([[0], self.under.astype(np.int8), [0]])))
        return [(float(self.time_s[a]), float(self.time_s[b - 1])) for a, b in zip(edges[::2], edges[1::2])]


def _depths(s: SlocumSeries) -> _Depths:
    depth = s.get("m_depth")
    if depth is not None:
        return _Depths(depth[0], depth[1] > UNDERWATER_DEPTH_M, depth[1], f"m_depth > {UNDERWATER_DEPTH_M:g} m")
    state = s.get("x_dr_state")
    if state is None:
        raise ValueError(f"{s.vehicle}: neither m_depth nor x_dr_state in the log: cannot tell dives apart")
    return _Depths(state[0], state[1] == DR_STATE_UNDERWATER, None, "x_dr_state == underwater (no m_depth)")


def _fixes(s: SlocumSeries) -> tuple[np.ndarray, int]:
    """(N, 3) valid fixes (time, lat, lon in degrees) and how many m_gps_status marked invalid."""
    lat, lon = s.get("m_gps_lat"), s.get("m_gps_lon")
    if lat is None or lon is None:
        raise ValueError(f"{s.vehicle}: no m_gps_lat/m_gps_lon in the log ({s.files} file{'s' * (s.files != 1)})")
    same_times = lat[0].size == lon[0].size and np.array_equal(lat[0], lon[0])
    fixes = np.column_stack([lat[0], lat[1], lon[1] if same_times else np.interp(lat[0], lon[0], lon[1])])
    fixes = fixes[nmea_ok(fixes[:, 1], fixes[:, 2])]
    status = s.get("m_gps_status")
    invalid = 0
    if status is not None:
        i = np.searchsorted(status[0], fixes[:, 0], side="right") - 1
        bad = (i >= 0) & (status[1][np.clip(i, 0, None)] != GPS_STATUS_VALID)
        invalid, fixes = int(bad.sum()), fixes[~bad]
    fixes[:, 1], fixes[:, 2] = nmea_to_deg(fixes[:, 1]), nmea_to_deg(fixes[:, 2])
    return fixes, invalid


def _dead_reckoning(s: SlocumSeries, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray]:
    dlat, dlon = s.get("m_lat"), s.get("m_lon")
    if dlat is None or dlon is None:
        raise ValueError(f"{s.vehicle}: no m_lat/m_lon (onboard dead reckoning) in the log")
    if not (dlat[0].size == dlon[0].size and np.array_equal(dlat[0], dlon[0])):
        raise ValueError(f"{s.vehicle}: m_lat and m_lon have different update times")
    good = nmea_ok(dlat[1], dlon[1])
    return dlat[0][good], frame.to_en_m(nmea_to_deg(dlat[1][good]), nmea_to_deg(dlon[1][good]))


def _zone_meridian(s: SlocumSeries, fixes: np.ndarray) -> tuple[float, str]:
    """The mission's UTM central meridian: its local coordinates keep the zone they started in."""
    zone = s.get("x_lmc_utm_zone_digit")
    if zone is not None and 1 <= zone[1][-1] <= 60:
        return float(zone[1][-1]) * UTM_ZONE_WIDTH_DEG - 183.0, "x_lmc_utm_zone_digit"
    return float(utm_central_meridian_deg(fixes[0, 2])), "the first fix"


@dataclass(frozen=True)
class _Stretch:
    """One dive before the correction is decided: its start, end fix, times and recorded track."""

    i1: int
    t0: float
    t1: float
    t_down: float
    t_up: float
    start_en_m: np.ndarray
    start_latlon_deg: tuple
    start_std_m: float
    time_s: np.ndarray
    dr_en_m: np.ndarray
    used_en_mps: np.ndarray | None
    new_en_mps: np.ndarray | None
    name: str | None
    how: str | None


def _dives_between_fixes(runs, fix_times: np.ndarray, notes: list[str]) -> list[tuple[int, float, float]]:
    """(index of the end fix, first and last underwater time) per dive: the underwater stretches
    between two consecutive surface fixes make one dive. A stretch shorter than
    MIN_UNDERWATER_S is a wave or a bad depth sample, not part of a dive."""
    long = [(a, b) for a, b in runs if b - a >= MIN_UNDERWATER_S]
    if len(long) < len(runs):
        notes.append(f"{len(runs) - len(long)} stretches below {UNDERWATER_DEPTH_M:g} m shorter than "
                     f"{MIN_UNDERWATER_S:g} s ignored (waves or single bad depth samples)")
    groups: dict[int, list[float]] = {}
    for t_down, t_up in long:
        i1 = int(np.searchsorted(fix_times, t_up, side="right"))
        if i1 == 0 or i1 >= fix_times.size or fix_times[i1 - 1] >= t_down:
            notes.append(f"underwater stretch {t_down:.0f}-{t_up:.0f} s skipped: no surface fix before or after it")
            continue
        span = groups.setdefault(i1, [t_down, t_up])
        span[0], span[1] = min(span[0], t_down), max(span[1], t_up)
    return [(i1, t_down, t_up) for i1, (t_down, t_up) in sorted(groups.items())]


def _start(fixes, fix_en, i0: int, t_down: float, dr_t, dr_en, depths: _Depths):
    """Where and when the dive starts: the last surface fix, or a newer fix the log holds only as
    a jump of the glider's surface m_lat/lon (a dead-reckoned position cannot move faster than
    the glider flies). (time, en, latlon or None, std, note or None)."""
    t0 = fixes[i0, 0]
    surface = (dr_t > t0) & (dr_t < t_down)
    surface[surface] = ~depths.submerged(dr_t[surface])
    step = np.zeros(dr_t.size)
    step[1:] = np.linalg.norm(np.diff(dr_en, axis=0), axis=1) - FLY_MPS * np.diff(dr_t)
    jumps = np.flatnonzero(surface & (step > NEW_FIX_M) & (np.linalg.norm(dr_en - fix_en[i0], axis=1) > NEW_FIX_M))
    if not jumps.size:
        return t0, fix_en[i0], (float(fixes[i0, 1]), float(fixes[i0, 2])), FIX_STD_M, None
    k = int(jumps[-1])
    window = dr_t[k] - max(dr_t[k - 1], t0)      # the fix came after the sample before
    return (float(dr_t[k]), dr_en[k], None, float(np.hypot(FIX_STD_M, SURFACE_DRIFT_MPS * window)),
            f"started at the glider's own surface position {dr_t[k] - t0:.0f} s after the last logged fix")


def _stretches(s, fixes, fix_en, frame, dr_t, dr_en, lon0, depths, notes) -> list[_Stretch]:
    dives = _dives_between_fixes(depths.runs(), fixes[:, 0], notes)
    vx, vy = s.get("m_water_vx"), s.get("m_water_vy")
    out, extended, waits, newer = [], [], [], 0
    for n, (i1, t_down, t_up) in enumerate(dives):
        t_start, start_en, start_ll, start_std, how = _start(fixes, fix_en, i1 - 1, t_down, dr_t, dr_en, depths)
        t1 = fixes[i1, 0]
        wait = max(t_down - t_start, t1 - t_up)
        if wait > MAX_SURFACE_WAIT_S:
            waits.append(f"{t_down:.0f} s ({wait / 60:.0f} min)")
            continue
        inside = (dr_t >= t_down) & (dr_t <= t_up)
        if not inside.any():
            notes.append(f"dive at {t_down:.0f} s skipped: no m_lat/m_lon inside it")
            continue
        newer += how is not None
        if start_ll is None:
            lat, lon = frame.to_latlon(start_en)
            start_ll = (float(lat[0]), float(lon[0]))
        # Underwater the glider dead-reckons from its position at the descent (its latest fix):
        # the recorded track is moved so that it starts on the dive's start.
        k0 = int(np.searchsorted(dr_t, t_down, side="left")) - 1
        offset = start_en - dr_en[k0] if k0 >= 0 else np.zeros(2)
        t_dr, dr = dr_t[inside], dr_en[inside] + offset
        if t_dr[-1] < t_up:
            # Sparse logs (.sbd) may stop dead reckoning samples before surfacing: carry the
            # track on to the surfacing at the dive's mean dead-reckoned velocity so far.
            v = (dr[-1] - start_en) / max(t_dr[-1] - t_down, 1.0)
            extended.append(t_up - t_dr[-1])
            t_dr, dr = np.append(t_dr, t_up), np.vstack([dr, dr[-1] + v * (t_up - t_dr[-1])])
        conv = float(grid_convergence_deg(start_ll[0], start_ll[1], lon0))
        next_down = dives[n + 1][1] if n + 1 < len(dives) else np.inf
        used = new = None
        if vx is not None and vy is not None:
            w = (_last_before(vx, t_down), _last_before(vy, t_down))
            used = None if None in w else grid_to_true_en([w], conv)[0]
            # The glider revises its estimate with later fixes (initial, then final): keep the last.
            w = (_last_within(vx, t_up, next_down), _last_within(vy, t_up, next_down))
            new = None if None in w else grid_to_true_en([w], conv)[0]
        out.append(_Stretch(i1, t_start, t1, t_down, t_up, start_en, start_ll, start_std, t_dr, dr, used, new,
                            s.segment_at(t_down), how))
    if waits:
        notes.append(f"{len(waits)} dives skipped: more than {MAX_SURFACE_WAIT_S / 60:.0f} min at the surface between "
                     f"their start or end and the nearest fix (the drift would hold surface drift): at "
                     + ", ".join(waits))
    if newer:
        notes.append(f"{newer} dives start at the glider's own surface position (m_lat/m_lon, reset by a fix the "
                     "log does not hold) after the last logged fix")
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


def _correction_in_force(mode: str, s: SlocumSeries, t_down: float) -> bool | None:
    if mode in ("on", "off"):
        return mode == "on"
    flag = _last_before(s.get("u_use_current_correction"), t_down)
    return None if flag is None else bool(flag)


def _no_dive(s: SlocumSeries, fixes, late: int, invalid: int, depths: _Depths, notes) -> NoDives:
    depth = (f"{depths.time_s.size} {depths.what.split()[0]} samples ({int(depths.under.sum())} underwater, "
             f"{len(depths.runs())} underwater stretches)")
    files = f"{s.files} file{'s' * (s.files != 1)}" if s.files else "the log"
    return NoDives(f"{s.vehicle}: no dive found in {files}: {len(fixes)} surface GPS fixes "
                   f"({late} stamped underwater and {invalid} marked invalid by m_gps_status dropped), {depth}"
                   + ("; " + "; ".join(notes) if notes else ""))


def slocum_mission(s: SlocumSeries, *, current_correction: str = "auto") -> GliderMission:
    """Dives of a Slocum log given as parameter series (what `read_slocum` gets from dbdreader).
    NoDives, saying what the log holds, when it has no dive."""
    if current_correction not in CORRECTION_MODES:
        raise ValueError(f"current_correction {current_correction!r}: expected one of {CORRECTION_MODES}")
    fixes, invalid = _fixes(s)
    depths = _depths(s)
    late = depths.submerged(fixes[:, 0])
    fixes = fixes[~late]
    if not fixes.size:
        raise _no_dive(s, fixes, int(late.sum()), invalid, depths, [])
    frame = LocalFrame(fixes[0, 1], fixes[0, 2])
    fix_en = frame.to_en_m(fixes[:, 1], fixes[:, 2])
    dr_t, dr_en = _dead_reckoning(s, frame)
    lon0, zone_from = _zone_meridian(s, fixes)
    notes = [f"underwater: {depths.what}; a dive runs from the last surface position before it to the first "
             "surface fix after it",
             "m_water_vx/vy rotated from UTM grid axes to true east/north by the grid convergence at the fix "
             f"(zone central meridian {lon0:g} deg, from {zone_from})"]
    if late.any():
        notes.append(f"{int(late.sum())} GPS fixes stamped underwater ({depths.what}) dropped: fixes logged late")
    stretches = _stretches(s, fixes, fix_en, frame, dr_t, dr_en, lon0, depths, notes)
    if not stretches:
        raise _no_dive(s, fixes, int(late.sum()), invalid, depths, notes[2:])
    mode = _correction_mode(current_correction, s, stretches, fix_en, notes)
    dives, removed, names = [], 0, Counter()
    for n, r in enumerate(stretches):
        names[r.name] += 1      # a surfacing with a fix inside one segment: its second dive is NAME/2
        name = (r.name if names[r.name] == 1 else f"{r.name}/{names[r.name]}") if r.name else n + 1
        t = np.concatenate([[r.t0], r.time_s, [r.t1]])
        dr = np.vstack([r.start_en_m, r.dr_en_m, r.dr_en_m[-1]])
        tlat, tlon = frame.to_latlon(dr)
        note = "current correction off: onboard dead reckoning used as recorded"
        if _correction_in_force(mode, s, r.t_down) and r.used_en_mps is not None:
            # The glider added its current along true east/north where it was: removed in the
            # start's own tangent plane.
            local = LocalFrame(*r.start_latlon_deg).to_en_m(tlat, tlon)
            local -= (np.clip(t, r.t_down, r.t_up) - r.t_down)[:, None] * r.used_en_mps[None, :]
            dr, tlat, tlon = displaced_en_m(frame, r.start_latlon_deg, local)
            removed += 1
            note = (f"current correction on: removed ({r.used_en_mps[0]:.3f}, {r.used_en_mps[1]:.3f}) m/s "
                    f"x {r.t_up - r.t_down:.0f} s underwater from the dead reckoning")
        cycle = Cycle(time_s=t, dr_en_m=dr, fix_en_m=fix_en[r.i1], start_std_m=r.start_std_m, fix_std_m=FIX_STD_M)
        dives.append(GliderDive(
            dive=name, cycle=cycle, start_latlon_deg=r.start_latlon_deg,
            fix_latlon_deg=(float(fixes[r.i1, 1]), float(fixes[r.i1, 2])),
            track_latlon_deg=np.column_stack([tlat, tlon]), onboard_forecast_en_mps=r.used_en_mps,
            onboard_dac_en_mps=r.new_en_mps, notes=(note,) + ((r.how,) if r.how else ())))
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


def segment_name(full_filename: str) -> tuple[str, str]:
    """(glider, segment) of a Slocum file name, `usf-bass-2016-252-1-3` -> ('usf-bass',
    '2016-252-1-3'); a name of another shape is both."""
    m = SEGMENT_NAME.match(str(full_filename).strip())
    return (m["vehicle"], m["segment"]) if m else (str(full_filename), str(full_filename))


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
    series, vehicle, skipped, segments = {}, None, [], []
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
            glider, segment = segment_name(dbd.headerInfo.get("full_filename") or f.stem)
            vehicle = vehicle or glider
            names = [p for p in PARAMETERS if p in dbd.parameterNames]
            if not names:
                continue
            got = dbd.get(*names, decimalLatLon=False, discardBadLatLon=True)
            got = [got] if len(names) == 1 else got
            times = [t for _, (t, _) in zip(names, got) if len(t)]
            if times:
                segments.append((float(min(map(np.min, times))), float(max(map(np.max, times))), segment))
            for name, (t, v) in zip(names, got):
                old = series.get(name, (np.empty(0), np.empty(0)))
                series[name] = (np.concatenate([old[0], t]), np.concatenate([old[1], v]))
        finally:
            dbd.close()
    s = SlocumSeries(series=series, vehicle=vehicle or "slocum", segments=tuple(segments), files=len(files))
    mission = slocum_mission(s, current_correction=current_correction)
    if skipped:
        mission = replace(mission, assumptions=mission.assumptions + (
            f"{len(skipped)} science files dbdreader could not open were skipped: {', '.join(skipped)}",))
    return mission
