"""Keeping up on a busy computer: mission transfers judged by when answers arrived, telemetry
slowed at the autopilot while the agent is behind, and a starved socket that keeps its GPS fixes
(real sockets, the simulator's real mission server)."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.plans import build_mission, home_item
from agent.navigation.mission import (
    DownloadComplete,
    MissionClient,
    OperationFailed,
    UploadComplete,
)
from agent.shell.link import BATCH_MESSAGES, Link
from agent.shell.shedding import SLOW_MAX_INTERVAL_S, StreamThrottle
from sim.mission_server import MissionServer
from tests.support.sockets import bound_udp, drain, free_udp_port

AP = (1, 1)
COMPANION = (1, 191)
HANDLING_S = 3e-4      # what handling one message costs a slow agent (wall s)


# --------------------------------------------------------------------------- mission deadlines

def _wire(mav_from: mavlink.MAVLink, msg):
    """`msg` as the other end decodes it (packed and parsed by pymavlink)."""
    return mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(mav_from)))[0]


def _transfer_behind(client: MissionClient, server: MissionServer, start, lag_s: float, by_arrival: bool,
                     step_s: float = 0.01, wire_s: float = 0.005, until_s: float = 60.0):
    """Run one transfer in which the client handles every answer `lag_s` after it arrived (a core
    behind its input; the vehicle answers at once). The client polls every `step_s` with
    `heard_until_s` = the arrival time of the newest answer it handled while older ones wait,
    else now (`by_arrival`), or without it (deadlines by handling time). Returns (events, the
    messages the client sent)."""
    enc_c, enc_s = mavlink.MAVLink(None, *COMPANION), mavlink.MAVLink(None, *AP)
    to_server, inbox, sent = [(wire_s, m) for m in start], [], list(start)
    newest = 0.0
    t = 0.0
    while t < until_s and client.busy:
        t += step_s
        while to_server and to_server[0][0] <= t:
            _, m = to_server.pop(0)
            inbox += [(t + wire_s, _wire(enc_s, r)) for r in server.handle(_wire(enc_c, m), t)]
        inbox += [(t + wire_s, _wire(enc_s, r)) for r in server.poll(t)]
        out = []
        while inbox and inbox[0][0] + lag_s <= t:          # FIFO, each handled lag_s after it arrived
            arrived, m = inbox.pop(0)
            newest = arrived
            out += client.handle(m, t)
        waiting = any(a <= t for a, _ in inbox)
        out += client.poll(t, (newest if waiting else t) if by_arrival else None)
        sent += out
        to_server += [(t + wire_s, m) for m in out]
    return client.take_events(), sent


def _pair():
    client = MissionClient(AP[0], AP[1], own_system=COMPANION[0], own_component=COMPANION[1])
    server = MissionServer(*AP, home=home_item(-35.36, 149.16, 584.0))
    return client, server


def _mission(n=6):
    return build_mission(home_item(-35.0, 149.0, 0.0), [(-35.36 + 0.001 * k, 149.16, -5.0) for k in range(n)])


def test_a_download_whose_answers_wait_behind_a_backlog_completes_without_a_resend():
    """Items arrive 5 ms after each request but are handled 2 s later (the 250 ms item timeout
    times 6). Judged by arrival time the download completes with one request per item; judged by
    handling time the same run resends and gives up (so the test can tell the two apart)."""
    items = _mission()
    client, server = _pair()
    server.items = list(items)
    events, sent = _transfer_behind(client, server, client.start_download(0.0), 2.0, by_arrival=True)
    assert [type(e) for e in events] == [DownloadComplete]
    assert [it.seq for it in events[0].items] == list(range(len(items)))
    requests = [m.seq for m in sent if m.get_type() == "MISSION_REQUEST_INT"]
    assert requests == list(range(len(items)))          # not one resend
    assert sum(m.get_type() == "MISSION_REQUEST_LIST" for m in sent) == 1

    client, server = _pair()
    server.items = list(items)
    events, _ = _transfer_behind(client, server, client.start_download(0.0), 2.0, by_arrival=False)
    assert len(events) == 1 and isinstance(events[0], OperationFailed) and "timeout" in events[0].reason


def test_an_upload_behind_its_answers_lands_the_mission_once():
    items = _mission()
    client, server = _pair()
    v0 = server.version
    events, sent = _transfer_behind(client, server, client.start_upload(items, 0.0), 1.0, by_arrival=True)
    assert [type(e) for e in events] == [UploadComplete]
    assert server.version == v0 + 1 and [it.seq for it in server.items] == list(range(len(items)))
    assert sum(m.get_type() == "MISSION_COUNT" for m in sent) == 1


def test_a_silent_vehicle_still_times_out_when_judged_by_arrival():
    """Caught up (nothing waits), arrival time is now: the spec's timeouts and retries apply."""
    client, _ = _pair()
    client.start_download(0.0)
    sent = []
    t = 0.0
    while client.busy and t < 30.0:
        t += 0.01
        sent += client.poll(t, t)
    events = client.take_events()
    assert len(events) == 1 and isinstance(events[0], OperationFailed)
    assert sum(m.get_type() == "MISSION_REQUEST_LIST" for m in sent) == client.max_retries
    assert t == pytest.approx((client.max_retries + 1) * client.timeout_s, abs=(client.max_retries + 1) * 0.01)


