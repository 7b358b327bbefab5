"""What the simulated vehicle announces: one small record per event, STATUSTEXT-ready."""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.mavlink import mavlink


@dataclass(frozen=True)
class Event:
    """Something the autopilot announces: `kind` plus a STATUSTEXT-ready `text`."""

    kind: str
    time_s: float
    text: str = ""
    severity: int = mavlink.MAV_SEVERITY_INFO
    seq: int = -1          # mission item, for "reached"
    next_seq: int = -1
