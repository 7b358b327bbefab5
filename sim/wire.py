"""The simulator's links: pymavlink endpoints with fault injection and optional signing.

`Transport` owns one pymavlink connection per endpoint URL (the `--connect` one first, then
every `--out`). It sends every message to every endpoint and receives from all of them; the
autopilot answers on all links, and peers filter by target ids. What one peer sends to another
(the agent's STATUSTEXT to a ground station, a ground station's to the agent) is forwarded as
ArduPilot's MAVLink_routing does it: each link learns the (system, component) pairs heard on
it; a HEARTBEAT goes on to every other link but those its sender was heard on; a message with
no target, or target system 0, to every other link a system was heard on; an addressed one to
the links its target was heard on (and not at all when it is for the autopilot alone).

Faults (all off by default), drawn from their own random stream so they never change the
simulation's truth: `loss` drops a packet (either direction), `duplicate` sends an outgoing
packet twice, `corrupt` flips one byte of an outgoing packet (the receiver's CRC then drops it),
`reorder` holds an outgoing packet back until 1-3 later packets to the same endpoint have gone
out. `silent` (set by the autopilot's run loop during a `--silence-at` window) drops
everything, both directions: the link is down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.mavlink import mavlink  # noqa: F401  (selects MAVLink 2 before mavutil loads)
from pymavlink import mavutil

_UDP_MAX = 65535


@dataclass(frozen=True)
class Faults:
    loss: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    reorder: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "corrupt", "reorder"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"fault probability --{name} must be in [0, 1], got {p!r}")

    @property
    def any(self) -> bool:
        return self.loss > 0 or self.duplicate > 0 or self.corrupt > 0 or self.reorder > 0


class Transport:
    """Every endpoint at once: `send(msgs)` to all, `receive()` from all (see module docstring)."""

    def __init__(self, urls, *, source_system: int = 1, source_component: int = 1,
                 faults: Faults = Faults(), seed: int = 0, signing_key: bytes | None = None):
        if not urls:
            raise ValueError("Transport needs at least one endpoint URL")
        self.faults = faults
        self.rng = np.random.default_rng([int(seed), 0xFA017])
        self.conns = []
        for k, url in enumerate(urls):
            try:
                conn = mavutil.mavlink_connection(
                    url, source_system=source_system, source_component=source_component,
                    dialect="ardupilotmega", autoreconnect=True)
            except Exception as exc:  # pymavlink raises bare Exception/OSError for bad URLs
                raise ValueError(f"endpoint {url!r}: {exc}") from None
            conn.mav.robust_parsing = True
            if signing_key is not None:
                conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None,
                                   link_id=k)
            self.conns.append(conn)
        self.urls = list(urls)
        self.sent = 0
        self.received = 0
        self.rejected = 0  # bad CRC, bad or missing signature
        self.silent = False
        self.own_ids = (int(source_system), int(source_component))
        self.routes: list[set[tuple[int, int]]] = [set() for _ in self.conns]   # per endpoint: ids heard
        self.forwarded = 0
        self._held: list[list[list]] = [[] for _ in self.conns]  # per endpoint: [packets to wait, buf]

    def _chance(self, p: float) -> bool:
        return p > 0.0 and float(self.rng.random()) < p

    def send(self, msgs) -> None:
        for conn, held in zip(self.conns, self._held):
            mav = conn.mav
            for msg in msgs:
                buf = self._pack(mav, msg)
                mav.seq = (mav.seq + 1) % 256
                if self.silent or self._chance(self.faults.loss):
                    continue
                copies = 2 if self._chance(self.faults.duplicate) else 1
                if self._chance(self.faults.corrupt):
                    b = bytearray(buf)
                    i = int(self.rng.integers(0, len(b)))
                    b[i] ^= int(self.rng.integers(1, 256))
                    buf = bytes(b)
                self.sent += 1
                if self._chance(self.faults.reorder):
                    held.append([int(self.rng.integers(1, 4)), buf, copies])
                    continue
                self._write(conn, buf, copies)
                for h in held:
                    h[0] -= 1
                for h in [h for h in held if h[0] <= 0]:
                    held.remove(h)
                    self._write(conn, h[1], h[2])

    @staticmethod
    def _pack(mav, msg) -> bytes:
        """Pack as the link's own ids, or as `msg.source_ids` (system, component) when another
        component of the vehicle (e.g. a DVL driver) is the sender."""
        ids = getattr(msg, "source_ids", None)
        if ids is None:
            return msg.pack(mav)
        own = mav.srcSystem, mav.srcComponent
        mav.srcSystem, mav.srcComponent = ids
        try:
            return msg.pack(mav)
        finally:
            mav.srcSystem, mav.srcComponent = own

    @staticmethod
    def _write(conn, buf: bytes, copies: int) -> None:
        for _ in range(copies):
            try:
                conn.write(buf)
            except OSError:
                pass  # peer not there (yet): UDP semantics, drop

    def _route(self, k: int, msg) -> None:
        """Forward `msg`, received on endpoint `k`, to the other endpoints (module docstring)."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self.own_ids or src[0] == 0:
            return
        self.routes[k].add(src)
        if len(self.conns) < 2:
            return
        if msg.get_type() == "HEARTBEAT":
            to = [j for j in range(len(self.conns)) if j != k and src not in self.routes[j]]
        else:
            ts, tc = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
            own_sys, own_comp = self.own_ids
            if ts == own_sys and tc == own_comp:
                return                    # for the autopilot alone
            to = [j for j in range(len(self.conns)) if j != k and any(
                ts == 0 or (s == ts and (tc == 0 or c == tc or ts != own_sys)) for s, c in self.routes[j])]
        buf = bytes(msg.get_msgbuf())
        for j in to:
            self._write(self.conns[j], buf, 1)
            self.forwarded += 1

    def receive(self) -> list:
        """Every message waiting on every endpoint (non-blocking), each forwarded on as a router would."""
        out = []
        for k, conn in enumerate(self.conns):
            for _ in range(1000):
                try:
                    data = conn.recv(_UDP_MAX)
                except OSError:
                    data = b""
                if not data:
                    break
                if isinstance(data, str):
                    data = data.encode("latin-1")
                try:
                    msgs = conn.mav.parse_buffer(data) or []
                except Exception:  # robust parsing should not raise; never let a peer crash us
                    self.rejected += 1
                    continue
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        self.rejected += 1
                        continue
                    if self.silent or self._chance(self.faults.loss):
                        continue
                    self.received += 1
                    self._route(k, msg)
                    out.append(msg)
        return out

    def filenos(self) -> list[int]:
        fds = []
        for conn in self.conns:
            try:
                fd = conn.fd if conn.fd is not None else conn.port.fileno()
            except (AttributeError, OSError):
                continue
            if fd is not None and fd >= 0:
                fds.append(fd)
        return fds

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.close()
            except Exception:
                pass
