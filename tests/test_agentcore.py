"""AgentCore's latch, its one-off requests, the facts it owns (identity, clock, acceptance radius),
through the public core API."""

from __future__ import annotations

import pytest

from agent.agentcore import AddMetadata, AgentCore, Log, Record, RecordRaw, Send, Submit
from agent.agentcore.inputs import AutopilotSeen, Telemetry, Tick
from agent.core.config import AgentConfig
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


def _param_requests(actions) -> list[str]:
    return [a.msg.param_id if isinstance(a.msg.param_id, str) else a.msg.param_id.decode()
            for a in actions if isinstance(a, Send) and a.msg.get_type() == "PARAM_REQUEST_READ"]


def test_passive_core_asks_the_latched_autopilot_until_answered():
    """Once latched: the EKF origin, the board (AUTOPILOT_VERSION), the simulator probe (SIMSTATE)
    and ArduPilot's waypoint radius, each until answered; then nothing more."""
    core = AgentCore(AgentConfig(passive=True))
    assert _requests(core.handle(Tick(), 0)) == []                      # nobody heard: nobody to ask
    core.handle(Telemetry(*_heartbeat(3, 1)), 0)
    assert core.target_system == 3 and core.scheduler is None   # passive: no mission client
    first = core.handle(Tick(), 1_000_000_000)
    assert sorted(_requests(first)) == [(3, 1, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN),
                                        (3, 1, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                                        (3, 1, mavlink.MAVLINK_MSG_ID_SIMSTATE)]
    assert _param_requests(first) == ["WPNAV_RADIUS"]
    assert core.accept_radius().source == "configured" and core.accept_radius().radius_m == 100.0
    origin = mavlink.MAVLink_gps_global_origin_message(-338000000, 1514000000, 0, 0)
    version = mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1234, 0x5678,
                                                        0xABCD, [0] * 18)
    simstate = mavlink.MAVLink_simstate_message(*[0.0] * 9, 0, 0)
    radius = mavlink.MAVLink_param_value_message(b"WPNAV_RADIUS", 200.0, mavlink.MAV_PARAM_TYPE_REAL32, 10, 1)
    for m in (origin, version, simstate):
        core.handle(Telemetry(*_packet(m, 3)), 2_000_000_000)
    logs = [a.text for a in core.handle(Telemetry(*_packet(radius, 3)), 2_000_000_000) if isinstance(a, Log)]
    assert core.accept_radius().radius_m == pytest.approx(2.0) and core.accept_radius().source == "WPNAV_RADIUS"
    assert any("WPNAV_RADIUS" in t and "2 m" in t for t in logs), logs
    later = core.handle(Tick(), 10_000_000_000)
    assert _requests(later) == [] and _param_requests(later) == []


@pytest.mark.parametrize("order", ["simstate first", "version first"])
def test_simulated_is_decided_by_one_rule_whatever_the_order(order):
    """ArduSub SITL sends SIMSTATE and AUTOPILOT_VERSION in either order: the identity is settled
    only once both had their chance, and then says simulated either way; a real autopilot (no
    SIMSTATE) is settled when the probe's wait is over, and is not."""
    version = _packet(mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                                0, list(b"4b6e0f0c2d1a5f0e33")), 1)
    simstate = _packet(mavlink.MAVLink_simstate_message(*[0.0] * 9, 0, 0), 1)
    answers = [simstate, version] if order == "simstate first" else [version, simstate]
    sitl, real = AgentCore(AgentConfig(passive=True)), AgentCore(AgentConfig(passive=True))
    for core in (sitl, real):
        core.handle(Telemetry(*_heartbeat(1)), 0)
        core.handle(Tick(), 0)                                           # the requests go out at t = 0
        assert not core.identity_settled(100_000_000)
    sitl.handle(Telemetry(*answers[0]), 100_000_000)
    assert not sitl.identity_settled(100_000_000)              # one of the two answers is not enough
    sitl.handle(Telemetry(*answers[1]), 200_000_000)
    real.handle(Telemetry(*version), 200_000_000)
    assert sitl.identity_settled(200_000_000) and sitl.identity.simulated
    assert not real.identity_settled(200_000_000)              # its probe may still be answered
    assert real.identity_settled(10_000_000_000) and not real.identity.simulated


