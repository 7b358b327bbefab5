"""Recording sessions: which MCAP files belong to one agent run, and which runs to resume.

Every file the recorder writes carries a "driftnav.session" record (session id, part number);
a run that resumed earlier ones names them in its "driftnav.resume" record. Everything that
groups files by those records lives here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from agent.recording.exceptions import SessionError
from agent.recording.readers import is_mcap, mcap_metadata
from agent.recording.recorder import SESSION_METADATA_NAME

logger = logging.getLogger("driftnav.recording.sessions")

RESUME_METADATA_NAME = "driftnav.resume"  # written by a resumed run: the sessions it rebuilt from


@dataclass(frozen=True)
class Session:
    """One agent run in a log directory."""

    session_id: str
    files: tuple[Path, ...]           # parts in order
    modified_s: float                 # last part's mtime (Unix s)
    resumed: tuple[str, ...] = ()     # sessions it had resumed, oldest first



def _part_info(path: Path) -> tuple[str, int, tuple[str, ...]]:
    """(session id, part, sessions it resumed) from a part's metadata; (f"file:{path}", 1, ())
    for an MCAP without a "driftnav.session" record, part 0 for an unreadable one."""
    try:
        meta = mcap_metadata(path)
    except (OSError, ValueError) as exc:
        logger.warning("%s: unreadable, left out of its session: %s", path, exc)
        return f"unreadable:{path}", 0, ()
    rec = meta.get(SESSION_METADATA_NAME)
    if not rec or "session" not in rec:
        return f"file:{path}", 1, ()
    try:
        part = int(rec.get("part", 1))
    except ValueError:
        part = 1
    chain = meta.get(RESUME_METADATA_NAME, {}).get("sessions", "")
    return rec["session"], part, tuple(x for x in chain.split(",") if x)


def session_files(path) -> list[Path]:
    """The files of one recording, in order.

    - a .tlog (or any non-MCAP file): itself;
    - an MCAP part: it and the later parts of its session found next to it (by the
      "driftnav.session" id and part number), so the first part gives the whole session;
    - a directory: the one session its `*.mcap` files hold (SessionError naming the sessions if
      there are several; pass one of their files instead).
    A session the agent resumed after a crash (agent.shell.resume) names the sessions it rebuilt
    from in its "driftnav.resume" record; given its first part (or the directory), their
    parts come first, as the agent read them, so replay reproduces the resumed run.
    """
    path = Path(path)
    if not path.is_dir() and not is_mcap(path):
        return [path]
    folder = path if path.is_dir() else path.parent
    sessions: dict[str, list[tuple[int, Path]]] = {}
    resumed: dict[str, tuple[str, ...]] = {}
    for f in sorted(folder.glob("*.mcap")):
        sid, part, chain = _part_info(f)
        if part:
            sessions.setdefault(sid, []).append((part, f))
            if chain:
                resumed[sid] = chain
    if path.is_dir():
        if not sessions:
            raise SessionError(f"{path}: no MCAP recordings in this directory")
        inside = {s for chain in resumed.values() for s in chain}
        heads = [sid for sid in sessions if sid not in inside]
        if len(heads) != 1:
            firsts = ", ".join(min(sessions[sid])[1].name for sid in heads)
            raise SessionError(f"{path}: holds {len(heads)} recording sessions (first files: {firsts}); "
                             f"pass one file to replay its session")
        sid, first = heads[0], None
    else:
        found = [(s, p) for s, parts in sessions.items() for p, f in parts if f == path]
        if not found:
            return [path]  # unreadable: the reader says why
        sid, first = found[0]
    parts = sorted(pt for pt in sessions[sid] if first is None or pt[0] >= first)
    numbers = [p for p, _ in parts]
    if numbers != list(range(numbers[0], numbers[0] + len(numbers))):
        logger.warning("%s: session parts %s are not consecutive; some part is missing", path, numbers)
    files = [f for _, f in parts]
    if numbers[0] == min(p for p, _ in sessions[sid]) and resumed.get(sid):
        before = []
        for other in resumed[sid]:
            if other in sessions:
                before += [f for _, f in sorted(sessions[other])]
            else:
                logger.warning("%s: resumed session %s is not in %s; replaying without it", path, other, folder)
        files = before + files
    return files


def find_sessions(log_dir, exclude_session: str | None = None) -> list[Session]:
    """The agent's sessions in `log_dir`, oldest first by last modification (files without a
    session record, and `exclude_session`, left out)."""
    groups: dict[str, list[tuple[int, Path]]] = {}
    resumed: dict[str, tuple[str, ...]] = {}
    for path in sorted(Path(log_dir).glob("*.mcap")):
        sid, part, chain = _part_info(path)
        if not part or sid.startswith(("file:", "unreadable:")) or sid == exclude_session:
            continue
        groups.setdefault(sid, []).append((part, path))
        if chain:
            resumed[sid] = chain
    out = []
    for sid, parts in groups.items():
        files = tuple(p for _, p in sorted(parts))
        out.append(Session(sid, files, max(p.stat().st_mtime for p in files), resumed.get(sid, ())))
    return sorted(out, key=lambda s: s.modified_s)
