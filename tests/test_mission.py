"""Mission client <-> mission server over a simulated wire that serialises every message with
a real pymavlink MAVLink 2 encoder/decoder and can drop, duplicate and delay them; plus the
server driven by pymavlink's own MAVWPLoader against the mavlink.io sequence diagrams."""

from __future__ import annotations

import heapq
import itertools
import math
import random
from dataclasses import replace

import numpy as np
import pytest
from pymavlink import mavwp
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.navigation.mission import (
    Cleared, CurrentSet, DownloadComplete, MissionClient, OperationFailed, State, UploadComplete,
)
from agent.navigation.plan_watch import PlanWatch, same_plan
from agent.core.plans import MissionItem, build_mission, home_item
from sim.mission_server import MissionFaults, MissionServer

AP = (1, 1)          # autopilot system/component
COMPANION = (1, 191)
VEHICLE_HOME = home_item(-35.3632621, 149.1652374, 584.0)


class Net:
    """Event-driven simulated link between a client and a server (either may be None = silent)."""

    def __init__(self, client, server, *, drop=0.0, duplicate=0.0, latency_s=0.01, jitter_s=0.0,
                 seed=0, keep=None):
        self.nodes = {"client": client, "server": server}
        ids = {"client": COMPANION if client is None else (client.own_system, client.own_component),
               "server": AP if server is None else (server.own_system, server.own_component)}
        self.enc = {k: mavlink.MAVLink(None, srcSystem=s, srcComponent=c) for k, (s, c) in ids.items()}
        self.dec = {k: mavlink.MAVLink(None) for k in ids}
        self.drop, self.duplicate = drop, duplicate
        self.latency_s, self.jitter_s = latency_s, jitter_s
        self.rng = random.Random(seed)
        self.keep = keep                 # keep(now, src, msg) -> False to drop that message
        self.queue: list = []
        self.counter = itertools.count()
        self.sent: list = []             # (time, src, msg) of everything a node emitted
        self.delivered: list = []        # (time, dst, decoded msg)
        self.dropped = 0
        self.now = 0.0

    def emit(self, src, msgs):
        dst = "server" if src == "client" else "client"
        for m in msgs:
            self.sent.append((self.now, src, m))
            buf = bytes(m.pack(self.enc[src]))
            if (self.keep is not None and not self.keep(self.now, src, m)) or self.rng.random() < self.drop:
                self.dropped += 1
                continue
            for _ in range(2 if self.rng.random() < self.duplicate else 1):
                t = self.now + self.latency_s + self.rng.uniform(0.0, self.jitter_s)
                heapq.heappush(self.queue, (t, next(self.counter), dst, buf))

    def inject(self, dst, msg, src_ids):
        """Deliver `msg` from a third party with ids `src_ids`."""
        enc = mavlink.MAVLink(None, srcSystem=src_ids[0], srcComponent=src_ids[1])
        heapq.heappush(self.queue, (self.now, next(self.counter), dst, bytes(msg.pack(enc))))

    def run(self, until_s=120.0):
        while True:
            times = [self.queue[0][0]] if self.queue else []
            times += [n.next_deadline_s for n in self.nodes.values()
                      if n is not None and n.next_deadline_s is not None]
            if not times or min(times) > until_s:
                break
            self.now = max(self.now, min(times))
            while self.queue and self.queue[0][0] <= self.now:
                _, _, dst, buf = heapq.heappop(self.queue)
                for m in self.dec[dst].parse_buffer(buf) or []:
                    self.delivered.append((self.now, dst, m))
                    if self.nodes[dst] is not None:
                        self.emit(dst, self.nodes[dst].handle(m, self.now))
            for name, node in self.nodes.items():
                if node is not None:
                    self.emit(name, node.poll(self.now))
        client = self.nodes["client"]
        return client.take_events() if client is not None else []

    def log(self, src=None):
        return [(t, s, m.get_type(), getattr(m, "seq", None)) for t, s, m in self.sent
                if src is None or s == src]


def make_pair(**server_kwargs):
    client = MissionClient(AP[0], AP[1], own_system=COMPANION[0], own_component=COMPANION[1])
    server = MissionServer(*AP, home=VEHICLE_HOME, **server_kwargs)
    return client, server


def dive_mission(n=5, home=home_item(-35.0, 149.0, 0.0)):
    pts = [(-35.36 + 0.001 * k, 149.16 - 0.0007 * k, -5.0 - 2.5 * k) for k in range(n)]
    return build_mission(home, pts, hold_s=12.5)


