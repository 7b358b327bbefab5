"""Current maps for planners, and the paper's Fig. 3 for a log.

Both rebuild the final estimate through the core (`agent.shell.replay.recorded_estimate`: from
the cycles the recording holds, else by replaying the log; deterministic, so it is the estimate
the agent had), then evaluate it where asked and when asked: `--time` is a UTC instant
(`2026-12-16T12:00:00Z`), `now`, or an offset from the latest surfacing (`+3h`, `-30m`, `+2d`,
`+90s`). A static model gives the same field at every time; the
space-time model's field evolves, and its uncertainty grows away from the data.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import logging
import math
import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from agent.core.estimator_config import PriorConfig
from agent.recording.channels import TOPIC_UPLOAD
from agent.shell.replay import recorded_estimate

log = logging.getLogger("driftnav.field")


def parse_grid(spec: str) -> tuple[np.ndarray, np.ndarray]:
    """"LAT0,LAT1,LON0,LON1,NLAT,NLON" -> flat (lat, lon) arrays of the grid's points."""
    parts = spec.split(",")
    if len(parts) != 6:
        raise ValueError(f"--grid needs LAT0,LAT1,LON0,LON1,NLAT,NLON, got {spec!r}")
    lat0, lat1, lon0, lon1 = map(float, parts[:4])
    nlat, nlon = int(parts[4]), int(parts[5])
    if nlat < 1 or nlon < 1:
        raise ValueError(f"--grid point counts must be >= 1, got {nlat}, {nlon}")
    lat, lon = np.meshgrid(np.linspace(lat0, lat1, nlat), np.linspace(lon0, lon1, nlon), indexing="ij")
    return lat.ravel(), lon.ravel()


def parse_points_csv(text: str) -> tuple[np.ndarray, np.ndarray]:
    """A CSV with a `lat,lon` header (other columns ignored) -> (lat, lon) arrays."""
    rows = list(csv.DictReader(io.StringIO(text)))
    if not rows or not {"lat", "lon"} <= set(rows[0]):
        raise ValueError("points CSV needs a header with 'lat' and 'lon' columns")
    try:
        return np.array([float(r["lat"]) for r in rows]), np.array([float(r["lon"]) for r in rows])
    except ValueError as exc:
        raise ValueError(f"points CSV has a non-numeric lat/lon: {exc}") from None


TIME_UNITS_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
_OFFSET = re.compile(r"^([+-])(\d+(?:\.\d*)?|\.\d+)([smhd])$")
MAX_TIME_OFFSET_S = 366 * 86400.0   # a field asked for further than a year from its data is a typo


class FieldTimeError(ValueError):
    """A `--time` that cannot be read, or that the recording cannot place in time."""


@dataclass(frozen=True)
class FieldTime:
    """A parsed `--time`: an offset from the latest surfacing (`offset_s`), or a Unix instant
    (`unix_s`; `now` is resolved to one by the caller, which owns the clock)."""

    text: str
    offset_s: float | None = None
    unix_s: float | None = None
    is_now: bool = False


def parse_time(text: str) -> FieldTime:
    """`2026-12-16T12:00:00Z` (ISO 8601 with Z or an explicit UTC offset), `now`, or `+3h` /
    `-30m` / `+2d` / `+90s` relative to the latest surfacing. ValueError says what was expected."""
    spec = str(text).strip()
    expected = "expected a UTC time like 2026-12-16T12:00:00Z, 'now', or an offset like +3h, -30m, +2d"
    if spec.lower() == "now":
        return FieldTime(spec, is_now=True)
    m = _OFFSET.match(spec)
    if m:
        offset = float(m[2]) * TIME_UNITS_S[m[3]] * (-1.0 if m[1] == "-" else 1.0)
        if not abs(offset) <= MAX_TIME_OFFSET_S:
            raise FieldTimeError(f"{spec!r} is {offset / 86400:+.0f} d from the latest surfacing: expected within "
                             f"{MAX_TIME_OFFSET_S / 86400:.0f} d")
        return FieldTime(spec, offset_s=offset + 0.0)
    try:
        when = _dt.datetime.fromisoformat(spec)
    except ValueError:
        raise FieldTimeError(f"{spec!r}: {expected}") from None
    if when.tzinfo is None or when.utcoffset() is None:
        raise FieldTimeError(f"{spec!r} has no time zone: expected UTC, e.g. {spec}Z")
    return FieldTime(spec, unix_s=when.timestamp())


