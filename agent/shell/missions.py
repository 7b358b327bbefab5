"""Which missions a path holds: what `replay` is given for each, and the Slocum cache beside it.

A mission is one recording (an MCAP file or a folder holding one session, a MAVLink .tlog) or
one glider log: a folder of glider files, or a folder whose one subfolder of glider files is
the log (`modena-2015/binary/`), with the Slocum sensor-list caches in a `cac/` subfolder
(`modena-2015/cac/`) as the GUTILS and Glider DAC layouts keep them. Any other folder is a
folder of missions: each of its subfolders and recording files that is one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from agent.recording.gliders import detect_format
from agent.recording.exceptions import NotARecording
from agent.recording.sniff import check_recording

CACHE_FOLDER = "cac"


@dataclass(frozen=True)
class MissionInput:
    """One mission: its name, what replay reads, the Slocum cache, and the mission's own path
    (the folder or file it was found as, named `name`)."""

    name: str
    log: Path
    cache_dir: Path | None = None
    path: Path | None = None


def _glider(path: Path) -> bool:
    try:
        return detect_format(path) is not None
    except ValueError:        # NetCDF 4 files without h5py: glider files all the same (the replay says so)
        return True


def mission_log(folder: Path) -> Path | None:
    """What `replay` is given for a mission folder: the folder (glider files or MCAP recordings
    in it), or its only subfolder besides `cac/` when that holds glider files; None otherwise."""
    folder = Path(folder)
    if _glider(folder) or any(folder.glob("*.mcap")):
        return folder
    subs = [p for p in sorted(folder.iterdir()) if p.is_dir() and p.name != CACHE_FOLDER]
    return subs[0] if len(subs) == 1 and _glider(subs[0]) else None


def _is_recording(path: Path) -> bool:
    try:
        check_recording(path)
    except (NotARecording, OSError):
        return False
    return True


def mission_input(path) -> MissionInput | None:
    """The mission `path` is (a recording file, a glider file, a mission folder), else None."""
    path = Path(path)
    if path.is_file():
        return MissionInput(path.stem, path, path=path) if _glider(path) or _is_recording(path) else None
    if not path.is_dir():
        return None
    log = mission_log(path)
    if log is None:
        return None
    cache = path / CACHE_FOLDER
    return MissionInput(path.name, log, cache if cache.is_dir() else None, path)


def require_mission(path) -> MissionInput:
    """`mission_input(path)`, or the error naming `path` and what it is not (FileNotFoundError,
    NotARecording) when it is no one mission."""
    one = mission_input(path)
    if one is None:
        check_recording(Path(path))     # raises, naming what the path holds
        raise NotARecording(f"{path}: not one mission (a recording, a glider log or a folder of either)")
    return one


def find_missions(paths) -> tuple[list[MissionInput], list[Path]]:
    """(every mission under `paths`, the entries of folders of missions that are none).

    Each path is a mission or a folder of missions; missions come in the order given and,
    within a folder, by name; one given twice is kept once. Missions of one name are told
    apart by their parent folders (`a/sg005`, `b/sg005`). ValueError naming a path that is
    neither a mission nor a folder holding one."""
    found: dict[Path, MissionInput] = {}
    skipped: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or directory")
        one = mission_input(p)
        if one is not None:
            found.setdefault(one.log.resolve(), one)
            continue
        entries = sorted(p.iterdir()) if p.is_dir() else []
        inside = [(q, m) for q in entries if (m := mission_input(q)) is not None]
        if not inside:
            raise ValueError(f"{p}: not a mission (a recording, a glider log or a folder of either) nor a folder "
                             f"of missions")
        skipped += [q for q in entries if q not in dict(inside)]
        for m in dict(inside).values():
            found.setdefault(m.log.resolve(), m)
    missions = list(found.values())
    roots = [(m.path or m.log).resolve() for m in missions]
    names = [m.name for m in missions]
    for depth in range(2, max(len(r.parts) for r in roots) + 1):
        repeated = {n for n in names if names.count(n) > 1}
        if not repeated:
            break
        names = ["/".join(r.parts[-depth:-1] + (m.name,)) if n in repeated else n
                 for r, m, n in zip(roots, missions, names)]
    return [replace(m, name=n) for n, m in zip(names, missions)], skipped
