"""One way to read a recording: `open_recording(path)` for every format (after mcap's `make_reader`).

`open_recording` asks `agent.recording.sniff.check_recording` what the path holds and returns
the reader for that format. Each reader yields, in time order, the items of
`agent.recording.records`:

- our MCAP recordings (one file, the parts of a rotated or resumed session, or their folder:
  `agent.recording.sessions.session_files`) and MAVLink .tlog files: a `Packet` for every
  received packet (and, when asked for, every sent one) at its log time, and a
  `FleetSurfacing` for every other vehicle's dive the recording's core took in, where it did;
- an MCAP's recorded cycles instead of its packets (`cycles=True`, when every cycle was
  recorded whole, with its track and speed source, and so was the frame's origin): a `Frame`,
  then a `Surfacing` per cycle at its surfacing time -- the estimate without decoding the
  MAVLink again (not for a recording whose estimate took in other vehicles' dives: those
  are on its log clock, not the cycles');
- glider logs (Seaglider, Slocum with its `cac` cache, IOOS; `agent.recording.gliders`): a
  `Frame`, a `Surfacing` per dive at its fix time, then an IOOS archive's `Measurements` at
  the time of the latest.

A reader is iterated once. Its clock (`clock_ns()`) is the time of the newest item it has
yielded (0 before the first): the clock a driver fed from it runs on, the recorder's log times
included. What a recording says of itself: `config` (the AgentConfig it was made with),
`unix_offset_s` (when the recording itself, not its stream, ties its times to Unix time),
`records(topic)` (its recorded JSON), `notes` (what a reader assumed), `message_count()`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from mcap.reader import make_reader

from agent.core.config import AgentConfig
from agent.core.estimator_config import OPTION_NAMES, EstimatorConfig
from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.recording import channels
from agent.recording.gliders import GliderMission, open_glider
from agent.recording.gliders.ioos import DAC_STD_MPS
from agent.recording.readers import (DecodeStats, decode, iter_mcap_json, iter_mcap_raw, iter_mcap_records, iter_tlog,
                                     mcap_metadata)
from agent.recording.recorder import METADATA_NAME, RAW_TOPICS
from agent.recording.records import FleetSurfacing, Frame, Item, Measurements, Packet, RawPacket, Surfacing
from agent.recording.sessions import session_files
from agent.recording.sniff import check_recording
from agent.recording.well_known import GLIDER_FORMATS, Format

log = logging.getLogger("driftnav.recording.reader")


def recorded_config(path) -> AgentConfig | None:
    """The AgentConfig an MCAP recording was made with (its "driftnav" metadata), None if it
    names none. Keys this version does not know are left out with a warning; the rest override
    the defaults."""
    text = mcap_metadata(path).get(METADATA_NAME, {}).get("config")
    if text is None:
        return None
    try:
        data = json.loads(text)
    except ValueError:
        log.warning("%s: recorded config is not JSON; using the default configuration", path)
        return None
    names = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        log.warning("%s: recorded config keys %s unknown to this version, ignored", path, unknown)
    data = {k: v for k, v in data.items() if k in names}
    if "estimator" in data:   # its flat table, as TOML writes it (every version's recordings)
        table = data["estimator"]
        unknown = sorted(set(table) - set(OPTION_NAMES))
        if unknown:
            log.warning("%s: recorded [estimator] keys %s unknown to this version, ignored", path, unknown)
        data["estimator"] = EstimatorConfig.from_options({k: v for k, v in table.items() if k not in unknown})
    return AgentConfig(**data)


class Recording:
    """One recording of one `format` in its `files`, read in time order by iterating it once."""

    unix_offset_s: float | None = None    # Unix time minus the recording's time axis, if it says
    mission: GliderMission | None = None  # a glider log: what its reader found, once read

    def __init__(self, format: str, files: Iterable) -> None:
        self.format = format
        self.files = tuple(Path(f) for f in files)
        self._clock_ns = 0

    def __iter__(self) -> Iterator[Item]:
        raise NotImplementedError

    def clock_ns(self) -> int:
        """The recording's clock: the time of the newest item yielded (ns; 0 before the first)."""
        return self._clock_ns

    @property
    def config(self) -> AgentConfig | None:
        """The configuration the recording was made with (our MCAP recordings name it)."""
        return recorded_config(self.files[0]) if self.format == Format.MCAP else None

    def records(self, topic: str) -> list[dict]:
        """The JSON records of `topic` in every file, in order (none but in our MCAP recordings)."""
        if self.format != Format.MCAP:
            return []
        return [rec for f in self.files for _, rec in iter_mcap_json(f, topic)]

    @property
    def vehicle(self) -> str | None:
        return None

    @property
    def notes(self) -> tuple[str, ...]:
        """What the reader assumed where the log did not say, in words."""
        return ()

    def message_count(self) -> int | None:
        """Received packets in the recording when its files say so cheaply, else None."""
        return None


