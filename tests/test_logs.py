"""Log readers: .tlog from pymavlink's own logger, garbage and truncation, cut MCAP files,
log-time order, and decoding with bad-CRC counting.

Truth: pymavlink's tlog writer and reader, mcap's own reader on complete files, and file
sizes measured right after each flush (the boundary a killed recorder leaves).
"""

from __future__ import annotations

import logging
import random
import struct
import time
from pathlib import Path

from mcap.reader import make_reader
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.recording import foxglove
from agent.recording.readers import DecodeStats, RawPacket, decode, iter_mcap_json, iter_mcap_raw, iter_tlog
from agent.recording.recorder import Recorder

T0_NS = 1_700_000_000_000_000_000
T0_US = T0_NS // 1000


def make_messages(n: int, seed: int = 0):
    """(message, packet) pairs: v1, v2 and signed v2, several types, real pymavlink packing."""
    rng = random.Random(seed)
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.timestamp = 1
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            msg = mavlink.MAVLink_heartbeat_message(12, 3, 0, i, 4, 3)
        elif kind == 1:
            msg = mavlink.MAVLink_gps_raw_int_message(
                T0_US + i, 3, rng.randrange(-900_000_000, 900_000_000),
                rng.randrange(-1_800_000_000, 1_800_000_000), -i, 120, 65535, 100, 0, 10)
        elif kind == 2:
            msg = mavlink.MAVLink_attitude_message(i, *(rng.uniform(-3, 3) for _ in range(6)))
        else:
            msg = mavlink.MAVLink_statustext_message(6, f"text {i}".encode())
        if kind in (0, 2) and i % 3 == 0:
            buf = msg.pack(plain, force_mavlink1=True)
        elif i % 5 == 0:
            buf = msg.pack(signed)
        else:
            buf = msg.pack(plain)
        out.append((msg, bytes(buf)))
    return out


def write_tlog(path: Path, records) -> None:
    with open(path, "wb") as f:
        for usec, packet in records:
            f.write(struct.pack(">Q", usec) + packet)


# ------------------------------------------------------------------------------ .tlog


def test_tlog_written_by_pymavlinks_logger_reads_back(tmp_path):
    packets = [p for _, p in make_messages(200)]
    stream = tmp_path / "stream.raw"
    stream.write_bytes(b"".join(packets))
    tlog = tmp_path / "flight.tlog"
    t_before = time.time()
    conn = mavutil.mavlink_connection(str(stream), notimestamps=True)
    conn.setup_logfile(str(tlog))  # pymavlink's own tlog writer: >Q µs + msgbuf per message
    while conn.recv_msg() is not None:
        pass
    conn.logfile.close()
    conn.close()
    t_after = time.time()

    got = list(iter_tlog(tlog))
    assert [r.packet for r in got] == packets
    assert all(r.direction == "in" and r.log_time_ns == r.publish_time_ns for r in got)
    assert all(t_before * 1e9 - 4000 <= r.log_time_ns <= t_after * 1e9 for r in got)

    reference = mavutil.mavlink_connection(str(tlog))  # pymavlink's own tlog reader
    ref = []
    while (m := reference.recv_msg()) is not None:
        ref.append((bytes(m.get_msgbuf()), m._timestamp))
    assert [p for p, _ in ref] == packets
    assert all(abs(r.log_time_ns / 1e9 - t) < 2e-6 for r, (_, t) in zip(got, ref))


