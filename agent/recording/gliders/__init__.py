"""Glider logs in: Seaglider basestation NetCDF, Slocum binary logs, IOOS Glider DAC profiles.

`open_glider(path)` reads a file, a folder or a list of them (format detected from content:
a NetCDF file, 3 or 4, with Seaglider GPS variables or with the IOOS depth-averaged current
variables, a Slocum header starting `dbd_label:`) into a
`GliderMission`: the local frame (origin = the mission's first fix), the vehicle, per dive a
driftnav `Cycle` with what the vehicle estimated itself, or (IOOS) time-stamped current
measurements. Slocum needs the `slocum` extra (dbdreader), NetCDF 4 files (Seaglider
basestation 3, most IOOS archives) the `netcdf4` extra (h5py).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from agent.recording.exceptions import NotARecording, UnknownFormat
from agent.recording.gliders.ioos import is_ioos, read_ioos
from agent.recording.gliders.mission import FORMATS, CurrentMeasurements, GliderDive, GliderMission
from agent.recording.gliders.netcdf import NetCDF4Unreadable, unreadable_netcdf4
from agent.recording.gliders.seaglider import is_seaglider, read_seaglider
from agent.recording.gliders.slocum import CORRECTION_MODES, is_slocum, read_slocum

__all__ = ["FORMATS", "CORRECTION_MODES", "CurrentMeasurements", "GliderDive", "GliderMission",
           "NetCDF4Unreadable", "detect_format", "open_glider"]

_DETECTORS = (("seaglider", is_seaglider), ("slocum", is_slocum), ("ioos", is_ioos))


def _detect_file(path: Path) -> str | None:
    for name, test in _DETECTORS:
        if test(path):
            return name
    return None


def detect_format(path) -> str | None:
    """'seaglider', 'slocum' or 'ioos' from the content of a file, a folder or a list; else None.

    A folder (or list) takes the format of the glider files in it; None when there are none
    or when they are of more than one format. NetCDF 4 files that cannot be looked into (no
    h5py) raise NetCDF4Unreadable, saying what they seem to be, unless other glider files decide.
    """
    if isinstance(path, (list, tuple)):
        kinds = Counter(k for p in path if (k := detect_format(p)) is not None)
        return next(iter(kinds)) if len(kinds) == 1 else None
    p = Path(path)
    if p.is_file():
        return _detect_file(p)
    if not p.is_dir():
        return None
    kinds, unreadable = Counter(), []
    for f in sorted(p.iterdir()):
        if f.is_file():
            try:
                kind = _detect_file(f)
            except NetCDF4Unreadable:
                unreadable.append(f)
                continue
            kinds.update([kind] if kind else [])
    if unreadable and not kinds:
        raise unreadable_netcdf4(p, unreadable)
    return next(iter(kinds)) if len(kinds) == 1 else None


def open_glider(path, *, format: str | None = None, current_correction: str = "auto",
                cache_dir=None) -> GliderMission:
    """Read a glider mission from `path` (file, folder or list), detecting the format unless given.

    `current_correction` (on/off/auto) and `cache_dir` (the `.cac` sensor-list cache) apply to
    Slocum logs only.
    """
    fmt = format or detect_format(path)
    if fmt is None:
        raise NotARecording(f"{path}: not a recognised glider log (expected Seaglider NetCDF, Slocum "
                            f"dbd/sbd, or IOOS NetCDF profiles; force one with format=...)")
    if fmt not in FORMATS:
        raise UnknownFormat(f"format {fmt!r}: expected one of {FORMATS}")
    if current_correction not in CORRECTION_MODES:
        raise ValueError(f"current_correction {current_correction!r}: expected one of {CORRECTION_MODES}")
    if fmt == "seaglider":
        return read_seaglider(path)
    if fmt == "slocum":
        return read_slocum(path, current_correction=current_correction, cache_dir=cache_dir)
    return read_ioos(path)
