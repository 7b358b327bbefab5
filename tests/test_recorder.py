"""Recorder: bit-exact raw channels, Foxglove JSON channels, rotation, crash safety, disk errors.

The truth is the mcap library's own reader (for complete files), the MCAP record framing (for
cut ones), pymavlink's packer, and Foxglove's published schema facts.
"""

from __future__ import annotations

import errno
import inspect
import itertools
import json
import logging
import os
import platform
import random
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import StreamReader
from mcap.records import DataEnd, Schema
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.recording import foxglove

from agent.recording import readers
from agent.recording.recorder import Recorder, RecorderLogHandler

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14 22:13:20 UTC


def fake_clock(start=T0_NS, step=1_000_000):
    counter = itertools.count(start, step)
    return lambda: next(counter)


def make_packets(n: int, seed: int = 0) -> list[bytes]:
    """`n` real pymavlink-packed packets: v1, v2 and signed v2, of several message types."""
    rng = random.Random(seed)
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 2
    signed.signing.timestamp = 1
    out = []
    for i in range(n):
        kind = i % 7
        if kind == 0:
            msg = mavlink.MAVLink_heartbeat_message(12, 3, 0, rng.randrange(2**32), 4, 3)
        elif kind == 1:
            msg = mavlink.MAVLink_gps_raw_int_message(
                rng.randrange(2**60), 3, rng.randrange(-900_000_000, 900_000_000),
                rng.randrange(-1_800_000_000, 1_800_000_000), rng.randrange(-10**6, 10**6),
                rng.randrange(65536), 65535, 120, 9000, 11)
        elif kind == 2:
            msg = mavlink.MAVLink_local_position_ned_message(
                rng.randrange(2**32), *(rng.uniform(-1e4, 1e4) for _ in range(6)))
        elif kind == 3:
            msg = mavlink.MAVLink_attitude_message(rng.randrange(2**32), *(rng.uniform(-3, 3) for _ in range(6)))
        elif kind == 4:
            msg = mavlink.MAVLink_system_time_message(rng.randrange(2**63), rng.randrange(2**32))
        elif kind == 5:
            msg = mavlink.MAVLink_statustext_message(rng.randrange(8), f"status {i} {'x' * rng.randrange(30)}".encode())
        else:
            msg = mavlink.MAVLink_mission_item_int_message(
                1, 1, i % 200, 6, 16, 0, 1, 0.0, 100.0, 0.0, float("nan"),
                rng.randrange(-900_000_000, 900_000_000), rng.randrange(-1_800_000_000, 1_800_000_000), -5.0)
        if kind in (0, 3) and i % 3 == 0:
            buf = msg.pack(plain, force_mavlink1=True)
        elif i % 5 == 0:
            buf = msg.pack(signed)
        else:
            buf = msg.pack(plain)
        out.append(bytes(buf))
    return out


def data_section_records(path):
    """Records of the data section (summary repeats excluded), via mcap's StreamReader."""
    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, DataEnd):
                break
            out.append(rec)
    return out


# ------------------------------------------------------------------------------ raw