# --------------------------------------------------------------------------- stream throttle

def _feed(th: StreamThrottle, streams: dict[str, float], t0_s: float, seconds: float) -> None:
    """Messages of each stream every `streams[name]` s of vehicle time over [t0_s, t0_s + seconds)."""
    events = sorted((t0_s + k * iv, name) for name, iv in streams.items() for k in range(int(seconds / iv)))
    for t, name in events:
        th.observe(name, t)


def test_throttle_slows_only_thinnable_streams_and_restores_the_normal_intervals():
    requested = {"ATTITUDE": 500_000, "GPS_RAW_INT": 500_000}
    streams = {"ATTITUDE": 5.0, "LOCAL_POSITION_NED": 2.0, "SYS_STATUS": 30.0, "GPS_RAW_INT": 5.0,
               "HEARTBEAT": 1.0, "SYSTEM_TIME": 1.0}
    th = StreamThrottle(requested, settle_s=1.0, restore_s=3.0, max_factor=8, max_interval_s=10.0)
    _feed(th, streams, 0.0, 300.0)
    for t in (100.0, 200.0):
        th.observe("TIMESYNC", t)                           # twice: an answer, not a stream
    assert th.update(0.1, 0.0) == []                      # caught up: nothing to ask
    first = dict(th.update(2.0, 1.0))                       # behind: twice the interval it arrives at
    assert first == {"ATTITUDE": 10_000_000, "LOCAL_POSITION_NED": 4_000_000}
    assert th.update(2.0, 1.5) == []                       # let the request settle first
    second = dict(th.update(2.0, 2.0))
    assert second == {"LOCAL_POSITION_NED": 8_000_000}     # ATTITUDE already at the 10 s cap
    assert dict(th.update(2.0, 3.0)) == {"LOCAL_POSITION_NED": 10_000_000}
    assert th.factor == 8 and th.update(5.0, 10.0) == []   # at its limit
    assert th.update(0.1, 11.0) == []                       # caught up, but not for restore_s yet
    steps = [dict(th.update(0.1, t)) for t in (13.0, 14.0, 15.0, 17.0, 18.0, 21.0)]
    assert steps[:3] == [{}, {"LOCAL_POSITION_NED": 8_000_000}, {}]     # halved every 3 s caught up
    assert steps[3:5] == [{"LOCAL_POSITION_NED": 4_000_000}, {}]
    # back at 1: the agent's own request for ATTITUDE, the measured 2 s for LOCAL_POSITION_NED
    assert steps[5] == {"ATTITUDE": 500_000, "LOCAL_POSITION_NED": 2_000_000} and th.factor == 1
    assert th.slowed_us == {}
    with pytest.raises(ValueError, match="max_factor >= 1"):
        StreamThrottle(max_factor=0)


