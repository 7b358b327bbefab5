"""The replay driver: a recording through the same core as live, on the log's clock; nothing sent.

LOG is one of our MCAP recordings (its raw `/mavlink/in` channel; given the first part of a
rotated session, or its directory, every part in order), or a MAVLink .tlog. The core does not
steer and there is no link, so nothing is ever sent; estimation runs inline, in the order live
ran it, with the configuration the recording's metadata names (unless one is given), so the
cycles and estimates are exactly the live run's. The core's time and every log time of the
output MCAP are the recording's own, so two replays of one log write the same bytes on every
channel but `/driftnav/timing` (the host's measured durations).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from mcap.reader import make_reader

from agent.agentcore import AgentCore, EstimationWorker, UpdateResult
from agent.core.config import AgentConfig
from agent.detection import Surfaced
from agent.recording.gliders import FORMATS, GliderMission, detect_format, open_glider
from agent.core.estimator_config import OPTION_NAMES, EstimatorConfig
from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.recording import channels
from agent.recording.readers import DecodeStats, decode, is_mcap, iter_mcap_json, iter_raw, mcap_metadata
from agent.recording.sessions import session_files
from agent.shell.driver import ActionRunner
from agent.shell.runtime import close_recorder, open_recorder

log = logging.getLogger("driftnav.shell.replay")

PROGRESS_INTERVAL_S = 0.5


def recorded_config(path) -> AgentConfig | None:
    """The AgentConfig a recording was made with (its "driftnav" metadata), None if it names none.

    Keys this version does not know are left out with a warning; the rest override the defaults.
    """
    if not is_mcap(path):
        return None
    text = mcap_metadata(path).get("driftnav", {}).get("config")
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


@dataclass
class Replayed:
    """What a replay leaves: the core (cycles, summary, frame), the final estimate, every update."""

    core: AgentCore
    worker: EstimationWorker
    recorder: object = None
    updates: list = field(default_factory=list)
    messages: int = 0
    interrupted: bool = False
    recorded_unix_offset_s: float | None = None  # from the recording when the core cannot know it
    mission: GliderMission | None = None          # a glider log: what its reader found

    @property
    def unix_offset_s(self) -> float | None:
        """Unix time minus the estimator's time axis (None when the recording never said)."""
        own = self.core.unix_offset_s
        return own if own is not None else self.recorded_unix_offset_s

    @property
    def frame(self):
        return self.core.frame

    @property
    def estimator(self):
        return self.worker.estimator

    @property
    def cycles(self) -> list[dict]:
        return self.core.cycles

    @property
    def surfacings(self) -> int:
        return self.core.surfacings


