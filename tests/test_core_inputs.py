"""AgentCore through its one entry point, `handle(input, t_ns)`: typed inputs in, actions out, and
which inputs each phase takes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.agentcore import AddMetadata, AgentCore, EstimationWorker, Log, Record, Send, Submit, SummaryChanged
from agent.agentcore.core import CoreError, Phase
from agent.agentcore.inputs import (EndOfLog, EstimationDone, FrameGiven, GoLive, LoggedSurfacing,
                                    RecordedMeasurements, Telemetry, Tick)
from agent.core.config import AgentConfig
from agent.core.geo import LocalFrame
from agent.core.mavlink import mavlink
from agent.core.records import Cycle
from agent.detection import Surfaced
from agent.recording import channels

FRAME = LocalFrame(-33.8, 151.3)
CURRENT_EN_MPS = np.array([0.2, -0.1])     # uniform and steady: every dive drifts by it
SPEED_MPS, DIVE_S, STEP_S = 1.0, 1800.0, 30.0
HEADINGS_DEG = (0.0, 90.0, 180.0, 270.0, 45.0, 225.0)


def dives() -> list[Surfaced]:
    """Dives whose dead reckoning flies the heading through still water, each surfacing where the
    current took it (the fix), the next starting from there."""
    start, t0, out = np.zeros(2), 0.0, []
    for heading in HEADINGS_DEG:
        unit = np.array([np.sin(np.radians(heading)), np.cos(np.radians(heading))])
        t = np.arange(0.0, DIVE_S + STEP_S / 2, STEP_S)
        dr = start + SPEED_MPS * t[:, None] * unit
        fix = dr[-1] + DIVE_S * CURRENT_EN_MPS
        (flat, flon), (dlat, dlon) = FRAME.to_latlon(fix[None, :]), FRAME.to_latlon(dr[-1:])
        out.append(Surfaced(Cycle(t0 + t, dr, fix, 3.0, 3.0), "autopilot", float(flat[0]), float(flon[0]),
                            float(dlat[0]), float(dlon[0]), 1.0, 10))
        start, t0 = fix, t0 + DIVE_S + 600.0
    return out


def packet(msg, system: int = 1, component: int = 1, seq: int = 0) -> Telemetry:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    buf = bytes(msg.pack(mav))
    return Telemetry(mav.decode(bytearray(buf)), buf)


def heartbeat(seq: int = 0) -> Telemetry:
    return packet(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                    0, 0, 4, 3), seq=seq)


def run_jobs(core: AgentCore, worker: EstimationWorker, actions: list, t_ns: int) -> list:
    """`actions` and, for every job submitted, what its result hands back (as a driver does)."""
    out = []
    for a in actions:
        out.append(a)
        if isinstance(a, Submit):
            out += run_jobs(core, worker, core.handle(EstimationDone(worker.run(a.job)), t_ns), t_ns)
    return out


def test_logged_dives_become_records_of_the_current_that_moved_them():
    """A frame, then each dive of a glider log: the core asks for the estimation jobs, and their
    results become the cycle, estimate, field and track records; the estimate at the last fix is
    the current the dives drifted in, the cycle records carry each dive's own drift."""
    config = AgentConfig(log_dir=None, learn_every=0)
    core, worker = AgentCore(config, steering=False), EstimationWorker(config.estimator, config.learn_every)
    assert core.handle(FrameGiven(FRAME), 0) == [AddMetadata(channels.ORIGIN_METADATA_NAME,
                                                              {"lat_deg": -33.8, "lon_deg": 151.3})]
    records: dict[str, list] = {}
    for k, ev in enumerate(dives()):
        t_ns = int(ev.cycle.surface_time_s * 1e9)
        asked = core.handle(LoggedSurfacing(ev, dive=100 + k), t_ns)
        assert [type(a.job).__name__ for a in asked if isinstance(a, Submit)] == ["UpdateJob", "LearnJob"]
        out = run_jobs(core, worker, asked, t_ns)
        assert any(isinstance(a, Log) and a.text.startswith(f"estimate updated (cycle {k})") for a in out)
        assert any(isinstance(a, SummaryChanged) for a in out)
        for a in out:
            if isinstance(a, Record):
                records.setdefault(a.topic, []).append(a.obj)
    n = len(HEADINGS_DEG)
    for topic in (channels.TOPIC_CYCLE, channels.TOPIC_ESTIMATE, channels.TOPIC_FIELD, channels.TOPIC_TRACKS):
        assert len(records[topic]) == n, topic
    for ev, rec in zip(dives(), records[channels.TOPIC_CYCLE]):
        assert [rec["drift_east_m"], rec["drift_north_m"]] == pytest.approx(ev.cycle.drift_en_m)
    last = records[channels.TOPIC_ESTIMATE][-1]
    assert last["cycles"] == n
    assert [last["east_mps"], last["north_mps"]] == pytest.approx(CURRENT_EN_MPS, abs=0.03)
    lat, lon = FRAME.to_latlon(dives()[-1].cycle.fix_en_m[None, :])
    assert (last["lat"], last["lon"]) == pytest.approx((float(lat[0]), float(lon[0])))
    assert [c["drift_east_m"] for c in core.summary()["cycles"]] == pytest.approx(
        [float(ev.cycle.drift_en_m[0]) for ev in dives()])
    field = json.loads(records[channels.TOPIC_FIELD][-1]["geojson"])["features"]
    arrows = [f["properties"] for f in field if f["properties"]["kind"] == "current"]
    assert np.median([a["east_mps"] for a in arrows]) == pytest.approx(CURRENT_EN_MPS[0], abs=0.05)
    measured = core.handle(RecordedMeasurements([1e5], [[0.0, 0.0]], [CURRENT_EN_MPS], 0.02), 10**14)
    out = run_jobs(core, worker, measured, 10**14)
    assert [a.topic for a in out if isinstance(a, Record)] == [channels.TOPIC_FIELD]