def test_a_driver_holding_packets_hands_them_to_the_core_which_latches_once():
    """While the resumer holds packets the core reads the autopilot's identity from them; handled
    later, the same HEARTBEAT latches nothing again and the identity is recorded once."""
    core = AgentCore(AgentConfig(passive=True), steering=False)
    hb = _heartbeat(5)
    said = core.handle(AutopilotSeen(hb[0]), 0)
    assert core.target_system == 5 and [a.text for a in said] == \
        ["autopilot is system 5 (MAV_TYPE_SUBMARINE); companion speaks as 5/191"]
    out = core.handle(Telemetry(*hb), 0)
    assert not [a for a in out if isinstance(a, Log) and "autopilot is system" in a.text]
    meta = [a for a in out if isinstance(a, AddMetadata)]
    assert len(meta) == 1 and meta[0].data["system_id"] == 5
    assert not [a for a in core.handle(Telemetry(*hb), 1) if isinstance(a, AddMetadata)]   # once, until news


def test_the_core_owns_the_vehicle_clock_and_a_reboot_resets_it():
    """SYSTEM_TIME gives the core's Unix offset; a reboot (the boot clock steps back) forgets it, so
    the new boot's first SYSTEM_TIME is a new offset, not a jump of the Unix time."""
    core = AgentCore(AgentConfig(passive=True))
    core.handle(Telemetry(*_heartbeat(1)), 0)
    unix0 = 1_700_000_000_000_000
    core.handle(Telemetry(*_packet(mavlink.MAVLink_system_time_message(unix0 + 500_000_000, 500_000), 1)), 0)
    assert core.unix_offset_s == pytest.approx(unix0 / 1e6)
    out = core.handle(Telemetry(*_packet(mavlink.MAVLink_system_time_message(unix0 + 520_000_000, 20_000), 1)), 1)
    texts = [a.text for a in out if isinstance(a, Log)]
    assert any("rebooted" in t for t in texts) and not any("jumped" in t for t in texts), texts
    assert core.unix_offset_s == pytest.approx(unix0 / 1e6 + 500.0)


def test_wanted_system_is_the_only_one_latched():
    core = AgentCore(AgentConfig(passive=True, target_system=2))
    core.handle(Telemetry(*_heartbeat(7)), 0)
    assert core.identity.system_id is None and core.target_system == 2
    assert _requests(core.handle(Tick(), 1_000_000_000)) == []          # no HEARTBEAT from 2 yet: no component to ask
    core.handle(Telemetry(*_heartbeat(2, 1)), 0)
    assert core.identity.system_id == 2
    assert {t[:2] for t in _requests(core.handle(Tick(), 2_000_000_000))} == {(2, 1)}
    # a GCS heartbeat never latches (it is not an autopilot)
    other = AgentCore(AgentConfig(passive=True))
    other.handle(Telemetry(*_heartbeat(9, 190, autopilot=mavlink.MAV_AUTOPILOT_INVALID)), 0)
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
        kept_out += kept.handle(Telemetry(msg, buf), i * 10_000_000)
        bare_out += bare.handle(Telemetry(msg, buf), i * 10_000_000)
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


def test_ground_station_report_reads_as_a_pilot_would_and_is_rate_limited():
    """A current of (0.15, 0.15) m/s is 0.21 m/s toward 045°; the next dive's drift in km; each line
    within STATUSTEXT's 50 characters, each name within NAMED_VALUE_FLOAT's 10; a second surfacing
    within MIN_INTERVAL_S says nothing, and a quiet report never speaks."""
    import numpy as np

    from agent.agentcore.gcs import MIN_INTERVAL_S, NAME_CHARS, STATUSTEXT_CHARS, GroundStationReport, headlines

    lines = headlines([0.15, 0.15], [0.03, 0.03], drift_en_m=[1000.0, -1000.0], drift_std_m=300.0)
    assert lines == ["driftnav: current 0.21 m/s to 045 +-0.03", "driftnav: next dive drift 1.4 km +-300 m"]
    report = GroundStationReport()
    cov = np.diag([0.03**2, 0.04**2])
    first = report.messages(100.0, 5000.25, [0.1, -0.1], cov)
    texts = [m.text for m in first if m.get_type() == "STATUSTEXT"]
    named = {m.name: m.value for m in first if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert texts == ["driftnav: current 0.14 m/s to 135 +-0.04"] and all(len(t) <= STATUSTEXT_CHARS for t in texts)
    assert named == {"DN_CUR_E": 0.1, "DN_CUR_N": -0.1, "DN_CUR_SD": pytest.approx(((0.03**2 + 0.04**2) / 2) ** 0.5)}
    assert all(len(n) <= NAME_CHARS for n in named)
    assert {m.time_boot_ms for m in first if m.get_type() == "NAMED_VALUE_FLOAT"} == {5000250}
    assert report.messages(100.0 + MIN_INTERVAL_S / 2, 6000.0, [0.1, -0.1], cov) == []
    assert report.messages(100.0 + MIN_INTERVAL_S, 7000.0, [0.1, -0.1], cov)
    assert GroundStationReport(enabled=False).messages(0.0, 1.0, [0.1, 0.1], cov) == []