def test_raw_round_trip_is_bit_exact_with_times_and_channel_facts(tmp_path):
    packets = make_packets(350)
    assert {p[0] for p in packets} == {0xFE, 0xFD} and any(p[0] == 0xFD and p[2] & 1 for p in packets)
    now = [T0_NS]
    rec = Recorder(tmp_path, metadata={"vehicle": "auv1"}, time_ns=lambda: now[0])
    expected = []
    for i, p in enumerate(packets):
        direction = "out" if i % 4 == 0 else "in"
        publish = None if i % 2 else 1_600_000_000_000_000_000 + i
        log_time = now[0] = T0_NS + i * 1_000_003
        rec.raw(direction, p, publish_time_ns=publish)
        expected.append((direction, p, log_time, log_time if publish is None else publish))
    rec.close()
    assert rec.ok and rec.dropped == 0 and len(rec.paths) == 1

    with open(rec.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        got = [(c.topic, s, c, m) for s, c, m in reader.iter_messages(log_time_order=False)]
    assert summary.statistics.message_count == len(packets)
    assert [(t, m.data, m.log_time, m.publish_time) for t, _, _, m in got] == [
        (f"/mavlink/{d}", p, lt, pt) for d, p, lt, pt in expected]
    for _, schema, channel, _ in got:
        assert schema is None and channel.schema_id == 0
        assert channel.message_encoding == "mavlink2"
        assert channel.metadata == {"dialect": "ardupilotmega"}
    # sequence numbers count per channel
    seq_in = [m.sequence for t, _, _, m in got if t == "/mavlink/in"]
    assert seq_in == list(range(len(seq_in)))

    both = list(readers.iter_mcap_raw(rec.path, directions=("in", "out")))
    assert [(r.direction, r.packet, r.log_time_ns, r.publish_time_ns) for r in both] == expected
    only_in = list(readers.iter_mcap_raw(rec.path))
    assert [r.packet for r in only_in] == [p for d, p, _, _ in expected if d == "in"]


def test_metadata_record_and_file_name(tmp_path):
    meta = {"vehicle": "auv1", "ell_m": 35000.0, "route": [[0, 0], [25000, 0]], "ok": True}
    rec = Recorder(tmp_path, metadata=meta, time_ns=fake_clock())
    rec.raw("in", make_packets(1)[0])
    rec.close()
    assert rec.path.name == "driftnav-" + time.strftime("%Y%m%d-%H%M%S", time.gmtime(T0_NS // 10**9)) + ".mcap"
    with open(rec.path, "rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert [r.name for r in records] == ["driftnav", "driftnav.session"]
    md = records[0].metadata
    assert md["vehicle"] == "auv1"
    versions = json.loads(md["versions"])
    assert versions["python"] == platform.python_version() and versions["numpy"] == np.__version__
    assert set(versions) >= {"driftnav", "scipy", "pymavlink", "mcap"}
    session = records[1].metadata
    assert re.fullmatch(r"[0-9a-f]{32}", session["session"]) and session["part"] == "1"
    assert session["reason"] == "start"
    assert json.loads(md["ell_m"]) == 35000.0
    assert json.loads(md["route"]) == [[0, 0], [25000, 0]]
    assert json.loads(md["ok"]) is True


def test_two_recorders_in_the_same_second_get_distinct_files(tmp_path):
    a = Recorder(tmp_path, metadata={}, time_ns=lambda: T0_NS)
    b = Recorder(tmp_path, metadata={}, time_ns=lambda: T0_NS)
    assert a.path != b.path and b.path.name.endswith("-1.mcap")
    a.close(), b.close()


# ------------------------------------------------------------------------------ JSON channels


LOCATION_FIX_FIELDS = {"timestamp", "frame_id", "latitude", "longitude", "altitude",
                       "position_covariance", "position_covariance_type"}
LOG_FIELDS = {"timestamp", "level", "message", "name", "file", "line"}

CYCLE_SCHEMA = {
    "type": "object",
    "properties": {
        "index": {"type": "integer", "minimum": 0},
        "drift_en_m": {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 2, "maxItems": 2},
    },
    "required": ["index", "drift_en_m"],
}


def test_json_channels_carry_foxglove_schemas_and_validate(tmp_path):
    t = 1_700_000_000_123_456_789
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock())
    rec.register_schema("driftnav.Cycle", CYCLE_SCHEMA)
    fix = foxglove.location_fix(t, -33.8, 151.2, 0.5, "gps", 3.0, 4.0)
    rec.record("/gps", foxglove.LOCATION_FIX, fix)
    rec.record("/gps", foxglove.LOCATION_FIX, foxglove.location_fix(t, -33.9, 151.3, 0.0, "gps", None, 4.0))
    feature = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "LineString", "coordinates": [[151.2, -33.8], [151.3, -33.9]]}}]}
    rec.record("/route", foxglove.GEOJSON, foxglove.geojson(t, feature))
    rec.record("/route", foxglove.GEOJSON, foxglove.geojson(feature))
    for level in range(6):
        rec.record("/log", foxglove.LOG, foxglove.log(t, level, f"m{level}", "agent", "x.py", 7))
    rec.record("/log2", foxglove.LOG, foxglove.log(t, 2, "other", "agent", "y.py", 0))
    rec.record("/cycle", "driftnav.Cycle", {"index": 3, "drift_en_m": np.array([12.5, -3.0])})
    rec.close()

    with open(rec.path, "rb") as f:
        msgs = list(make_reader(f).iter_messages(log_time_order=False))
    assert len(msgs) == 12
    for schema, channel, message in msgs:
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        schema_dict = json.loads(schema.data)
        jsonschema.Draft202012Validator.check_schema(schema_dict)
        jsonschema.Draft202012Validator(schema_dict).validate(json.loads(message.data))

    by_topic = {}
    for schema, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append((schema, json.loads(message.data)))
    fix_schema, fix0 = by_topic["/gps"][0]
    assert fix_schema.name == "foxglove.LocationFix"
    assert set(json.loads(fix_schema.data)["properties"]) == LOCATION_FIX_FIELDS
    assert fix0["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert (fix0["latitude"], fix0["longitude"], fix0["altitude"], fix0["frame_id"]) == (-33.8, 151.2, 0.5, "gps")
    cov = np.array(fix0["position_covariance"]).reshape(3, 3)
    assert np.array_equal(cov, np.diag([9.0, 16.0, 0.0])) and fix0["position_covariance_type"] == 2
    assert by_topic["/gps"][1][1]["position_covariance_type"] == 0  # an unknown std: UNKNOWN

    geo_schema, geo = by_topic["/route"][0]
    assert geo_schema.name == "foxglove.GeoJSON"
    assert json.loads(geo_schema.data)["properties"] == {
        "geojson": {"type": "string", "description": "GeoJSON data encoded as a UTF-8 string"}}
    assert set(geo) == {"geojson"} and json.loads(geo["geojson"]) == feature
    assert by_topic["/route"][1][1] == geo

    log_schema, _ = by_topic["/log"][0]
    log_props = json.loads(log_schema.data)["properties"]
    assert log_schema.name == "foxglove.Log" and set(log_props) == LOG_FIELDS
    assert [(o["title"], o["const"]) for o in log_props["level"]["oneOf"]] == [
        ("UNKNOWN", 0), ("DEBUG", 1), ("INFO", 2), ("WARNING", 3), ("ERROR", 4), ("FATAL", 5)]
    assert [m["level"] for _, m in by_topic["/log"]] == list(range(6))
    assert by_topic["/cycle"][0][1] == {"index": 3, "drift_en_m": [12.5, -3.0]}

    # the validation above can fail: a level outside the enum is rejected
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"level": 7}, json.loads(log_schema.data))

    # one schema record per name in the file, although two topics use foxglove.Log
    names = [r.name for r in data_section_records(rec.path) if isinstance(r, Schema)]
    assert sorted(names) == sorted(["driftnav.Cycle", "foxglove.LocationFix", "foxglove.GeoJSON", "foxglove.Log"])