class MavlinkLog(Recording):
    """Our MCAP recordings and .tlog files: their packets of `directions` ("in" received, "out"
    sent; a .tlog holds received ones only) as `Packet`s; decode counts go to `stats`."""

    def __init__(self, format: str, files: Iterable, directions: Iterable[str] = ("in",),
                 stats: DecodeStats | None = None) -> None:
        super().__init__(format, files)
        self.directions = tuple(directions)
        if format == Format.TLOG and self.directions != ("in",):
            raise ValueError(f"{self.files[0]}: a .tlog has no direction; only 'in' can be read from it")
        self.stats = stats if stats is not None else DecodeStats()

    def _raw(self, fleet: list):
        """The packets; the other vehicles' dives the core took in (read in the same pass) go to `fleet`."""
        for path in self.files:
            if self.format != Format.MCAP:
                yield from iter_tlog(path)
                continue
            for x in iter_mcap_raw(path, directions=self.directions, json_topics=(channels.TOPIC_FLEET,)):
                if isinstance(x, RawPacket):
                    yield x
                else:
                    fleet.append(FleetSurfacing(x[1], FleetDive.from_dict(x[2])))

    def __iter__(self) -> Iterator[Packet | FleetSurfacing]:
        fleet: list[FleetSurfacing] = []

        def taken_in():       # what was read before the packet decode yields next, in the recorded order
            for item in fleet:
                self._clock_ns = max(self._clock_ns, item.time_ns)
                yield item
            fleet.clear()
        for packet in decode(self._raw(fleet), stats=self.stats):
            yield from taken_in()
            self._clock_ns = packet.raw.log_time_ns
            yield packet
        yield from taken_in()

    def message_count(self) -> int | None:
        """Received packets in the MCAP files' summaries (None for a .tlog or a file without one)."""
        if self.format != Format.MCAP:
            return None
        total = 0
        for f in self.files:
            try:
                with open(f, "rb") as fh:
                    summary = make_reader(fh).get_summary()
            except Exception:
                return None
            if summary is None or summary.statistics is None:
                return None
            ids = [c.id for c in summary.channels.values() if c.topic == RAW_TOPICS["in"]]
            total += sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
        return total


class RecordedCycles(Recording):
    """The cycles an MCAP recording holds (`/driftnav/cycle`), in the frame of its origin."""

    def __init__(self, files: Iterable, cycles: list[dict], origin: dict) -> None:
        super().__init__(Format.MCAP, files)
        self._cycles = sorted(cycles, key=lambda r: r["index"])
        self._origin = origin
        offsets = [r["surface_unix_s"] - r["surface_time_s"] for r in cycles if r.get("surface_unix_s") is not None]
        self.unix_offset_s = offsets[-1] if offsets else None

    @classmethod
    def find(cls, files: list[Path]) -> RecordedCycles | None:
        """The cycles of an MCAP session when every one was recorded whole (its track and speed
        source) and so was the frame's origin, and no other vehicle's dive was taken in; else None
        (a replay must decode the packets)."""
        found = [(topic, rec) for f in files
                 for topic, _, rec in iter_mcap_records(f, (channels.TOPIC_CYCLE, channels.TOPIC_FLEET))]
        records = [rec for topic, rec in found if topic == channels.TOPIC_CYCLE]
        origin = mcap_metadata(files[0]).get(channels.ORIGIN_METADATA_NAME)
        if not records or origin is None or len(records) < len(found) or \
                not all("track" in r and "speed_source" in r for r in records):
            return None
        return cls(files, records, origin)

    def __iter__(self) -> Iterator[Frame | Surfacing]:
        yield Frame(LocalFrame(float(self._origin["lat_deg"]), float(self._origin["lon_deg"])))
        for r in self._cycles:
            cycle = channels.cycle_from_record(r["track"])
            self._clock_ns = t = int(cycle.surface_time_s * 1e9)
            yield Surfacing(t, cycle, r["dr_source"], (r["gps_lat"], r["gps_lon"]), (r["dr_lat"], r["dr_lon"]),
                            speed_source=r["speed_source"])


