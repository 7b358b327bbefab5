"""Live Foxglove view: a WebSocket client speaking the Foxglove protocol sees the MCAP's channels
advertised with the MCAP's schemas and encodings, subscribes, and receives a fix."""

from __future__ import annotations

import json
import struct
import time

import pytest

pytest.importorskip("foxglove", reason="the live view needs the 'live' extra (foxglove-sdk)")
pytest.importorskip("websockets", reason="the test's Foxglove client needs the websockets package")

from mcap.reader import make_reader  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from agent.recording import channels, foxglove  # noqa: E402
from agent.shell.live_view import LiveView  # noqa: E402
from agent.shell.sinks import feed_recording  # noqa: E402

# Foxglove WebSocket protocol (foxglove/ws-protocol, spec "ws-protocol.md"): the SDK's server
# speaks the subprotocol "foxglove.sdk.v1"; server binary opcode 0x01 = Message Data:
# u32 subscription id, u64 timestamp (ns), payload.
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
WAIT_S = 60.0


def mcap_channels(path) -> dict[str, tuple[str, str | None, str | None]]:
    """topic -> (message encoding, schema name, schema text) of an MCAP file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = {}
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        out[ch.topic] = (ch.message_encoding, schema.name if schema else None,
                         schema.data.decode() if schema else None)
    return out


def receive_json(ws, op: str, deadline: float) -> dict:
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str) and json.loads(msg).get("op") == op:
            return json.loads(msg)
    raise AssertionError(f"no {op!r} from the server within {WAIT_S} s")


def test_live_view_advertises_the_mcap_channels_and_delivers_a_fix(sim_recording):
    view = LiveView("127.0.0.1", 0)
    try:
        # The agent's own recording of a simulated run, fed as the runtime feeds its sinks.
        feed_recording(sim_recording["mcap"], view)
        recorded = mcap_channels(sim_recording["mcap"])
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=[SUBPROTOCOL], open_timeout=30,
                     max_size=None) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            deadline = time.monotonic() + WAIT_S
            info = receive_json(ws, "serverInfo", deadline)
            assert info["name"] == "driftnav"
            advertised: dict[str, dict] = {}
            while set(advertised) != set(recorded) and time.monotonic() < deadline:
                msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                    advertised.update({c["topic"]: c for c in json.loads(msg)["channels"]})
            assert set(advertised) == set(recorded)
            for topic, (encoding, schema_name, schema_text) in recorded.items():
                ch = advertised[topic]
                assert ch["encoding"] == encoding, topic
                if schema_name is not None:
                    assert ch["schemaName"] == schema_name and ch.get("schemaEncoding") == "jsonschema", topic
                    assert json.loads(ch["schema"]) == json.loads(schema_text), topic

            gps = advertised[channels.TOPIC_GPS]["id"]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": gps}]}))
            fix = foxglove.location_fix(1_767_225_600 * 10**9, -33.85, 151.45, 0.0, "gps", 1.5, 2.5)
            got = None
            while got is None and time.monotonic() < deadline:
                view.record(channels.TOPIC_GPS, foxglove.LOCATION_FIX, fix, 1_767_225_600 * 10**9)
                try:
                    msg = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes) and msg[0] == MESSAGE_DATA:
                    got = msg
            assert got is not None, "no fix arrived on the subscription"
            sub_id, stamp_ns = struct.unpack_from("<IQ", got, 1)
            assert sub_id == 7 and stamp_ns == 1_767_225_600 * 10**9
            assert json.loads(got[13:]) == fix
    finally:
        view.close()
    view.close()   # idempotent
    view.record(channels.TOPIC_GPS, foxglove.LOCATION_FIX, fix, None)   # after close: dropped, no error


def test_unknown_schema_is_refused():
    view = LiveView("127.0.0.1", 0)
    try:
        with pytest.raises(ValueError, match="driftnav.Nope"):
            view.record("/x", "driftnav.Nope", {}, None)
        with pytest.raises(ValueError, match="sideways"):
            view.raw("sideways", b"\xfd", None)
    finally:
        view.close()


def test_only_the_sdk_subprotocol_is_spoken():
    """docs/onboard.md: a client offering only the older `foxglove.websocket.v1` is refused at the
    handshake, one offering both gets `foxglove.sdk.v1`."""
    from websockets.exceptions import InvalidHandshake

    view = LiveView("127.0.0.1", 0)
    try:
        with pytest.raises(InvalidHandshake):
            with connect(f"ws://127.0.0.1:{view.port}", subprotocols=["foxglove.websocket.v1"], open_timeout=30):
                pass
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=["foxglove.websocket.v1", SUBPROTOCOL],
                     open_timeout=30) as ws:
            assert ws.subprotocol == SUBPROTOCOL
    finally:
        view.close()