def _sender(sysid=1, comp=1):
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=comp)


def _heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             0, 0, 4, 3)


def _interval_requests(bufs: list[bytes]) -> list[tuple[int, int]]:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    return [(int(m.param1), int(m.param2)) for b in bufs for m in (mav.parse_buffer(b) or [])
            if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]


def test_a_link_behind_asks_for_slower_attitude_and_restores_it_but_leaves_gps_alone():
    """The autopilot streams ATTITUDE and GPS_RAW_INT; the agent's loop is blocked long enough
    to fall behind. The link asks for a longer ATTITUDE interval (never for GPS_RAW_INT), and
    once it has caught up asks for its normal interval again."""
    port = free_udp_port()
    tx = _sender()
    ap = bound_udp()
    iv_ms = 100

    def stream(k0: int, n: int) -> list[bytes]:
        out = []
        for k in range(k0, k0 + n):
            out.append(mavlink.MAVLink_attitude_message(k * iv_ms, 0.1, 0.2, 0.3, 0, 0, 0).pack(tx))
            out.append(mavlink.MAVLink_gps_raw_int_message(k * iv_ms * 1000, 3, -338000000, 1514000000, 0, 100,
                                                           100, 0, 0, 10).pack(tx))
        return out

    async def main():
        th = StreamThrottle({"ATTITUDE": 200_000, "GPS_RAW_INT": 200_000}, settle_s=0.0, restore_s=0.3)
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: None, target_system=1, throttle=th)
        await link.start()
        ap.sendto(_heartbeat().pack(tx), ("127.0.0.1", port))
        k = 0
        for _ in range(20):                                  # normal traffic: the intervals are measured
            for b in stream(k, 2):
                ap.sendto(b, ("127.0.0.1", port))
            k += 2
            await asyncio.sleep(0.01)
        drain(ap)                                        # the link's start-up stream requests
        for b in stream(k, 50):                              # a burst, then the loop is busy: behind
            ap.sendto(b, ("127.0.0.1", port))
        k += 50
        time.sleep(1.5)
        slowed = []
        for _ in range(500):
            await asyncio.sleep(0.01)
            slowed += _interval_requests(drain(ap))
            if slowed and link.input_lag_s() == 0.0:
                break
        restored = []
        for _ in range(1000):                                # caught up: fresh traffic, handled at once
            for b in stream(k, 1):
                ap.sendto(b, ("127.0.0.1", port))
            k += 1
            await asyncio.sleep(0.01)
            restored += _interval_requests(drain(ap))
            if th.factor == 1 and restored:
                break
        await link.close()
        return slowed, restored

    slowed, restored = asyncio.run(main())
    att, gps = mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
    assert slowed and all(msg_id == att for msg_id, _ in slowed), slowed
    assert all(us >= 2 * iv_ms * 1000 for _, us in slowed), slowed    # at least twice as long
    assert all(us <= SLOW_MAX_INTERVAL_S * 1e6 for _, us in slowed)
    assert restored[-1] == (att, 200_000) and gps not in [i for i, _ in slowed + restored]


# --------------------------------------------------------------------------- a starved socket

