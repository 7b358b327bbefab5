"""MAVLink facts the whole project shares: the dialect, who is who, and how long a frame is.

Importing this module selects MAVLink 2 for pymavlink (it reads `MAVLINK20` when its dialects
are first loaded), so every other module gets `mavlink` from here, never sets it itself.
"""

from __future__ import annotations

import os
import stat

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191: the agent's own component id
MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1_BYTES = 6
HEADER_V2_BYTES = 10
CRC_BYTES = 2
SIGNATURE_BYTES = 13
INCOMPAT_SIGNED = 0x01


def is_autopilot_heartbeat(msg) -> bool:
    """A HEARTBEAT from a flight controller (not a ground station, companion or 'invalid' autopilot)."""
    return (msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            and msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER))


def frame_length(buf, at: int = 0, end: int | None = None) -> int | None:
    """Bytes of the MAVLink frame starting at `buf[at]`: None without a magic byte there or
    with its header cut off before `end` (the frame itself may still run past `end`)."""
    end = len(buf) if end is None else end
    if at + 3 > end:
        return None
    magic = buf[at]
    if magic == MAGIC_V1:
        return buf[at + 1] + HEADER_V1_BYTES + CRC_BYTES
    if magic == MAGIC_V2:
        signed = buf[at + 2] & INCOMPAT_SIGNED
        return buf[at + 1] + HEADER_V2_BYTES + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)
    return None


def signing_key(raw: bytes, mode: int, name: str) -> bytes:
    """A MAVLink 2 signing key from a key file's bytes and st_mode: 32 raw bytes, or 64 hex
    characters (whitespace ignored). A key file that other users can read or write is refused:
    whoever has the key can steer."""
    if mode & (stat.S_IRGRP | stat.S_IROTH | stat.S_IWGRP | stat.S_IWOTH):
        raise PermissionError(f"signing key {name}: readable or writable by group/others "
                              f"(mode {stat.filemode(mode)}); run: chmod 600 {name}")
    if len(raw) == 32:
        return raw
    text = b"".join(raw.split())
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key {name}: expected 32 raw bytes or 64 hex characters, got {len(raw)} bytes")
