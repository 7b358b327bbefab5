"""The framing under `agent.recording.reader`: recorded MAVLink packets out of driftnav MCAP
files and MAVLink telemetry logs (.tlog), and their decoding. Open a recording with
`open_recording`; this module is its file-level part.

MCAP: a recorder killed with SIGKILL leaves a file without summary and footer, maybe with a
half-written record at the end. mcap's own readers either need the footer (SeekingReader) or
raise at the cut (NonSeekingReader, before sorting anything by log time), so this module
walks the record framing itself and parses the records with mcap's record classes: it
yields everything up to the last complete chunk and logs one warning naming the file and
how many bytes were lost. Messages come out in log-time order by the same merge mcap's
SeekingReader uses (chunks keyed by their start time, then their messages).

.tlog: repeated [8-byte big-endian Unix µs][one MAVLink v1 or v2 packet], the format
pymavlink (`mavfile.setup_logfile`), MAVProxy and QGroundControl write. Garbage is skipped
by scanning for the next plausible record, with a warning.
"""

from __future__ import annotations

import heapq
import importlib
import io
import json
import logging
import mmap
import operator
import os
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata

from agent.core.mavlink import frame_length
from agent.recording.recorder import RAW_TOPICS
from agent.recording.records import Packet, RawPacket
from agent.recording.well_known import MCAP_MAGIC, MessageEncoding

logger = logging.getLogger("driftnav.recording.readers")

_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_TIMES = struct.Struct("<QQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE, _CHANNEL = int(Opcode.MESSAGE), int(Opcode.CHANNEL)
_log_time = operator.itemgetter(0)

_TLOG_MAX_GAP_US = 3 * 24 * 3600 * 10**6  # pymavlink's own resync window: 3 days
_MAX_RESYNC_WARNINGS = 5
_MAGIC = re.compile(b"[\xfd\xfe]")


# ---------------------------------------------------------------------------------- MCAP


@dataclass
class _McapScan:
    size: int
    chunks: list[tuple[int, int, int, int]]  # (start_time, end_time, offset, length)
    messages: list[tuple[int, Message]]  # (offset, message) outside chunks
    channels: dict[int, Channel]
    metadata: list[Metadata]
    complete: bool  # reached DataEnd / Footer
    good_end: int  # offset just past the last complete record


def _scan_mcap(f, path) -> _McapScan:
    """Walk the record framing of the data section; parse everything but chunk payloads."""
    size = os.fstat(f.fileno()).st_size
    if f.read(8) != MCAP_MAGIC:
        raise ValueError(f"{path}: not an MCAP file (bad magic)")
    scan = _McapScan(size, [], [], {}, [], False, 8)
    pos = 8
    while True:
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            break
        opcode, length = _RECORD_HEAD.unpack(head)
        body_at = pos + _RECORD_HEAD.size
        if opcode == 0 or body_at + length > size:
            break  # cut mid-record, or zeros a crash left behind
        if opcode == Opcode.CHUNK:
            start_time, end_time = _CHUNK_TIMES.unpack(f.read(_CHUNK_TIMES.size))
            scan.chunks.append((start_time, end_time, pos, length))
            f.seek(body_at + length)
        elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
            scan.complete = True
            scan.good_end = body_at + length
            break
        elif opcode in (Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
            stream = ReadDataStream(io.BytesIO(f.read(length)))
            try:
                if opcode == Opcode.CHANNEL:
                    rec = Channel.read(stream)
                    scan.channels[rec.id] = rec
                elif opcode == Opcode.MESSAGE:
                    scan.messages.append((pos, Message.read(stream, length)))
                else:
                    scan.metadata.append(Metadata.read(stream))
            except Exception as exc:  # a damaged record whose framing is intact
                logger.warning("%s: record at offset %d (opcode 0x%02x) unreadable, skipped: %s",
                               path, pos, opcode, exc)
        else:
            f.seek(body_at + length)
        pos = body_at + length
        scan.good_end = pos
    return scan


def _chunk_data(f, offset: int, length: int) -> bytes:
    """The decompressed, CRC-checked records of the chunk record at `offset`."""
    f.seek(offset + _RECORD_HEAD.size)
    chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(length))))
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise UnsupportedCompressionError(chunk.compression)
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError(f"chunk CRC mismatch: {zlib.crc32(data):#010x} != {chunk.uncompressed_crc:#010x}")
    return data