def assert_same_mission(got, want):
    """Equal after the wire: float32 params, degE7 positions."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert (g.seq, g.frame, g.command, g.autocontinue) == (w.seq, w.frame, w.command, w.autocontinue)
        np.testing.assert_array_equal(np.float32([g.param1, g.param2, g.param3, g.param4, g.alt_m]),
                                      np.float32([w.param1, w.param2, w.param3, w.param4, w.alt_m]))
        assert abs(g.lat_deg - w.lat_deg) <= 0.5e-7 + 1e-12
        assert abs(g.lon_deg - w.lon_deg) <= 0.5e-7 + 1e-12


def upload(client, server, items, **net_kwargs):
    net = Net(client, server, **net_kwargs)
    net.emit("client", client.start_upload(items, net.now))
    return net, net.run()


# --------------------------------------------------------------------------- happy paths


def test_upload_follows_the_spec_sequence_and_lands_the_mission():
    client, server = make_pair()
    items = dive_mission(4)
    net, events = upload(client, server, items)
    assert events == [UploadComplete(5)]
    seen = [(s, k, q) for _, s, k, q in net.log()]
    expected = [("client", "MISSION_COUNT", None)]
    for k in range(5):
        expected += [("server", "MISSION_REQUEST", k), ("client", "MISSION_ITEM_INT", k)]
    expected += [("server", "MISSION_ACK", None)]
    assert seen == expected
    assert_same_mission(server.items[1:], items[1:])
    assert server.items[0] == VEHICLE_HOME           # the uploaded home is not the vehicle's
    assert server.version == 1 and server.current_seq == 1
    ack = [m for _, s, m in net.sent if m.get_type() == "MISSION_ACK"][0]
    assert (ack.type, ack.target_system, ack.target_component) == ((mavlink.MAV_MISSION_ACCEPTED,) + COMPANION)


def test_download_returns_vehicle_home_at_zero_and_acks():
    client, server = make_pair()
    items = dive_mission(3)
    upload(client, server, items)
    net = Net(client, server)
    net.emit("client", client.start_download(net.now))
    events = net.run()
    assert len(events) == 1 and isinstance(events[0], DownloadComplete)
    got = list(events[0].items)
    assert_same_mission(got, [VEHICLE_HOME] + items[1:])
    assert got[1].current == 1 and all(it.current == 0 for it in got if it.seq != 1)
    kinds = [(s, k, q) for _, s, k, q in net.log()]
    assert kinds[:2] == [("client", "MISSION_REQUEST_LIST", None), ("server", "MISSION_COUNT", None)]
    assert [q for s, k, q in kinds if k == "MISSION_REQUEST_INT"] == [0, 1, 2, 3]
    last = net.sent[-1][2]
    assert (net.sent[-1][1], last.get_type(), last.type) == ("client", "MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)


def test_clear_keeps_home_and_bumps_version():
    client, server = make_pair()
    upload(client, server, dive_mission(3))
    net = Net(client, server)
    net.emit("client", client.start_clear(net.now))
    assert net.run() == [Cleared()]
    assert server.items == [VEHICLE_HOME] and server.version == 2 and server.current_seq == 0


def test_empty_upload_is_a_clear():
    client, server = make_pair()
    upload(client, server, dive_mission(3))
    net, events = upload(client, server, [])
    assert events == [UploadComplete(0)] and server.items == [VEHICLE_HOME]


@pytest.mark.parametrize("by_command", [True, False])
def test_set_current_by_command_and_legacy_message(by_command):
    client, server = make_pair()
    client.set_current_by_command = by_command
    upload(client, server, dive_mission(4))
    net = Net(client, server)
    net.emit("client", client.start_set_current(3, net.now))
    assert net.run() == [CurrentSet(3)]
    assert server.current_seq == 3 and client.current_seq == 3
    first = net.sent[0][2]
    if by_command:
        assert (first.get_type(), first.command, first.param1) == (
            "COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 3.0)
        assert [m.get_type() for _, s, m in net.sent if s == "server"] == ["COMMAND_ACK", "MISSION_CURRENT"]
    else:
        assert first.get_type() == "MISSION_SET_CURRENT" and first.seq == 3


def test_set_current_out_of_range():
    client, server = make_pair()
    upload(client, server, dive_mission(2))
    net = Net(client, server)
    net.emit("client", client.start_set_current(9, net.now))
    [ev] = net.run()
    assert isinstance(ev, OperationFailed) and ev.op == "set_current"
    assert "MAV_RESULT_FAILED" in ev.reason and "SET_CURRENT" in ev.reason
    assert any(m.get_type() == "STATUSTEXT" for _, _, m in net.delivered)
    # legacy message: the vehicle only broadcasts STATUSTEXT, so the client times out
    client.set_current_by_command = False
    net = Net(client, server)
    net.emit("client", client.start_set_current(9, net.now))
    [ev] = net.run()
    assert "timeout" in ev.reason and net.now == pytest.approx(6 * 1.5)


# --------------------------------------------------------------------------- lossy wire


@pytest.mark.parametrize("seed", [3, 11])
def test_lossy_wire_still_completes(seed):
    client, server = make_pair()
    items = dive_mission(6)
    kw = dict(drop=0.3, duplicate=0.1, jitter_s=0.03, seed=seed)
    net, events = upload(client, server, items, **kw)
    assert events == [UploadComplete(7)], events
    assert net.dropped > 3
    net = Net(client, server, **kw)
    net.emit("client", client.start_download(net.now))
    [ev] = net.run()
    assert isinstance(ev, DownloadComplete), ev
    assert_same_mission(list(ev.items), [VEHICLE_HOME] + items[1:])
    assert net.dropped > 3


def test_lossy_wire_completes_for_every_seed_with_more_retries():
    """With the spec's 5 retries an exchange that fails 6 times in a row (p = 0.51**6 at 30 %
    loss each way) abandons the transfer, so about 1 seed in 9 fails above; 12 retries make
    that negligible, and then every seed must complete with the right mission."""
    items = dive_mission(6)
    for seed in range(20):
        client = MissionClient(*AP, own_system=1, own_component=191, max_retries=12)
        server = MissionServer(*AP, home=VEHICLE_HOME, max_retries=12)
        kw = dict(drop=0.3, duplicate=0.1, jitter_s=0.03, seed=seed)
        _, events = upload(client, server, items, **kw)
        assert events == [UploadComplete(7)], (seed, events)
        net = Net(client, server, **kw)
        net.emit("client", client.start_download(0.0))
        [ev] = net.run()
        assert isinstance(ev, DownloadComplete), (seed, ev)
        assert_same_mission(list(ev.items), [VEHICLE_HOME] + items[1:])


def test_lost_final_ack_is_recovered_by_resending_the_last_item():
    client, server = make_pair()
    dropped = []

    def keep(now, src, m):
        if src == "server" and m.get_type() == "MISSION_ACK" and not dropped:
            dropped.append(now)
            return False
        return True

    net, events = upload(client, server, dive_mission(2), keep=keep)
    assert events == [UploadComplete(3)] and dropped
    resent = [(t, q) for t, s, k, q in net.log("client") if k == "MISSION_ITEM_INT" and q == 2]
    assert len(resent) == 2 and resent[1][0] - resent[0][0] == pytest.approx(1.5)


# --------------------------------------------------------------------------- silent peers, timing


@pytest.mark.parametrize("op, kind, wait", [
    ("upload", "MISSION_COUNT", 1.5),
    ("download", "MISSION_REQUEST_LIST", 1.5),
    ("clear", "MISSION_CLEAR_ALL", 1.5),
])
def test_silent_vehicle_fails_after_exactly_five_retries(op, kind, wait):
    client = MissionClient(*AP)
    net = Net(client, None)
    start = {"upload": lambda: client.start_upload(dive_mission(2), 0.0),
             "download": lambda: client.start_download(0.0),
             "clear": lambda: client.start_clear(0.0)}[op]
    net.emit("client", start())
    [ev] = net.run()
    sends = [t for t, s, k, q in net.log("client")]
    assert [k for _, _, k, _ in net.log("client")] == [kind] * 6          # 1 try + 5 retries
    np.testing.assert_allclose(sends, wait * np.arange(6))
    assert ev.op == op and "timeout" in ev.reason and "5 retries" in ev.reason
    assert net.now == pytest.approx(6 * wait) and client.state is State.IDLE


def test_vehicle_silent_after_count_item_requests_use_the_250ms_item_timeout():
    client, server = make_pair()
    upload(client, server, dive_mission(2))
    net = Net(client, server, keep=lambda now, src, m: m.get_type() != "MISSION_ITEM_INT")
    net.emit("client", client.start_download(net.now))
    [ev] = net.run()
    reqs = [t for t, s, k, q in net.log("client") if k == "MISSION_REQUEST_INT"]
    assert len(reqs) == 6
    np.testing.assert_allclose(np.diff(reqs), 0.25)
    assert ev.op == "download" and "MISSION_ITEM_INT seq 0" in ev.reason
    assert net.now == pytest.approx(reqs[0] + 1.5)


def test_server_rerequests_every_250ms_then_cancels_and_keeps_old_mission():
    client, server = make_pair()
    old = dive_mission(2)
    upload(client, server, old)
    # the client goes silent after item 1
    net = Net(client, server, keep=lambda now, src, m: not (src == "client" and m.get_type() == "MISSION_ITEM_INT" and m.seq >= 2))
    net.emit("client", client.start_upload(dive_mission(4, home=home_item(1, 2, 3)), net.now))
    [ev] = net.run()
    reqs = [t for t, s, k, q in net.log("server") if k == "MISSION_REQUEST" and q == 2]
    assert len(reqs) == 6
    np.testing.assert_allclose(np.diff(reqs), 0.25)
    cancel = [(t, m) for t, s, m in net.sent if s == "server" and m.get_type() == "MISSION_ACK"]
    assert cancel[0][1].type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert cancel[0][0] == pytest.approx(reqs[0] + 1.5)
    assert ev.op == "upload" and "MAV_MISSION_OPERATION_CANCELLED" in ev.reason
    assert_same_mission(server.items[1:], old[1:]) and server.version == 1


# --------------------------------------------------------------------------- errors


def test_nack_fails_with_its_name():
    client, server = make_pair(max_items=3)
    net, events = upload(client, server, dive_mission(5))
    [ev] = events
    assert ev.op == "upload" and "MAV_MISSION_NO_SPACE" in ev.reason and "UPLOAD" in ev.reason
    assert server.version == 0


def test_bad_item_is_rejected_and_the_mission_left_alone():
    client, server = make_pair()
    items = dive_mission(3)
    items[2] = MissionItem(2, mavlink.MAV_FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0, 1.0, 2.0, -3.0)
    net, [ev] = upload(client, server, items)
    assert "MAV_MISSION_UNSUPPORTED_FRAME" in ev.reason
    assert server.items == [VEHICLE_HOME] and server.version == 0 and not server.receiving


def test_busy_client_refuses_a_second_operation_without_disturbing_the_first():
    client, server = make_pair()
    net = Net(client, server)
    net.emit("client", client.start_upload(dive_mission(2), 0.0))
    assert client.start_download(0.0) == []
    [busy] = client.take_events()
    assert busy.op == "download" and busy.reason.startswith("busy: upload")
    assert net.run() == [UploadComplete(3)]


def _from(msg, src=AP):
    enc = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(enc)))[0]


def test_client_download_rerequests_on_wrong_sequence():
    client = MissionClient(*AP)
    client.start_download(0.0)
    [req0] = client.handle(_from(mavlink.MAVLink_mission_count_message(1, 191, 3)), 0.1)
    assert (req0.get_type(), req0.seq) == ("MISSION_REQUEST_INT", 0)
    item = lambda s: mavlink.MAVLink_mission_item_int_message(1, 191, s, 0, 16, 0, 1, 0, 0, 0, 0, 10 * s, 0, 0)
    [again] = client.handle(_from(item(1)), 0.2)              # out of sequence: dropped
    assert (again.get_type(), again.seq) == ("MISSION_REQUEST_INT", 0)
    assert [m.seq for m in client.handle(_from(item(0)), 0.3)] == [1]
    assert [m.seq for m in client.handle(_from(item(0)), 0.35)] == [1]   # duplicate of 0
    client.handle(_from(item(1)), 0.4)
    [ack] = client.handle(_from(item(2)), 0.5)
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink.MAV_MISSION_ACCEPTED
    [ev] = client.take_events()
    assert [it.seq for it in ev.items] == [0, 1, 2] and ev.items[2].lat_deg == pytest.approx(2e-6)


def test_client_upload_answers_any_order_repeats_and_ignores_ardupilot_sequence_nack():
    client = MissionClient(*AP)
    items = dive_mission(3)
    client.start_upload(items, 0.0)
    for seq, kind in [(2, "MISSION_REQUEST_INT"), (0, "MISSION_REQUEST"), (0, "MISSION_REQUEST_INT")]:
        cls = getattr(mavlink, f"MAVLink_{kind.lower()}_message")
        [out] = client.handle(_from(cls(1, 191, seq, 0)), 0.1)
        assert (out.get_type(), out.seq, out.x) == ("MISSION_ITEM_INT", seq, round(items[seq].lat_deg * 1e7))
    nack = mavlink.MAVLink_mission_ack_message(1, 191, mavlink.MAV_MISSION_INVALID_SEQUENCE, 0)
    assert client.handle(_from(nack), 0.2) == [] and client.state is State.UPLOAD
    # a request beyond the mission is stale (unanswerable): ignored, and named if we time out
    assert client.handle(_from(mavlink.MAVLink_mission_request_int_message(1, 191, 7, 0)), 0.3) == []
    assert client.state is State.UPLOAD
    t = 0.3
    while client.busy:
        t = client.next_deadline_s
        client.poll(t)
    [ev] = client.take_events()
    assert ev.op == "upload" and "timeout" in ev.reason and "seq 7 out of range (count 4)" in ev.reason
    assert t == pytest.approx(0.1 + 6 * 1.5)


def test_server_rerequests_expected_item_on_wrong_sequence():
    server = MissionServer(*AP, home=VEHICLE_HOME)
    gcs = (255, 190)
    [req] = server.handle(_from(mavlink.MAVLink_mission_count_message(1, 1, 2), gcs), 0.0)
    assert (req.get_type(), req.seq, req.target_system, req.target_component) == ("MISSION_REQUEST", 0, *gcs)
    item = lambda s: mavlink.MAVLink_mission_item_int_message(1, 1, s, 6, 16, 0, 1, 0, 0, 0, 0, 1, 2, -1)
    [again] = server.handle(_from(item(1), gcs), 0.1)
    assert (again.get_type(), again.seq) == ("MISSION_REQUEST", 0)
    assert [m.seq for m in server.handle(_from(item(0), gcs), 0.2)] == [1]
    [ack] = server.handle(_from(item(1), gcs), 0.3)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and server.version == 1
    # another system uploading meanwhile is denied while one runs
    server.handle(_from(mavlink.MAVLink_mission_count_message(1, 1, 2), gcs), 1.0)
    [deny] = server.handle(_from(mavlink.MAVLink_mission_count_message(1, 1, 2), (254, 1)), 1.1)
    assert deny.type == mavlink.MAV_MISSION_DENIED and deny.target_system == 254


def test_legacy_request_path_vs_request_int():
    for use_int, kind in [(False, "MISSION_REQUEST"), (True, "MISSION_REQUEST_INT")]:
        client, server = make_pair(use_request_int=use_int)
        net, events = upload(client, server, dive_mission(2))
        assert events == [UploadComplete(3)]
        assert {k for _, s, k, _ in net.log("server")} == {kind, "MISSION_ACK"}
        assert {k for _, s, k, _ in net.log("client")} == {"MISSION_COUNT", "MISSION_ITEM_INT"}
    # the server answers a legacy MISSION_REQUEST on download with MISSION_ITEM_INT
    [out] = server.handle(_from(mavlink.MAVLink_mission_request_message(1, 1, 1, 0), COMPANION), 9.0)
    assert out.get_type() == "MISSION_ITEM_INT" and out.seq == 1


def test_mission_type_is_echoed_and_enforced():
    fence = mavlink.MAV_MISSION_TYPE_FENCE
    client = MissionClient(*AP, own_system=1, own_component=191, mission_type=fence)
    server = MissionServer(*AP, home=VEHICLE_HOME)
    net, [ev] = upload(client, server, dive_mission(2))
    assert "MAV_MISSION_UNSUPPORTED" in ev.reason
    assert all(m.mission_type == fence for _, _, m in net.delivered)
    assert all(m.mission_type == fence for _, _, m in net.sent if hasattr(m, "mission_type"))
    net = Net(client, server)
    net.emit("client", client.start_download(net.now))
    assert net.run() == [DownloadComplete(())]
    assert [(m.get_type(), m.mission_type) for _, _, m in net.delivered] == [
        ("MISSION_REQUEST_LIST", fence), ("MISSION_COUNT", fence), ("MISSION_ACK", fence)]
    # a plain-mission client never takes a fence ACK for its own
    plain = MissionClient(*AP)
    plain.start_clear(0.0)
    plain.handle(_from(mavlink.MAVLink_mission_ack_message(1, 191, 0, fence)), 0.1)
    assert plain.take_events() == [] and plain.state is State.CLEAR
    # ...and all of a normal upload carries mission_type 0
    client, server = make_pair()
    net, _ = upload(client, server, dive_mission(2))
    assert {m.mission_type for _, _, m in net.delivered} == {0}


def test_messages_from_other_systems_or_for_other_components_are_ignored():
    client, server = make_pair()
    items = dive_mission(2)
    upload(client, server, items)
    net = Net(client, server, latency_s=0.05)
    net.emit("client", client.start_download(net.now))
    net.inject("client", mavlink.MAVLink_mission_count_message(1, 191, 9), (7, 1))      # stranger
    net.inject("client", mavlink.MAVLink_mission_count_message(1, 191, 9), (AP[0], 154))  # its camera
    net.inject("client", mavlink.MAVLink_mission_count_message(1, 42, 9), AP)           # not for us
    net.inject("client", mavlink.MAVLink_mission_ack_message(2, 191, 3, 0), AP)         # other system
    [ev] = net.run()
    assert isinstance(ev, DownloadComplete) and len(ev.items) == 3
    # broadcast addressing (0) is accepted
    c = MissionClient(*AP)
    c.start_clear(0.0)
    c.handle(_from(mavlink.MAVLink_mission_ack_message(0, 0, 0, 0)), 0.1)
    assert c.take_events() == [Cleared()]
    # the server ignores messages for another autopilot
    assert server.handle(_from(mavlink.MAVLink_mission_clear_all_message(2, 1, 0), COMPANION), 0) == []
    assert server.handle(_from(mavlink.MAVLink_mission_clear_all_message(1, 5, 0), COMPANION), 0) == []


def test_server_replaces_mission_only_when_upload_completes():
    client, server = make_pair()
    old = dive_mission(2)
    upload(client, server, old)
    new = dive_mission(5)
    new = [new[0]] + [MissionItem(k, it.frame, it.command, 0, 1, it.param1, 0, 0, 0,
                                  it.lat_deg + 0.01, it.lon_deg, it.alt_m) for k, it in enumerate(new[1:], 1)]
    checked = []

    def keep(now, src, m):
        if src == "client" and m.get_type() == "MISSION_ITEM_INT" and m.seq == 4 and not checked:
            # mid-upload: the old mission still stands
            assert_same_mission(server.items[1:], old[1:])
            assert server.version == 1 and server.receiving
            checked.append(now)
        return True

    net, events = upload(client, server, new, keep=keep)
    assert checked and events == [UploadComplete(6)]
    assert_same_mission(server.items[1:], new[1:]) and server.version == 2


def test_same_client_may_restart_an_upload_midway():
    client, server = make_pair()
    first, second = dive_mission(4), dive_mission(2, home=home_item(5, 5, 5))
    net = Net(client, server)
    net.emit("client", client.start_upload(first, 0.0))
    while not any(k == "MISSION_ITEM_INT" and q == 2 for _, _, k, q in net.log("client")):
        net.now = net.queue[0][0]
        _, _, dst, buf = heapq.heappop(net.queue)
        for m in net.dec[dst].parse_buffer(buf):
            net.emit(dst, net.nodes[dst].handle(m, net.now))
    net.emit("client", client.cancel(net.now))
    assert client.take_events() == [OperationFailed("upload", "cancelled")]
    net.emit("client", client.start_upload(second, net.now))
    assert net.run() == [UploadComplete(3)]
    assert_same_mission(server.items[1:], second[1:]) and server.version == 1


# --------------------------------------------------------------------------- independent peer


PYMAVLINK_WPL = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t-35.363262\t149.165237\t584.09\t1
1\t0\t3\t16\t5\t0\t0\t0\t-35.361354\t149.163117\t-10\t1
2\t0\t3\t16\t0\t0\t0\t0\t-35.36482\t149.1645\t-20\t1
3\t0\t3\t178\t1\t0.8\t-1\t0\t0\t0\t0\t1
4\t0\t3\t16\t0\t0\t0\t0\t-35.363\t149.167\t-5\t1
"""


