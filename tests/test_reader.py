"""`open_recording`: every format as one stream of timed items, against what the files hold as
mcap's own reader, a .tlog written byte by byte, and the glider readers see them."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from mcap.reader import make_reader

from agent.recording import channels
from agent.recording.exceptions import NotARecording, RecordingError, SessionError, UnknownFormat
from agent.recording.gliders import open_glider
from agent.recording.recorder import Recorder
from agent.recording.reader import GliderLog, MavlinkLog, RecordedCycles, open_recording
from agent.recording.records import Frame, Measurements, Packet, Surfacing
from agent.recording.well_known import Format
from sim.gliderlogs import simulate_mission, write_ioos_profiles, write_seaglider_mission
from tests.support.files import write_foreign_mcap


def _raw_in(mcap_path) -> list[tuple[int, bytes]]:
    with open(mcap_path, "rb") as f:
        return [(m.log_time, m.data) for _, _, m in
                make_reader(f).iter_messages(topics=["/mavlink/in"], log_time_order=True)]


def test_an_mcap_yields_its_received_packets_in_log_time_order(sim_recording):
    truth = _raw_in(sim_recording["mcap"])
    rec = open_recording(sim_recording["mcap"])
    assert isinstance(rec, MavlinkLog) and rec.format == Format.MCAP
    assert rec.clock_ns() == 0 and rec.message_count() == len(truth)
    items = list(rec)
    assert all(type(i) is Packet and i.raw.direction == "in" for i in items)
    assert [(i.time_ns, i.raw.packet) for i in items] == truth
    assert rec.clock_ns() == truth[-1][0]
    assert rec.stats.messages == len(items) and rec.stats.bad_crc == 0
    assert rec.config is not None and rec.config.detector == open_recording(sim_recording["log_dir"]).config.detector


def test_a_tlog_yields_the_same_packets_at_its_microsecond_times(sim_recording, tmp_path):
    truth = _raw_in(sim_recording["mcap"])[:3000]
    tlog = tmp_path / "run.tlog"
    tlog.write_bytes(b"".join(struct.pack(">Q", t // 1000) + p for t, p in truth))
    rec = open_recording(tlog)
    assert rec.format == Format.TLOG and rec.config is None and rec.message_count() is None
    assert [(i.time_ns, i.raw.packet) for i in rec] == [(t // 1000 * 1000, p) for t, p in truth]
    with pytest.raises(ValueError, match="only 'in'"):
        open_recording(tlog, directions=("in", "out"))


def test_recorded_cycles_come_whole_in_their_origin_frame(sim_recording):
    with open(sim_recording["mcap"], "rb") as f:
        records = [m.data for _, _, m in make_reader(f).iter_messages(topics=[channels.TOPIC_CYCLE])]
    rec = open_recording(sim_recording["mcap"], cycles=True)
    assert isinstance(rec, RecordedCycles)
    items = list(rec)
    assert type(items[0]) is Frame and all(type(i) is Surfacing for i in items[1:])
    assert len(items) - 1 == len(records) == len(sim_recording["summary_data"]["cycles"])
    times = [i.time_ns for i in items[1:]]
    assert times == sorted(times) and rec.clock_ns() == times[-1]
    assert rec.unix_offset_s is not None


def test_a_seaglider_mission_yields_its_dives_at_their_fix_times(tmp_path):
    sim = simulate_mission(n_dives=4, seed=3)
    write_seaglider_mission(tmp_path, sim)
    rec = open_recording(tmp_path)
    assert isinstance(rec, GliderLog) and rec.format == Format.SEAGLIDER and rec.unix_offset_s == 0.0
    items = list(rec)
    mission = open_glider(tmp_path)
    assert type(items[0]) is Frame and items[0].frame == mission.frame
    dives = items[1:]
    assert [d.dive for d in dives] == [d.dive for d in mission.dives]
    assert [d.time_ns for d in dives] == [int(d.cycle.surface_time_s * 1e9) for d in mission.dives]
    for item, dive in zip(dives, mission.dives):
        assert np.array_equal(item.cycle.fix_en_m, dive.cycle.fix_en_m)
        assert item.fix_latlon_deg == pytest.approx(tuple(dive.fix_latlon_deg), abs=0)


def test_ioos_profiles_yield_their_measurements_at_the_latest_time(tmp_path):
    sim = simulate_mission(n_dives=4, seed=4)
    write_ioos_profiles(tmp_path, sim, netcdf3=True)
    items = list(open_recording(tmp_path))
    meas = open_glider(tmp_path).measurements
    assert [type(i) for i in items] == [Frame, Measurements]
    assert items[1].time_ns == int(np.max(meas.time_s) * 1e9)
    assert np.array_equal(items[1].current_en_mps, meas.current_en_mps) and items[1].std_mps > 0


def test_what_cannot_be_read_says_why_in_one_hierarchy(tmp_path, sim_recording):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    with pytest.raises(NotARecording, match="notes.txt: not MCAP or MAVLink: text starting 'hello'"):
        open_recording(text)
    foreign = tmp_path / "other.mcap"
    write_foreign_mcap(foreign)
    with pytest.raises(NotARecording, match="without driftnav/MAVLink channels"):
        open_recording(foreign)
    with pytest.raises(UnknownFormat, match="'netcdf'"):
        open_recording(sim_recording["mcap"], format="netcdf")
    with pytest.raises(FileNotFoundError):
        open_recording(tmp_path / "missing.mcap")
    two = tmp_path / "two"
    packet = _raw_in(sim_recording["mcap"])[0][1]
    for _ in range(2):                       # two recorders: two sessions in one folder
        rec = Recorder(two, metadata={})
        rec.raw("in", packet)
        rec.close()
    with pytest.raises(SessionError, match="holds 2 recording sessions"):
        open_recording(two)
    assert issubclass(NotARecording, RecordingError) and issubclass(RecordingError, ValueError)
