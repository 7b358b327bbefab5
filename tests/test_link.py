"""agent.shell.link: signature checking, key files, who the link talks to, keeping up under a backlog (real sockets)."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import functools
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.identity import AutopilotIdentity
from agent.shell.link import BATCH_MESSAGES, COMPANION_COMPONENT, Link, check_signature, load_signing_key
from agent.shell.shedding import NEVER_SHED, LoadShedder, shed_class
from tests.support.sockets import bound_udp, drain, free_udp_port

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


def _run_link(target_system, key, script) -> tuple[list, Link]:
    """Start a udpin Link, run `script(send_to_link)` (a list of (delay_s, socket, bytes)), collect.
    Without a target system the link reads the latch of an identity that observes what the link
    delivers (as the core does in the agent)."""
    port = free_udp_port()
    got = []
    ident = AutopilotIdentity(wanted_system=target_system)

    def on_message(m, p, t):
        ident.observe(m)
        got.append(m)

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", on_message, target_system=lambda: ident.target_system,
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
    stranger, autopilot = bound_udp(), bound_udp()
    script = [(0.05, stranger, heartbeat().pack(sender(sysid=7))), (0.05, stranger, heartbeat().pack(sender(sysid=7))),
              (0.1, autopilot, heartbeat().pack(sender(sysid=1)))]
    got, link = _run_link(1, None, script)
    assert drain(stranger) == []
    heard = _decoded(drain(autopilot))
    assert {m.get_srcComponent() for m in heard} == {COMPANION_COMPONENT}
    assert {m.get_srcSystem() for m in heard} == {1}
    requests = [m for m in heard if m.get_type() == "COMMAND_LONG"]
    assert requests and {m.target_system for m in requests} == {1}
    assert sorted(m.get_srcSystem() for m in got) == [1, 7, 7]   # the agent sees both; it acts on 1 only


def test_udpin_with_signing_ignores_an_unsigned_spoof_of_the_autopilot():
    stranger, autopilot = bound_udp(), bound_udp()
    tx = sender(KEY, sysid=1)
    script = [(0.05, stranger, heartbeat().pack(sender(sysid=1))),            # unsigned, the autopilot's ids
              (0.05, stranger, heartbeat().pack(sender(OTHER_KEY, sysid=1, timestamp=2**47))),
              (0.1, autopilot, heartbeat().pack(tx)), (0.1, autopilot, heartbeat().pack(tx))]
    got, link = _run_link(None, KEY, script)
    assert drain(stranger) == []
    heard = drain(autopilot)
    assert heard and all(b[2] & 0x01 for b in heard)                         # everything we sent is signed
    rx = receiver()
    assert all(m.get_type() != "BAD_DATA" for b in heard for m in rx.parse_buffer(b) or [])
    assert len(got) == 2 and link.rejected == 2


# ----- keeping up -----
def _datagrams(msgs: list[bytes], max_bytes: int = 1400) -> list[bytes]:
    """Pack MAVLink packets into UDP datagrams of at most `max_bytes` (several per datagram)."""
    out, cur = [], b""
    for m in msgs:
        if len(cur) + len(m) > max_bytes:
            out.append(cur)
            cur = b""
        cur += m
    return out + ([cur] if cur else [])


def _attitude(mav, boot_ms: int) -> bytes:
    return mavlink.MAVLink_attitude_message(boot_ms, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)


def test_a_backlog_queued_before_the_loop_runs_lets_a_timer_fire_within_two_batches():
    """6000 messages wait on the socket when the loop first looks at it; a timer scheduled then
    fires after at most two reader batches, long before the backlog is read, and nothing is lost."""
    port, n = free_udp_port(), 6000
    tx = sender(sysid=1)
    packets = [heartbeat().pack(tx)] + [_attitude(tx, 100 * k) for k in range(n - 1)]
    got = []

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: got.append(m.get_type()), target_system=1)
        await link.start()
        out = bound_udp()
        for d in _datagrams(packets):    # all queued while the loop is not running
            out.sendto(d, ("127.0.0.1", port))
        fired = {}
        asyncio.get_running_loop().call_later(0.0, lambda: fired.update(batches=link.batches, got=len(got)))
        for _ in range(6000):            # until everything is read (or a generous bound)
            if len(got) >= n:
                break
            await asyncio.sleep(0.01)
        await link.close()
        return fired, link

    fired, link = asyncio.run(main())
    assert fired["batches"] <= 2, fired
    assert fired["got"] <= fired["batches"] * BATCH_MESSAGES < n, fired
    assert len(got) == n and link.received == n      # bounded batches, nothing dropped
    assert link.batches >= n // BATCH_MESSAGES


def test_shed_classes_follow_the_stated_order():
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert shed_class(kind) == 0
    assert shed_class("SYS_STATUS") == 1
    for kind in ("GPS_RAW_INT", "HEARTBEAT", "MISSION_ITEM_INT", "MISSION_ACK", "SYSTEM_TIME", "COMMAND_ACK"):
        assert shed_class(kind) == 2 and (kind in NEVER_SHED or kind.startswith("MISSION_"))
    s = LoadShedder(behind_s=1.0, more_s=5.0, caught_up_s=0.2)
    assert [s.update(x) for x in (0.5, 1.5, 0.5, 6.0, 3.0, 0.5, 0.1, 0.5)] == [0, 1, 1, 2, 2, 1, 0, 0]
    with pytest.raises(ValueError, match="caught_up_s < behind_s"):
        LoadShedder(behind_s=1.0, caught_up_s=2.0)


def _run_behind(shedder: LoadShedder, packets: list[bytes], block_s: float):
    """Queue `packets`, keep the loop busy for `block_s` (a busy agent), then let the link read.
    Returns (types given to on_raw with their shed flag, types given to on_message, link)."""
    port = free_udp_port()
    raw, delivered = [], []

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: delivered.append(m.get_type()), target_system=1,
                    on_raw=lambda p, t, m, shed: raw.append((m.get_type(), shed)), shedder=shedder)
        await link.start()
        # Linux turns receive timestamps on for the first timestamping socket from a work queue:
        # a datagram arriving before that is stamped when it is read. Let it happen first.
        await asyncio.sleep(0.05)
        out = bound_udp()
        for d in _datagrams(packets):
            out.sendto(d, ("127.0.0.1", port))
        time.sleep(block_s)              # the loop is busy: every packet ages in the kernel
        for _ in range(3000):
            if len(raw) >= len(packets):
                break
            await asyncio.sleep(0.01)
        await link.close()
        return link

    return raw, delivered, asyncio.run(main())


def _mixed_traffic(seconds: int) -> list[bytes]:
    """10 Hz ATTITUDE and LOCAL_POSITION_NED, 5 Hz GPS_RAW_INT and SYS_STATUS, 1 Hz HEARTBEAT and
    MISSION_CURRENT, over `seconds` of vehicle time."""
    tx, out = sender(sysid=1), []
    for k in range(seconds * 10):
        ms = 100 * k
        out.append(_attitude(tx, ms))
        out.append(mavlink.MAVLink_local_position_ned_message(ms, 1, 2, 3, 0, 0, 0).pack(tx))
        if k % 2 == 0:
            out.append(mavlink.MAVLink_gps_raw_int_message(ms * 1000, 3, -338000000, 1514000000, 0, 100, 100,
                                                           0, 0, 10).pack(tx))
            out.append(mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx))
        if k % 10 == 0:
            out.append(heartbeat().pack(tx))
            out.append(mavlink.MAVLink_mission_current_message(k // 10).pack(tx))
    return out


def test_behind_the_link_thins_high_rate_telemetry_first_and_records_everything():
    seconds = 20
    packets = _mixed_traffic(seconds)
    raw, delivered, link = _run_behind(LoadShedder(behind_s=0.3, more_s=60.0, caught_up_s=0.1), packets, 0.6)
    assert len(raw) == len(packets)                   # on_raw: every packet, shed or not
    count = {k: delivered.count(k) for k in set(delivered)}
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED"):   # one per second of vehicle time
        assert count[kind] <= seconds + 1, count
    assert count["GPS_RAW_INT"] == 10 * seconds // 2  # never shed
    assert count["HEARTBEAT"] == count["MISSION_CURRENT"] == seconds
    assert count["SYS_STATUS"] == 10 * seconds // 2   # class 1: only when far behind
    assert sum(shed for _, shed in raw) == len(packets) - len(delivered) == link.stats().shed > 0
    st = link.stats()
    assert st.processing_lag_max_s >= 0.3 and st.delivered == len(delivered)


def test_far_behind_the_link_thins_other_telemetry_too_but_never_fixes_heartbeats_or_mission():
    seconds = 20
    packets = _mixed_traffic(seconds)
    raw, delivered, link = _run_behind(LoadShedder(behind_s=0.2, more_s=0.3, caught_up_s=0.1), packets, 0.6)
    count = {k: delivered.count(k) for k in set(delivered)}
    assert count["SYS_STATUS"] <= seconds + 1 and count["ATTITUDE"] <= seconds + 1, count
    assert count["GPS_RAW_INT"] == 10 * seconds // 2
    assert count["HEARTBEAT"] == count["MISSION_CURRENT"] == seconds
    assert len(raw) == len(packets)


def test_without_on_raw_nothing_is_shed():
    packets = _mixed_traffic(5)
    port = free_udp_port()
    got = []

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: got.append(m), target_system=1,
                    shedder=LoadShedder(behind_s=0.2, more_s=0.3, caught_up_s=0.1))
        await link.start()
        out = bound_udp()
        for d in _datagrams(packets):
            out.sendto(d, ("127.0.0.1", port))
        time.sleep(0.5)
        for _ in range(3000):
            if len(got) >= len(packets):
                break
            await asyncio.sleep(0.01)
        await link.close()

    asyncio.run(main())
    assert len(got) == len(packets)


def test_no_autopilot_says_waiting_once_and_never_reconnecting(caplog):
    port = free_udp_port()

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: None, quiet_s=0.1)
        await link.start()
        await asyncio.sleep(1.5)          # many quiet periods
        await link.close()

    with caplog.at_level("INFO", logger="driftnav"):
        asyncio.run(main())
    texts = [r.getMessage() for r in caplog.records]
    assert sum("waiting for an autopilot on udpin:127.0.0.1" in t for t in texts) == 1, texts
    assert not any("reconnect" in t for t in texts), texts


def test_drain_reads_everything_already_queued():
    port, n = free_udp_port(), 3000
    tx = sender(sysid=1)
    packets = [heartbeat().pack(tx)] + [_attitude(tx, 100 * k) for k in range(n - 1)]
    got = []

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: got.append(m), target_system=1)
        await link.start()
        out = bound_udp()
        for d in _datagrams(packets):
            out.sendto(d, ("127.0.0.1", port))
        done = await link.drain(timeout_s=120.0)
        await link.close()
        return done

    assert asyncio.run(main()) is True and len(got) == n


def test_a_stalled_agent_with_packets_waiting_is_behind_not_quiet():
    """The agent's loop stalls past `quiet_s` (a busy computer) while the autopilot keeps sending:
    its packets wait on the socket, so the link says up, not quiet, and does not reconnect; once
    the autopilot really falls silent the link says so."""
    port = free_udp_port()
    tx = sender(sysid=1)

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: None, target_system=1, quiet_s=0.5)
        await link.start()
        out = bound_udp()
        out.sendto(heartbeat().pack(tx), ("127.0.0.1", port))
        for _ in range(6000):
            if link.received:
                break
            await asyncio.sleep(0.01)
        time.sleep(1.0)                  # the loop stalls, reading nothing ...
        out.sendto(heartbeat().pack(tx), ("127.0.0.1", port))   # ... while the autopilot speaks
        stalled = link.report()
        for _ in range(6000):            # then silence, until the link says it
            if link.report()["state"] == "reconnecting":
                break
            await asyncio.sleep(0.01)
        silent = link.report()
        await link.close()
        return stalled, silent

    stalled, silent = asyncio.run(main())
    assert stalled["state"] == "up" and stalled["reconnects"] == 0 and stalled["packets_in"] == 1, stalled
    assert silent["state"] == "reconnecting" and silent["reconnects"] == 1 and silent["packets_in"] == 2, silent
