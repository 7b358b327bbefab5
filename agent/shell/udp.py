"""The agent's UDP socket: a receive buffer large enough for a burst, the kernel's arrival time of
every datagram, and how much waits in the receive queue (Linux socket options where Python has
no name for them)."""

from __future__ import annotations

import errno
import socket
import struct
import sys
import time

from pymavlink import mavutil

RECEIVE_BUFFER_BYTES = 8 * 2**20
# Python names SO_RCVBUFFORCE on few platforms; Linux's value (asm-generic/socket.h) otherwise.
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)


def grow_receive_buffer(sock) -> None:
    """Ask the kernel for a large receive buffer, so a burst (a fast simulator, a radio catching
    up, an event loop busy for a moment) waits in the socket instead of being dropped. Best
    effort: SO_RCVBUFFORCE needs CAP_NET_ADMIN; plain SO_RCVBUF is capped by net.core.rmem_max."""
    if sock is None or not hasattr(sock, "setsockopt"):
        return
    for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RECEIVE_BUFFER_BYTES)
            return
        except OSError:
            continue


_TIMESPEC = struct.Struct("@qq")
# Linux socket options Python does not name (asm-generic/socket.h): the kernel's receive time of
# each datagram as a timespec (SCM_TIMESTAMPNS == SO_TIMESTAMPNS), and sk_meminfo ([0]: the
# receive queue's memory).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55 if sys.platform.startswith("linux") else None)


def timestamped_udp_recv(conn) -> None:
    """Replace a pymavlink UDP connection's `recv` by one that also notes, per datagram, the
    sender (`conn.rx_addr`, None when nothing was read) and the kernel's arrival time
    (`conn.rx_time_ns`, Unix ns from SO_TIMESTAMPNS; the read time where unsupported).

    udpin: unlike pymavlink's, it never adds the sender to `conn.clients` (see the module
    docstring); the Link does that once the datagram proved to be the autopilot's.
    """
    port = conn.port
    stamps = _SO_TIMESTAMPNS is not None
    if stamps:
        try:
            port.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            stamps = False
    anc_size = socket.CMSG_SPACE(_TIMESPEC.size) if stamps else 0

    def recv(n=None):
        conn.rx_addr = None
        try:
            data, anc, _flags, addr = port.recvmsg(mavutil.UDP_MAX_PACKET_LEN, anc_size)
        except socket.error as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return ""
            raise
        conn.rx_time_ns = time.time_ns()
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack(payload[:_TIMESPEC.size])
                conn.rx_time_ns = sec * 1_000_000_000 + nsec
        conn.rx_addr = addr
        if not conn.udp_server and conn.broadcast:
            conn.last_address = addr
        return data

    conn.rx_addr = None
    conn.rx_time_ns = None
    conn.recv = recv


def queued_bytes(conn) -> int:
    """Bytes waiting on the connection: the kernel's receive-queue memory for a socket (Linux
    SO_MEMINFO; it counts per-datagram overhead too), pyserial's `in_waiting`, else 0."""
    port = getattr(conn, "port", None)
    try:
        if isinstance(port, socket.socket) and _SO_MEMINFO is not None:
            return struct.unpack_from("I", port.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 36))[0]
        waiting = getattr(port, "in_waiting", None)
        return int(waiting) if waiting is not None else 0
    except (OSError, struct.error, TypeError, ValueError):
        return 0