def test_nonfinite_values_become_null_with_one_warning_per_topic(tmp_path, caplog):
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock())
    rec.register_schema("test.Any", {"type": "object"})
    obj = {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32("nan"), "d": np.arange(3),
           "e": {"f": -np.inf}}
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.recorder"):
        rec.record("/any", "test.Any", obj)
        rec.record("/any", "test.Any", {"a": float("nan")})
    rec.close()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "/any" in warnings[0].getMessage()
    assert "$.a" in warnings[0].getMessage() and "$.e.f" in warnings[0].getMessage()
    assert rec.nonfinite_replaced == 5

    def refuse(token):
        raise AssertionError(f"invalid JSON constant {token} written")

    with open(rec.path, "rb") as f:
        data = [m.data for _, _, m in make_reader(f).iter_messages()]
    decoded = [json.loads(d, parse_constant=refuse) for d in data]
    assert decoded == [{"a": None, "b": [1.0, None], "c": None, "d": [0, 1, 2], "e": {"f": None}}, {"a": None}]


def test_misuse_raises_value_errors_naming_the_input(tmp_path):
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock())
    with pytest.raises(ValueError, match="driftnav.Nope"):
        rec.record("/x", "driftnav.Nope", {})
    rec.record("/x", foxglove.LOG, foxglove.log(0, 1, "m", "n", "f", 1))
    with pytest.raises(ValueError, match="/x"):
        rec.record("/x", foxglove.GEOJSON, {"geojson": "{}"})
    with pytest.raises(ValueError, match="sideways"):
        rec.raw("sideways", b"\xfe")
    with pytest.raises(ValueError, match="/mavlink/in"):
        rec.record("/mavlink/in", foxglove.LOG, {})
    with pytest.raises(ValueError, match="level"):
        foxglove.log(0, 20, "m", "n", "f", 1)
    with pytest.raises(ValueError, match="lat"):
        foxglove.location_fix(0, float("nan"), 0.0, 0.0, "gps", 1.0, 1.0)
    rec.close()


