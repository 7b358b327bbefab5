"""Names a recording is read and written by: its formats and its MCAP encodings (after mcap's
`well_known`), so no reader or writer spells them as string literals of its own."""

from __future__ import annotations

MCAP_MAGIC = b"\x89MCAP0\r\n"


class Format:
    """What `agent.recording.reader.open_recording` found a path to hold."""

    MCAP = "mcap"              # our recordings: one MCAP file, the parts of a session, or their folder
    TLOG = "tlog"              # a MAVLink telemetry log ([8-byte big-endian Unix µs][packet] records)
    SEAGLIDER = "seaglider"    # Seaglider basestation NetCDF, one file per dive
    SLOCUM = "slocum"          # Slocum binary logs (dbd/sbd/tbd ...) and their `cac` sensor-list caches
    IOOS = "ioos"              # IOOS Glider DAC profiles (NetCDF) with depth-averaged currents
    MAVLINK = "mavlink"        # the user's name for either MAVLink format (`--format mavlink`)


GLIDER_FORMATS = (Format.SEAGLIDER, Format.SLOCUM, Format.IOOS)


class MessageEncoding:
    """MCAP channel message encodings."""

    JSON = "json"              # the decoded channels
    MAVLINK2 = "mavlink2"      # the raw channels: the packet bytes as they crossed the link


class SchemaEncoding:
    """MCAP schema encodings."""

    JSONSCHEMA = "jsonschema"
