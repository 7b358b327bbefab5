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

from agent.agentcore import AgentCore, EstimationWorker, UpdateResult
from agent.core.config import AgentConfig
from agent.recording.readers import DecodeStats, decode, is_mcap, iter_raw, mcap_metadata
from agent.recording.sessions import session_files
from agent.shell.driver import ActionRunner
from agent.shell.runtime import close_recorder, open_recorder

log = logging.getLogger("driftnav.replay")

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
    return AgentConfig(**{k: v for k, v in data.items() if k in names})


@dataclass
class Replayed:
    """What a replay leaves: the core (cycles, summary, frame), the final estimate, every update."""

    core: AgentCore
    worker: EstimationWorker
    recorder: object = None
    updates: list = field(default_factory=list)
    messages: int = 0
    interrupted: bool = False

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
    """A one-line progress report on stderr, redrawn at most twice a second."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.t0 = self.last = time.monotonic()
        self.shown = False

    def update(self, n: int, rep: Replayed, log_time_ns: int, first_ns: int) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S:
            return
        self.last, self.shown = now, True
        hours = (log_time_ns - first_ns) / 3.6e12
        print(f"\rreplay {self.name}: {n} messages, {hours:.1f} h of log, {rep.surfacings} surfacings, "
              f"{len(rep.cycles)} cycles, {n / (now - self.t0):.0f} msg/s ", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.shown:
            print(file=sys.stderr, flush=True)


def replay(log_path, *, out_path=None, summary_json=None, config: AgentConfig | None = None,
           on_update: Callable | None = None, progress: bool | None = None,
           stats: DecodeStats | None = None) -> Replayed:
    """Run a log through a core that does not steer, as fast as possible.

    `config`: default, the recording's own (recorded_config), else AgentConfig(); either way
    passive, with no link, mission file or log directory.
    `out_path`: record the replay (raw inbound packets and every decoded channel) there.
    `summary_json`: the summary (channels.summary) at the end; `"partial": true` when the replay
    was interrupted. `on_update(replayed, update_result)` after each estimate update.
    `progress`: the progress line (default: when stderr is a terminal). `stats`: decode counts.
    """
    log_path = Path(log_path)
    files = session_files(log_path)
    if config is None:
        config = recorded_config(files[0]) or AgentConfig()
    config = dataclasses.replace(config, passive=True, log_dir=None, summary_json=None, mission_file=None,
                                 connect=None)
    clock = [0]
    recorder = open_recorder(config, path=Path(out_path), clock_ns=lambda: clock[0]) if out_path else None
    core = AgentCore(config, steering=False)
    worker = EstimationWorker(config.estimator, config.learn_every)
    rep = Replayed(core, worker, recorder)

    def collect(result) -> None:
        if isinstance(result, UpdateResult):
            rep.updates.append(result)
            if on_update is not None:
                on_update(rep, result)

    runner = ActionRunner(core, worker, clock_ns=lambda: clock[0], recorder=recorder, summary_json=summary_json,
                          on_result=collect)
    show = sys.stderr.isatty() if progress is None else progress
    bar = _Progress(log_path.name) if show else None
    stats = stats if stats is not None else DecodeStats()
    if len(files) > 1:
        log.info("replaying %d parts of one session: %s", len(files), ", ".join(f.name for f in files))
    t0 = time.monotonic()
    first_ns = None
    try:
        for raw, msg in decode(iter_raw(files), stats=stats):
            clock[0] = t = raw.log_time_ns
            runner.run(core.handle(msg, raw.packet, t))
            rep.messages += 1
            if first_ns is None:
                first_ns = t
            if bar is not None and not rep.messages & 1023:
                bar.update(rep.messages, rep, t, first_ns)
    except KeyboardInterrupt:
        rep.interrupted = True
    finally:
        if bar is not None:
            bar.done()
        runner.write_summary(partial=rep.interrupted)
        close_recorder(recorder)
    log.info("replayed %s: %d messages (%d bad CRC), %d surfacings, %d cycles in %.1f s%s", log_path, rep.messages,
             stats.bad_crc, rep.surfacings, len(rep.cycles), time.monotonic() - t0,
             " (interrupted: partial)" if rep.interrupted else "")
    return rep