def test_a_rebuilt_core_steers_only_once_it_goes_live():
    """Fed from a log the core sends no mission traffic; `GoLive` makes it steer: the autopilot's
    next HEARTBEAT starts the scheduler, which asks for the vehicle's plan at once."""
    core = AgentCore(AgentConfig(log_dir=None), steering=False)
    assert core.phase is Phase.FROM_LOG
    quiet = core.handle(heartbeat(0), 0) + core.handle(Tick(), 1_000_000_000)
    assert not [a for a in quiet if isinstance(a, Send) and a.msg.get_type().startswith("MISSION_")]
    assert core.handle(GoLive(), 2_000_000_000) == [] and core.phase is Phase.LIVE
    live = core.handle(heartbeat(1), 3_000_000_000)
    asked = [a.msg for a in live if isinstance(a, Send) and a.msg.get_type() == "MISSION_REQUEST_LIST"]
    assert [(m.target_system, m.target_component) for m in asked] == [(1, 1)]


def test_an_input_the_phase_has_no_row_for_names_input_and_phase():
    live = AgentCore(AgentConfig(log_dir=None, passive=True))
    with pytest.raises(CoreError) as info:
        live.handle(EndOfLog(), 0)                      # a live stream has no end of log
    assert (info.value.machine, info.value.event, info.value.state) == ("agent core", EndOfLog, Phase.LIVE)
    assert str(info.value) == "agent core: event EndOfLog has no transition from state LIVE"
    with pytest.raises(CoreError, match="event GoLive has no transition from state LIVE"):
        live.handle(GoLive(), 0)
    replayed = AgentCore(AgentConfig(log_dir=None), steering=False)
    assert replayed.handle(EndOfLog(), 0) == [] and replayed.phase is Phase.ENDED
    with pytest.raises(CoreError, match="event Telemetry has no transition from state ENDED"):
        replayed.handle(heartbeat(), 1)
    with pytest.raises(CoreError, match="event tuple has no transition from state ENDED"):
        replayed.handle((heartbeat().msg, b""), 1)      # the old calling convention: not an input