class GliderLog(Recording):
    """A glider mission (a file, a folder or a list of its files), read on first use. Its
    times are Unix seconds, so its Unix offset is 0."""

    unix_offset_s = 0.0

    def __init__(self, path, format: str, *, current_correction: str = "auto", cache_dir=None) -> None:
        super().__init__(format, [path])
        self._path, self._correction, self._cache_dir = path, current_correction, cache_dir

    def read(self) -> GliderMission:
        """The mission (read once: its frame, its dives, its current measurements)."""
        if self.mission is None:
            self.mission = open_glider(self._path, format=self.format, current_correction=self._correction,
                                       cache_dir=self._cache_dir)
        return self.mission

    @property
    def vehicle(self) -> str:
        mission = self.read()
        return mission.vehicle or mission.format

    @property
    def notes(self) -> tuple[str, ...]:
        return self.read().assumptions

    def __iter__(self) -> Iterator[Frame | Surfacing | Measurements]:
        mission = self.read()
        frame = mission.frame
        yield Frame(frame)
        for dive in mission.dives:
            cycle = dive.cycle
            self._clock_ns = t = int(cycle.surface_time_s * 1e9)
            dr_lat, dr_lon = frame.to_latlon(cycle.dr_en_m[-1])
            yield Surfacing(t, cycle, f"{mission.format} dive {dive.dive}",
                            (float(dive.fix_latlon_deg[0]), float(dive.fix_latlon_deg[1])),
                            (float(np.ravel(dr_lat)[0]), float(np.ravel(dr_lon)[0])),
                            onboard_current_en_mps=dive.onboard_forecast_en_mps, dive=dive.dive)
        meas = mission.measurements
        if meas is not None and len(meas.time_s):
            self._clock_ns = t = int(float(np.max(meas.time_s)) * 1e9)
            yield Measurements(t, meas.time_s, meas.en_m, meas.current_en_mps, DAC_STD_MPS)


def open_recording(path, *, format: str | None = None, directions: Iterable[str] = ("in",), cycles: bool = False,
                   stats: DecodeStats | None = None, current_correction: str = "auto", cache_dir=None) -> Recording:
    """The reader for what `path` holds (see the module docstring).

    `path`: a recording (file or folder), or a list of MCAP files read as the parts of one
    session in that order (as resume finds them; not checked). `format`: `Format.MAVLINK` or a
    glider format; default: from the content. `directions`: the MAVLink packets to read.
    `cycles`: an MCAP's recorded cycles instead of its packets, when it holds them whole.
    `stats`: decode counts. `current_correction`, `cache_dir`: for Slocum logs. Raises
    NotARecording (or FileNotFoundError) for a path that holds nothing to read, SessionError
    for a folder of several sessions.
    """
    if isinstance(path, (list, tuple)):
        return MavlinkLog(Format.MCAP, path, directions, stats)
    path = Path(path)
    kind = check_recording(path, format=format)
    if kind in GLIDER_FORMATS:
        return GliderLog(path, kind, current_correction=current_correction, cache_dir=cache_dir)
    files = session_files(path) if kind == Format.MCAP else [path]
    if cycles and kind == Format.MCAP:
        found = RecordedCycles.find(files)
        if found is not None:
            return found
    return MavlinkLog(kind, files, directions, stats)
