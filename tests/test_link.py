"""agent.shell.link: signature checking, key files, and who the link talks to (real sockets, one process)."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import functools
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.shell.link import COMPANION_COMPONENT, Link, check_signature, load_signing_key

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def sender(key=None, sysid=1, comp=1, link_id=0, timestamp=None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp if timestamp is not None else int((time.time() - 1420070400) * 1e5)
    return mav


def receiver(key=KEY, *, ours=True) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    mav.signing.secret_key = key
    mav.signing.allow_unsigned_callback = lambda m, msg_id: False
    mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    if ours:
        mav.check_signature = functools.partial(check_signature, mav)
    return mav


def heartbeat(kind=mavlink.MAV_TYPE_SUBMARINE) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(kind, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)


def accepted(rx, buf: bytes) -> bool:
    msgs = rx.parse_buffer(buf) or []
    return len(msgs) == 1 and msgs[0].get_type() == "HEARTBEAT"


def test_signed_accepted_unsigned_tampered_replayed_rejected():
    rx, tx = receiver(), sender(KEY)
    good = heartbeat().pack(tx)
    assert accepted(rx, good)
    assert not accepted(rx, good)                       # the same packet again: a replay
    assert not accepted(rx, heartbeat().pack(sender()))  # unsigned
    assert not accepted(rx, heartbeat().pack(sender(OTHER_KEY)))
    tampered = bytearray(heartbeat().pack(tx))
    tampered[12] ^= 0x01                                 # a payload byte; CRC fixed below so only the signature fails
    crc = mavlink.x25crc(bytes(tampered[1:-15]))
    crc.accumulate(bytes([mavlink.MAVLink_heartbeat_message.crc_extra]))
    tampered[-15:-13] = crc.crc.to_bytes(2, "little")
    assert not accepted(rx, bytes(tampered))
    assert accepted(rx, heartbeat().pack(tx))           # the genuine stream goes on


def test_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    """A packet with a bad signature but a far-future timestamp on the autopilot's stream."""
    forged = heartbeat().pack(sender(OTHER_KEY, timestamp=2**47))
    for ours, genuine_after in ((True, True), (False, False)):   # ours, and pymavlink's own check
        rx, tx = receiver(ours=ours), sender(KEY)
        assert accepted(rx, heartbeat().pack(tx))
        assert not accepted(rx, forged)
        assert accepted(rx, heartbeat().pack(tx)) is genuine_after


def test_signing_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_signing_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex()[:32] + "\n" + KEY.hex()[32:] + "\n")
    hexed.chmod(0o400)
    assert load_signing_key(hexed) == KEY
    for mode in (0o644, 0o640, 0o604, 0o620):
        hexed.chmod(mode)
        with pytest.raises(PermissionError, match="chmod 600"):
            load_signing_key(hexed)
    short = tmp_path / "short.key"
    short.write_bytes(b"0123456789")
    short.chmod(0o600)
    with pytest.raises(ValueError, match="32 raw bytes or 64 hex"):
        load_signing_key(short)


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(65535))
        except BlockingIOError:
            return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_link(target_system, key, script) -> tuple[list, Link]:
    """Start a udpin Link, run `script(send_to_link)` (a list of (delay_s, socket, bytes)), collect."""
    port = _free_port()
    got = []

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: got.append(m), target_system=target_system,
                    signing_key=key, heartbeat_s=0.05)
        await link.start()
        for delay, sock, buf in script:
            await asyncio.sleep(delay)
            sock.sendto(buf, ("127.0.0.1", port))
        await asyncio.sleep(0.4)
        await link.close()
        return link

    return got, asyncio.run(main())


def _decoded(bufs: list[bytes]) -> list:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    return [m for b in bufs for m in (mav.parse_buffer(b) or []) if m.get_type() != "BAD_DATA"]


def test_udpin_answers_only_the_autopilot_with_target_system():
    """--target-system 1: a stranger's autopilot HEARTBEAT (system 7), sent first, latches nothing
    and is answered with nothing; the real autopilot gets heartbeats and the stream requests."""
    stranger, autopilot = _udp(), _udp()
    script = [(0.05, stranger, heartbeat().pack(sender(sysid=7))), (0.05, stranger, heartbeat().pack(sender(sysid=7))),
              (0.1, autopilot, heartbeat().pack(sender(sysid=1)))]
    got, link = _run_link(1, None, script)
    assert _drain(stranger) == []
    heard = _decoded(_drain(autopilot))
    assert {m.get_srcComponent() for m in heard} == {COMPANION_COMPONENT}
    assert {m.get_srcSystem() for m in heard} == {1}
    requests = [m for m in heard if m.get_type() == "COMMAND_LONG"]
    assert requests and {m.target_system for m in requests} == {1}
    assert sorted(m.get_srcSystem() for m in got) == [1, 7, 7]   # the agent sees both; it acts on 1 only


def test_udpin_with_signing_ignores_an_unsigned_spoof_of_the_autopilot():
    stranger, autopilot = _udp(), _udp()
    tx = sender(KEY, sysid=1)
    script = [(0.05, stranger, heartbeat().pack(sender(sysid=1))),            # unsigned, the autopilot's ids
              (0.05, stranger, heartbeat().pack(sender(OTHER_KEY, sysid=1, timestamp=2**47))),
              (0.1, autopilot, heartbeat().pack(tx)), (0.1, autopilot, heartbeat().pack(tx))]
    got, link = _run_link(None, KEY, script)
    assert _drain(stranger) == []
    heard = _drain(autopilot)
    assert heard and all(b[2] & 0x01 for b in heard)                         # everything we sent is signed
    rx = receiver()
    assert all(m.get_type() != "BAD_DATA" for b in heard for m in rx.parse_buffer(b) or [])
    assert len(got) == 2 and link.rejected == 2
