"""MCAP flight recorder: every MAVLink packet bit-exact, plus decoded JSON channels.

Theory of operation
- One session per Recorder, one file per part: `<prefix>-YYYYmmdd-HHMMSS[-N].mcap` (UTC) in
  `log_dir`. A new part starts after `rotate_bytes` ("size") or on `rotate(reason)`; the agent
  calls `rotate("mission")` when it adopts a new intended mission, so each mission gets its
  own file. Every part starts with the same "driftnav" metadata record (the caller's
  metadata plus `versions`), a "driftnav.session" record `{"session", "part", "reason"}`
  (part 1, 2, ... in order; replay chains the parts of one session by it), the records given
  to `add_metadata` so far (e.g. "driftnav.origin"), and re-declares the schemas and channels
  already in use, so each part stands alone.
- Raw channels `/mavlink/in` and `/mavlink/out`: schema-less (id 0), message encoding
  "mavlink2", the packet bytes exactly as received or sent.
- Decoded channels: message encoding "json", schema encoding "jsonschema"; the schema is
  Foxglove's well-known one (agent.recording.foxglove) or one given to `register_schema`. NaN and
  Infinity become null with a warning: the file never holds invalid JSON.
- Times: log_time is the host clock (`time_ns()`, Unix ns); publish_time is the caller's
  autopilot time mapped to Unix ns, else log_time.
- Durability: zstd chunks. `flush()` ends the open chunk and hands it to the OS, so what was
  recorded before it survives a SIGKILL (the file then lacks its summary and footer;
  agent.recording.readers reads such files). `maybe_flush()` does that at most once a second.
- Failure: an OSError (disk full, unwritable directory) logs one ERROR line, sets `ok` False
  and from then on drops records (counted in `dropped`); nothing is raised to the caller.
  Misuse (unknown schema, a topic reused with another schema) raises ValueError.
"""

from __future__ import annotations

import datetime as _dt
import errno
import importlib.metadata
import json
import logging
import platform
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from agent.recording import foxglove
from agent.recording.well_known import MessageEncoding, SchemaEncoding
from agent.version import package_version

# "shed": received packets the live agent was too busy to process (recorded, never replayed, so
# a replay sees exactly what the live core saw)
RAW_TOPICS = {"in": "/mavlink/in", "out": "/mavlink/out", "shed": "/mavlink/in/shed"}
RAW_ENCODING = MessageEncoding.MAVLINK2
RAW_METADATA = {"dialect": "ardupilotmega"}
METADATA_NAME = "driftnav"
SESSION_METADATA_NAME = "driftnav.session"
FLUSH_INTERVAL_NS = 1_000_000_000

_MAX_U64 = 2**64 - 1


class _File:
    """The output file, counting bytes written (the rotation size) without a syscall."""

    def __init__(self, raw) -> None:
        self.raw = raw
        self.bytes_written = 0

    def write(self, data) -> int:
        n = self.raw.write(data)
        self.bytes_written += len(data)
        return n

    def tell(self) -> int:
        return self.bytes_written

    def flush(self) -> None:
        self.raw.flush()

    def close(self) -> None:
        self.raw.close()


