"""Loopback UDP sockets for link tests: a bound non-blocking socket, a free port, and draining."""

from __future__ import annotations

import socket


def bound_udp() -> socket.socket:
    """A non-blocking UDP socket bound to a free loopback port."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drain(s: socket.socket) -> list[bytes]:
    """Every datagram waiting on the non-blocking socket `s`."""
    out = []
    while True:
        try:
            out.append(s.recv(65535))
        except BlockingIOError:
            return out
