"""What a file is, from its content: so a replay of something that is not a recording is refused
with what it is, instead of replaying nothing.

`describe(path)` names the content ("an MCAP file with channels /mavlink/in, ...", "a MAVLink
telemetry log", "an empty file", "text starting 'hello'", "binary data (PNG image)");
`check_recording(path)` is the one place that decides what a path is (`agent.recording.reader`
opens it by that): a glider log (`agent.recording.gliders.detect_format`), or received MAVLink
this project can replay -- an MCAP with a `/mavlink/in` channel (or recorded cycles), a
directory of such MCAP files, or a MAVLink telemetry log (.tlog: [8-byte big-endian Unix µs]
[MAVLink packet] records, the format pymavlink, MAVProxy and QGroundControl write) -- and
raises `NotARecording` for anything else. Only the head of a file is read, except for an MCAP,
whose channel records are read up to the first MAVLink one (or the whole file, for one that
has none).
"""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel
from mcap.stream_reader import StreamReader

from agent.core.mavlink import frame_length, mavlink
from agent.recording.channels import TOPIC_CYCLE
from agent.recording.exceptions import NotARecording, UnknownFormat
from agent.recording.gliders import detect_format
from agent.recording.recorder import RAW_TOPICS
from agent.recording.well_known import GLIDER_FORMATS, MCAP_MAGIC, Format

HEAD_BYTES = 64 * 1024
MIN_MAVLINK_FRAMES = 3         # consecutive CRC-valid frames at the start: random bytes never have 3
OUR_PREFIXES = ("/mavlink/", "/driftnav/")
_SHOWN_TOPICS = 5
_TLOG_STAMP = struct.Struct(">Q")
_TLOG_MIN_US, _TLOG_MAX_US = 946_684_800 * 10**6, 4_102_444_800 * 10**6   # years 2000 .. 2100
# Other formats people point a replay at by mistake, by their leading bytes.
_MAGICS = ((b"\x89PNG", "PNG image"), (b"\x1f\x8b", "gzip data"), (b"PK\x03\x04", "zip archive"),
           (b"%PDF", "PDF document"), (b"\x7fELF", "ELF executable"), (b"\x28\xb5\x2f\xfd", "zstd data"),
           (b"BZh", "bzip2 data"), (b"SQLite format 3", "SQLite database"), (b"\xff\xd8\xff", "JPEG image"),
           (b"#ROSBAG", "ROS 1 bag"), (b"\x04\x22\x4d\x18", "lz4 data"))


def _mcap_topics(path: Path) -> list[str]:
    """Topics of an MCAP's channels: from its summary when it has one, else by streaming its
    records (through chunks) up to the first of ours, or up to a cut."""
    topics: list[str] = []
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
            if summary is not None and summary.channels:
                return sorted({c.topic for c in summary.channels.values()})
        except (McapError, struct.error, ValueError, EOFError, OSError):
            pass
        f.seek(0)
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel) and rec.topic not in topics:
                    topics.append(rec.topic)
                    if rec.topic == RAW_TOPICS["in"]:
                        break
        except (McapError, struct.error, ValueError, EOFError):
            pass                        # a cut file: what came before the cut counts
    return topics


def _topic_list(topics: list[str]) -> str:
    shown = ", ".join(topics[:_SHOWN_TOPICS])
    return shown + (f" and {len(topics) - _SHOWN_TOPICS} more" if len(topics) > _SHOWN_TOPICS else "")


def _frame_ok(packet: bytes) -> bool:
    """A whole MAVLink 1 or 2 frame of a message this dialect knows, with a matching CRC."""
    if packet[0] == 0xFE:
        msgid, body_end = packet[5], len(packet) - 2
    else:
        if len(packet) < 12:
            return False
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16
        body_end = len(packet) - 2 - (13 if packet[2] & 0x01 else 0)
    cls = mavlink.mavlink_map.get(msgid)
    if body_end < 6:
        return False
    if cls is None:
        return True             # another dialect's message: its framing (checked by the caller) must do
    crc = mavlink.x25crc(packet[1:body_end])
    crc.accumulate(bytes([cls.crc_extra]))
    return crc.crc == struct.unpack_from("<H", packet, body_end)[0]


def _mavlink_frames(head: bytes, stamped: bool) -> int:
    """Consecutive valid frames from the start of `head`: bare, or each after an 8-byte .tlog
    timestamp (`stamped`). Stops at the first thing that is not one."""
    n, at, skip = 0, 0, 8 if stamped else 0
    while True:
        if stamped and (len(head) < at + 8 or not _TLOG_MIN_US <= _TLOG_STAMP.unpack_from(head, at)[0] <= _TLOG_MAX_US):
            return n
        length = frame_length(head, at + skip)
        if length is None or at + skip + length > len(head) or not _frame_ok(head[at + skip:at + skip + length]):
            return n
        n += 1
        at += skip + length