def versions() -> dict[str, str]:
    """Versions of Python and of the packages that decide what a recording holds."""
    out = {"python": platform.python_version(), "driftnav": package_version()}
    for dist in ("numpy", "scipy", "pymavlink", "mcap"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def _metadata_strings(metadata: dict) -> dict[str, str]:
    """MCAP metadata is str -> str: strings stay as they are, anything else is JSON-encoded."""
    out = {}
    for key, value in metadata.items():
        out[str(key)] = value if isinstance(value, str) else foxglove.dumps_strict(value)[0]
    return out


class Recorder:
    """Synchronous MCAP recorder (see the module docstring). Safe to call from several threads."""

    def __init__(self, log_dir, *, metadata: dict, rotate_bytes: int = 256 * 2**20,
                 prefix: str = "driftnav", time_ns: Callable[[], int] = time.time_ns,
                 logger: logging.Logger | None = None, path=None) -> None:
        if rotate_bytes <= 0:
            raise ValueError(f"rotate_bytes must be > 0, got {rotate_bytes}")
        self.log_dir = Path(log_dir)
        self._fixed_path = Path(path) if path is not None else None  # first file's exact name (replace)
        self.metadata = _metadata_strings({"versions": versions()} | dict(metadata))
        self.session_id = uuid.uuid4().hex
        self._extra_metadata: dict[str, dict[str, str]] = {}
        self._next_reason = "start"
        self.rotate_bytes = int(rotate_bytes)
        self.prefix = prefix
        self.time_ns = time_ns
        self.logger = logger or logging.getLogger("driftnav.recording.recorder")
        # Chunks end at least every second via maybe_flush(); this only bounds their size.
        self.chunk_bytes = max(1024, min(2**20, self.rotate_bytes // 8))

        self.path: Path | None = None
        self.paths: list[Path] = []
        self.ok = True
        self.dropped = 0
        self.messages = 0
        self.nonfinite_replaced = 0
        self.error: OSError | None = None

        self._lock = threading.RLock()
        self._schemas: dict[str, str] = dict(foxglove.SCHEMAS)
        self._topics: dict[str, tuple[str, str | None]] = {}  # topic -> (encoding, schema name)
        self._sequence: dict[str, int] = {}
        self._warned_nonfinite: set[str] = set()
        self._closed = False
        self._file: _File | None = None
        self._writer: Writer | None = None
        self._file_schema_ids: dict[str, int] = {}
        self._file_channel_ids: dict[str, int] = {}
        self._dirty = False
        self._part_messages = 0
        self._last_flush_ns = self.time_ns()
        with self._lock:
            self._open()

    # ----------------------------------------------------------------- public API

    def register_schema(self, name: str, schema: dict) -> None:
        """Declare a JSON Schema (a dict) for `record()` channels named `name`, e.g. "driftnav.Cycle"."""
        if not isinstance(schema, dict):
            raise ValueError(f"schema {name!r} must be a JSON Schema dict, got {type(schema).__name__}")
        text = json.dumps(schema, allow_nan=False, indent=2)
        with self._lock:
            known = self._schemas.get(name)
            if known is not None and known != text:
                raise ValueError(f"schema {name!r} is already registered with different content")
            self._schemas[name] = text

    def raw(self, direction: str, packet: bytes, publish_time_ns: int | None = None) -> None:
        """Record one MAVLink packet, `direction` "in" (received) or "out" (sent)."""
        topic = RAW_TOPICS.get(direction)
        if topic is None:
            raise ValueError(f"raw() direction must be one of {sorted(RAW_TOPICS)}, got {direction!r}")
        with self._lock:
            if not self._accepting():
                return
            self._topics.setdefault(topic, (RAW_ENCODING, None))
            self._write(topic, bytes(packet), publish_time_ns)

    def record(self, topic: str, schema_name: str, obj: dict, publish_time_ns: int | None = None) -> None:
        """Record `obj` as JSON on `topic`, whose schema is `schema_name` (Foxglove or registered)."""
        if topic in RAW_TOPICS.values():
            raise ValueError(f"topic {topic!r} is reserved for raw MAVLink; use raw()")
        with self._lock:
            bound = self._topics.get(topic)
            if bound is None:
                if schema_name not in self._schemas:
                    raise ValueError(f"unknown schema {schema_name!r} for topic {topic!r}; "
                                     f"call register_schema() first")
            elif bound[1] != schema_name:
                raise ValueError(f"topic {topic!r} already records schema {bound[1]!r}, not {schema_name!r}")
            if not self._accepting():
                return
            text, bad = foxglove.dumps_strict(obj)
            self._topics.setdefault(topic, (MessageEncoding.JSON, schema_name))
            self._write(topic, text.encode(), publish_time_ns)
            if bad:
                self.nonfinite_replaced += len(bad)
                if topic not in self._warned_nonfinite:
                    self._warned_nonfinite.add(topic)
                    self.logger.warning(
                        "recorder: %s: non-finite values written as null at %s "
                        "(further ones on this topic are only counted)", topic, ", ".join(bad[:10]))

    def flush(self) -> None:
        """End the open chunk and hand all recorded data to the OS (no fsync)."""
        with self._lock:
            self._last_flush_ns = self.time_ns()
            if not self.ok or self._writer is None:
                return
            try:
                self._writer.flush()
                self._file.flush()
                self._dirty = False
            except OSError as exc:
                self._fail(exc, "flushing")

    def maybe_flush(self) -> None:
        """flush() if at least a second has passed since the last one (call it often)."""
        with self._lock:
            if self._dirty and self.time_ns() - self._last_flush_ns >= FLUSH_INTERVAL_NS:
                self.flush()

    def add_metadata(self, name: str, metadata: dict) -> None:
        """Write a metadata record now and at the start of every later part (e.g. the frame
        origin once it is known). The same name and content again writes nothing."""
        if name in (METADATA_NAME, SESSION_METADATA_NAME):
            raise ValueError(f"metadata name {name!r} is reserved for the recorder")
        strings = _metadata_strings(metadata)
        with self._lock:
            if self._extra_metadata.get(name) == strings:
                return
            self._extra_metadata[name] = strings
            if not self.ok or self._writer is None:
                return
            try:
                self._writer.add_metadata(name, strings)
            except OSError as exc:
                self._fail(exc, "writing metadata to")

    def rotate(self, reason: str = "requested") -> None:
        """Finish the current part (summary and footer) and continue the session in a new one;
        `reason` ("mission", ...) goes into the new part's "driftnav.session" record."""
        with self._lock:
            if not self.ok or self._closed or self._writer is None or not self._part_messages:
                return  # an empty part stays the current one
            self._finish_file()
            if self.ok:
                self._next_reason = str(reason)
                self._open()

    def close(self) -> None:
        """Finish the current file. Later records are dropped. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._finish_file()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ----------------------------------------------------------------- internals

    def _accepting(self) -> bool:
        if self.ok and not self._closed and self._writer is not None:
            return True
        self.dropped += 1
        return False

    def _file_name(self) -> Path:
        stamp = _dt.datetime.fromtimestamp(self.time_ns() / 1e9, tz=_dt.timezone.utc)
        return self.log_dir / f"{self.prefix}-{stamp:%Y%m%d-%H%M%S}.mcap"

    def _open(self) -> None:
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            fixed = self._fixed_path is not None and not self.paths
            base = self._fixed_path if fixed else self._file_name()
            path, n = base, 0
            while True:
                try:
                    raw = open(path, "wb" if fixed else "xb")
                    break
                except FileExistsError:
                    n += 1
                    path = base.with_name(f"{base.stem}-{n}.mcap")
            self.path = path
            self.paths.append(path)
            self._file = _File(raw)
            self._writer = Writer(self._file, chunk_size=self.chunk_bytes,
                                  compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=f"driftnav; {LIBRARY_IDENTIFIER}")
            self._writer.add_metadata(METADATA_NAME, self.metadata)
            self._writer.add_metadata(SESSION_METADATA_NAME, {
                "session": self.session_id, "part": str(len(self.paths)), "reason": self._next_reason})
            for name, strings in self._extra_metadata.items():
                self._writer.add_metadata(name, strings)
            self._file_schema_ids = {}
            self._file_channel_ids = {}
            self._part_messages = 0
            for topic in self._topics:
                self._channel_id(topic)
            self._file.flush()
            self._last_flush_ns = self.time_ns()
        except OSError as exc:
            self._fail(exc, "opening")

    def _channel_id(self, topic: str) -> int:
        cid = self._file_channel_ids.get(topic)
        if cid is not None:
            return cid
        encoding, schema_name = self._topics[topic]
        if schema_name is None:
            sid, metadata = 0, RAW_METADATA
        else:
            sid = self._file_schema_ids.get(schema_name)
            if sid is None:
                sid = self._writer.register_schema(schema_name, SchemaEncoding.JSONSCHEMA,
                                                   self._schemas[schema_name].encode())
                self._file_schema_ids[schema_name] = sid
            metadata = {}
        cid = self._writer.register_channel(topic, encoding, sid, dict(metadata))
        self._file_channel_ids[topic] = cid
        return cid

    def _write(self, topic: str, data: bytes, publish_time_ns: int | None) -> None:
        log_time = int(self.time_ns())
        publish = log_time if publish_time_ns is None else int(publish_time_ns)
        if not 0 <= publish <= _MAX_U64:
            raise ValueError(f"publish_time_ns must be Unix ns >= 0, got {publish_time_ns!r} on {topic!r}")
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = (seq + 1) & 0xFFFFFFFF
        try:
            cid = self._channel_id(topic)
            self._writer.add_message(cid, log_time, data, publish, seq)
            self.messages += 1
            self._part_messages += 1
            self._dirty = True
            if self._file.bytes_written >= self.rotate_bytes:
                self._finish_file()
                if self.ok:
                    self._next_reason = "size"
                    self._open()
        except OSError as exc:
            self.dropped += 1
            self._fail(exc, "writing")

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        writer, file = self._writer, self._file
        self._writer, self._file = None, None
        if not self.ok:
            return
        try:
            writer.finish()
            file.close()
        except OSError as exc:
            self._file = file
            self._fail(exc, "finishing")

    def _fail(self, exc: OSError, action: str) -> None:
        """Stop recording for good: one ERROR line; keep what is already on disk."""
        self.ok = False  # first, so a log handler that records this line drops it
        self.error = exc
        reason = errno.errorcode.get(exc.errno, "") if exc.errno else ""
        self.logger.error("recorder: %s %s failed (%s%s); recording stopped, the agent carries on; "
                          "data flushed before this stays readable",
                          action, self.path or self.log_dir, f"{reason}: " if reason else "", exc)
        file, self._file, self._writer = self._file, None, None
        if file is not None:
            try:
                file.close()
            except (OSError, ValueError):
                pass


class RecorderLogHandler(logging.Handler):
    """A logging handler that records each log record as a foxglove.Log message on `topic` of
    `recorder` (any sink), stamped by `time_ns` (default: the recorder's own clock)."""

    def __init__(self, recorder: Recorder, topic: str = "/log", level: int = logging.NOTSET,
                 time_ns: Callable[[], int] | None = None) -> None:
        super().__init__(level)
        self.recorder = recorder
        self.topic = topic
        self._time_ns = time_ns if time_ns is not None else recorder.time_ns
        self._local = threading.local()

    def handle(self, record: logging.LogRecord):
        # No handler lock: the recorder has its own, and holding both in opposite orders in
        # two threads (a log line raised inside the recorder) would deadlock.
        rv = self.filter(record)
        if rv:
            self.emit(record)
        return rv

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._local, "busy", False):
            return  # a log line raised while recording a log line: do not recurse
        self._local.busy = True
        try:
            # the recorder's clock, not the host's: a replay stamps its lines with the log's time
            msg = foxglove.log(self._time_ns(), foxglove.LogLevel.from_logging(record.levelno),
                               self.format(record), record.name, record.pathname or "",
                               max(0, record.lineno or 0))
            self.recorder.record(self.topic, foxglove.LOG, msg)
        except Exception:
            self.handleError(record)
        finally:
            self._local.busy = False