def _read_chunk(f, offset: int, length: int) -> tuple[list[Channel], list[tuple[int, int, int, bytes]]]:
    """Channels and messages `(log_time, channel_id, publish_time, data)` of a chunk, in file order.

    Message records are unpacked with one struct call each rather than mcap's field-by-field
    stream reader: replay reads every packet of a log through here.
    """
    data = _chunk_data(f, offset, length)
    channels, messages = [], []
    head, msg_head = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    pos, end = 0, len(data)
    while pos < end:
        if pos + _RECORD_HEAD.size > end:
            raise McapError(f"chunk records end mid-header at {pos} of {end}")
        opcode, n = head(data, pos)
        body = pos + _RECORD_HEAD.size
        if body + n > end:
            raise McapError(f"chunk record at {pos} (opcode 0x{opcode:02x}, {n} bytes) overruns the chunk")
        if opcode == _MESSAGE:
            if n < _MESSAGE_HEAD.size:
                raise McapError(f"message record at {pos} is {n} bytes, shorter than its header")
            channel_id, _, log_time, publish_time = msg_head(data, body)
            messages.append((log_time, channel_id, publish_time, data[body + _MESSAGE_HEAD.size:body + n]))
        elif opcode == _CHANNEL:
            channels.append(Channel.read(ReadDataStream(io.BytesIO(data[body:body + n]))))
        pos = body + n
    return channels, messages


def _iter_mcap(path, topics: set[str] | None) -> Iterator[tuple[Channel, int, int, bytes]]:
    """(channel, log_time, publish_time, data) of `topics` (None: all) in log-time order,
    tolerating a cut file. Ties in log time keep file order (as mcap's SeekingReader merges).

    Why not mcap's own `StreamReader(f).records`, which also reads a cut file up to the cut:
    it parses every message field by field (4.2x slower on a demo recording, 60 726 messages,
    measured beside this reader), stops at the first damaged chunk instead of skipping it, and
    yields file order, not log-time order."""
    with open(path, "rb") as f:
        scan = _scan_mcap(f, path)
        if not scan.complete:
            lost = scan.size - scan.good_end
            logger.warning("%s: MCAP has no footer (recorder killed?): %d of %d bytes after offset %d "
                           "lost; reading the %d complete chunks before them",
                           path, lost, scan.size, scan.good_end, len(scan.chunks))
        channels = scan.channels
        all_channels = False
        wanted: dict[int, Channel | None] = {}  # channel id -> channel if its topic is wanted
        unknown_channel = 0

        def channel_of(channel_id: int) -> Channel | None:
            # A chunk that starts earlier in time than one before it in the file may use a
            # channel declared there: then read the declarations of every chunk once.
            nonlocal all_channels
            if channel_id not in channels and not all_channels:
                all_channels = True
                for _, _, off, length in scan.chunks:
                    try:
                        found, _ = _read_chunk(f, off, length)
                    except Exception:
                        continue  # reported when its turn comes
                    channels.update((c.id, c) for c in found)
            return channels.get(channel_id)

        def emit(log_time, channel_id, publish_time, data):
            nonlocal unknown_channel
            if channel_id in wanted:
                return wanted[channel_id]
            channel = channel_of(channel_id)
            if channel is None:
                unknown_channel += 1
                return None
            wanted[channel_id] = channel if topics is None or channel.topic in topics else None
            return wanted[channel_id]

        def chunk_messages(off, length):
            try:
                found, msgs = _read_chunk(f, off, length)
            except Exception as exc:  # McapError, CRC mismatch, zstd/lz4 errors, short reads
                logger.warning("%s: chunk at offset %d (%d bytes) unreadable, skipped: %s", path, off, length, exc)
                return []
            channels.update((c.id, c) for c in found)
            return msgs

        in_file_order = sorted(scan.chunks, key=lambda c: c[2])
        sequential = not scan.messages and all(a[1] <= b[0] for a, b in zip(in_file_order, in_file_order[1:]))
        if sequential:  # the recorder's files: chunks one after another in time
            for _, _, off, length in in_file_order:
                msgs = chunk_messages(off, length)
                msgs.sort(key=_log_time)  # stable: ties keep file order
                for m in msgs:
                    channel = wanted[m[1]] if m[1] in wanted else emit(*m)
                    if channel is not None:
                        yield channel, m[0], m[2], m[3]
        else:
            heap: list[tuple] = [(t0, off, -1, length) for t0, _, off, length in scan.chunks]
            heap += [(msg.log_time, off, 0, (msg.log_time, msg.channel_id, msg.publish_time, msg.data))
                     for off, msg in scan.messages]
            heapq.heapify(heap)
            while heap:
                _, off, index, item = heapq.heappop(heap)
                if index >= 0:
                    channel = emit(*item)
                    if channel is not None:
                        yield channel, item[0], item[2], item[3]
                    continue
                for i, m in enumerate(chunk_messages(off, item)):
                    heapq.heappush(heap, (m[0], off, i, m))
        if unknown_channel:
            logger.warning("%s: %d messages on channels never declared, skipped", path, unknown_channel)


