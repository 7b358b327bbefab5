"""Live Foxglove view: the channels the MCAP gets, published on a Foxglove WebSocket server.

`LiveView` is a recording sink (`register_schema`, `record`, `raw`, `close`, like
agent.recording.recorder.Recorder) built on foxglove-sdk (the optional extra `live`). Each
topic becomes a channel with the same schema name, schema text (JSON Schema) and message
encoding as in the MCAP: decoded channels "json", raw `/mavlink/in` and `/mavlink/out`
"mavlink2" without a schema. Messages are the same JSON text the recorder writes (strict: NaN
and Infinity as null). Open it in Foxglove with "Open connection" > Foxglove WebSocket >
`ws://<vehicle>:<port>`.

The server runs in the SDK's own threads; `record` only hands the message over, so a slow or
absent client never blocks the agent (the SDK drops the oldest messages of a slow client).
It has its own SDK context, so nothing else logged through foxglove-sdk leaks onto it.
"""

from __future__ import annotations

import logging
import threading

from agent.recording import foxglove as fox
from agent.recording.recorder import RAW_ENCODING, RAW_TOPICS

log = logging.getLogger("driftnav.live")

SERVER_NAME = "driftnav"
DEFAULT_PORT = 8765   # foxglove-sdk's and Foxglove's default WebSocket port


class LiveView:
    """A Foxglove WebSocket server fed like the recorder (see the module doc)."""

    def __init__(self, host: str = "0.0.0.0", port: int = DEFAULT_PORT, *, name: str = SERVER_NAME) -> None:
        import foxglove

        self._sdk = foxglove
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._context)
        self.host, self.port = host, int(self._server.port)
        self._schemas: dict[str, str] = dict(fox.SCHEMAS)
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self.messages = 0
        self.closed = False
        log.info("live Foxglove view on ws://%s:%d", host, self.port)

    def register_schema(self, name: str, schema) -> None:
        text = schema if isinstance(schema, str) else fox.dumps_strict(schema)[0]
        with self._lock:
            self._schemas[name] = text

    def _channel(self, topic: str, schema_name: str | None, encoding: str):
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        schema = self._sdk.Schema(name="", encoding="", data=b"")   # schema-less, as in the MCAP
        if schema_name is not None:
            text = self._schemas.get(schema_name)
            if text is None:
                raise ValueError(f"live view: schema {schema_name!r} for {topic!r} was never registered")
            schema = self._sdk.Schema(name=schema_name, encoding="jsonschema", data=text.encode())
        ch = self._sdk.Channel(topic, schema=schema, message_encoding=encoding, context=self._context)
        self._channels[topic] = ch
        return ch

    def record(self, topic: str, schema_name: str, obj: dict, publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        text = fox.dumps_strict(obj)[0]
        with self._lock:
            ch = self._channel(topic, schema_name, "json")
        ch.log(text.encode(), log_time=publish_time_ns)
        self.messages += 1

    def raw(self, direction: str, packet: bytes, publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        topic = RAW_TOPICS.get(direction)
        if topic is None:
            raise ValueError(f"live view: raw direction must be one of {sorted(RAW_TOPICS)}, got {direction!r}")
        with self._lock:
            ch = self._channel(topic, None, RAW_ENCODING)
        ch.log(bytes(packet), log_time=publish_time_ns)
        self.messages += 1

    def close(self) -> None:
        """Stop the server and close the channels. Idempotent."""
        if self.closed:
            return
        self.closed = True
        with self._lock:
            for ch in self._channels.values():
                ch.close()
            self._channels.clear()
        self._server.stop()