def test_tlog_resyncs_over_garbage_with_warnings(tmp_path, caplog):
    pairs = make_messages(120, seed=3)
    records = [(T0_US + 10_000 * i, p) for i, (_, p) in enumerate(pairs)]
    rng = random.Random(7)
    blob = bytearray()
    for i, (usec, packet) in enumerate(records):
        if i in (0, 17, 60, 61, 99):
            # garbage that is full of magic bytes and record-like stamps
            junk = bytearray(rng.randrange(256) for _ in range(rng.randrange(5, 200)))
            for j in range(0, len(junk), 9):
                junk[j] = rng.choice((0xFE, 0xFD))
            blob += struct.pack(">Q", usec) + junk
        blob += struct.pack(">Q", usec) + packet
    path = tmp_path / "noisy.tlog"
    path.write_bytes(bytes(blob))
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        got = list(iter_tlog(path))
    assert [(r.log_time_ns // 1000, r.packet) for r in got] == records
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 5 and all(str(path) in w and "garbage" in w for w in warnings)


def test_tlog_with_a_cut_last_record_and_a_corrupt_length(tmp_path, caplog):
    records = [(T0_US + i, p) for i, (_, p) in enumerate(make_messages(30))]
    path = tmp_path / "cut.tlog"
    write_tlog(path, records)
    data = path.read_bytes()
    path.write_bytes(data[:-5])
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        got = list(iter_tlog(path))
    assert [(r.log_time_ns // 1000, r.packet) for r in got] == records[:-1]
    assert any("to the end of the file" in r.getMessage() for r in caplog.records)

    # record 10's length byte made larger: its CRC fails, it is skipped as garbage and the
    # reader resyncs at record 11
    offset = sum(8 + len(p) for _, p in records[:10])
    corrupt = bytearray(data)
    corrupt[offset + 9] += 20
    path.write_bytes(bytes(corrupt))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        got = list(iter_tlog(path))
    assert [r.packet for r in got] == [p for _, p in records[:10] + records[11:]]
    assert [r.getMessage() for r in caplog.records] == [
        f"{path}: skipped {8 + len(records[10][1])} bytes of garbage at offset {offset}, resynced at "
        f"{offset + 8 + len(records[10][1])}"]
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert list(iter_tlog(empty)) == []


# ------------------------------------------------------------------------------ decode


def test_decode_yields_messages_and_counts_bad_crc(tmp_path):
    pairs = make_messages(100, seed=5)
    packets = []
    corrupted = set()
    for i, (_, p) in enumerate(pairs):
        if i % 9 == 4:
            b = bytearray(p)
            b[len(b) // 2 + 2] ^= 0x40  # a payload byte: the CRC no longer matches
            p = bytes(b)
            corrupted.add(i)
        packets.append(RawPacket("in", p, T0_NS + i, T0_NS + i))
    stats = DecodeStats()
    out = list(decode(packets, stats=stats))
    assert stats.packets == 100 and stats.bad_crc == len(corrupted) and stats.bad_data == 0
    assert stats.messages == 100 - len(corrupted) == len(out)
    kept = [pairs[i] for i in range(100) if i not in corrupted]
    for (raw, msg), (src, packet) in zip(out, kept):
        assert raw.packet == packet and bytes(msg.get_msgbuf()) == packet
        assert msg.get_type() == src.get_type()
        if src.get_type() == "GPS_RAW_INT":
            assert (msg.lat, msg.lon, msg.time_usec) == (src.lat, src.lon, src.time_usec)
        elif src.get_type() == "HEARTBEAT":
            assert msg.custom_mode == src.custom_mode
        elif src.get_type() == "ATTITUDE":
            f32 = struct.unpack("<f", struct.pack("<f", src.roll))[0]
            assert msg.roll == f32


# ------------------------------------------------------------------------------ MCAP


def record_batches(tmp_path, batches, clock):
    """Record the batches, flushing after each; returns (path, file size after each flush)."""
    rec = Recorder(tmp_path, metadata={"k": "v"}, time_ns=clock)
    sizes = [rec.path.stat().st_size]
    for batch in batches:
        for t, p in batch:
            clock.now = t
            rec.raw("in", p)
        rec.flush()
        sizes.append(rec.path.stat().st_size)
    return rec, sizes


class Clock:
    def __init__(self, now):
        self.now = now

    def __call__(self):
        return self.now


def test_cut_mcap_yields_complete_chunks_and_says_how_much_was_lost(tmp_path, caplog):
    packets = [p for _, p in make_messages(90)]
    batches = [[(T0_NS + 10**6 * i, p) for i, p in enumerate(packets[k:k + 30], start=k)] for k in (0, 30, 60)]
    rec, sizes = record_batches(tmp_path, batches, Clock(T0_NS))
    data = rec.path.read_bytes()
    rec.close()
    cut = tmp_path / "cut.mcap"
    for end, n_expected in ((sizes[2] + (sizes[3] - sizes[2]) // 2, 60), (sizes[2], 60), (sizes[1] + 3, 30),
                            (sizes[0], 0), (sizes[0] - 4, 0)):
        cut.write_bytes(data[:end])
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
            got = list(iter_mcap_raw(cut))
        assert [r.packet for r in got] == packets[:n_expected]
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        boundary = max(s for s in sizes if s <= end) if end >= sizes[0] else None
        assert len(warnings) == 1 and str(cut) in warnings[0]
        if boundary is not None:
            assert f" {end - boundary} of {end} bytes" in warnings[0]
    # zeros a crash can leave after the last write
    cut.write_bytes(data[:sizes[2]] + bytes(4096))
    assert [r.packet for r in iter_mcap_raw(cut)] == packets[:60]
    # the complete file: everything, and no warning
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        assert [r.packet for r in iter_mcap_raw(rec.path)] == packets
    assert not caplog.records


def test_corrupt_chunk_is_skipped_and_the_rest_read(tmp_path, caplog):
    packets = [p for _, p in make_messages(60)]
    batches = [[(T0_NS + i, p) for i, p in enumerate(packets[k:k + 20], start=k)] for k in (0, 20, 40)]
    rec, sizes = record_batches(tmp_path, batches, Clock(T0_NS))
    rec.close()
    data = bytearray(rec.path.read_bytes())
    at = sizes[1]  # the second batch's chunk record starts here
    opcode, length = struct.unpack_from("<BQ", data, at)
    assert opcode == 0x06  # MCAP Chunk
    data[at + 9 + length - 10] ^= 0xFF  # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="driftnav.recording.readers"):
        got = [r.packet for r in iter_mcap_raw(bad)]
    assert got == packets[:20] + packets[40:]
    assert any(f"offset {at}" in r.getMessage() for r in caplog.records)


def test_mcap_messages_come_out_in_log_time_order(tmp_path):
    packets = [p for _, p in make_messages(60, seed=9)]
    rng = random.Random(1)
    # the host clock steps back between the flushes and jitters inside a chunk
    starts = (T0_NS + 10**9, T0_NS, T0_NS + 5 * 10**8)
    batches = [[(s + 10**7 * i + rng.randrange(-2 * 10**7, 2 * 10**7), p)
                for i, p in enumerate(packets[k:k + 20])] for s, k in zip(starts, (0, 20, 40))]
    rec, _ = record_batches(tmp_path, batches, Clock(T0_NS))
    rec.close()
    expected = sorted((t, p) for batch in batches for t, p in batch)
    got = [(r.log_time_ns, r.packet) for r in iter_mcap_raw(rec.path)]
    assert got == expected
    with open(rec.path, "rb") as f:
        ref = [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
    assert got == ref


def test_iter_mcap_json_reads_a_decoded_channel(tmp_path):
    clock = Clock(T0_NS)
    rec = Recorder(tmp_path, metadata={}, time_ns=clock)
    sent = []
    for i in range(5):
        clock.now = T0_NS + i
        obj = foxglove.location_fix(T0_NS + i, -33.0 - i * 1e-4, 151.0, 0.0, "gps", 2.0, 2.0)
        rec.record("/gps", foxglove.LOCATION_FIX, obj)
        rec.raw("in", make_messages(1)[0][1])
        sent.append((T0_NS + i, obj))
    rec.close()
    assert list(iter_mcap_json(rec.path, "/gps")) == sent
    assert list(iter_mcap_json(rec.path, "/nothing")) == []