def resolve_time(when: FieldTime | None, latest_time_s: float, unix_offset_s: float | None,
                 now_unix_s: float | None = None) -> float:
    """The estimator time (its own clock) of a parsed `--time`; None -> the latest surfacing.
    `unix_offset_s` is Unix time minus the estimator's (None when the recording never had
    the autopilot's Unix time); `now_unix_s` is the caller's wall clock for `now`."""
    if when is None:
        return float(latest_time_s)
    if when.offset_s is not None:
        return float(latest_time_s) + when.offset_s
    unix = now_unix_s if when.is_now else when.unix_s
    if unix is None or not math.isfinite(unix):
        raise FieldTimeError(f"{when.text!r}: no wall-clock time was given to resolve it")
    if unix_offset_s is None:
        raise FieldTimeError(f"{when.text!r}: the recording has no Unix (GPS) time to tie it to (no SYSTEM_TIME from "
                         f"the autopilot); expected an offset from the latest surfacing like +3h")
    t = unix - unix_offset_s
    if not abs(t - latest_time_s) <= MAX_TIME_OFFSET_S:
        raise FieldTimeError(f"{when.text!r} is {(t - latest_time_s) / 86400:+.0f} d from the latest surfacing "
                         f"({utc_text(latest_time_s + unix_offset_s)}): expected within "
                         f"{MAX_TIME_OFFSET_S / 86400:.0f} d")
    return t


def utc_text(unix_s: float | None) -> str | None:
    """ISO 8601 UTC with a Z, to the second (None stays None)."""
    if unix_s is None:
        return None
    return _dt.datetime.fromtimestamp(unix_s, tz=_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def latest_time_s(replayed) -> float:
    """The time an estimate's predictions default to: its latest surfacing (or measurement)."""
    own = getattr(replayed.estimator, "latest_time_s_", None)
    if own is not None:
        return float(own)
    return float(max(c["surface_time_s"] for c in replayed.cycles)) if replayed.cycles else 0.0


def field_at(replayed, lat: np.ndarray, lon: np.ndarray, time_s: float | None = None) -> list[dict]:
    """The agent's final current estimate (mean and 1-sigma per axis) at each (lat, lon), at
    `time_s` on the estimator's clock (default: the latest surfacing)."""
    frame = replayed.frame
    if frame is None or not replayed.cycles:
        raise ValueError("the log holds no completed cycle: there is no current estimate to export")
    mean, cov = replayed.estimator.predict(frame.to_en_m(lat, lon), time_s)
    std = np.sqrt(np.maximum(np.stack([cov[:, 0, 0], cov[:, 1, 1]], 1), 0.0))
    return [{"lat": float(a), "lon": float(b), "east_mps": float(m[0]), "north_mps": float(m[1]),
             "std_east_mps": float(s[0]), "std_north_mps": float(s[1])} for a, b, m, s in zip(lat, lon, mean, std)]


# Beyond about three of the prior's length scales from every dive the estimate is the prior's
# (mean 0, its std): an answer there is no measurement, and `field` says so.
FAR_FROM_DATA_M = 3 * PriorConfig().length_m


def distance_to_data_m(replayed, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Each (lat, lon)'s distance (m) to the nearest point the estimate was learned from: every
    cycle's dead-reckoned track and its surfacing fix."""
    data = np.vstack([np.vstack([c.dr_en_m, c.fix_en_m]) for c in replayed.learned_cycles])
    return cKDTree(data).query(replayed.frame.to_en_m(lat, lon))[0]


def export_field(log_path, lat, lon, json_path=None, csv_path=None, config=None, when: FieldTime | None = None,
                 now_unix_s: float | None = None) -> dict:
    """field_at() of the final estimate in a log at the time `when` (default: the latest
    surfacing), written as `{"time_s", "time_utc", "points": [...]}` JSON and/or CSV (the
    points). `time_s` is on the estimator's clock, `time_utc` is None when the recording has
    no Unix time. `config`: as for `replay` (default: the recording's own)."""
    return write_field(recorded_estimate(log_path, config=config), lat, lon, json_path, csv_path, when, now_unix_s)


def write_field(rep, lat, lon, json_path=None, csv_path=None, when: FieldTime | None = None,
                now_unix_s: float | None = None) -> dict:
    """`export_field` of an estimate in hand: anything with `frame`, `cycles`, `estimator` and
    `unix_offset_s` (a replay's, or a fusion's on the Unix clock)."""
    t = resolve_time(when, latest_time_s(rep), rep.unix_offset_s, now_unix_s)
    offset = rep.unix_offset_s
    out = {"time_s": t, "time_utc": utc_text(None if offset is None else t + offset),
           "points": field_at(rep, lat, lon, t)}
    far = distance_to_data_m(rep, lat, lon)
    if np.any(far > FAR_FROM_DATA_M):
        log.warning("%d of %d points are more than %.0f km from every dive (the farthest %.0f km): there the "
                    "estimate is the prior's (mean 0), not a measurement", int(np.sum(far > FAR_FROM_DATA_M)),
                    far.size, FAR_FROM_DATA_M / 1e3, far.max() / 1e3)
    points = out["points"]
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=1, allow_nan=False))
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(points[0]))
            w.writeheader()
            w.writerows(points)
    return out