# ------------------------------------------------------------------------------ rotation


def test_rotation_writes_several_complete_self_describing_files(tmp_path):
    packets = make_packets(1500, seed=1)
    rec = Recorder(tmp_path, metadata={"run": "r1"}, rotate_bytes=20_000, time_ns=fake_clock())
    for i, p in enumerate(packets):
        rec.raw("in", p)
        if i == 10:
            rec.record("/log", foxglove.LOG, foxglove.log(T0_NS, 2, "start", "agent", "a.py", 1))
    rec.close()
    assert rec.ok and len(rec.paths) >= 3
    assert sorted(tmp_path.iterdir()) == sorted(rec.paths)
    got, sessions = [], []
    for path in rec.paths:
        assert re.fullmatch(r"driftnav-\d{8}-\d{6}(-\d+)?\.mcap", path.name)
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()  # complete file: footer and summary present
            assert summary is not None
            assert {c.topic for c in summary.channels.values()} == {"/mavlink/in", "/log"}
            records = {m.name: m.metadata for m in reader.iter_metadata()}
            assert records["driftnav"]["run"] == "r1" and set(records) == {"driftnav", "driftnav.session"}
            sessions.append(records["driftnav.session"])
            got += [m.data for _, c, m in reader.iter_messages(topics=["/mavlink/in"], log_time_order=False)]
    assert got == packets
    assert {s["session"] for s in sessions} == {rec.session_id}
    assert [s["part"] for s in sessions] == [str(k) for k in range(1, len(rec.paths) + 1)]
    assert [s["reason"] for s in sessions] == ["start"] + ["size"] * (len(rec.paths) - 1)
    sizes = [p.stat().st_size for p in rec.paths]
    assert all(s >= 20_000 for s in sizes[:-1])
    assert all(s < 20_000 + 2 * rec.chunk_bytes + 4096 for s in sizes)


