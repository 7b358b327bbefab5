"""The MAVLink link: one pymavlink connection read from the asyncio event loop, never blocking it.

The connection's file descriptor is registered with `loop.add_reader`; each wake-up drains
`recv_msg()` and hands every message (with its exact bytes and the host receive time) to the
callback. The link also speaks for the companion computer: HEARTBEAT at 1 Hz as
MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID from component 191 with the autopilot's
system id (latched from its first HEARTBEAT, or `target_system`), and the stream requests the
agent needs. When nothing arrives for `quiet_s` it closes and reopens the connection, and says so
in the log.

Who gets in (and out)
- Signing (`signing_key`): everything sent is MAVLink 2 signed; an unsigned or wrongly signed
  packet is dropped before anyone sees it (it is not even recorded, so replay and resume only
  ever read authenticated traffic); the drops are counted in `rejected` and logged. The
  signature is checked before its timestamp is believed: pymavlink stores the timestamp of a
  packet whose signature then fails, so one forged packet with a far-future timestamp would
  make every genuine packet after it look like a replay.
- udpin: pymavlink answers every address that ever sent it a datagram. Here only the address
  of a datagram holding one accepted message from the autopilot's system (signed, when signing
  is on) becomes a destination, so a stranger sending to the agent's port hears nothing back.
- The link never forwards: it only sends the companion's own messages (source component 191).
"""

from __future__ import annotations

import asyncio
import errno
import functools
import hashlib
import hmac
import logging
import os
import socket
from pathlib import Path
import struct
import time
from typing import Callable

from pymavlink import mavutil

from agent.core.mavlink import COMPANION_COMPONENT, is_autopilot_heartbeat, mavlink, signing_key

log = logging.getLogger("driftnav.link")

# message id -> interval (µs) the agent asks the autopilot for
STREAMS_US = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 500_000,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 500_000,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 500_000,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 500_000,
}


def load_signing_key(path) -> bytes:
    """The MAVLink 2 signing key in file `path` (see `agent.core.mavlink.signing_key`)."""
    return signing_key(Path(path).read_bytes(), os.stat(path).st_mode, str(path))


_SIGN_TIME = struct.Struct("<IH")
_NEW_STREAM_MAX_AGE = 6_000_000     # 10 µs units: a new stream may start at most a minute behind us


