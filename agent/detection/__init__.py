"""Surfacing detection: MAVLink messages in, dive cycles out (see `agent.detection.surfacing`).

Modules: `events` (what it reports), `config` (DetectorConfig), `fixes` (fix validity and
consistency), `cadence` (stream timeouts and outages), `autopilot` (the autopilot's track in
its own NED convention), `deadreckoning` (own DR through the water), `machine` (states and the
transition table), `surfacing` (the detector).
"""

from agent.detection.config import SPEED_SOURCES, DetectorConfig
from agent.detection.events import (
    CycleDropped,
    DiveStarted,
    DrSourceChanged,
    Event,
    FixRejected,
    FixRejections,
    OriginSet,
    Rebooted,
    Surfaced,
)
from agent.detection.machine import (
    TRANSITIONS,
    DetectorError,
    State,
    Transition,
    Trigger,
)
from agent.detection.surfacing import SurfacingDetector

__all__ = [
    "SPEED_SOURCES",
    "TRANSITIONS",
    "CycleDropped",
    "DetectorConfig",
    "DetectorError",
    "DiveStarted",
    "DrSourceChanged",
    "Event",
    "FixRejected",
    "FixRejections",
    "OriginSet",
    "Rebooted",
    "State",
    "Surfaced",
    "SurfacingDetector",
    "Transition",
    "Trigger",
]
