"""The live agent's fleet feed: other vehicles' recordings in a folder, read again as they grow.

`run --fleet DIR` (config `fleet_dir`): every entry of DIR is one other vehicle, named by the
entry -- a folder of its driftnav recordings (MCAP, any number of sessions), a glider folder
(Seaglider or Slocum files, a mission folder with a `cac/` cache, an IOOS file), or one such
file -- put there from shore by whatever carries it (rsync over a radio link, files mailed over
Iridium). Every `fleet_poll_s` the agent looks again: an entry whose files changed (names,
sizes, modification times) is read again, and its dives not handed in before go to the core
(`FleetDiveReceived` into `AgentCore.handle`, `agent.agentcore.fleet`), which takes them into the estimate.

A driftnav recording's dives are its `/driftnav/cycle` records (the track, its frame's
`driftnav.origin` metadata and `surface_unix_s`): read without decoding its MAVLink, and only
the vehicle's own (the dives it took from its fleet are on `/driftnav/fleet`, not shared on).
A recording still being written is read up to its last complete chunk. A glider folder's dives
are the surfacings its reader yields (`agent.recording.reader.open_recording`), on Unix time. An entry that cannot be
read is reported once (per version of its files) and tried again when it changes.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.recording import channels
from agent.recording.reader import GliderLog, open_recording
from agent.recording.readers import is_mcap, mcap_metadata
from agent.recording.records import Frame, Surfacing
from agent.shell.missions import require_mission

log = logging.getLogger("driftnav.shell.fleet")


def _signature(entry: Path) -> tuple:
    """What changes when an entry's files do: (relative name, size, mtime) of each, sorted."""
    files = [entry] if entry.is_file() else sorted(p for p in entry.rglob("*") if p.is_file())
    out = []
    for f in files:
        try:
            st = f.stat()
        except OSError:
            continue
        out.append((str(f.relative_to(entry.parent)), st.st_size, st.st_mtime_ns))
    return tuple(out)


def recording_dives(entry: Path, vehicle: str) -> list[FleetDive]:
    """The dives of a vehicle's driftnav recordings (a file, or every MCAP under a folder)."""
    files = [entry] if entry.is_file() else sorted(entry.rglob("*.mcap"))
    out = []
    for f in files:
        if not is_mcap(f):
            continue
        origin = mcap_metadata(f).get(channels.ORIGIN_METADATA_NAME)
        if origin is None:
            continue
        frame = LocalFrame(float(origin["lat_deg"]), float(origin["lon_deg"]))
        for rec in open_recording([f]).records(channels.TOPIC_CYCLE):
            unix = rec.get("surface_unix_s")
            if unix is None or "track" not in rec:
                continue     # no Unix time: its dives cannot be put on another vehicle's clock
            cycle = channels.cycle_from_record(rec["track"])
            out.append(FleetDive.from_cycle(cycle, frame, float(unix) - cycle.surface_time_s, vehicle))
    return out


def entry_dives(entry: Path) -> list[FleetDive]:
    """Every dive one entry of the fleet folder holds, named by the entry."""
    vehicle = entry.stem if entry.is_file() else entry.name
    if entry.is_dir() and any(entry.rglob("*.mcap")) or entry.is_file() and is_mcap(entry):
        return recording_dives(entry, vehicle)
    one = require_mission(entry)
    recording = open_recording(one.log, cache_dir=one.cache_dir)
    if not isinstance(recording, GliderLog):
        raise ValueError(f"{entry}: a {recording.format} log; a fleet entry is a driftnav recording (MCAP) "
                         f"or a glider log")
    frame, out = None, []
    for item in recording:
        if isinstance(item, Frame):
            frame = item.frame
        elif isinstance(item, Surfacing):
            out.append(FleetDive.from_cycle(item.cycle, frame, recording.unix_offset_s, vehicle))
    return out


class FleetWatch:
    """The fleet folder and what was handed in from it (module docstring). `poll` does blocking
    file I/O: live, it runs on a thread of its own."""

    def __init__(self, folder, exclude=()):
        self.folder = Path(folder)
        self.exclude = {Path(p).resolve() for p in exclude if p is not None}
        self._signatures: dict[Path, tuple] = {}
        self._failed: dict[Path, tuple] = {}
        self._given: set = set()

    def poll(self) -> list[FleetDive]:
        """The dives not handed in before, from the entries that changed, in order of surfacing."""
        try:
            entries = sorted(p for p in self.folder.iterdir() if not p.name.startswith("."))
        except OSError as exc:
            log.warning("fleet folder %s: %s", self.folder, exc)
            return []
        new: list[FleetDive] = []
        for entry in entries:
            if entry.resolve() in self.exclude:
                continue
            sig = _signature(entry)
            if not sig or self._signatures.get(entry) == sig or self._failed.get(entry) == sig:
                continue
            try:
                dives = entry_dives(entry)
            except Exception as exc:   # one unreadable vehicle must not stop the others
                self._failed[entry] = sig
                log.warning("fleet %s: not read (%s); trying again when its files change", entry, exc)
                continue
            self._signatures[entry] = sig
            for d in dives:
                key = (d.vehicle, round(d.surface_unix_s, 3))
                if key not in self._given:
                    self._given.add(key)
                    new.append(d)
        return sorted(new, key=lambda d: d.surface_unix_s)


class FleetFeed:
    """`FleetWatch.poll` every `poll_s` on a worker thread, its dives handed to `deliver` on the loop."""

    def __init__(self, watch: FleetWatch, poll_s: float, deliver):
        self.watch, self.poll_s, self.deliver = watch, float(poll_s), deliver
        self._due_s = 0.0
        self._busy = False

    def tick(self, loop: asyncio.AbstractEventLoop, now_s: float) -> None:
        if self._busy or now_s < self._due_s:
            return
        self._busy, self._due_s = True, now_s + self.poll_s

        def done(fut) -> None:
            self._busy = False
            exc = fut.exception()
            if exc is not None:
                log.error("fleet folder %s: %r", self.watch.folder, exc)
            elif fut.result():
                self.deliver(fut.result())

        loop.run_in_executor(None, self.watch.poll).add_done_callback(done)
