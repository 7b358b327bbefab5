"""Surfacing detection: MAVLink messages in, dive cycles out (see `agent.detection.surfacing`).

Modules: `events` (what it reports), `config` (DetectorConfig), `machine` (states and the
transition table), `surfacing` (the detector: its message handlers and the table's actions), and
the helpers that compute facts, each owning its own state: `inputs` (field readers, the boot
clock, the EKF status, the streams' stamps), `origin` (the EKF origin and the agent's frame),
`fixes` (fix validity and consistency), `depth`, `cadence` (stream timeouts and outages),
`drsource` (which DR a dive uses and its track), `autopilot` (the autopilot's track in its own
NED convention), `deadreckoning` (own DR through the water), `cycles` (a track's checks).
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
