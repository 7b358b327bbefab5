"""Replay of the shared recording of the demo's mission: determinism, the Foxglove channels,
.tlog, cut files, rotation.

Truth: the agent's own summary and recording of the run (what replay must reproduce), mcap's
reader, `jsonschema`, a .tlog written here byte by byte from the recording's raw packets, and
the simulator's ground truth. The recording is made in one process (the `sim_recording`
fixture); tests/test_e2e.py replays one made by the live agent process.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from agent.tools.demo import drift_error_m, nearest_truth_cycle
from agent.recording.readers import DecodeStats, mcap_metadata
from agent.recording.sessions import session_files
from agent.recording.recorder import Recorder
from agent.shell.replay import replay

ROOT = Path(__file__).parents[1]
ISSUE_CYCLE_KEYS = {"index", "dive_time_s", "surface_time_s", "duration_s", "gps_lat", "gps_lon", "dr_lat",
                    "dr_lon", "drift_east_m", "drift_north_m", "predicted_drift_east_m",
                    "predicted_drift_north_m", "em_iterations", "update_ms"}
SUMMARY_CYCLE_KEYS = ISSUE_CYCLE_KEYS | {"predicted_drift_std_m", "predicted_drift_cov_m2", "weights", "dr_source"}
FOXGLOVE_TOPICS = {"/gps/fix": "foxglove.LocationFix", "/dr/position": "foxglove.LocationFix",
                   "/current/field": "foxglove.GeoJSON", "/cycle/tracks": "foxglove.GeoJSON",
                   "/mission/intended": "foxglove.GeoJSON", "/mission/compensated": "foxglove.GeoJSON",
                   "/log": "foxglove.Log",
                   "/driftnav/cycle": "driftnav.Cycle", "/driftnav/estimate": "driftnav.Estimate",
                   "/driftnav/upload": "driftnav.Upload"}


def cli(*args, timeout=240):
    return subprocess.Popen([sys.executable, "-m", "agent", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def finish(proc, timeout=240):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return out, err


def strict_json(data: bytes):
    def refuse(name):
        raise AssertionError(f"non-JSON constant {name} in a recorded message")
    return json.loads(data, parse_constant=refuse)


def without_update_ms(cycles, keys=None):
    return [{k: v for k, v in c.items() if k != "update_ms" and (keys is None or k in keys)} for c in cycles]


def read_topics(path, topics):
    out = {t: [] for t in topics}
    with open(path, "rb") as f:
        for _, c, m in make_reader(f).iter_messages(topics=list(topics)):
            out[c.topic].append(strict_json(m.data))
    return out


def write_tlog(mcap_path, tlog_path) -> int:
    """A .tlog as MAVProxy writes it: [8-byte big-endian Unix µs][packet], from the raw inbound channel."""
    n = 0
    with open(mcap_path, "rb") as f, open(tlog_path, "wb") as out:
        for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"], log_time_order=True):
            out.write(struct.pack(">Q", m.log_time // 1000) + m.data)
            n += 1
    return n


@pytest.fixture(scope="module")
def replays(sim_recording, tmp_path_factory):
    """CLI replays of the recording and of a .tlog written from it, run side by side."""
    tmp = tmp_path_factory.mktemp("replay")
    tlog = tmp / "demo.tlog"
    n_tlog = write_tlog(sim_recording["mcap"], tlog)
    # a .tlog names no configuration: give it the one the agent ran with (the MCAP names it)
    procs = {"mcap": cli("replay", sim_recording["mcap"], "--out", tmp / "out.mcap", "--summary-json", tmp / "s.json"),
             "tlog": cli("replay", tlog, "--summary-json", tmp / "t.json", "--config", sim_recording["config_toml"])}
    logs = {k: finish(p) for k, p in procs.items()}
    return {"out": tmp / "out.mcap", "summary": json.loads((tmp / "s.json").read_text()),
            "tlog_summary": json.loads((tmp / "t.json").read_text()), "n_tlog": n_tlog, "logs": logs}


def test_replay_of_the_live_mcap_reproduces_its_cycles_and_estimates(sim_recording, replays):
    live = sim_recording["summary_data"]
    got = replays["summary"]
    assert len(live["cycles"]) >= 3
    assert without_update_ms(got["cycles"]) == without_update_ms(live["cycles"])
    assert got["hyperparameters"] == live["hyperparameters"]
    # every decoded channel the estimate drives is identical in the live and the replayed MCAP
    topics = ["/driftnav/cycle", "/driftnav/estimate", "/current/field", "/cycle/tracks", "/gps/fix"]
    a, b = read_topics(sim_recording["mcap"], topics), read_topics(replays["out"], topics)
    assert without_update_ms(b["/driftnav/cycle"]) == without_update_ms(a["/driftnav/cycle"])
    for t in topics[1:]:
        assert len(b[t]) == len(a[t]) > 0
    assert b["/driftnav/estimate"] == a["/driftnav/estimate"]
    assert b["/current/field"] == a["/current/field"] and b["/cycle/tracks"] == a["/cycle/tracks"]
    assert [(m["latitude"], m["longitude"]) for m in b["/gps/fix"]] == \
           [(m["latitude"], m["longitude"]) for m in a["/gps/fix"]]
    # replay sends nothing: no outbound channel in its recording
    with open(replays["out"], "rb") as f:
        assert "/mavlink/out" not in {c.topic for c in make_reader(f).get_summary().channels.values()}


def test_demo_mcap_has_every_channel_with_valid_schemas_and_metadata(sim_recording, replays):
    with open(sim_recording["mcap"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        for topic in ("/mavlink/in", "/mavlink/out"):
            c = channels[topic]
            assert c.message_encoding == "mavlink2" and c.schema_id == 0
            assert c.metadata == {"dialect": "ardupilotmega"} and counts[c.id] > 0
        validators = {}
        for topic, name in FOXGLOVE_TOPICS.items():
            c = channels[topic]
            schema = summary.schemas[c.schema_id]
            assert (schema.name, schema.encoding, c.message_encoding) == (name, "jsonschema", "json"), topic
            assert counts[c.id] > 0, topic
            doc = json.loads(schema.data)
            jsonschema.validators.validator_for(doc).check_schema(doc)
            validators[topic] = jsonschema.validators.validator_for(doc)(doc)
        n = 0
        for _, channel, msg in reader.iter_messages(topics=list(FOXGLOVE_TOPICS)):
            obj = strict_json(msg.data)
            validators[channel.topic].validate(obj)
            if channel.topic in ("/current/field", "/cycle/tracks", "/mission/intended", "/mission/compensated"):
                geo = strict_json(obj["geojson"].encode())
                assert geo["type"] == "FeatureCollection" and geo["features"]
            n += 1
        assert n == sum(counts[channels[t].id] for t in FOXGLOVE_TOPICS)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    config = json.loads(meta["driftnav"]["config"])
    assert config["passive"] is False and config["log_dir"] == str(sim_recording["log_dir"])
    versions = json.loads(meta["driftnav"]["versions"])
    assert {"python", "driftnav", "numpy", "pymavlink", "mcap"} <= set(versions)
    assert meta["driftnav.session"]["part"] == "1"
    # the frame origin, once known (the replay's recording; live needs runtime's OriginSet hook)
    origins = [mcap_metadata(replays["out"])["driftnav.origin"]] + \
        ([meta["driftnav.origin"]] if "driftnav.origin" in meta else [])
    for origin in origins:
        truth = sim_recording["truth_data"]["origin"]
        d_north = (float(origin["lat_deg"]) - truth["lat_deg"]) * 111e3
        d_east = (float(origin["lon_deg"]) - truth["lon_deg"]) * 111e3 * math.cos(math.radians(truth["lat_deg"]))
        assert math.hypot(d_east, d_north) < 50.0


def test_tlog_replay_gives_the_same_cycles(sim_recording, replays):
    assert replays["n_tlog"] > 10_000
    assert without_update_ms(replays["tlog_summary"]["cycles"]) == without_update_ms(replays["summary"]["cycles"])
    assert replays["tlog_summary"]["hyperparameters"] == replays["summary"]["hyperparameters"]


def test_a_log_ending_while_a_surfacing_is_confirmed_keeps_that_cycle(sim_recording, replays, tmp_path):
    """A .tlog cut right after the third surfacing's first fix (no fix left to confirm it with):
    the replay decides that surfacing with the fix it has, and it is the cycle the whole log gives."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    full = replays["summary"]["cycles"]
    surface_s = full[2]["surface_time_s"]
    parser = mavlink.MAVLink(None)
    cut, boot_s = tmp_path / "cut.tlog", 0.0
    with open(sim_recording["mcap"], "rb") as f, open(cut, "wb") as out:
        for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"], log_time_order=True):
            out.write(struct.pack(">Q", m.log_time // 1000) + m.data)
            msg = (parser.parse_buffer(m.data) or [None])[0]
            boot_s = max(boot_s, getattr(msg, "time_boot_ms", 0) / 1e3)   # GPS_RAW_INT carries Unix time
            if msg is not None and msg.get_type() == "GPS_RAW_INT" and boot_s >= surface_s - 1.0:
                break
    proc = cli("replay", cut, "--summary-json", tmp_path / "cut.json", "--config", sim_recording["config_toml"])
    finish(proc)
    cycles = json.loads((tmp_path / "cut.json").read_text())["cycles"]
    assert len(cycles) == 3
    assert without_update_ms(cycles, {"surface_time_s", "drift_east_m", "drift_north_m"}) == \
        without_update_ms(full[:3], {"surface_time_s", "drift_east_m", "drift_north_m"})


def test_summary_json_keys_and_first_forecast(replays):
    s = replays["summary"]
    assert set(s) == {"cycles", "hyperparameters", "uploads", "dropped", "partial", "forecast"} and s["partial"] is False
    assert all(set(c) == SUMMARY_CYCLE_KEYS for c in s["cycles"])
    assert [c["index"] for c in s["cycles"]] == list(range(len(s["cycles"])))
    first = s["cycles"][0]
    assert first["predicted_drift_east_m"] == 0.0 and first["predicted_drift_north_m"] == 0.0
    assert all(math.hypot(c["predicted_drift_east_m"], c["predicted_drift_north_m"]) > 10 for c in s["cycles"][1:])
    assert set(s["hyperparameters"]) and all(math.isfinite(v) for v in s["hyperparameters"].values())


def test_replayed_drifts_match_the_simulators_truth(sim_recording, replays):
    for c in replays["summary"]["cycles"]:
        tc, off_s = nearest_truth_cycle(c["surface_time_s"], sim_recording["truth_data"])
        assert off_s < 30.0
        err = drift_error_m(c, tc)
        assert err < 20.0, (c["index"], err)


@pytest.fixture(scope="module")
def cut_mcap(sim_recording, tmp_path_factory):
    """The recording cut in the middle of the chunk that ends past 40% of the file, as a killed
    recorder leaves it; with the number of raw inbound packets in its complete chunks (mcap's
    index finds the chunk, mcap's stream reader counts the messages before the cut)."""
    src = sim_recording["mcap"]
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut_chunk = next(c for c in chunks if c.chunk_start_offset + c.chunk_length > 0.4 * src.stat().st_size)
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2
    data = src.read_bytes()[:cut]
    topics, expected = {}, 0
    try:
        for record in StreamReader(io.BytesIO(data)).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and topics.get(record.channel_id) == "/mavlink/in":
                expected += 1
    except EndOfFile:       # the cut chunk
        pass
    cut_path = tmp_path_factory.mktemp("cut") / "cut.mcap"
    cut_path.write_bytes(data)
    return cut_path, expected


def test_cut_mcap_replays_its_complete_chunks_with_a_warning(cut_mcap, replays, caplog):
    cut_path, expected = cut_mcap
    stats = DecodeStats()
    with caplog.at_level(logging.WARNING):
        agent = replay(cut_path, progress=False, stats=stats)
    assert stats.packets == expected > 0
    warnings = [r.getMessage() for r in caplog.records
                if r.levelno == logging.WARNING and "no footer" in r.getMessage()]
    assert len(warnings) == 1 and str(cut_path) in warnings[0]
    full = replays["summary"]["cycles"]
    assert 0 < len(agent.cycles) < len(full)
    assert without_update_ms(agent.cycles, SUMMARY_CYCLE_KEYS) == without_update_ms(full[:len(agent.cycles)])


def test_rotated_and_resumed_sessions_replay_as_one(sim_recording, replays, tmp_path):
    """The demo's inbound packets recorded as a killed session A (tiny rotation size, a mission
    rotation) and a session B that resumed A (its "driftnav.resume" record names A, as
    agent.shell.resume writes it); replaying B's first part or the directory gives the live cycles."""
    parts_dir = tmp_path / "parts"
    now = [0]
    live_config = mcap_metadata(sim_recording["mcap"])["driftnav"]["config"]  # every live part names it
    with open(sim_recording["mcap"], "rb") as f:
        packets = [(m.log_time, m.data, m.publish_time)
                   for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"])]
    a = Recorder(parts_dir, metadata={"config": live_config}, rotate_bytes=100_000, time_ns=lambda: now[0])
    half = len(packets) // 2
    for i, (t, data, pub) in enumerate(packets[:half]):
        now[0] = t
        a.raw("in", data, pub)
        if i == 1000:
            a.rotate("mission")
    a.flush()  # then "killed": no footer
    b = Recorder(parts_dir, metadata={"config": live_config}, rotate_bytes=100_000, time_ns=lambda: now[0])
    b.add_metadata("driftnav.resume", {"sessions": a.session_id})
    for t, data, pub in packets[half:]:
        now[0] = t
        b.raw("in", data, pub)
    b.close()
    assert len(a.paths) >= 3 and len(b.paths) >= 2
    assert session_files(a.paths[0]) == a.paths
    assert session_files(a.paths[1]) == a.paths[1:]
    assert session_files(b.paths[0]) == a.paths + b.paths
    assert session_files(b.paths[1]) == b.paths[1:]
    assert session_files(parts_dir) == a.paths + b.paths
    reasons = [mcap_metadata(p)["driftnav.session"]["reason"] for p in a.paths]
    assert reasons[:2] == ["start", "mission"] and set(reasons[2:]) == {"size"}
    assert [mcap_metadata(p)["driftnav.session"]["part"] for p in b.paths] == [str(k + 1) for k in range(len(b.paths))]
    finish(cli("replay", parts_dir, "--summary-json", tmp_path / "r.json"))
    got = json.loads((tmp_path / "r.json").read_text())["cycles"]
    assert without_update_ms(got) == without_update_ms(replays["summary"]["cycles"])
    other = Recorder(parts_dir, metadata={}, time_ns=lambda: now[0] + 10**9)
    other.raw("in", packets[0][1])
    other.close()
    with pytest.raises(ValueError, match="2 recording sessions"):
        session_files(parts_dir)
    assert session_files(b.paths[0]) == a.paths + b.paths


def test_full_disk_under_the_replays_recorder_keeps_it_going(cut_mcap, replays, caplog):
    """A full disk (/dev/full) under the replay's recorder: one error, the cycles all the same."""
    if not os.access("/dev/full", os.W_OK):
        pytest.skip("/dev/full is not writable here")
    with caplog.at_level(logging.ERROR):
        agent = replay(cut_mcap[0], out_path="/dev/full", progress=False)
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR and "recorder" in r.getMessage()]
    assert len(errors) == 1 and "ENOSPC" in errors[0] and "recording stopped" in errors[0]
    assert agent.recorder.ok is False and agent.recorder.dropped > 10_000
    full = replays["summary"]["cycles"]
    assert 0 < len(agent.cycles) < len(full)
    assert without_update_ms(agent.cycles, SUMMARY_CYCLE_KEYS) == without_update_ms(full[:len(agent.cycles)])


def test_progress_line_on_request(sim_recording, tmp_path, capsys, monkeypatch):
    import agent.shell.replay as rp

    monkeypatch.setattr(rp, "PROGRESS_INTERVAL_S", 0.0)
    cut = tmp_path / "short.mcap"
    cut.write_bytes(sim_recording["mcap"].read_bytes()[:300_000])
    replay(cut, progress=True)
    err = capsys.readouterr().err
    lines = [x.removeprefix("\x1b[K") for x in err.split("\r")]
    lines = [x for x in lines if x.startswith("replay short.mcap:")]
    assert lines and "messages" in lines[-1] and "msg/s" in lines[-1] and err.endswith("\n")
    counts = [int(x.split(": ")[1].split()[0]) for x in lines]
    assert counts == sorted(counts) and counts[0] >= 1024


def test_two_replays_of_one_log_write_identical_channels_but_timing(sim_recording, tmp_path):
    """Determinism: every message of every channel, payload and log time, is the same in two
    replays; only /driftnav/timing (the host's measured durations) may differ."""
    outs = []
    for k in range(2):
        out = tmp_path / f"r{k}.mcap"
        replay(sim_recording["mcap"], out_path=out, progress=False)
        with open(out, "rb") as f:
            msgs = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in
                    make_reader(f).iter_messages(log_time_order=True)]
        outs.append(msgs)
    a, b = ([m for m in o if not m[0].endswith("/timing")] for o in outs)
    topics = {m[0] for m in a}
    assert {"/mavlink/in", "/gps/fix", "/dr/position", "/driftnav/cycle", "/log", "/current/field"} <= topics
    assert len(a) == len(b) and a == b
    timing = [m for m in outs[0] if m[0].endswith("/timing")]
    assert timing and all(strict_json(m[3])["elapsed_ms"] >= 0 for m in timing)


def test_progress_is_in_vehicle_time_with_percentage_and_eta(sim_recording, capsys, monkeypatch):
    import agent.shell.replay as rp

    monkeypatch.setattr(rp, "PROGRESS_INTERVAL_S", 0.0)     # redraw at every 1024 messages
    rep = replay(sim_recording["mcap"], progress=True)
    err = capsys.readouterr().err
    lines = [x for x in err.replace("\r", "\n").split("\n") if x.startswith("\x1b[Kreplay")]
    assert lines, err[-500:]
    last = lines[-1]
    pct, hours = re.search(r"(\d+) %, ETA \d+ s, ([0-9.]+) h of vehicle time", last).groups()
    truth_h = max(c["surface_time_s"] for c in rep.cycles) / 3600
    assert 50 <= int(pct) <= 100 and float(hours) >= 0.5 * truth_h