def test_rotate_on_demand_starts_a_new_file(tmp_path):
    packets = make_packets(20)
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock(step=600_000_000))
    for p in packets[:10]:
        rec.raw("in", p)
    first = rec.path
    rec.add_metadata("driftnav.origin", {"lat_deg": -33.8, "lon_deg": 151.4})
    rec.add_metadata("driftnav.origin", {"lat_deg": -33.8, "lon_deg": 151.4})  # same again: nothing new
    rec.rotate("mission")
    rec.rotate("mission")  # nothing recorded in the new part yet: it stays
    for p in packets[10:]:
        rec.raw("in", p)
    rec.close()
    assert rec.paths == [first, rec.path] and first != rec.path
    for part, path in enumerate(rec.paths, 1):
        with open(path, "rb") as f:
            records = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
        assert [n for n, _ in records] == ["driftnav", "driftnav.session", "driftnav.origin"]
        assert records[1][1] == {"session": rec.session_id, "part": str(part),
                                 "reason": "start" if part == 1 else "mission"}
        assert json.loads(records[2][1]["lat_deg"]) == -33.8
    assert [r.packet for r in readers.iter_mcap_raw(first)] == packets[:10]
    assert [r.packet for r in readers.iter_mcap_raw(rec.path)] == packets[10:]


# ------------------------------------------------------------------------------ crash safety


CHILD = textwrap.dedent("""
    import sys, time
    from agent.recording.recorder import Recorder
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rec = Recorder(sys.argv[1], metadata={"child": "1"})
    for i in range(int(sys.argv[2]) + 50):
        rec.raw("in", mavlink.MAVLink_heartbeat_message(12, 3, 0, i, 4, 3).pack(mav))
        if i + 1 == int(sys.argv[2]):
            rec.flush()
            print(rec.path, flush=True)
    time.sleep(60)
""")


def test_flush_survives_sigkill(tmp_path, caplog):
    n = 400
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path), str(n)],
                            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
    try:
        path = Path(proc.stdout.readline().strip())
        time.sleep(0.2)  # let it record the 50 unflushed packets too
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    expected = [bytes(mavlink.MAVLink_heartbeat_message(12, 3, 0, i, 4, 3).pack(mav)) for i in range(n)]

    # mcap's own linear reader gets every flushed message, then stops at the missing footer
    seen = []
    with open(path, "rb") as f, pytest.raises(McapError):
        for _, _, m in NonSeekingReader(f).iter_messages(log_time_order=False):
            seen.append(m.data)
    assert seen == expected

    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        got = [r.packet for r in readers.iter_mcap_raw(path)]
    assert got == expected
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(path) in warnings[0]
    md = readers.mcap_metadata(path)
    assert md["driftnav"]["child"] == "1" and md["driftnav.session"]["part"] == "1"


def test_maybe_flush_flushes_once_a_second(tmp_path):
    now = [T0_NS]
    rec = Recorder(tmp_path, metadata={}, time_ns=lambda: now[0])
    packets = make_packets(30)
    for p in packets:
        rec.raw("in", p)
    now[0] += 999_000_000
    rec.maybe_flush()
    assert list(readers.iter_mcap_raw(rec.path)) == []  # still in the open chunk
    now[0] += 1_000_000
    rec.maybe_flush()
    assert [r.packet for r in readers.iter_mcap_raw(rec.path)] == packets
    rec.close()


# ------------------------------------------------------------------------------ disk errors


