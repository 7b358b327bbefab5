"""What the agent records to: the run's recorder, a fan-out to several sinks, and feeding a
recording back into sinks.

`open_recorder` makes the run's MCAP recorder (live and replay alike: the core's schemas, the
operator's log lines on /log, the configuration in its metadata) and `close_recorder` ends it;
`attach_log` puts the operator's log lines on another sink's /log too (the live views).

A sink is anything with the recorder's four calls: `register_schema(name, schema)`,
`record(topic, schema_name, obj, publish_time_ns)`, `raw(direction, packet, publish_time_ns)`
and `close()` (agent.recording.recorder.Recorder, agent.shell.web.StatusSink,
agent.shell.live_view.LiveView). `Fanout` hands every call to each of them, so the runtime talks
to one object; a sink that raises is logged (once per sink and call) and never stops the others.
The recording's own calls `add_metadata` and `rotate` go to each sink that has them (views
have neither, and without a recording nothing does); anything else asked of a Fanout
(`maybe_flush`, `path`, `ok`, ...) is the first sink's, so a Fanout led by the Recorder stands in
for the Recorder.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
import time

from mcap.reader import make_reader

from agent.core.config import AgentConfig
from agent.recording import channels
from agent.recording.recorder import RAW_TOPICS, Recorder, RecorderLogHandler
from agent.recording.well_known import MessageEncoding
from agent.version import package_version

log = logging.getLogger("driftnav.sinks")


def open_recorder(config: AgentConfig, path=None, clock_ns=None) -> Recorder | None:
    """The run's recorder (None without a log directory or path), with the core's schemas and
    the operator's log lines on /log."""
    if config.log_dir is None and path is None:
        return None
    kwargs = {"time_ns": clock_ns} if clock_ns is not None else {}
    rec = Recorder(config.log_dir or Path(path).parent, metadata={"config": json.dumps(config.metadata(), default=str),
                                                                    "version": f"driftnav {package_version()}"},
                   rotate_bytes=int(config.rotate_mb * 2**20), path=path, **kwargs)
    for name, schema in channels.SCHEMAS.items():
        rec.register_schema(name, schema)
    handler = RecorderLogHandler(rec)
    handler.setLevel(logging.INFO)
    logger = logging.getLogger("driftnav")
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)     # the recording keeps the operator's lines whatever the console shows
    logger.addHandler(handler)
    return rec


def close_recorder(recorder: Recorder | None) -> None:
    """Close it and take its log handler off the "driftnav" logger."""
    if recorder is None:
        return
    recorder.close()
    detach_log(recorder)


def attach_log(sink, time_ns=time.time_ns) -> None:
    """The operator's log lines (INFO and up) on `sink`'s /log too (the views: status page, live view)."""
    handler = RecorderLogHandler(sink, time_ns=time_ns)
    handler.setLevel(logging.INFO)
    logging.getLogger("driftnav").addHandler(handler)


def detach_log(sink) -> None:
    """Take `sink`'s log handler off the "driftnav" logger."""
    logger = logging.getLogger("driftnav")
    for h in list(logger.handlers):
        if getattr(h, "recorder", None) is sink:
            logger.removeHandler(h)


class Fanout:
    """One sink standing for several (None entries are skipped)."""

    def __init__(self, *sinks) -> None:
        self.sinks = [s for s in sinks if s is not None]
        if not self.sinks:
            raise ValueError("Fanout needs at least one sink, got none")
        self._warned: set[tuple[int, str]] = set()

    def __getattr__(self, name: str):
        if name.startswith("__") or name in ("sinks", "_warned"):
            raise AttributeError(name)
        return getattr(self.sinks[0], name)

    def _each(self, call: str, *args, only_if_defined: bool = False) -> None:
        for sink in self.sinks:
            if only_if_defined and not hasattr(sink, call):
                continue
            try:
                getattr(sink, call)(*args)
            except Exception as exc:  # one failing view must never stop the recording
                key = (id(sink), call)
                if key not in self._warned:
                    self._warned.add(key)
                    log.error("%s.%s failed: %r (further failures of this call not logged)",
                              type(sink).__name__, call, exc)

    def register_schema(self, name: str, schema) -> None:
        self._each("register_schema", name, schema)

    def record(self, topic: str, schema_name: str, obj: dict, publish_time_ns: int | None = None) -> None:
        self._each("record", topic, schema_name, obj, publish_time_ns)

    def raw(self, direction: str, packet: bytes, publish_time_ns: int | None = None) -> None:
        self._each("raw", direction, packet, publish_time_ns)

    def close(self) -> None:
        self._each("close")

    def add_metadata(self, name: str, data: dict) -> None:
        self._each("add_metadata", name, data, only_if_defined=True)

    def rotate(self, reason: str) -> None:
        self._each("rotate", reason, only_if_defined=True)


def one_sink(*sinks):
    """What the runner records to: the only sink, a Fanout of several, or None without any."""
    present = [s for s in sinks if s is not None]
    return None if not present else present[0] if len(present) == 1 else Fanout(*present)


RAW_DIRECTIONS = {RAW_TOPICS[d]: d for d in ("in", "out")}


def feed_recording(path, sink, *, raw: bool = True) -> int:
    """Play an MCAP recording into `sink` as the agent recorded it (schemas, JSON records with
    their publish times, and with `raw` the MAVLink packets); returns the messages fed."""
    n = 0
    seen: set[str] = set()
    with open(Path(path), "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic in RAW_DIRECTIONS:
                if raw:
                    sink.raw(RAW_DIRECTIONS[channel.topic], message.data, message.publish_time)
                    n += 1
                continue
            if channel.message_encoding != MessageEncoding.JSON or schema is None:
                continue
            if schema.name not in seen:
                seen.add(schema.name)
                sink.register_schema(schema.name, schema.data.decode())
            sink.record(channel.topic, schema.name, json.loads(message.data), message.publish_time)
            n += 1
    return n
