"""The MAVLink link: one pymavlink connection read from the asyncio event loop, never blocking it.

The connection's file descriptor is registered with `loop.add_reader`; each wake-up reads a
bounded batch (at most `BATCH_MESSAGES` messages or `BATCH_S` seconds) and returns to the loop,
so timers, heartbeats, estimation results, uploads and recorder flushes get their turn even
under a backlog. The link also speaks for the companion computer: HEARTBEAT at 1 Hz as
MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID from component 191 with the autopilot's
system id, and the stream requests the agent needs. Which autopilot that is, the link does not
decide: it reads `target_system` (the core's latch, a callable, or a fixed id) and reports what
it heard (`report()`: its state, when the last packet and the autopilot's last HEARTBEAT
arrived, the counts). Until an autopilot is heard it says "waiting for an autopilot on URL"
(once, then every `WAITING_REPEAT_S`); when a heard autopilot falls quiet for `quiet_s` it
reopens the connection (quiet: nothing arrived; packets waiting unread are a lag, not silence).

Keeping up (see `LinkStats`, `Link.stats()`)
- Event-loop lag: how late a `LAG_PROBE_S` sleep wakes up. Processing lag: for UDP, how long
  the packet being handled waited in the kernel since it arrived (SO_TIMESTAMPNS); elsewhere
  the receive-queue size only. When either passes `BEHIND_S` the link logs one warning a
  minute with the backlog.
- Under overload it sheds load in this order (`agent.shell.shedding.LoadShedder`): first high-rate telemetry
  (`THIN_FIRST`: ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT ...) is thinned to one per
  `THIN_INTERVAL_S` of the vehicle's own clock per sender; past `SHED_MORE_S` of lag, all
  other telemetry too. GPS fixes, heartbeats, the clock, the EKF origin, mission and command
  traffic (`NEVER_SHED`) are never shed. Shedding only starts once `on_raw` is given: every
  accepted packet goes to `on_raw` (the recorder keeps it), and only the ones not shed go on
  to `on_message`.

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
import collections
import contextlib
import functools
import hashlib
import hmac
import io
import logging
import math
import os
from pathlib import Path
import struct
import time
from typing import Callable

from pymavlink import mavutil

from agent.core.mavlink import COMPANION_COMPONENT, mavlink, signing_key
from agent.shell.config import parse_connect
from agent.shell.shedding import BEHIND_S, URGENT, LinkStats, LoadShedder, StreamThrottle
from agent.shell.udp import grow_receive_buffer as _grow_receive_buffer
from agent.shell.udp import queued_bytes as _queued_bytes
from agent.shell.udp import timestamped_udp_recv as _timestamped_udp_recv

log = logging.getLogger("driftnav." + __name__.removeprefix("agent."))

BATCH_MESSAGES = 256     # at most this many messages per wake-up ...
BATCH_S = 0.02           # ... or this long (wall s): then back to the event loop
READ_AHEAD_MESSAGES = 20_000   # at most this many read but not yet handled (UDP; see _readable)
READ_EVERY = 32          # while handling what was read ahead, read again after this many messages
LAG_PROBE_S = 0.1        # the event-loop lag probe's sleep
BEHIND_WARN_S = 60.0     # at most one "falling behind" warning per this long
WAITING_REPEAT_S = 600.0  # "still waiting for an autopilot" this rarely
QUIET_AFTER_S = 3.0       # no packet for this long (three heartbeat periods): the link is "quiet"
AUTOPILOT_COMPONENT = 1   # MAV_COMP_ID_AUTOPILOT1: whose streams the agent sets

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


class _DebugLines(io.TextIOBase):
    """A stdout whose every finished line becomes a debug log line (print writes in pieces)."""

    def __init__(self, fmt: str):
        self.fmt, self._pending = fmt, ""

    def write(self, text: str) -> int:
        *lines, self._pending = (self._pending + text).split("\n")
        for line in filter(None, map(str.strip, lines)):
            log.debug(self.fmt, line)
        return len(text)


class Link:
    """A pymavlink connection wired into the event loop.

    `on_raw(packet: bytes, host_time_ns, msg, shed: bool)` (optional) gets every accepted
    packet, for the recorder; `on_message(msg, packet, host_time_ns)` every accepted message
    that was not shed (all of them when `on_raw` is None: shedding needs a recorder to keep
    what the agent skips). `on_sent(msg, packet, host_time_ns)` gets every message this link
    sent. `host_time_ns` is the arrival time (Unix ns: the kernel's for UDP). `target_system`:
    the autopilot's system id, or a callable giving it (None until someone latched one).
    """

    def __init__(self, url: str, on_message: Callable, on_sent: Callable | None = None, *,
                 on_raw: Callable | None = None, target_system: int | Callable[[], int | None] | None = None,
                 signing_key: bytes | None = None, quiet_s: float = 10.0, heartbeat_s: float = 1.0,
                 shedder: LoadShedder | None = None, throttle: StreamThrottle | None = None):
        self.url = url
        self.on_message = on_message
        self.on_sent = on_sent
        self.on_raw = on_raw
        self._target = target_system if callable(target_system) else (lambda: target_system)
        self.signing_key = signing_key
        self.quiet_s = quiet_s
        self.heartbeat_s = heartbeat_s
        self.shedder = shedder or LoadShedder()
        self.throttle = throttle or StreamThrottle(
            {mavlink.mavlink_map[i].msgname: us for i, us in STREAMS_US.items()})
        self._newest_rx_ns: int | None = None   # arrival time of the newest packet handled
        self._vehicle_s: float | None = None    # the autopilot's latest time_boot_ms
        self._read_rx_ns: int | None = None     # arrival time of the newest packet read
        self._ahead: collections.deque = collections.deque()   # (msg, arrival ns, sender): read, not handled
        self.conn = None
        self.last_rx_s = time.monotonic()
        self.received = 0
        self.delivered = 0
        self.sent = 0
        self.last_rx_ns: int | None = None        # host arrival (Unix ns) of the newest accepted packet
        self.last_heartbeat_ns: int | None = None  # ... and of the autopilot's newest HEARTBEAT
        self._closed = False
        self.rejected = 0               # unsigned or wrongly signed packets dropped
        self.reconnects = 0
        self.batches = 0
        self.peers: set = set()         # udpin: the addresses we send to
        self._udp = False
        self._udp_server = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._streams_requested = False
        self._heard = False             # any accepted packet since the link started
        self._waiting_logged_s = -math.inf
        self._behind_logged_s = -math.inf
        self._loop_lag_s = self._loop_lag_max_s = 0.0
        self._proc_lag_s = self._proc_lag_max_s = 0.0
        self._resume_scheduled = False

    # ----- connection -----
    def _open(self) -> None:
        device, baud = self.url, 115200
        if self.url.startswith(("serial:", "/dev/")):      # pymavlink takes the device and the baud apart
            ep = parse_connect(self.url)
            device, baud = ep.device, ep.baud
        # pymavlink prints each refused TCP attempt ("... sleeping") to stdout: into the log instead
        with contextlib.redirect_stdout(_DebugLines(f"{self.url}: %s (pymavlink)")):
            self.conn = mavutil.mavlink_connection(device, baud=baud, source_system=self.target_system or 1,
                                                   source_component=COMPANION_COMPONENT, autoreconnect=True,
                                                   dialect="ardupilotmega")
        self.conn.mav.robust_parsing = True
        _grow_receive_buffer(getattr(self.conn, "port", None))
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=lambda mav, msg_id: False)
            self.conn.mav.check_signature = functools.partial(check_signature, self.conn.mav)
        self._udp = isinstance(self.conn, mavutil.mavudp)
        self._udp_server = self._udp and self.conn.udp_server
        if self._udp:
            _timestamped_udp_recv(self.conn)
        if self._udp_server:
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
        self._tasks = [asyncio.create_task(self._heartbeat()), asyncio.create_task(self._watchdog()),
                       asyncio.create_task(self._lag_probe())]

    async def close(self) -> None:
        self._closed = True
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._close()

    async def drain(self, timeout_s: float = 5.0) -> bool:
        """Read what has already arrived (batch by batch, letting the loop run in between), for a
        clean shutdown: True once nothing is left, False after `timeout_s` (wall)."""
        t_end = time.monotonic() + timeout_s
        while self.conn is not None and time.monotonic() < t_end:
            if _queued_bytes(self.conn) == 0 and not self.conn.mav.buf_len() and not self._ahead:
                return True
            self._readable()
            await asyncio.sleep(0)
        return self.conn is None

    def stats(self) -> LinkStats:
        lag = max(self._loop_lag_s, self._proc_lag_s)
        return LinkStats(self.received, self.delivered, self.shedder.shed, dict(self.shedder.shed_by_type),
                         self.rejected, self.batches, self._loop_lag_s, self._loop_lag_max_s, self._proc_lag_s,
                         self._proc_lag_max_s, _queued_bytes(self.conn) if self.conn is not None else 0,
                         self.shedder.level, lag > BEHIND_S, len(self._ahead))

    # ----- reading -----
    def _readable(self) -> None:
        """One bounded batch: at most BATCH_MESSAGES messages or BATCH_S seconds, then back to the loop.

        UDP reads ahead (`_read_ahead`): decoded packets are taken off the socket (cheap next to
        handling them), mission-protocol answers and command ACKs (`URGENT`) are handled at once
        and the rest waits, in order, for the handling half of the batch, which reads ahead
        again every READ_EVERY messages. So a transfer's answers never queue behind a backlog of
        telemetry, and a starved agent's backlog waits here instead of overflowing the kernel's
        buffer (up to READ_AHEAD_MESSAGES)."""
        self._resume_scheduled = False
        conn = self.conn
        if conn is None:
            return
        self.batches += 1
        self._read_ahead(conn, time.monotonic() + BATCH_S, 4 * BATCH_MESSAGES if self._udp else BATCH_MESSAGES)
        t_end = time.monotonic() + BATCH_S
        for k in range(1, BATCH_MESSAGES + 1):
            if not self._ahead or conn is not self.conn:
                break
            msg, conn.rx_time_ns, conn.rx_addr = self._ahead.popleft()   # as when it was read
            last_rx_s = self.last_rx_s
            self._accept(conn, msg)
            self.last_rx_s = last_rx_s      # the link is alive when packets arrive, not when handled
            if k % READ_EVERY == 0:
                self._read_ahead(conn, time.monotonic() + BATCH_S / 4, BATCH_MESSAGES)
            if time.monotonic() > t_end:
                break
        # Stopped with work left. The socket stays readable (level-triggered), but bytes already
        # in pymavlink's buffer and packets read ahead do not wake the loop: come back for them.
        if conn is self.conn and (conn.mav.buf_len() or self._ahead) and not self._resume_scheduled:
            self._resume_scheduled = True
            self._loop.call_soon(self._readable)

    def _read_ahead(self, conn, t_end: float, limit: int) -> None:
        """Read up to `limit` messages (or until `t_end`, or the socket is empty): URGENT ones and
        everything on a link without arrival times are handled now, the rest queued."""
        for _ in range(limit):
            if conn is not self.conn or len(self._ahead) >= READ_AHEAD_MESSAGES:
                return                  # a callback closed or reopened the link, or enough read ahead
            try:
                msg = conn.recv_msg()
            except (OSError, ValueError, IndexError) as exc:  # a broken packet or socket hiccup
                log.warning("link read error on %s: %s", self.url, exc)
                return
            if msg is None:
                return
            self._read_rx_ns = getattr(conn, "rx_time_ns", None)
            if not self._udp or msg.get_type() in URGENT:
                self._accept(conn, msg)
            else:
                self._ahead.append((msg, self._read_rx_ns, conn.rx_addr if not conn.mav.buf_len() else None))
                if msg.get_type() != "BAD_DATA" and (self.signing_key is None or getattr(msg, "_signed", False)):
                    self.last_rx_s = time.monotonic()
                    self._note_heartbeat(msg, self._read_rx_ns)   # arrived now, handled maybe much later
            if time.monotonic() > t_end:
                return

    def _note_heartbeat(self, msg, rx_ns: int | None) -> None:
        """The autopilot's HEARTBEAT arrived at `rx_ns` (host Unix ns), handled yet or not."""
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() != COMPANION_COMPONENT and \
                self.target_system is not None and msg.get_srcSystem() == self.target_system:
            self.last_heartbeat_ns = max(time.time_ns() if rx_ns is None else rx_ns, self.last_heartbeat_ns or 0)

    def _accept(self, conn, msg) -> None:
        if msg.get_type() == "BAD_DATA":
            if self.signing_key is not None and "signature" in str(getattr(msg, "reason", "")):
                data = bytes(msg.data)
                self._reject(msg, "wrongly signed" if data[:1] == b"\xfd" and data[2] & 0x01 else "unsigned")
            return
        if self.signing_key is not None and not getattr(msg, "_signed", False):
            self._reject(msg, "unsigned")
            return  # unsigned traffic never reaches the agent when signing is on
        now_ns = time.time_ns()
        rx_ns = getattr(conn, "rx_time_ns", None) if self._udp else None
        rx_ns = now_ns if rx_ns is None or rx_ns > now_ns else rx_ns
        self.last_rx_s = time.monotonic()
        self.received += 1
        if not self._heard:
            self._heard = True
            if self._waiting_logged_s > -math.inf:
                log.info("link: heard from %d/%d on %s", msg.get_srcSystem(), msg.get_srcComponent(), self.url)
        if msg.get_srcSystem() == conn.mav.srcSystem and msg.get_srcComponent() == COMPANION_COMPONENT:
            return  # our own packets echoed back by a router
        target = self.target_system
        from_target = target is not None and msg.get_srcSystem() == target
        if self._udp_server and from_target:
            self._trust_sender(conn)
        self.last_rx_ns = rx_ns
        self._note_heartbeat(msg, rx_ns)
        self._proc_lag_s = (now_ns - rx_ns) / 1e9
        self._newest_rx_ns = rx_ns
        if from_target and msg.get_srcComponent() == AUTOPILOT_COMPONENT:
            boot_ms = getattr(msg, "time_boot_ms", None)
            self._vehicle_s = boot_ms / 1e3 if isinstance(boot_ms, int) else self._vehicle_s
            if self._vehicle_s is not None:
                self.throttle.observe(msg.get_type(), self._vehicle_s)
        self._proc_lag_max_s = max(self._proc_lag_max_s, self._proc_lag_s)
        packet = bytes(msg.get_msgbuf())
        shed = False
        self._note_lag()
        if self.on_raw is not None:
            boot_ms = getattr(msg, "time_boot_ms", None)
            shed = self.shedder.level > 0 and self.shedder.shed_message(
                msg.get_type(), (msg.get_srcSystem(), msg.get_srcComponent()),
                boot_ms / 1e3 if isinstance(boot_ms, int) else None, rx_ns / 1e9)
            self.on_raw(packet, rx_ns, msg, shed)
        if not shed:
            self.delivered += 1
            self.on_message(msg, packet, rx_ns)
        if not self._streams_requested and conn is self.conn:
            target = self.target_system     # latched by whoever read this message, maybe this one
            if target is not None and msg.get_srcSystem() == target:
                if self._udp_server and not from_target:
                    self._trust_sender(conn)
                conn.mav.srcSystem = target
                self._request_streams()

    @property
    def target_system(self) -> int | None:
        """The autopilot's system id, as the one who latches it says (None until then)."""
        return self._target()

    def report(self) -> dict:
        """What the link heard, for the status page (JSON values): `state` waiting (nothing heard
        since it opened), up, quiet (nothing for QUIET_AFTER_S), reconnecting (quiet for `quiet_s`:
        reopened, waiting for the autopilot again) or down (closed); the host's arrival time (Unix
        ns) of the last packet and of the autopilot's last HEARTBEAT; packet counts; the lag."""
        if self._closed or self.conn is None:
            state = "down"
        elif not self._heard:
            state = "reconnecting" if self.reconnects else "waiting"
        else:
            quiet = self._quiet_for_s() > min(QUIET_AFTER_S, self.quiet_s)
            state = "quiet" if quiet else "up"
        newest = self._read_rx_ns if self._udp and self._read_rx_ns is not None else self.last_rx_ns
        return {"state": state, "last_packet_ns": newest, "last_heartbeat_ns": self.last_heartbeat_ns,
                "packets_in": self.received, "packets_out": self.sent, "rejected": self.rejected,
                "reconnects": self.reconnects, "lag_s": round(max(self._proc_lag_s, self._loop_lag_s), 3)}

    def _quiet_for_s(self) -> float:
        """How long nothing arrived; 0 while packets wait unread (the agent is behind, not the link quiet)."""
        if self.conn is not None and (_queued_bytes(self.conn) or self.conn.mav.buf_len()):
            return 0.0
        return time.monotonic() - self.last_rx_s

    @property
    def latched(self) -> bool:
        return self.target_system is not None

    def _note_lag(self) -> None:
        """Set the shedding level from the lags, and warn (once a minute) when behind."""
        lag = max(self._proc_lag_s, self._loop_lag_s)
        self.shedder.update(lag)
        if lag > BEHIND_S:
            now = time.monotonic()
            if now - self._behind_logged_s >= BEHIND_WARN_S:
                self._behind_logged_s = now
                st = self.stats()
                shedding = ("no shedding (no raw recorder)" if self.on_raw is None else
                            f"thinning {'all non-essential' if st.shedding_level >= 2 else 'high-rate'} telemetry "
                            f"({st.shed} messages shed so far, all recorded)")
                log.warning("link: falling behind on %s: handling packets %.1f s after they arrived, event loop "
                            "%.1f s late, %.1f MB queued, %d packets read ahead; %s", self.url, st.processing_lag_s,
                            st.loop_lag_s, st.queued_bytes / 2**20, st.read_ahead, shedding)

    async def _lag_probe(self) -> None:
        """Event-loop lag: how late a LAG_PROBE_S sleep wakes up."""
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(LAG_PROBE_S)
            self._loop_lag_s = max(0.0, time.monotonic() - t0 - LAG_PROBE_S)
            self._loop_lag_max_s = max(self._loop_lag_max_s, self._loop_lag_s)
            self._throttle_streams()

    def _throttle_streams(self) -> None:
        """Slower telemetry while behind, the normal rates once caught up (`StreamThrottle`)."""
        lag, before = max(self._proc_lag_s, self._loop_lag_s), self.throttle.factor
        asked = self.throttle.update(lag, time.monotonic()) if self.target_system is not None else []
        for name, interval_us in asked:
            self.send(mavlink.MAVLink_command_long_message(
                self.target_system, AUTOPILOT_COMPONENT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                getattr(mavlink, "MAVLINK_MSG_ID_" + name), interval_us, 0, 0, 0, 0, 0))
        if asked:
            slower = self.throttle.factor > before
            log.log(logging.WARNING if slower else logging.INFO, "link: %s on %s: telemetry intervals asked for: %s",
                    f"{lag:.1f} s behind" if slower else "caught up", self.url,
                    ", ".join(f"{n} {us / 1e6:g} s" for n, us in asked))

    def input_lag_s(self) -> float:
        """How far the urgent input (mission answers, command ACKs) trails the wall clock: 0 when
        nothing waits to be read, else how long ago the newest packet read arrived."""
        newest = self._read_rx_ns if self._udp else self._newest_rx_ns
        if self.conn is None or newest is None:
            return 0.0
        if _queued_bytes(self.conn) == 0 and not self.conn.mav.buf_len():
            return 0.0
        return max(0.0, (time.time_ns() - newest) / 1e9)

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
        self.sent += 1
        if self.on_sent is not None:
            self.on_sent(msg, bytes(msg.get_msgbuf()), time.time_ns())

    def _request_streams(self) -> None:
        ts = self.target_system
        self.throttle.reset()
        for msg_id, interval in STREAMS_US.items():
            self.send(mavlink.MAVLink_command_long_message(
                ts, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0))
        self._streams_requested = True

    async def _heartbeat(self) -> None:
        while True:
            self.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            await asyncio.sleep(self.heartbeat_s)

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(min(1.0, self.quiet_s / 2))
            quiet = self._quiet_for_s()
            if quiet <= self.quiet_s:
                continue
            now = time.monotonic()
            if self._heard:
                self._heard = False
                self.reconnects += 1
                log.warning("link quiet for %.0f s on %s: reconnecting; waiting for the autopilot", quiet, self.url)
                self._waiting_logged_s = now
            elif now - self._waiting_logged_s >= WAITING_REPEAT_S:
                log.info("waiting for an autopilot on %s%s", self.url,
                         "" if self._waiting_logged_s == -math.inf else " (still)")
                self._waiting_logged_s = now
            if self._udp_server:
                self.last_rx_s = time.monotonic()
                continue          # a listening socket has nothing to reconnect: keep listening
            self._close()
            try:
                self._open()
                if self.latched:
                    self._request_streams()
            except OSError as exc:
                log.debug("reopening %s failed: %s", self.url, exc)
                self.last_rx_s = time.monotonic()