def check_signature(mav, msgbuf, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check (pymavlink's rules), but the HMAC before the timestamp.

    Bound to `mav.check_signature`, which pymavlink's decoder calls for every signed packet.
    """
    signing = mav.signing
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    low, high = _SIGN_TIME.unpack(bytes(msgbuf[-12:-6]))
    timestamp = low + (high << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False                                   # a replayed (or reordered) packet
    if last is None and timestamp + _NEW_STREAM_MAX_AGE < signing.timestamp:
        return False                                   # a new stream from more than a minute ago
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


RECEIVE_BUFFER_BYTES = 8 * 2**20


def _grow_receive_buffer(sock) -> None:
    """Ask the kernel for a large receive buffer, so a burst (a fast simulator, a radio catching
    up, an event loop busy for a moment) waits in the socket instead of being dropped. Best
    effort: SO_RCVBUFFORCE needs CAP_NET_ADMIN; plain SO_RCVBUF is capped by net.core.rmem_max."""
    if sock is None or not hasattr(sock, "setsockopt"):
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RECEIVE_BUFFER_BYTES)
            return
        except OSError:
            continue


def _guard_udp_server(conn) -> None:
    """udpin: stop pymavlink from adding every sender to its destinations (see module docstring).

    `conn.recv` is replaced by one that notes the sender of each datagram in `conn.rx_addr`
    (None when this call read nothing); the Link adds it to `conn.clients` once trusted.
    """
    port = conn.port

    def recv(n=None):
        conn.rx_addr = None
        try:
            data, addr = port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except socket.error as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return ""
            raise
        conn.rx_addr = addr
        return data

    conn.rx_addr = None
    conn.recv = recv


def _describe_packet(buf: bytes) -> str:
    """"sys/comp MSGNAME" from a raw MAVLink 1 or 2 packet's header, for log lines."""
    if len(buf) >= 10 and buf[0] == 0xFD:
        sysid, comp, msgid = buf[5], buf[6], buf[7] | buf[8] << 8 | buf[9] << 16
    elif len(buf) >= 6 and buf[0] == 0xFE:
        sysid, comp, msgid = buf[3], buf[4], buf[5]
    else:
        return f"{len(buf)} bytes"
    cls = mavlink.mavlink_map.get(msgid)
    return f"{sysid}/{comp} {cls.msgname if cls else f'msg {msgid}'}"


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
        self.rejected = 0               # unsigned or wrongly signed packets dropped
        self.reconnects = 0
        self.peers: set = set()         # udpin: the addresses we send to
        self._udp_server = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._streams_requested = False

    # ----- connection -----
    def _open(self) -> None:
        self.conn = mavutil.mavlink_connection(self.url, source_system=self.target_system or 1,
                                               source_component=COMPANION_COMPONENT, autoreconnect=True,
                                               dialect="ardupilotmega")
        self.conn.mav.robust_parsing = True
        _grow_receive_buffer(getattr(self.conn, "port", None))
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=lambda mav, msg_id: False)
            self.conn.mav.check_signature = functools.partial(check_signature, self.conn.mav)
        self._udp_server = isinstance(self.conn, mavutil.mavudp) and self.conn.udp_server
        if self._udp_server:
            _guard_udp_server(self.conn)
            self.peers = set()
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
                if self.signing_key is not None and "signature" in str(getattr(msg, "reason", "")):
                    data = bytes(msg.data)
                    self._reject(msg, "wrongly signed" if data[:1] == b"\xfd" and data[2] & 0x01 else "unsigned")
                continue
            if self.signing_key is not None and not getattr(msg, "_signed", False):
                self._reject(msg, "unsigned")
                continue  # unsigned traffic never reaches the agent when signing is on
            self.last_rx_s = time.monotonic()
            self.received += 1
            first = (is_autopilot_heartbeat(msg) and not self._streams_requested
                     and msg.get_srcSystem() == (self.target_system or msg.get_srcSystem()))
            if first:
                self.target_system = msg.get_srcSystem()
                self.latched = True
                conn.mav.srcSystem = self.target_system
                log.info("autopilot is system %d (%s); companion speaks as %d/%d", self.target_system,
                         mavlink.enums["MAV_TYPE"][msg.type].name, self.target_system, COMPANION_COMPONENT)
            if msg.get_srcSystem() == conn.mav.srcSystem and msg.get_srcComponent() == COMPANION_COMPONENT:
                continue  # our own packets echoed back by a router
            if self._udp_server and self.latched and msg.get_srcSystem() == self.target_system:
                self._trust_sender(conn)
            if first:
                self._request_streams()
            self.on_message(msg, bytes(msg.get_msgbuf()), time.time_ns())

    def _trust_sender(self, conn) -> None:
        """Send to the sender of this datagram: it held exactly one accepted autopilot message."""
        addr = getattr(conn, "rx_addr", None)
        if addr is None or conn.mav.buf_len() != 0:
            return
        conn.clients_last_alive[addr] = time.time()
        if addr not in self.peers:
            self.peers.add(addr)
            conn.clients.add(addr)
            log.info("link: sending to the autopilot at %s:%d", *addr[:2])

    def _reject(self, msg, why: str) -> None:
        self.rejected += 1
        n = self.rejected
        if n & (n - 1) == 0:   # 1st, 2nd, 4th, 8th ...: visible, never a flood
            who = _describe_packet(bytes(msg.get_msgbuf()) if msg.get_type() != "BAD_DATA" else bytes(msg.data))
            log.warning("link: dropped %s %s on %s (%d unauthenticated packets dropped so far)",
                        why, who, self.url, n)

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
