"""The MAVLink link: one pymavlink connection read from the asyncio event loop, never blocking it.

The connection's file descriptor is registered with `loop.add_reader`; each wake-up drains
`recv_msg()` and hands every message (with its exact bytes and the host receive time) to the
callback. The link also speaks for the companion computer: HEARTBEAT at 1 Hz as
MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID from component 191 with the autopilot's
system id (latched from its first HEARTBEAT), and the stream requests the agent needs. When
nothing arrives for `quiet_s` it closes and reopens the connection, and says so in the log.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

log = logging.getLogger("driftnav.link")

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
# message id -> interval (µs) the agent asks the autopilot for
STREAMS_US = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 500_000,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 500_000,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 500_000,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 500_000,
}


def is_autopilot_heartbeat(msg) -> bool:
    return (msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            and msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER))


def load_signing_key(path: str) -> bytes:
    """A MAVLink 2 signing key: 32 raw bytes or 64 hex characters. Refuses world-readable files."""
    st = os.stat(path)
    if st.st_mode & 0o004:
        raise PermissionError(f"signing key {path} is world-readable (mode {st.st_mode & 0o777:o}); chmod 600 it")
    data = open(path, "rb").read().strip()
    if len(data) == 64:
        return bytes.fromhex(data.decode("ascii"))
    if len(data) == 32:
        return data
    raise ValueError(f"signing key {path} must be 32 raw bytes or 64 hex characters, got {len(data)} bytes")


class Link:
    """A pymavlink connection wired into the event loop.

    `on_message(msg, packet: bytes, host_time_ns)` gets every decoded message; `on_sent(msg,
    packet, host_time_ns)` every message this link sent (for the recorder).
    """

    def __init__(self, url: str, on_message: Callable, on_sent: Callable | None = None, *,
                 target_system: int | None = None, signing_key: bytes | None = None,
                 quiet_s: float = 10.0, heartbeat_s: float = 1.0):
        self.url = url
        self.on_message = on_message
        self.on_sent = on_sent
        self.target_system = target_system
        self.latched = target_system is not None
        self.signing_key = signing_key
        self.quiet_s = quiet_s
        self.heartbeat_s = heartbeat_s
        self.conn = None
        self.last_rx_s = time.monotonic()
        self.received = 0
        self.reconnects = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._streams_requested = False

    # ----- connection -----
    def _open(self) -> None:
        self.conn = mavutil.mavlink_connection(self.url, source_system=self.target_system or 1,
                                               source_component=COMPANION_COMPONENT, autoreconnect=True,
                                               dialect="ardupilotmega")
        self.conn.mav.robust_parsing = True
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=lambda mav, msg_id: False)
        self._loop.add_reader(self.conn.fd, self._readable)
        self.last_rx_s = time.monotonic()

    def _close(self) -> None:
        if self.conn is not None:
            try:
                self._loop.remove_reader(self.conn.fd)
                self.conn.close()
            except (OSError, ValueError):
                pass
            self.conn = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._open()
        log.info("link open on %s", self.url)
        self._tasks = [asyncio.create_task(self._heartbeat()), asyncio.create_task(self._watchdog())]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._close()

    def _readable(self) -> None:
        conn = self.conn
        while conn is not None:
            try:
                msg = conn.recv_msg()
            except (OSError, ValueError, IndexError) as exc:  # a broken packet or socket hiccup
                log.warning("link read error on %s: %s", self.url, exc)
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            if self.signing_key is not None and not getattr(msg, "_signed", False):
                continue  # unsigned traffic never reaches the agent when signing is on
            self.last_rx_s = time.monotonic()
            self.received += 1
            if not self.latched and is_autopilot_heartbeat(msg):
                self.target_system = msg.get_srcSystem()
                self.latched = True
                conn.mav.srcSystem = self.target_system
                log.info("autopilot is system %d (%s); companion speaks as %d/%d", self.target_system,
                         mavlink.enums["MAV_TYPE"][msg.type].name, self.target_system, COMPANION_COMPONENT)
                self._request_streams()
            if msg.get_srcSystem() == conn.mav.srcSystem and msg.get_srcComponent() == COMPANION_COMPONENT:
                continue  # our own packets echoed back by a router
            self.on_message(msg, bytes(msg.get_msgbuf()), time.time_ns())

    # ----- sending -----
    def send(self, msg) -> None:
        if self.conn is None:
            return
        try:
            self.conn.mav.send(msg)
        except OSError as exc:
            log.warning("send %s failed: %s", msg.get_type(), exc)
            return
        if self.on_sent is not None:
            self.on_sent(msg, bytes(msg.get_msgbuf()), time.time_ns())

    def _request_streams(self) -> None:
        ts = self.target_system
        for msg_id, interval in STREAMS_US.items():
            self.send(mavlink.MAVLink_command_long_message(
                ts, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0))
        self.send(mavlink.MAVLink_command_long_message(
            ts, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
        self._streams_requested = True

    async def _heartbeat(self) -> None:
        while True:
            self.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            await asyncio.sleep(self.heartbeat_s)

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(min(1.0, self.quiet_s / 2))
            quiet = time.monotonic() - self.last_rx_s
            if quiet > self.quiet_s:
                self.reconnects += 1
                log.warning("link quiet for %.0f s on %s: reconnecting (attempt %d)", quiet, self.url, self.reconnects)
                self._close()
                try:
                    self._open()
                    if self.latched:
                        self._request_streams()
                except OSError as exc:
                    log.error("reconnect to %s failed: %s", self.url, exc)
                    self.last_rx_s = time.monotonic()
