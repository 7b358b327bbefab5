"""Replay a recording through the same core as live: detector, estimator, records; nothing sent.

LOG is one of our MCAP recordings (its raw `/mavlink/in` channel; given the first part of a
rotated session, or its directory, every part in order), or a MAVLink .tlog. The Agent is
passive and has no link, so nothing is ever sent; estimation runs inline, in the order live
ran it, and with the configuration the recording's metadata names (unless one is given), so
the cycles and estimates are exactly the live run's. The output MCAP keeps the
original log times, so it lines up with the recording in Foxglove.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Callable

from agent.recording import channels
from agent.recording.readers import DecodeStats, decode, is_mcap, iter_raw, mcap_metadata, session_files
from agent.recording.recorder import Recorder
from agent.shell.runtime import Agent, AgentConfig, open_recorder

log = logging.getLogger("driftnav.replay")

PROGRESS_INTERVAL_S = 0.5


def log_packets(path: Path):
    """Raw inbound packets of a recording (all parts of an MCAP session) or a .tlog."""
    return iter_raw(session_files(path))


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


def write_summary(path, agent: Agent) -> None:
    """The summary JSON (channels.summary) of `agent`, replaced atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(channels.summary(agent.cycles, agent.worker.estimator.hyperparameters_),
                              indent=1, allow_nan=False))
    os.replace(tmp, path)


def _detach_log_handlers(recorder: Recorder) -> None:
    """Remove the RecorderLogHandler open_recorder hung on the "driftnav" logger for `recorder`."""
    logger = logging.getLogger("driftnav")
    for h in list(logger.handlers):
        if getattr(h, "recorder", None) is recorder:
            logger.removeHandler(h)


class _Progress:
    """A one-line progress report on stderr, redrawn at most twice a second."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.t0 = self.last = time.monotonic()
        self.shown = False

    def update(self, n: int, agent: Agent, log_time_ns: int, first_ns: int) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S:
            return
        self.last, self.shown = now, True
        hours = (log_time_ns - first_ns) / 3.6e12
        print(f"\rreplay {self.name}: {n} messages, {hours:.1f} h of log, {agent.surfacings} surfacings, "
              f"{len(agent.cycles)} cycles, {n / (now - self.t0):.0f} msg/s ", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.shown:
            print(file=sys.stderr, flush=True)


def replay(log_path, *, out_path=None, summary_json=None, config: AgentConfig | None = None,
           on_update: Callable | None = None, progress: bool | None = None,
           stats: DecodeStats | None = None) -> Agent:
    """Run a log through a passive Agent as fast as possible; returns the agent (estimator inside).

    `config`: default, the recording's own (recorded_config), else AgentConfig(); either way
    passive, with no link, mission file or log directory.
    `out_path`: record the replay (raw inbound packets and every decoded channel) there.
    `summary_json`: write channels.summary() there at the end. `progress`: the progress line
    (default: when stderr is a terminal). `stats`: filled with the decode counts.
    """
    log_path = Path(log_path)
    files = session_files(log_path)
    if config is None:
        config = recorded_config(files[0]) or AgentConfig()
    config = dataclasses.replace(config, passive=True, log_dir=None, summary_json=None, mission_file=None,
                                 connect=None)
    clock = [0]
    recorder: Recorder | None = None
    if out_path is not None:
        recorder = open_recorder(config, path=Path(out_path))
        recorder.time_ns = lambda: clock[0]
    agent = Agent(config, recorder=recorder, send=None)
    if on_update is not None:
        inner = agent._on_update

        def hooked(up):
            inner(up)
            on_update(agent, up)

        agent._on_update = hooked
    show = sys.stderr.isatty() if progress is None else progress
    bar = _Progress(log_path.name) if show else None
    stats = stats if stats is not None else DecodeStats()
    if len(files) > 1:
        log.info("replaying %d parts of one session: %s", len(files), ", ".join(f.name for f in files))
    t0 = time.monotonic()
    n, first_ns, origin_done = 0, None, recorder is None
    on_message = agent.on_message
    try:
        for raw, msg in decode(iter_raw(files), stats=stats):
            clock[0] = t = raw.log_time_ns
            on_message(msg, raw.packet, t)
            n += 1
            if n == 1:
                first_ns = t
            if not origin_done and agent.detector.frame is not None:
                origin_done = True
                recorder.add_metadata(channels.ORIGIN_METADATA_NAME, channels.origin_metadata(agent.detector.frame))
            if bar is not None and not n & 1023:
                bar.update(n, agent, t, first_ns)
    finally:
        if bar is not None:
            bar.done()
        if summary_json is not None:
            try:
                write_summary(summary_json, agent)
            except (OSError, ValueError) as exc:
                log.error("cannot write summary %s: %s", summary_json, exc)
        if recorder is not None:
            recorder.close()
            _detach_log_handlers(recorder)
    log.info("replayed %s: %d messages (%d bad CRC), %d surfacings, %d cycles in %.1f s", log_path, n,
             stats.bad_crc, agent.surfacings, len(agent.cycles), time.monotonic() - t0)
    return agent