def test_a_starved_link_keeps_every_gps_fix_of_a_burst():
    """3000 datagrams (one GPS fix in every 20) reach the agent while its loop is blocked, far
    more than a default receive buffer holds; the link's larger buffer keeps them all."""
    port = free_udp_port()
    tx = _sender()
    n, fixes = 3000, []

    def datagram(k: int) -> bytes:
        if k % 20 == 0:
            return mavlink.MAVLink_gps_raw_int_message(k * 1000, 3, -338000000 + k, 1514000000, 0, 100, 100,
                                                       0, 0, 10).pack(tx)
        return mavlink.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0, 0, 0).pack(tx)

    async def main():
        got = []
        link = Link(f"udpin:127.0.0.1:{port}", lambda m, p, t: got.append(m), target_system=1)
        await link.start()
        rcvbuf = link.conn.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            default = probe.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        out, control = bound_udp(), bound_udp()                        # control: a socket left as the OS makes it
        for k in range(n):                                   # the loop does not run meanwhile
            out.sendto(datagram(k), ("127.0.0.1", port))
            out.sendto(datagram(k), control.getsockname())
        got_control = len(drain(control))
        for _ in range(3000):
            if len(got) >= n:
                break
            await asyncio.sleep(0.01)
        await link.close()
        return got, rcvbuf, default, got_control

    got, rcvbuf, default, got_control = asyncio.run(main())
    if rcvbuf < 4 * 2**20:
        pytest.skip(f"the OS gave the socket only {rcvbuf} bytes of receive buffer (net.core.rmem_max)")
    assert default < rcvbuf and got_control < n              # the burst does not fit a default buffer
    fixes = [m.lat for m in got if m.get_type() == "GPS_RAW_INT"]
    assert fixes == [-338000000 + k for k in range(0, n, 20)]
    assert len(got) == n


# --------------------------------------------------------------------------- answers ahead of telemetry

def test_a_mission_answer_behind_a_telemetry_backlog_is_handled_before_it():
    """2000 ATTITUDE messages, then a MISSION_ACK, then 100 more ATTITUDE wait on the socket
    when the loop first looks, and handling a message costs the agent more than reading it:
    the ACK reaches the agent ahead of telemetry that arrived before it (in arrival order it
    would be the 2001st), and all of that telemetry still arrives, in order."""
    port = free_udp_port()
    tx = _sender()
    got = []

    def slow_agent(m, p, t):
        got.append(m)
        t_end = time.perf_counter() + HANDLING_S
        while time.perf_counter() < t_end:
            pass

    async def main():
        link = Link(f"udpin:127.0.0.1:{port}", slow_agent, target_system=1)
        await link.start()
        out = bound_udp()
        for k in range(2000):
            out.sendto(mavlink.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0).pack(tx), ("127.0.0.1", port))
        out.sendto(mavlink.MAVLink_mission_ack_message(1, 191, mavlink.MAV_MISSION_ACCEPTED, 0).pack(tx),
                   ("127.0.0.1", port))
        for k in range(2000, 2100):
            out.sendto(mavlink.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0).pack(tx), ("127.0.0.1", port))
        for _ in range(3000):
            if len(got) >= 2101:
                break
            await asyncio.sleep(0.01)
        await link.close()

    asyncio.run(main())
    kinds = [m.get_type() for m in got]
    assert kinds.count("MISSION_ACK") == 1 and len(got) == 2101
    assert kinds.index("MISSION_ACK") < 2000 - BATCH_MESSAGES      # at least a batch overtaken
    assert [m.time_boot_ms for m in got if m.get_type() == "ATTITUDE"] == list(range(2100))


def test_telemetry_handled_after_an_answer_that_overtook_it_is_not_taken_for_late():
    from agent.agentcore.telemetry import SequenceFilter

    enc, dec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1), mavlink.MAVLink(None)

    def pkt(seq, msg):
        enc.seq = seq
        buf = bytes(msg.pack(enc))
        return dec.parse_buffer(buf)[0], buf

    f = SequenceFilter(window=32)
    ack = mavlink.MAVLink_mission_ack_message(1, 191, 0, 0)
    order = [(13, ack)] + [(s, mavlink.MAVLink_attitude_message(s, 0, 0, 0, 0, 0, 0)) for s in (10, 11, 12, 14)]
    assert [f.drop(*pkt(s, m)) for s, m in order] == [False] * 5
    assert f.drop(*pkt(12, mavlink.MAVLink_attitude_message(12, 0, 0, 0, 0, 0, 0)))   # really late: dropped