def _is_mavlink(head: bytes, stamped: bool) -> bool:
    """At least MIN_MAVLINK_FRAMES valid frames from the start (or the whole head, if shorter)."""
    n = _mavlink_frames(head, stamped)
    return n >= MIN_MAVLINK_FRAMES or (n >= 1 and len(head) < HEAD_BYTES and _consumed(head, stamped, n))


def _consumed(head: bytes, stamped: bool, n: int) -> bool:
    """The n frames found are all of `head` (a tiny but valid log)."""
    at, skip = 0, 8 if stamped else 0
    for _ in range(n):
        at += skip + frame_length(head, at + skip)
    return at == len(head)


def _text_head(head: bytes) -> str | None:
    """The first line of `head` if it reads as text, else None."""
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:       # not just a character cut at the end of the head
            return None
        text = head[:exc.start].decode("utf-8")
    if not text or sum(c.isprintable() or c in "\r\n\t" for c in text) < 0.95 * len(text):
        return None
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line[:40] + ("..." if len(line) > 40 else "")


def describe(path) -> str:
    """What `path` holds, in a few words (see the module docstring)."""
    path = Path(path)
    if path.is_dir():
        mcaps = sorted(path.glob("*.mcap"))
        return f"a directory with {len(mcaps)} MCAP file(s)" if mcaps else "a directory without MCAP files"
    with open(path, "rb") as f:
        head = f.read(HEAD_BYTES)
    if not head:
        return "an empty file"
    if head.startswith(MCAP_MAGIC):
        topics = _mcap_topics(path)
        return f"an MCAP file with channels {_topic_list(topics)}" if topics else "an MCAP file with no channels"
    if _is_mavlink(head, stamped=True):
        return "a MAVLink telemetry log"
    if _is_mavlink(head, stamped=False):
        return "MAVLink packets without .tlog timestamps"
    for magic, name in _MAGICS:
        if head.startswith(magic):
            return f"binary data ({name})"
    line = _text_head(head)
    if line is not None:
        return f"text starting {line!r}" if line else "blank text"
    return f"binary data ({path.stat().st_size} bytes starting {head[:8].hex(' ')})"


def check_recording(path, *, format: str | None = None) -> str:
    """The `Format` of what `path` holds if replay can read it (see the module docstring); else
    NotARecording (or FileNotFoundError) with one line saying what it is instead. A glider
    `format` named by the user is not second-guessed (its reader checks the files);
    `Format.MAVLINK` skips the glider formats; any other name is an UnknownFormat."""
    path = Path(path)
    if format not in (None, Format.MAVLINK, *GLIDER_FORMATS):
        raise UnknownFormat(f"format {format!r}: expected {Format.MAVLINK!r} or one of {GLIDER_FORMATS}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or directory")
    if format in GLIDER_FORMATS:
        return format
    if format is None and (glider := detect_format(path)) is not None:   # a glider mission
        return glider
    if path.is_dir():
        mcaps = sorted(path.glob("*.mcap"))
        if not mcaps:
            inside = [(sub, kind) for sub in sorted(path.iterdir()) if sub.is_dir() and (kind := detect_format(sub))]
            hint = "".join(f"; {sub} holds {kind} files: replay that" for sub, kind in inside[:1])
            raise NotARecording(f"{path}: a directory without MCAP recordings or glider logs{hint}")
        for f in mcaps:
            check_recording(f, format=Format.MAVLINK)
        return Format.MCAP
    with open(path, "rb") as f:
        head = f.read(HEAD_BYTES)
    if head.startswith(MCAP_MAGIC):
        topics = _mcap_topics(path)
        if RAW_TOPICS["in"] in topics or TOPIC_CYCLE in topics:   # raw MAVLink, or recorded cycles
            return Format.MCAP
        ours = [t for t in topics if t.startswith(OUR_PREFIXES)]
        holds = _topic_list(topics) if topics else "no channels"
        if ours:
            raise NotARecording(f"{path}: MCAP without received MAVLink ({RAW_TOPICS['in']}): it holds {holds}")
        raise NotARecording(f"{path}: MCAP without driftnav/MAVLink channels: it holds {holds}")
    if _is_mavlink(head, stamped=True):
        return Format.TLOG
    raise NotARecording(f"{path}: not MCAP or MAVLink: {describe(path)}")
