"""AgentCore's latch and its one-off requests, through the public core API."""

from __future__ import annotations

from agent.agentcore import AddMetadata, AgentCore, Log, Record, RecordRaw, Send, Submit
from agent.core.config import AgentConfig
from agent.core.identity import AutopilotIdentity
from agent.core.mavlink import mavlink
from agent.recording import channels
from tests.support.detector_stream import Sim


def _packet(msg, system: int, component: int = 1) -> tuple:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    buf = msg.pack(mav)
    return mav.decode(bytearray(buf)), buf


def _heartbeat(system: int, component: int = 1, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA):
    return _packet(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, autopilot, 0, 0, 4, 3),
                   system, component)


def _requests(actions) -> list[tuple]:
    return [(a.msg.target_system, a.msg.target_component, int(a.msg.param1)) for a in actions
            if isinstance(a, Send) and a.msg.get_type() == "COMMAND_LONG"
            and a.msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE]


def test_passive_core_asks_the_latched_autopilot_for_origin_and_identity_until_answered():
    core = AgentCore(AgentConfig(passive=True))
    assert _requests(core.poll(0)) == []                      # nobody heard: nobody to ask
    core.handle(*_heartbeat(3, 1), 0)
    assert core.target_system == 3 and core.mission is None   # passive: no mission client
    asked = _requests(core.poll(1_000_000_000))
    assert sorted(asked) == [(3, 1, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN),
                             (3, 1, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]
    origin = mavlink.MAVLink_gps_global_origin_message(-338000000, 1514000000, 0, 0)
    version = mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1234, 0x5678,
                                                        0xABCD, [0] * 18)
    core.handle(*_packet(origin, 3), 2_000_000_000)
    core.handle(*_packet(version, 3), 2_000_000_000)
    assert _requests(core.poll(10_000_000_000)) == []


def test_one_latch_shared_whoever_hears_first():
    """The link latches the run's identity before the core sees the HEARTBEAT: the core still
    follows that autopilot and still records who it is."""
    shared = AutopilotIdentity(wanted_system=None)
    hb = _heartbeat(5)
    assert shared.observe(hb[0])                              # the link got there first
    core = AgentCore(AgentConfig(passive=True), identity=shared)
    out = core.handle(*hb, 0)
    assert core.target_system == 5
    meta = [a for a in out if isinstance(a, AddMetadata)]
    assert len(meta) == 1 and meta[0].data["system_id"] == 5
    assert not [a for a in core.handle(*hb, 1) if isinstance(a, AddMetadata)]   # once, until news


def test_wanted_system_is_the_only_one_latched():
    core = AgentCore(AgentConfig(passive=True, target_system=2))
    core.handle(*_heartbeat(7), 0)
    assert core.identity.system_id is None and core.target_system == 2
    assert _requests(core.poll(1_000_000_000)) == []          # no HEARTBEAT from 2 yet: no component to ask
    core.handle(*_heartbeat(2, 1), 0)
    assert core.identity.system_id == 2
    assert {t[:2] for t in _requests(core.poll(2_000_000_000))} == {(2, 1)}
    # a GCS heartbeat never latches (it is not an autopilot)
    other = AgentCore(AgentConfig(passive=True))
    other.handle(*_heartbeat(9, 190, autopilot=mavlink.MAV_AUTOPILOT_INVALID), 0)
    assert other.target_system is None


def _dive_packets() -> list[tuple]:
    """One dive of the constructed vehicle, as decoded messages and their packets from system 1."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for m in Sim(dives=((100.0, 400.0),), end_s=460.0, gpi_latlon=True).messages():
        buf = bytes(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        out.append((mav.decode(bytearray(buf)), buf))
    return out


def test_a_core_keeping_no_recording_builds_no_records_and_decides_the_same():
    """A driver without a recorder (a replay with no output file): the core leaves out the record
    actions it would drop, and every other action, in order, is the recording core's."""
    packets = _dive_packets()
    kept, bare = AgentCore(AgentConfig(passive=True)), AgentCore(AgentConfig(passive=True), recording=False)
    kept_out, bare_out = [], []
    for i, (msg, buf) in enumerate(packets):
        kept_out += kept.handle(msg, buf, i * 10_000_000)
        bare_out += bare.handle(msg, buf, i * 10_000_000)
    records = (Record, RecordRaw)
    assert not [a for a in bare_out if isinstance(a, records)]
    assert sum(isinstance(a, RecordRaw) for a in kept_out) == len(packets)
    assert {a.topic for a in kept_out if isinstance(a, Record)} == {channels.TOPIC_GPS, channels.TOPIC_DR}
    rest = [a for a in kept_out if not isinstance(a, records)]
    assert [type(a) for a in rest] == [type(a) for a in bare_out]
    assert [a.text for a in rest if isinstance(a, Log)] == [a.text for a in bare_out if isinstance(a, Log)]
    jobs = [[type(a.job).__name__ for a in out if isinstance(a, Submit)] for out in (rest, bare_out)]
    assert jobs[0] == jobs[1] == ["UpdateJob", "LearnJob"]       # the one surfacing, found by both
    assert kept.surfacings == bare.surfacings == 1
