"""What a recording yields (`agent.recording.reader.open_recording`): one stream of items in
time order, each with the time it happened on the recording's clock (`time_ns`, None for an
item that has no time of its own).

- `Packet`: one MAVLink packet as it crossed the link (`raw`) and its decoded message.
- `Frame`: the local frame the items after it are in (a log without MAVLink states its own).
- `Surfacing`: a dive that ended in a surfacing fix, as a log gives it (no detector).
- `Measurements`: direct, time-stamped current measurements.
- `FleetSurfacing`: another vehicle's dive, where the recording's core took it in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.core.records import Cycle


class RawPacket(NamedTuple):
    """One MAVLink packet as it crossed the link, with host (log) and autopilot (publish) time.

    A named tuple: one is made for every packet a replay reads (a frozen dataclass costs 2-3x more)."""

    direction: str
    packet: bytes
    log_time_ns: int
    publish_time_ns: int


class Packet(NamedTuple):
    """A packet and its decoded pymavlink message (`for raw, msg in ...` unpacks it)."""

    raw: RawPacket
    msg: Any

    @property
    def time_ns(self) -> int:
        return self.raw.log_time_ns


@dataclass(frozen=True)
class Frame:
    """The local ENU frame of the items that follow."""

    frame: LocalFrame
    time_ns: None = None


@dataclass(frozen=True)
class Surfacing:
    """A dive the log already cut out: its `Cycle`, the surfacing fix and the dead-reckoned
    position there, which dead reckoning it used (`dr_source`) and, where the log says, which
    speed (`speed_source`), the vehicle's own current forecast for it and its own name for it."""

    time_ns: int
    cycle: Cycle
    dr_source: str
    fix_latlon_deg: tuple[float, float]
    dr_latlon_deg: tuple[float, float]
    speed_source: str | None = None
    onboard_current_en_mps: np.ndarray | None = None
    dive: int | str | None = None


@dataclass(frozen=True)
class Measurements:
    """Current measurements (m/s, east/north) at points (m, in the frame) and times (s), with
    their one-sigma error."""

    time_ns: int
    time_s: np.ndarray
    en_m: np.ndarray
    current_en_mps: np.ndarray
    std_mps: float


@dataclass(frozen=True)
class FleetSurfacing:
    """Another vehicle's dive (`/driftnav/fleet`) at the time the recording's core took it in."""

    time_ns: int
    dive: FleetDive


Item = Packet | Frame | Surfacing | Measurements | FleetSurfacing
