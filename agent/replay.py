"""Replay a recording through the same core as live: detector, estimator, records; nothing sent.

LOG is one of our MCAP recordings (its raw `/mavlink/in` channel) or a MAVLink .tlog. The
output MCAP keeps the original log times, so it lines up with the recording in Foxglove.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Callable

from .logs import DecodeStats, decode, iter_mcap_raw, iter_tlog
from .recorder import Recorder
from .runtime import Agent, AgentConfig, open_recorder

log = logging.getLogger("driftnav.replay")


def log_packets(path: Path):
    """Raw packets of an MCAP recording or a .tlog, by content."""
    with open(path, "rb") as f:
        magic = f.read(8)
    return iter_mcap_raw(path) if magic.startswith(b"\x89MCAP") else iter_tlog(path)


def replay(log_path, *, out_path=None, summary_json=None, config: AgentConfig | None = None,
           on_update: Callable | None = None, progress: bool | None = None) -> Agent:
    """Run a log through a passive Agent as fast as possible; returns the agent (estimator inside)."""
    log_path = Path(log_path)
    config = dataclasses.replace(config or AgentConfig(), passive=True, log_dir=None,
                                 summary_json=Path(summary_json) if summary_json else None)
    clock = {"ns": 0}
    recorder: Recorder | None = None
    if out_path is not None:
        recorder = open_recorder(config, path=Path(out_path))
        recorder.time_ns = lambda: clock["ns"]
    agent = Agent(config, recorder=recorder, send=None)
    if on_update is not None:
        inner = agent._on_update

        def hooked(up):
            inner(up)
            on_update(agent, up)

        agent._on_update = hooked
    show = sys.stderr.isatty() if progress is None else progress
    stats = DecodeStats()
    t0 = last = time.monotonic()
    size = max(log_path.stat().st_size, 1)
    n = 0
    try:
        for raw, msg in decode(log_packets(log_path), stats=stats):
            clock["ns"] = raw.log_time_ns
            agent.on_message(msg, raw.packet, raw.log_time_ns)
            n += 1
            if show and n % 2000 == 0 and time.monotonic() - last > 0.5:
                last = time.monotonic()
                print(f"\rreplay {log_path.name}: {n} messages, {agent.surfacings} surfacings, "
                      f"{n / (last - t0):.0f} msg/s", end="", file=sys.stderr, flush=True)
    finally:
        if show:
            print(file=sys.stderr)
        agent._write_summary()
        if recorder is not None:
            recorder.close()
    log.info("replayed %s: %d messages (%d bad CRC), %d surfacings, %d cycles in %.1f s", log_path, n,
             stats.bad_crc, agent.surfacings, len(agent.cycles), time.monotonic() - t0)
    return agent