def image_formats() -> list[str]:
    """The file name endings matplotlib writes (its Agg canvas: png, pdf, svg, jpg, ...)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    return sorted(FigureCanvasAgg.get_supported_filetypes())


def check_image_name(path) -> str:
    """The format of an image file name, or ValueError naming what it should end in: matplotlib
    would find out only when it saves, after all the work."""
    suffix = Path(path).suffix.lower().lstrip(".")
    formats = image_formats()
    if suffix not in formats:
        raise ValueError(f"{path}: {'no file name ending' if not suffix else f'.{suffix} is not an image format'}; "
                         f"expected a name ending in {', '.join('.' + f for f in formats)}")
    return suffix


LEGEND_BAND = 0.12           # fraction of the figure height kept under the axes for the legend and the key
FIG_SIZE_IN = (8, 7)
FIG_DPI = 110
TITLE_CHARS = 75            # a title line at 9 pt fits over the axes
LABEL_PT = 14.0             # fixes closer than this on the page share one cycle label
METRES_PER_DEG_LON_EQUATOR = 111_320.0


def _nice(x: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above x (for keys and scale bars)."""
    e = 10.0 ** np.floor(np.log10(x))
    return float(next(f * e for f in (5, 2, 1) if f * e <= x))


def _scale_bar(ax, lat0_deg: float) -> None:
    """A distance bar (lower left, ~1/5 of the width) on lon/lat axes."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    x0, x1 = ax.get_xlim()
    m_per_deg = METRES_PER_DEG_LON_EQUATOR * np.cos(np.radians(lat0_deg))
    length_m = _nice((x1 - x0) * m_per_deg / 5)
    label = f"{length_m / 1000:g} km" if length_m >= 1000 else f"{length_m:g} m"
    ax.add_artist(AnchoredSizeBar(ax.transData, length_m / m_per_deg, label, "lower left", pad=0.4,
                                  frameon=True, size_vertical=0, fontproperties={"size": 8}))


def plot_log(log_path, png_path, config=None, when: FieldTime | None = None, now_unix_s: float | None = None) -> Path:
    """draw_log() saved as an image (its format from the name: check_image_name)."""
    import matplotlib.pyplot as plt

    fig = draw_log(log_path, config=config, when=when, now_unix_s=now_unix_s)
    fig.savefig(png_path, dpi=FIG_DPI)
    plt.close(fig)
    return Path(png_path)


def _label_clusters(points_pt: np.ndarray, within_pt: float) -> list[list[int]]:
    """Indices of points grouped so that each group's first point is within `within_pt` of the
    rest (greedy, in order): labels that would print over each other become one."""
    groups: list[list[int]] = []
    for k, p in enumerate(points_pt):
        home = next((g for g in groups if np.hypot(*(points_pt[g[0]] - p)) < within_pt), None)
        if home is None:
            groups.append([k])
        else:
            home.append(k)
    return groups


def draw_log(log_path, config=None, when: FieldTime | None = None, now_unix_s: float | None = None):
    """Fig. 3 of the paper for a log, as a matplotlib Figure: tracks, fixes and drifts, current
    arrows with uncertainty, intended vs compensated waypoints, on lat/lon axes; a scale bar,
    the start marked, cycle numbers (from 0, as everywhere) at the fixes, one label for fixes
    that share a place; the legend and the arrow key under the axes, the title above them. The
    current is the estimate at `when` (as for `export_field`; default: the latest surfacing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = recorded_estimate(log_path, config=config)
    frame = rep.frame
    if frame is None or not rep.cycles:
        raise ValueError(f"{log_path}: no completed cycle to plot")
    ups = [u for u in rep.updates if u.result is not None]
    pts = np.vstack([np.vstack([u.surfaced.cycle.dr_en_m, u.result.trajectory_en_m]) for u in ups])
    lo, hi = pts.min(0) - 3e3, pts.max(0) + 3e3
    ge, gn = np.meshgrid(np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60))
    grid = np.column_stack([ge.ravel(), gn.ravel()])
    latest = latest_time_s(rep)
    t = resolve_time(when, latest, rep.unix_offset_s, now_unix_s)
    mean, cov = rep.estimator.predict(grid, t)
    glat, glon = frame.to_latlon(grid)
    std = np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]))

    fig, ax = plt.subplots(figsize=FIG_SIZE_IN)
    sh = ax.pcolormesh(glon.reshape(ge.shape), glat.reshape(ge.shape), std.reshape(ge.shape), cmap="Greys",
                       shading="auto", alpha=0.6)
    fig.colorbar(sh, ax=ax, label="current std (m/s)", shrink=0.8)
    q = slice(None, None, 5)
    arrows = ax.quiver(glon.reshape(ge.shape)[q, q], glat.reshape(ge.shape)[q, q],
                       mean[:, 0].reshape(ge.shape)[q, q], mean[:, 1].reshape(ge.shape)[q, q],
                       color="tab:blue", alpha=0.8, label="estimated current")
    fixes = []
    for k, u in enumerate(ups):
        c, r = u.surfaced.cycle, u.result
        dlat, dlon = frame.to_latlon(c.dr_en_m)
        tlat, tlon = frame.to_latlon(r.trajectory_en_m)
        flat, flon = frame.to_latlon(np.vstack([c.dr_en_m[-1], c.fix_en_m]))
        ax.plot(dlon, dlat, "--", color="grey", lw=1, label="dead-reckoned" if k == 0 else None)
        ax.plot(tlon, tlat, "-", color="tab:green", lw=1.5, label="corrected (EM)" if k == 0 else None)
        ax.plot(flon, flat, "-", color="tab:red", lw=1, label="drift" if k == 0 else None)
        ax.plot(flon[1:], flat[1:], "o", color="tab:red", ms=4, label="GPS fix" if k == 0 else None)
        fixes.append((r.index, float(flon[1]), float(flat[1])))
    slat, slon = frame.to_latlon(ups[0].surfaced.cycle.dr_en_m[:1])
    ax.plot(slon, slat, "s", color="tab:green", ms=9, mec="k", label="start", zorder=5)
    uploads = rep.recording.records(TOPIC_UPLOAD)
    targets = {(a["target_lat"], a["target_lon"]) for rec in uploads for a in rec["aims"]}
    if targets:
        tlat, tlon = zip(*sorted(targets))
        ax.plot(tlon, tlat, "k*", ms=12, label="intended waypoints")
    flown = [rec["aims"][0] for rec in uploads if rec.get("ok") and rec["aims"]]  # the leg each upload steered
    for k, a in enumerate(flown):
        ax.plot([a["target_lon"], a["aim_lon"]], [a["target_lat"], a["aim_lat"]], ":", color="m", lw=1)
        ax.plot(a["aim_lon"], a["aim_lat"], "m^", ms=7, label="compensated aim (flown)" if k == 0 else None)
    _scale_bar(ax, frame.lat0_deg)
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis):       # five-decimal degrees: a few ticks, or their labels run together
        axis.set_major_locator(MaxNLocator(nbins=5))
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    utc = utc_text(None if rep.unix_offset_s is None else t + rep.unix_offset_s)
    about = (f"{len(ups)} cycles, numbered from 0 at their fix; current at {utc or f't = {t:.0f} s'} "
             f"({(t - latest) / 3600:+.1f} h from the last fix)")
    ax.set_title("\n".join(textwrap.wrap(Path(log_path).name, TITLE_CHARS) + textwrap.wrap(about, TITLE_CHARS)),
                 fontsize=9, loc="left")
    ax.set_aspect(1 / np.cos(np.radians(frame.lat0_deg)))
    # the legend and the arrows' key below the axes, never over the data or the title
    fig.legend(*ax.get_legend_handles_labels(), loc="lower left", bbox_to_anchor=(0.01, 0.0), ncol=3, fontsize=8,
               frameon=False)
    speed_key = _nice(float(np.max(np.hypot(mean[:, 0], mean[:, 1]))) or 0.1)
    ax.quiverkey(arrows, 0.84, 0.05, speed_key, f"{speed_key:g} m/s", labelpos="E", coordinates="figure",
                 fontproperties={"size": 8})
    fig.tight_layout(rect=(0, LEGEND_BAND, 1, 1))
    fig.canvas.draw()              # places the axes (their aspect) so that data map to the page
    # cycle numbers last, once the axes have their place: fixes closer than a label share one
    to_pt = 72.0 / fig.dpi
    at_pt = ax.transData.transform([(lon, lat) for _, lon, lat in fixes]) * to_pt
    for group in _label_clusters(at_pt, LABEL_PT):
        _, lon, lat = fixes[group[0]]
        ax.annotate(", ".join(str(fixes[k][0]) for k in group), (lon, lat), xytext=(4, 4), textcoords="offset points",
                    fontsize=8, color="tab:red", fontweight="bold", gid="cycle-label")
    return fig