def iter_mcap_raw(path, *, directions: Iterable[str] = ("in",),
                  json_topics: Iterable[str] = ()) -> Iterator[RawPacket | tuple[str, int, dict]]:
    """MAVLink packets recorded on `/mavlink/<direction>` in log-time order (default: received),
    and, read in the same pass, the records of `json_topics` as (topic, log_time_ns, object)."""
    wanted = {}
    for d in directions:
        if d not in RAW_TOPICS:
            raise ValueError(f"direction must be one of {sorted(RAW_TOPICS)}, got {d!r}")
        wanted[RAW_TOPICS[d]] = d
    records = set(json_topics)
    for channel, log_time, publish_time, data in _iter_mcap(path, set(wanted) | records):
        if channel.topic in records:
            yield channel.topic, log_time, json.loads(data)
        else:
            yield RawPacket(wanted[channel.topic], data, log_time, publish_time)


def iter_mcap_records(path, topics: Iterable[str]) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time_ns, decoded object) of JSON channels, in log-time order (one pass)."""
    for channel, log_time, _, data in _iter_mcap(path, set(topics)):
        if channel.message_encoding != MessageEncoding.JSON:
            raise ValueError(f"{path}: topic {channel.topic!r} is {channel.message_encoding!r}, not json")
        yield channel.topic, log_time, json.loads(data)


def iter_mcap_json(path, topic: str) -> Iterator[tuple[int, dict]]:
    """(log_time_ns, decoded object) of a JSON channel, in log-time order."""
    for _, log_time, obj in iter_mcap_records(path, (topic,)):
        yield log_time, obj


def mcap_metadata(path) -> dict[str, dict[str, str]]:
    """Metadata records of an MCAP file by name (a cut file included)."""
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in _scan_mcap(f, path).metadata}


# ---------------------------------------------------------------------------------- .tlog


def _dialect(dialect: str):
    return importlib.import_module(f"pymavlink.dialects.v20.{dialect}")



def _crc_ok(mod, packet: bytes) -> bool | None:
    """True/False if the packet's CRC checks against the dialect, None for an unknown msgid."""
    if packet[0] == 0xFE:
        msgid, body_end = packet[5], len(packet) - 2
    else:
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16
        body_end = len(packet) - 2 - (13 if packet[2] & 0x01 else 0)
    cls = mod.mavlink_map.get(msgid)
    if cls is None:
        return None
    crc = mod.x25crc(packet[1:body_end])
    crc.accumulate(bytes([cls.crc_extra]))
    return crc.crc == struct.unpack_from("<H", packet, body_end)[0]


def _ts_plausible(ts: int, last_ts: int | None) -> bool:
    return last_ts is None or abs(ts - last_ts) <= _TLOG_MAX_GAP_US