@pytest.mark.parametrize("use_request_int", [True, False])
def test_server_against_pymavlink_mavwp_follows_the_docs_sequence_diagrams(tmp_path, use_request_int):
    path = tmp_path / "dive.txt"
    path.write_text(PYMAVLINK_WPL)
    loader = mavwp.MAVWPLoader(target_system=1, target_component=1)
    n = loader.load(str(path))
    assert n == 5
    gcs = (255, 190)
    server = MissionServer(*AP, home=VEHICLE_HOME, use_request_int=use_request_int)
    request = "MISSION_REQUEST_INT" if use_request_int else "MISSION_REQUEST"

    def exchange(msg, t):
        return [_from(m, AP) for m in server.handle(_from(msg, gcs), t)]   # both ways on the wire

    # Upload diagram: COUNT -> REQUEST(0) -> ITEM(0) ... REQUEST(count-1) -> ITEM(count-1) -> ACK
    out = exchange(mavlink.MAVLink_mission_count_message(1, 1, n, 0), 0.0)
    for k in range(n):
        assert [(m.get_type(), m.seq, m.target_system, m.target_component, m.mission_type)
                for m in out] == [(request, k, *gcs, 0)]
        out = exchange(loader.wp(k), 0.01 * (k + 1))        # pymavlink's legacy MISSION_ITEM
    assert [(m.get_type(), m.type, m.target_system, m.mission_type) for m in out] == [
        ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED, gcs[0], 0)]
    for k in range(1, n):
        w, it = loader.wp(k), server.items[k]
        assert (it.command, it.frame, it.seq) == (w.command, w.frame, k)
        np.testing.assert_allclose([it.param1, it.param2, it.param3, it.alt_m],
                                   [w.param1, w.param2, w.param3, w.z], atol=1e-6)
        np.testing.assert_allclose([it.lat_deg, it.lon_deg], [w.x, w.y], atol=1e-5)  # float32 degrees

    # Download diagram: REQUEST_LIST -> COUNT; REQUEST_INT(k) -> ITEM_INT(k); ACK -> nothing
    out = exchange(mavlink.MAVLink_mission_request_list_message(1, 1, 0), 1.0)
    assert [(m.get_type(), m.count, m.target_system) for m in out] == [("MISSION_COUNT", n, gcs[0])]
    for k in range(n):
        [m] = exchange(mavlink.MAVLink_mission_request_int_message(1, 1, k, 0), 1.1)
        assert (m.get_type(), m.seq, m.target_system) == ("MISSION_ITEM_INT", k, gcs[0])
        want = VEHICLE_HOME if k == 0 else server.items[k]
        assert (m.x, m.y, m.command) == (round(want.lat_deg * 1e7), round(want.lon_deg * 1e7), want.command)
    assert exchange(mavlink.MAVLink_mission_ack_message(1, 1, 0, 0), 1.2) == []

    # Clear diagram: CLEAR_ALL -> ACK; set current: SET_CURRENT -> MISSION_CURRENT
    out = exchange(mavlink.MAVLink_mission_set_current_message(1, 1, 2), 1.3)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_CURRENT", 2)]
    out = exchange(mavlink.MAVLink_mission_clear_all_message(1, 1, 0), 1.4)
    assert [(m.get_type(), m.type) for m in out] == [("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)]
    assert server.items == [VEHICLE_HOME]


def test_server_item_reached_advances_and_set_current_zero_restarts():
    server = MissionServer(*AP, home=VEHICLE_HOME)
    client = MissionClient(*AP)
    upload(client, server, dive_mission(3))
    out = server.item_reached(1)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_ITEM_REACHED", 1), ("MISSION_CURRENT", 2)]
    assert server.mission_current_msg().total == 3
    assert [(m.get_type(), m.seq) for m in server.set_current(0)] == [("MISSION_CURRENT", 1)]
    assert [m.get_type() for m in server.set_current(4)] == ["STATUSTEXT"] and server.current_seq == 1


# --------------------------------------------------------------------------- server faults, retry hints


def test_nacks_are_transient_or_permanent():
    client, server = make_pair(max_items=3)
    [ev] = upload(client, server, dive_mission(5))[1]
    assert ev.result == mavlink.MAV_MISSION_NO_SPACE and not ev.transient      # the plan will never fit
    client, server = make_pair(faults=MissionFaults(nack=1.0), rng=np.random.default_rng(0))
    [ev] = upload(client, server, dive_mission(3))[1]
    assert ev.result == mavlink.MAV_MISSION_ERROR and ev.transient and "MAV_MISSION_ERROR" in ev.reason
    assert server.version == 0                                                  # nothing replaced
    client, server = make_pair()
    [ev] = Net(client, None).run() or [None]    # silent vehicle: a timeout is transient
    client.start_download(0.0)
    [ev] = Net(client, None).run()
    assert ev.result is None and ev.transient and "timeout" in ev.reason


def test_server_fault_nack_lands_at_a_random_item_and_keeps_the_old_mission():
    rng = np.random.default_rng(4)
    at = []
    for _ in range(40):
        client, server = make_pair(faults=MissionFaults(nack=1.0), rng=rng)
        net, [ev] = upload(client, server, dive_mission(4))
        items_sent = [q for _, _, k, q in net.log("client") if k == "MISSION_ITEM_INT"]
        at.append(items_sent[-1])
        assert ev.result == mavlink.MAV_MISSION_ERROR and server.version == 0
    assert set(at) == {0, 1, 2, 3, 4}           # anywhere in the transfer


@pytest.mark.parametrize("seed", range(5))
def test_wrong_sequence_numbers_from_the_vehicle_are_recovered(seed):
    """The server asks for the wrong item (upload) or answers with the wrong one (download) 40 %
    of the time; both transfers still complete exactly."""
    client, server = make_pair(faults=MissionFaults(wrong_seq=0.4), rng=np.random.default_rng(seed))
    items = dive_mission(6)
    net, events = upload(client, server, items)
    assert events == [UploadComplete(len(items))]
    wrong = [q for _, _, k, q in net.log("server") if k == "MISSION_REQUEST"]
    assert wrong != sorted(wrong)                # the fault really happened
    net = Net(client, server)
    net.emit("client", client.start_download(net.now))
    [ev] = net.run()
    assert isinstance(ev, DownloadComplete)
    assert_same_mission(list(ev.items)[1:], items[1:])


def test_server_that_never_answers():
    client, server = make_pair(faults=MissionFaults(ignore=1.0), rng=np.random.default_rng(0))
    net, [ev] = upload(client, server, dive_mission(2))
    assert ev.op == "upload" and "timeout" in ev.reason and ev.transient
    assert not [m for _, s, m in net.sent if s == "server"]


def test_mission_fault_probabilities_are_checked():
    with pytest.raises(ValueError, match="nack"):
        MissionFaults(nack=1.5)
    with pytest.raises(ValueError, match="rng"):
        MissionServer(*AP, faults=MissionFaults(ignore=0.5))


# --------------------------------------------------------------------------- whose plan is it?


def _ap_msg(msg):
    return _from(msg, AP)


def test_same_plan_ignores_home_and_current_and_wire_rounding():
    items = dive_mission(3)
    got = [home_item(1.0, 2.0, 3.0)] + [replace(it, current=1, lat_deg=round(it.lat_deg * 1e7) / 1e7,
                                                param1=float(np.float32(it.param1)))
                                        for it in items[1:]]
    assert same_plan(items, got)
    moved = list(items)
    moved[2] = replace(moved[2], lat_deg=moved[2].lat_deg + 2e-5)          # ~2 m
    assert not same_plan(items, moved)
    assert not same_plan(items, items[:-1]) and not same_plan(None, items)
    assert math.isnan(items[1].param4)                  # the yaw of a dive waypoint: NaN = unchanged
    assert same_plan(items, [replace(it) for it in items])
    assert not same_plan(items, [items[0]] + [replace(it, param4=90.0) for it in items[1:]])


def test_plan_watch_tells_own_uploads_from_the_operators():
    w = PlanWatch(1, 1, 191)
    intent, ours, theirs = dive_mission(3), dive_mission(3, home=home_item(9, 9, 9)), dive_mission(3)
    ours = [ours[0]] + [replace(it, lat_deg=it.lat_deg + 0.001) for it in ours[1:]]
    theirs = [theirs[0]] + [replace(it, lon_deg=it.lon_deg + 0.002) for it in theirs[1:]]
    assert w.classify(intent) == "first" and w.known == intent
    w.own_upload_started(ours)
    # the final ACK was lost: the agent thinks its upload failed, yet the vehicle holds it
    w.own_upload_finished(False)
    assert w.classify(ours) == "own"
    assert w.classify(theirs) == "operator" and w.check is None
    assert w.classify(theirs) == "own"                 # known now: not adopted twice


def test_plan_watch_signs_of_someone_elses_transfer():
    w = PlanWatch(1, 1, 191)
    w.classify(dive_mission(3))                        # 3 waypoints + home: total 3
    mc = lambda total: _ap_msg(mavlink.MAVLink_mission_current_message(1, total, 0, 0))  # noqa: E731
    assert w.handle(mc(3)) is None
    w.own_upload_started(dive_mission(5))              # our own bigger plan in flight
    assert w.handle(mc(5)) is None                     # ... is not a sign
    w.own_upload_finished(True)
    assert w.handle(mc(5)) is None and w.check is None
    sign = w.handle(mc(7))
    assert sign.kind == "total" and "7 items" in sign.text and w.check == sign.text
    assert w.handle(mc(7)) is None                     # reported once
    # traffic the autopilot addresses to a ground station (when a router shares it)
    assert w.handle(_ap_msg(mavlink.MAVLink_mission_request_message(255, 190, 2, 0))).kind == "foreign_upload"
    assert w.handle(_ap_msg(mavlink.MAVLink_mission_ack_message(255, 190, 0, 0))).kind == "foreign_ack"
    assert w.handle(_ap_msg(mavlink.MAVLink_mission_ack_message(255, 190, 1, 0))) is None   # it failed
    assert w.handle(_ap_msg(mavlink.MAVLink_mission_ack_message(1, 191, 0, 0))) is None     # ours
    assert w.handle(_ap_msg(mavlink.MAVLink_mission_ack_message(255, 190, 0, 1))) is None   # a fence
    assert w.handle(_from(mavlink.MAVLink_mission_ack_message(255, 190, 0, 0), (7, 1))) is None  # not our autopilot