def test_enospc_stops_recording_but_never_raises(tmp_path, caplog):
    packets = make_packets(60)
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock())
    for p in packets[:20]:
        rec.raw("in", p)
    rec.flush()

    def disk_full(data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    rec._file.write = disk_full
    with caplog.at_level(logging.ERROR, logger="driftnav.recording.recorder"):
        for p in packets[20:40]:
            rec.raw("in", p)
        rec.flush()  # the open chunk cannot be written
        for p in packets[40:]:
            rec.raw("in", p)
        rec.record("/log", foxglove.LOG, foxglove.log(0, 4, "x", "n", "f", 1))
        rec.maybe_flush(), rec.rotate(), rec.flush(), rec.close()
    assert rec.ok is False and isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
    assert rec.dropped == 21
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "ENOSPC" in errors[0]
    assert [r.packet for r in readers.iter_mcap_raw(rec.path)] == packets[:20]


def test_unwritable_directory_is_reported_once_and_tolerated(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.ERROR, logger="driftnav.recording.recorder"):
        rec = Recorder(blocker / "logs", metadata={}, time_ns=fake_clock())
        rec.raw("in", make_packets(1)[0])
        rec.record("/log", foxglove.LOG, foxglove.log(0, 2, "x", "n", "f", 1))
        rec.flush(), rec.maybe_flush(), rec.close()
    assert rec.ok is False and rec.path is None and rec.paths == []
    assert rec.dropped == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and str(blocker / "logs") in errors[0]


def test_a_really_full_device_is_reported_once_and_tolerated(tmp_path, caplog):
    """/dev/full: every write hands ENOSPC back when the buffer is flushed, as a full disk does."""
    if not os.access("/dev/full", os.W_OK):
        pytest.skip("/dev/full is not writable here")
    with caplog.at_level(logging.ERROR, logger="driftnav.recording.recorder"):
        rec = Recorder(tmp_path, metadata={}, path="/dev/full", time_ns=fake_clock())
        for p in make_packets(30):
            rec.raw("in", p)
        rec.record("/log", foxglove.LOG, foxglove.log(0, 2, "x", "n", "f", 1))
        rec.flush(), rec.rotate("mission"), rec.maybe_flush(), rec.close()
    assert rec.ok is False and rec.error.errno == errno.ENOSPC and rec.dropped == 31
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "ENOSPC" in errors[0] and "/dev/full" in errors[0]
    assert list(tmp_path.iterdir()) == []


def test_a_read_only_directory_is_reported_once_and_tolerated(tmp_path, caplog):
    """A directory the process may not write in (mode 0555; root ignores modes, so for root a
    directory under /sys, which no one may create files in)."""
    if os.geteuid() == 0:
        log_dir = Path("/sys/driftnav-recorder-test")
    else:
        log_dir = tmp_path / "ro"
        log_dir.mkdir()
        log_dir.chmod(0o555)
    with caplog.at_level(logging.ERROR, logger="driftnav.recording.recorder"):
        rec = Recorder(log_dir, metadata={}, time_ns=fake_clock())
        rec.raw("in", make_packets(1)[0])
        rec.close()
    assert rec.ok is False and rec.error.errno in (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT)
    assert rec.dropped == 1 and rec.paths == []
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and str(log_dir) in errors[0] and "recording stopped" in errors[0]
    assert not log_dir.exists() or list(log_dir.iterdir()) == []


# ------------------------------------------------------------------------------ log handler


def test_log_handler_records_foxglove_log_messages(tmp_path):
    rec = Recorder(tmp_path, metadata={}, time_ns=fake_clock())
    log = logging.getLogger("driftnav.test.handler")
    log.propagate = False
    log.setLevel(1)
    handler = RecorderLogHandler(rec)
    log.addHandler(handler)
    try:
        before = time.time_ns()
        log.debug("d %d", 1)
        line = inspect.currentframe().f_lineno + 1
        log.info("surfaced at %s", "wp3")
        log.warning("w"), log.error("e"), log.critical("c"), log.log(5, "fine")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("failed")
        after = time.time_ns()
    finally:
        log.removeHandler(handler)
    rec.close()
    stamped = list(readers.iter_mcap_json(rec.path, "/log"))
    got = [m for _, m in stamped]
    assert [m["level"] for m in got] == [1, 2, 3, 4, 5, 0, 4]
    info = got[1]
    assert info["message"] == "surfaced at wp3" and info["name"] == "driftnav.test.handler"
    assert info["file"] == __file__ and info["line"] == line
    stamp = info["timestamp"]["sec"] * 10**9 + info["timestamp"]["nsec"]
    # stamped by the recorder's clock (in replay the log's), one tick before the message's log time
    assert stamped[1][0] - 1_000_000 <= stamp <= stamped[1][0] and not before - 1000 <= stamp <= after + 1000
    assert "RuntimeError: boom" in got[-1]["message"]
