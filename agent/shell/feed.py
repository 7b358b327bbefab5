"""The feed loop: what a recording holds, through one `AgentCore`, on the recording's clock.

Replay, the estimate behind `field` and `plot`, and resume's rebuild all drive a core this one
way. Each item `agent.recording.reader.open_recording` yields becomes the core's input for it
(`agent.agentcore.inputs`), handed in at the item's time -- a received packet as `Telemetry`,
a frame as `FrameGiven`, a surfacing as `LoggedSurfacing` (a glider's dive or a recorded cycle:
the estimation path without the detector), measurements as `RecordedMeasurements`, another
vehicle's dive as `FleetDiveReceived` -- and the actions it returns go to the caller's
`ActionRunner`, whose clock is the recording's own (`Recording.clock_ns`) wherever the driver
wants the recording's time on what it writes. At the end of the log, `EndOfLog` decides a
surfacing still being confirmed, unless the stream goes on live (resume).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from agent.agentcore import AgentCore
from agent.agentcore.inputs import (EndOfLog, FleetDiveReceived, FrameGiven, LoggedSurfacing, RecordedMeasurements,
                                    Telemetry)
from agent.detection import Surfaced
from agent.recording.reader import Recording
from agent.recording.records import FleetSurfacing, Frame, Measurements, Packet, Surfacing
from agent.shell.driver import ActionRunner


def surfaced(item: Surfacing) -> Surfaced:
    """The detector's event for a surfacing a log gives (no HDOP or satellite count to say)."""
    ev = Surfaced(item.cycle, item.dr_source, *item.fix_latlon_deg, *item.dr_latlon_deg, math.nan, -1)
    return ev if item.speed_source is None else dataclasses.replace(ev, speed_source=item.speed_source)


def core_input(item):
    """The core's input for one item of a recording (None for a sent packet: the core hears only
    what it received)."""
    kind = type(item)
    if kind is Packet:
        return Telemetry(item.msg, item.raw.packet) if item.raw.direction == "in" else None
    if kind is Surfacing:
        return LoggedSurfacing(surfaced(item), item.onboard_current_en_mps, item.dive)
    if kind is Frame:
        return FrameGiven(item.frame)
    if kind is Measurements:
        return RecordedMeasurements(item.time_s, item.en_m, item.current_en_mps, item.std_mps)
    if kind is FleetSurfacing:
        return FleetDiveReceived(item.dive)
    raise TypeError(f"feed: {type(item).__name__} is no item of a recording")


def feed(core: AgentCore, runner: ActionRunner, recording: Recording, *,
         on_packet: Callable[[Packet], object] | None = None, finish: bool = True) -> None:
    """Drive `core` with every item of `recording` (see the module docstring), its actions run by
    `runner`. `on_packet(packet)` sees every packet after the core has (a sent one only there);
    a true answer ends the feed at once. `finish`: end with the end of the log (replay)."""
    handle, run = core.handle, runner.run
    for item in recording:
        if type(item) is Packet:      # the hot path (every packet of a replay): `core_input` inlined
            raw = item.raw
            if raw.direction == "in":
                run(handle(Telemetry(item.msg, raw.packet), raw.log_time_ns))
            if on_packet is not None and on_packet(item):
                return
        else:   # a frame has no time of its own: the recording's clock
            run(handle(core_input(item), recording.clock_ns() if item.time_ns is None else item.time_ns))
    if finish:
        run(handle(EndOfLog(), recording.clock_ns()))
