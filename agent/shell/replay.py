"""The replay driver: a recording through the same core as live, on the log's clock; nothing sent.

LOG is anything `agent.recording.reader.open_recording` reads: one of our MCAP recordings
(given the first part of a rotated session, or its directory, every part in order), a MAVLink
.tlog, or a glider log. The core does not steer and there is no link, so nothing is ever sent;
estimation runs inline, in the order live ran it, with the configuration the recording's
metadata names (unless one is given), so the cycles and estimates are exactly the live run's.
The recording's items go through the one feed loop (`agent.shell.feed`); the core's time and
every log time of the output MCAP are the recording's own clock, so two replays of one log
write the same bytes on every channel but `/driftnav/timing` (the host's measured durations).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from agent.agentcore import AgentCore, EstimationWorker, UpdateResult
from agent.core.config import AgentConfig
from agent.recording.gliders import GliderMission
from agent.recording.reader import GliderLog, RecordedCycles, Recording, open_recording
from agent.recording.readers import DecodeStats
from agent.shell.driver import ActionRunner
from agent.shell.feed import feed
from agent.shell.sinks import close_recorder, open_recorder

log = logging.getLogger("driftnav.shell.replay")

PROGRESS_INTERVAL_S = 0.5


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
    recording: Recording | None = None            # what was read (its recorded records, its files)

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
    def learned_cycles(self) -> list:
        """The `Cycle`s the estimate took in (the updates it accepted), in its frame."""
        return [u.surfaced.cycle for u in self.updates if u.result is not None]

    @property
    def surfacings(self) -> int:
        return self.core.surfacings


class _Progress:
    """A one-line progress report on stderr, redrawn at most twice a second: vehicle time covered,
    percentage and ETA (from the recordings' message counts), surfacings and cycles. A log line
    first clears it (a filter on the root handlers), so the two never land on top of each other."""

    def __init__(self, name: str, total: int | None, rep: Replayed) -> None:
        self.name = name
        self.total = total
        self.rep = rep
        self.t0 = self.last = time.monotonic()
        self.shown = False
        self.messages = 0
        self.vehicle_s = 0.0          # the autopilot's boot time covered (reboots restart its clock)
        self._last_boot_s: float | None = None
        self._handlers = list(logging.getLogger().handlers)
        for h in self._handlers:
            h.addFilter(self._clear)

    def _clear(self, record) -> bool:
        if self.shown:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
        return True

    def packet(self, packet) -> None:
        """One more packet fed (the feed's `on_packet`); redrawn every 1024."""
        self.messages += 1
        boot_ms = getattr(packet.msg, "time_boot_ms", None)
        if boot_ms is not None:
            t = boot_ms / 1e3
            if self._last_boot_s is not None and t > self._last_boot_s:
                self.vehicle_s += t - self._last_boot_s
            self._last_boot_s = t
        if not self.messages & 1023:
            self.update()

    def update(self) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S:
            return
        self.last, self.shown = now, True
        n, rep = self.messages, self.rep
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


def _passive_config(config: AgentConfig) -> AgentConfig:
    """`config` for a replay: passive, with no link, mission file, summary or log directory of its own."""
    return dataclasses.replace(config, passive=True, log_dir=None, summary_json=None, mission_file=None, connect=None)


def _passive_run(config: AgentConfig, recording: Recording, *, recorder=None, summary_json=None,
                 on_update: Callable | None = None, min_log_level: int = logging.NOTSET) -> tuple[Replayed, ActionRunner]:
    """A core that does not steer, its worker and an inline runner on the recording's clock, for
    the recording's contents (`_passive_config`)."""
    config = _passive_config(config)
    core = AgentCore(config, steering=False, recording=recorder is not None)
    worker = EstimationWorker(config.estimator, config.learn_every)
    rep = Replayed(core, worker, recorder, recorded_unix_offset_s=recording.unix_offset_s, recording=recording)

    def collect(result) -> None:
        if isinstance(result, UpdateResult):
            rep.updates.append(result)
            if on_update is not None:
                on_update(rep, result)

    runner = ActionRunner(core, worker, clock_ns=recording.clock_ns, recorder=recorder, summary_json=summary_json,
                          on_result=collect, min_log_level=min_log_level)
    return rep, runner


def replay(log_path, *, out_path=None, summary_json=None, config: AgentConfig | None = None,
           on_update: Callable | None = None, progress: bool | None = None,
           stats: DecodeStats | None = None, format: str | None = None, current_correction: str = "auto",
           cache_dir=None, min_log_level: int = logging.NOTSET) -> Replayed:
    """Run a log through a core that does not steer, as fast as possible.

    `config`: default, the recording's own (its metadata), else AgentConfig(); either way
    passive, with no link, mission file or log directory.
    `out_path`: record the replay (raw inbound packets and every decoded channel) there.
    `summary_json`: the summary (channels.summary), `"partial": true` while the replay runs and
    when it was interrupted; a replay that fails (an unreadable log, a glider log without a
    dive) writes none. `on_update(replayed, update_result)` after each estimate update.
    `progress`: the progress line (default: when stderr is a terminal). `stats`: decode counts.
    `format`: "mavlink" or a glider format (`agent.recording.well_known`); default: from the
    content. `current_correction`, `cache_dir`: for Slocum logs. `min_log_level`: the core's log
    lines below it are not logged.
    """
    recording = open_recording(log_path, format=format, stats=stats, current_correction=current_correction,
                               cache_dir=cache_dir)
    return _replay(recording, Path(log_path), out_path=out_path, summary_json=summary_json, config=config,
                   on_update=on_update, progress=progress, min_log_level=min_log_level)


def _replay(recording: Recording, log_path: Path, *, out_path=None, summary_json=None,
            config: AgentConfig | None = None, on_update: Callable | None = None,
            progress: bool | None = None, min_log_level: int = logging.NOTSET) -> Replayed:
    glider = isinstance(recording, GliderLog)
    config = _passive_config(config or recording.config or AgentConfig())
    recorder = open_recorder(config, path=Path(out_path), clock_ns=recording.clock_ns) if out_path else None
    rep, runner = _passive_run(config, recording, recorder=recorder, summary_json=summary_json, on_update=on_update,
                               min_log_level=min_log_level)
    runner.in_progress = True        # summaries written before the end say partial
    completed = False
    show = not glider and (sys.stderr.isatty() if progress is None else progress)
    bar = _Progress(log_path.name, recording.message_count(), rep) if show else None
    t0 = time.monotonic()
    try:
        if len(recording.files) > 1:
            log.info("replaying %d parts of one session: %s", len(recording.files),
                     ", ".join(f.name for f in recording.files))
        for line in recording.notes:
            log.info("%s: %s", recording.vehicle, line)
        feed(rep.core, runner, recording, on_packet=bar.packet if bar is not None else None)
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
    rep.mission = recording.mission
    if rep.cycles:
        log.info("%s", rep.core.forecast_skill().line())
    done = " (interrupted: partial)" if rep.interrupted else ""
    if glider:
        found = f"{len(rep.mission.dives)} dives" if rep.mission is not None else "reading interrupted"
        log.info("replayed %s mission %s: %s, %d cycles in %.1f s%s", recording.format, log_path, found,
                 len(rep.cycles), time.monotonic() - t0, done)
    else:
        rep.messages = recording.stats.messages
        log.info("replayed %s: %d messages (%d bad CRC), %d surfacings, %d cycles in %.1f s%s", log_path,
                 rep.messages, recording.stats.bad_crc, rep.surfacings, len(rep.cycles), time.monotonic() - t0, done)
    return rep


def recorded_estimate(log_path, config: AgentConfig | None = None) -> Replayed:
    """The estimate a recording ended with, rebuilt from the cycles it holds (`/driftnav/cycle`
    with their tracks and speed sources, in the frame of its "driftnav.origin") without decoding
    its MAVLink again; a recording without such cycles (a .tlog, an older MCAP, a glider log, one
    whose estimate also took in other vehicles' dives: they need its clock) is replayed instead,
    and Ctrl-C during that replay ends the caller (a partial estimate is no answer for `field` or
    `plot`)."""
    recording = open_recording(log_path, cycles=True)
    if not isinstance(recording, RecordedCycles):
        log.info("%s: no estimate recorded in it (a glider log, a .tlog or an older MCAP): replaying it", log_path)
        rep = _replay(recording, Path(log_path), progress=False, config=config)
        if rep.interrupted:
            raise KeyboardInterrupt
        return rep
    rep, runner = _passive_run(config or recording.config or AgentConfig(), recording, min_log_level=logging.WARNING)
    feed(rep.core, runner, recording)
    return rep