def iter_tlog(path, *, dialect: str = "ardupilotmega") -> Iterator[RawPacket]:
    """Packets of a MAVLink .tlog (direction "in"; log and publish time = the record's stamp).

    A record is taken when its timestamp is within 3 days of the last one, its magic byte and
    length fit, and its CRC checks against `dialect` (for a message id the dialect lacks: when
    the next record's header fits as well). Otherwise the bytes are garbage: the reader scans
    forward to the next position whose timestamp, magic and length fit and whose CRC checks
    (a message the dialect knows), and logs a warning. A packet damaged inside (bad CRC) is
    thus skipped as garbage too; `decode` still counts bad CRCs in packets from MCAP files.
    """
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        return
    mod = _dialect(dialect)
    resyncs = skipped = 0
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:

        def header_ok(at: int, last_ts: int | None) -> int | None:
            if at + 8 + 3 > size:
                return None
            if not _ts_plausible(struct.unpack_from(">Q", buf, at)[0], last_ts):
                return None
            n = frame_length(buf, at + 8, size)
            if n is None or at + 8 + n > size:
                return None
            return n

        def plausible(at: int, last_ts: int | None) -> bool:
            # Only a CRC is real evidence: an unknown message id is never a resync point.
            n = header_ok(at, last_ts)
            return n is not None and _crc_ok(mod, bytes(buf[at + 8:at + 8 + n])) is True

        def record_ok(at: int, last_ts: int | None) -> bytes | None:
            n = header_ok(at, last_ts)
            if n is None:
                return None
            packet = bytes(buf[at + 8:at + 8 + n])
            crc = _crc_ok(mod, packet)
            if crc is None and last_ts is not None:
                # unknown message id: trust the framing if the next record's header fits too
                nxt = at + 8 + n
                crc = nxt == size or header_ok(nxt, struct.unpack_from(">Q", buf, at)[0]) is not None
            return packet if crc else None

        pos, last_ts = 0, None
        while pos < size:
            packet = record_ok(pos, last_ts)
            if packet is None:
                start = pos
                pos = start + 1
                while pos < size:
                    # the next candidate is 8 bytes before a magic byte
                    found = _MAGIC.search(buf, pos + 8)
                    if found is None:
                        pos = size
                        break
                    pos = found.start() - 8
                    if plausible(pos, last_ts):
                        break
                    pos += 1
                gap = min(pos, size) - start
                skipped += gap
                resyncs += 1
                if resyncs <= _MAX_RESYNC_WARNINGS:
                    if pos >= size:
                        logger.warning("%s: %d unreadable bytes at offset %d to the end of the file", path, gap, start)
                    else:
                        logger.warning("%s: skipped %d bytes of garbage at offset %d, resynced at %d",
                                       path, gap, start, pos)
                continue
            ts = struct.unpack_from(">Q", buf, pos)[0]
            yield RawPacket("in", packet, ts * 1000, ts * 1000)
            last_ts = ts
            pos += 8 + len(packet)
    if resyncs > _MAX_RESYNC_WARNINGS:
        logger.warning("%s: %d resyncs in all, %d bytes skipped", path, resyncs, skipped)


# ---------------------------------------------------------------------------------- decode


@dataclass
class DecodeStats:
    """Counts from `decode`: packets fed, messages yielded, and what was rejected."""

    packets: int = 0
    messages: int = 0
    bad_crc: int = 0
    bad_data: int = 0
    unknown: int = 0


def _one_frame(p: bytes) -> bool:
    """Whether `p` is exactly one MAVLink v1/v2 frame by its header (the recorder's unit)."""
    n = len(p)
    if n < 8:
        return False
    if p[0] == 0xFE:
        return p[1] + 8 == n
    return p[0] == 0xFD and not p[2] & 0xFE and p[1] + 12 + (13 if p[2] & 0x01 else 0) == n


def decode(packets: Iterable[RawPacket], dialect: str = "ardupilotmega",
           stats: DecodeStats | None = None) -> Iterator[Packet]:
    """A `Packet` (raw packet, pymavlink message) for each packet that decodes; bad ones are
    counted in `stats`.

    A packet that is exactly one frame (every packet our recorder or a .tlog holds) goes
    straight to pymavlink's `decode` (CRC and length checked there), skipping its byte-wise
    framer; anything else is fed to one pymavlink parser (robust parsing). Messages whose id
    the dialect lacks are yielded as pymavlink's `MAVLink_unknown` and counted in `stats.unknown`.
    """
    stats = stats if stats is not None else DecodeStats()
    mod = _dialect(dialect)
    mav = mod.MAVLink(None)
    mav.robust_parsing = True
    mav_decode, error, bad = mav.decode, mod.MAVError, mod.MAVLink_bad_data
    for raw in packets:
        stats.packets += 1
        p = raw.packet
        if _one_frame(p) and mav.buf_len() == 0:
            try:
                msgs = (mav_decode(bytearray(p)),)
            except error as exc:
                msgs = (bad(bytearray(p), exc.message),)
        else:
            msgs = mav.parse_buffer(p) or ()
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "CRC" in str(getattr(msg, "reason", "")):
                    stats.bad_crc += 1
                else:
                    stats.bad_data += 1
                continue
            if kind.startswith("UNKNOWN_"):
                stats.unknown += 1
            stats.messages += 1
            yield Packet(raw, msg)
    if stats.bad_crc or stats.bad_data:
        logger.warning("decode: %d of %d packets rejected (%d bad CRC, %d malformed)",
                       stats.bad_crc + stats.bad_data, stats.packets, stats.bad_crc, stats.bad_data)


def is_mcap(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == MCAP_MAGIC