class _Progress:
    """A one-line progress report on stderr, redrawn at most twice a second: vehicle time covered,
    percentage and ETA (from the recordings' message counts), surfacings and cycles. A log line
    first clears it (a filter on the root handlers), so the two never land on top of each other."""

    def __init__(self, name: str, total: int | None) -> None:
        self.name = name
        self.total = total
        self.t0 = self.last = time.monotonic()
        self.shown = False
        self.vehicle_s = 0.0          # the autopilot's boot time covered (reboots restart its clock)
        self._last_boot_s: float | None = None
        self._handlers = list(logging.getLogger().handlers)
        for h in self._handlers:
            h.addFilter(self._clear)

    def _clear(self, record) -> bool:
        if self.shown:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
        return True

    def message(self, msg) -> None:
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            t = boot_ms / 1e3
            if self._last_boot_s is not None and t > self._last_boot_s:
                self.vehicle_s += t - self._last_boot_s
            self._last_boot_s = t

    def update(self, n: int, rep: Replayed) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S:
            return
        self.last, self.shown = now, True
        hours = self.vehicle_s / 3600
        done = ""
        if self.total:
            frac = min(n / self.total, 1.0)
            eta = (now - self.t0) * (1 - frac) / frac if frac > 0 else float("nan")
            done = f"{100 * frac:.0f} %, ETA {eta:.0f} s, "
        print(f"\r\033[Kreplay {self.name}: {n} messages, {done}{hours:.1f} h of vehicle time, {rep.surfacings} surfacings, "
              f"{len(rep.cycles)} cycles, {n / (now - self.t0):.0f} msg/s", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        for h in self._handlers:
            h.removeFilter(self._clear)
        if self.shown:
            print(file=sys.stderr, flush=True)


def _message_count(files) -> int | None:
    """Received packets in the recordings (their MCAP summaries), None when a file has none."""
    total = 0
    for f in files:
        if not is_mcap(f):
            return None
        try:
            with open(f, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception:
            return None
        if summary is None or summary.statistics is None:
            return None
        ids = [c.id for c in summary.channels.values() if c.topic == "/mavlink/in"]
        total += sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
    return total


def _passive_config(config: AgentConfig) -> AgentConfig:
    """`config` for a replay: passive, with no link, mission file, summary or log directory of its own."""
    return dataclasses.replace(config, passive=True, log_dir=None, summary_json=None, mission_file=None, connect=None)


def _passive_run(config: AgentConfig, clock: list, *, recorder=None, summary_json=None,
                 on_update: Callable | None = None, min_log_level: int = logging.NOTSET) -> tuple[Replayed, ActionRunner]:
    """A core that does not steer, its worker and an inline runner on the clock `clock[0]`
    (ns), for a recording's contents (`_passive_config`)."""
    config = _passive_config(config)
    core = AgentCore(config, steering=False, recording=recorder is not None)
    worker = EstimationWorker(config.estimator, config.learn_every)
    rep = Replayed(core, worker, recorder)

    def collect(result) -> None:
        if isinstance(result, UpdateResult):
            rep.updates.append(result)
            if on_update is not None:
                on_update(rep, result)

    runner = ActionRunner(core, worker, clock_ns=lambda: clock[0], recorder=recorder, summary_json=summary_json,
                          on_result=collect, min_log_level=min_log_level)
    return rep, runner


def replay(log_path, *, out_path=None, summary_json=None, config: AgentConfig | None = None,
           on_update: Callable | None = None, progress: bool | None = None,
           stats: DecodeStats | None = None, format: str | None = None, current_correction: str = "auto",
           cache_dir=None, min_log_level: int = logging.NOTSET) -> Replayed:
    """Run a log through a core that does not steer, as fast as possible.

    `config`: default, the recording's own (recorded_config), else AgentConfig(); either way
    passive, with no link, mission file or log directory.
    `out_path`: record the replay (raw inbound packets and every decoded channel) there.
    `summary_json`: the summary (channels.summary), `"partial": true` while the replay runs and
    when it was interrupted; a replay that fails (an unreadable log, a glider log without a
    dive) writes none. `on_update(replayed, update_result)` after each estimate update.
    `progress`: the progress line (default: when stderr is a terminal). `stats`: decode counts.
    `format`: "mavlink" or a glider format (`agent.recording.gliders.FORMATS`); default: from
    the content. `current_correction`, `cache_dir`: for Slocum logs. `min_log_level`: the core's
    log lines below it are not logged.
    """
    log_path = Path(log_path)
    glider = format if format in FORMATS else None if format == "mavlink" else detect_format(log_path)
    files = [log_path] if glider else session_files(log_path)
    if config is None:
        config = (None if glider else recorded_config(files[0])) or AgentConfig()
    config = _passive_config(config)
    clock = [0]
    recorder = open_recorder(config, path=Path(out_path), clock_ns=lambda: clock[0]) if out_path else None
    rep, runner = _passive_run(config, clock, recorder=recorder, summary_json=summary_json, on_update=on_update,
                               min_log_level=min_log_level)
    core = rep.core
    runner.in_progress = True        # summaries written before the end say partial
    completed = False
    show = not glider and (sys.stderr.isatty() if progress is None else progress)
    bar = _Progress(log_path.name, _message_count(files)) if show else None
    stats = stats if stats is not None else DecodeStats()
    t0 = time.monotonic()
    try:
        if glider:
            rep.recorded_unix_offset_s = 0.0   # glider logs are stamped in Unix seconds
            rep.mission = open_glider(log_path, format=glider, current_correction=current_correction,
                                      cache_dir=cache_dir)
            _feed_glider(rep.mission, core, runner, clock)
        else:
            _feed_mavlink(files, core, runner, clock, rep, bar, stats)
        completed = True
    except KeyboardInterrupt:
        rep.interrupted = True
    finally:
        if bar is not None:
            bar.done()
        runner.in_progress = False
        if completed or rep.interrupted:   # a failed replay leaves no summary claiming it is whole
            runner.write_summary(partial=rep.interrupted)
        close_recorder(recorder)
    if rep.cycles:
        log.info("%s", core.forecast_skill().line())
    done = " (interrupted: partial)" if rep.interrupted else ""
    if glider:
        found = f"{len(rep.mission.dives)} dives" if rep.mission is not None else "reading interrupted"
        log.info("replayed %s mission %s: %s, %d cycles in %.1f s%s", glider, log_path, found, len(rep.cycles),
                 time.monotonic() - t0, done)
    else:
        log.info("replayed %s: %d messages (%d bad CRC), %d surfacings, %d cycles in %.1f s%s", log_path,
                 rep.messages, stats.bad_crc, rep.surfacings, len(rep.cycles), time.monotonic() - t0, done)
    return rep


def fleet_dives(files) -> list[tuple[int, FleetDive]]:
    """(log time, dive) of the other vehicles' dives a recording's core took in (`/driftnav/fleet`)."""
    return [(t, FleetDive.from_dict(rec)) for f in files if is_mcap(f) for t, rec in iter_mcap_json(f, channels.TOPIC_FLEET)]


def _feed_mavlink(files, core: AgentCore, runner: ActionRunner, clock: list, rep: Replayed, bar, stats) -> None:
    """A MAVLink recording's received packets through the core, in log-time order, then its end;
    the other vehicles' dives it took in go in where it took them (after the packets before)."""
    if len(files) > 1:
        log.info("replaying %d parts of one session: %s", len(files), ", ".join(f.name for f in files))
    fleet = sorted(fleet_dives(files), key=lambda x: x[0])
    k = 0
    for raw, msg in decode(iter_raw(files), stats=stats):
        clock[0] = t = raw.log_time_ns
        while k < len(fleet) and fleet[k][0] < t:
            runner.run(core.handle_fleet_dive(fleet[k][1], fleet[k][0]))
            k += 1
        runner.run(core.handle(msg, raw.packet, t))
        rep.messages += 1
        if bar is not None:
            bar.message(msg)
            if not rep.messages & 1023:
                bar.update(rep.messages, rep)
    for t, dive in fleet[k:]:
        runner.run(core.handle_fleet_dive(dive, t))
    runner.run(core.finish(clock[0]))


# The IOOS archive gives no error for its depth-averaged currents; a glider's DAC comes from its
# flight model and two fixes, good to a few cm/s (Seaglider basestations report 1-3 cm/s).
IOOS_DAC_STD_MPS = 0.03


def _feed_glider(mission: GliderMission, core: AgentCore, runner: ActionRunner, clock: list) -> None:
    """A glider mission through the core's detector-free path: its frame, each dive as a
    surfacing at its fix time (Unix s), then any direct current measurements."""
    for line in mission.assumptions:
        log.info("%s: %s", mission.vehicle or mission.format, line)
    runner.run(core.set_frame(mission.frame))
    for dive in mission.dives:
        cycle = dive.cycle
        clock[0] = int(cycle.surface_time_s * 1e9)
        dr_lat, dr_lon = mission.frame.to_latlon(cycle.dr_en_m[-1])
        ev = Surfaced(cycle, f"{mission.format} dive {dive.dive}", float(dive.fix_latlon_deg[0]),
                      float(dive.fix_latlon_deg[1]), float(np.ravel(dr_lat)[0]), float(np.ravel(dr_lon)[0]),
                      float("nan"), -1)
        runner.run(core.handle_surfacing(ev, clock[0], dive.onboard_forecast_en_mps, dive=dive.dive))
    meas = mission.measurements
    if meas is not None and len(meas.time_s):
        clock[0] = int(float(np.max(meas.time_s)) * 1e9)
        runner.run(core.handle_measurements(meas.time_s, meas.en_m, meas.current_en_mps, IOOS_DAC_STD_MPS, clock[0]))


def recorded_estimate(log_path, config: AgentConfig | None = None) -> Replayed:
    """The estimate a recording ended with, rebuilt from the cycles it holds (`/driftnav/cycle`
    with their tracks and speed sources, in the frame of its "driftnav.origin") without decoding
    its MAVLink again; a recording without such cycles (a .tlog, an older MCAP), or one whose
    estimate also took in other vehicles' dives (they need its clock), is replayed instead."""
    log_path = Path(log_path)
    files = [] if detect_format(log_path) else session_files(log_path)
    mcaps = [f for f in files if is_mcap(f)]
    records = [rec for f in mcaps for _, rec in iter_mcap_json(f, channels.TOPIC_CYCLE)] if mcaps else []
    origin = mcap_metadata(mcaps[0]).get(channels.ORIGIN_METADATA_NAME) if mcaps else None
    if not records or origin is None or not all("track" in r and "speed_source" in r for r in records) or \
            fleet_dives(mcaps):
        return replay(log_path, progress=False, config=config)
    if config is None:
        config = recorded_config(mcaps[0]) or AgentConfig()
    clock = [0]
    rep, runner = _passive_run(config, clock, min_log_level=logging.WARNING)
    core = rep.core
    runner.run(core.set_frame(LocalFrame(float(origin["lat_deg"]), float(origin["lon_deg"]))))
    for r in sorted(records, key=lambda r: r["index"]):
        cycle = channels.cycle_from_record(r["track"])
        clock[0] = int(cycle.surface_time_s * 1e9)
        ev = Surfaced(cycle, r["dr_source"], r["gps_lat"], r["gps_lon"], r["dr_lat"], r["dr_lon"], float("nan"), -1,
                      speed_source=r["speed_source"])
        runner.run(core.handle_surfacing(ev, clock[0]))
    offsets = [r["surface_unix_s"] - r["surface_time_s"] for r in records if r.get("surface_unix_s") is not None]
    rep.recorded_unix_offset_s = offsets[-1] if offsets else None
    return rep
