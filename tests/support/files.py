"""Files for the CLI to refuse or read: a .tlog of synthetic telemetry, another tool's MCAP."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import struct
from pathlib import Path

from mcap.writer import Writer
from pymavlink.dialects.v20 import ardupilotmega as mavlink

TLOG_T0_US = 1_765_000_000 * 10**6       # a Unix time in microseconds (December 2025)


def write_tlog(path: Path, seconds: int, hz: int = 10) -> int:
    """A .tlog of a submarine's HEARTBEAT (1 Hz) and ATTITUDE/LOCAL_POSITION_NED (`hz`) at the
    surface, `seconds` long; returns the packet count."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    n = 0
    with open(path, "wb") as f:
        for k in range(seconds * hz):
            ms = k * 1000 // hz
            msgs = [mavlink.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_local_position_ned_message(ms, 0, 0, 0, 0, 0, 0)]
            if k % hz == 0:
                msgs.insert(0, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE,
                                                                 mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
            for m in msgs:
                f.write(struct.pack(">Q", TLOG_T0_US + ms * 1000) + m.pack(mav))
                n += 1
    return n


def write_foreign_mcap(path: Path, topic: str = "/temperature") -> None:
    """An MCAP another tool wrote: one JSON channel `topic`, no MAVLink."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="another-tool")
        schema = w.register_schema("Temperature", "jsonschema", b'{"type": "object"}')
        channel = w.register_channel(topic, "json", schema)
        for k in range(10):
            w.add_message(channel, log_time=k * 10**9, data=b'{"celsius": 12.5}', publish_time=k * 10**9)
        w.finish()
