"""The feed loop: what a recording holds, through one `AgentCore`, on the recording's clock.

Replay, the estimate behind `field` and `plot`, and resume's rebuild all drive a core this one
way. Each item `agent.recording.reader.open_recording` yields goes to the core's entry point for
it at the item's time -- a received packet to `handle`, a frame to `set_frame`, a surfacing to
`handle_surfacing` (a glider's dive or a recorded cycle: the estimation path without the
detector), measurements to `handle_measurements`, another vehicle's dive to
`handle_fleet_dive` -- and the actions it returns to the caller's `ActionRunner`, whose clock
is the recording's own (`Recording.clock_ns`) wherever the driver wants the recording's time
on what it writes. At the end of the log, `finish` decides a
surfacing still being confirmed, unless the stream goes on live (resume).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from agent.agentcore import AgentCore
from agent.detection import Surfaced
from agent.recording.reader import Recording
from agent.recording.records import FleetSurfacing, Frame, Measurements, Packet, Surfacing
from agent.shell.driver import ActionRunner


def surfaced(item: Surfacing) -> Surfaced:
    """The detector's event for a surfacing a log gives (no HDOP or satellite count to say)."""
    ev = Surfaced(item.cycle, item.dr_source, *item.fix_latlon_deg, *item.dr_latlon_deg, math.nan, -1)
    return ev if item.speed_source is None else dataclasses.replace(ev, speed_source=item.speed_source)


def actions(core: AgentCore, item, time_ns: int | None = None) -> list:
    """The core's actions for one item of a recording at the item's time, or at `time_ns` (a
    live link's host clock: bench.onboard); none for a sent packet."""
    kind = type(item)
    t_ns = item.time_ns if time_ns is None else time_ns
    if kind is Packet:
        return core.handle(item.msg, item.raw.packet, t_ns) if item.raw.direction == "in" else []
    if kind is Surfacing:
        return core.handle_surfacing(surfaced(item), t_ns, item.onboard_current_en_mps, dive=item.dive)
    if kind is Frame:
        return core.set_frame(item.frame)
    if kind is Measurements:
        return core.handle_measurements(item.time_s, item.en_m, item.current_en_mps, item.std_mps, t_ns)
    if kind is FleetSurfacing:
        return core.handle_fleet_dive(item.dive, t_ns)
    raise TypeError(f"feed: {type(item).__name__} is no item of a recording")


def feed(core: AgentCore, runner: ActionRunner, recording: Recording, *,
         on_packet: Callable[[Packet], object] | None = None, finish: bool = True) -> None:
    """Drive `core` with every item of `recording` (see the module docstring), its actions run by
    `runner`. `on_packet(packet)` sees every packet after the core has (a sent one only there);
    a true answer ends the feed at once. `finish`: end with the end of the log (replay)."""
    handle, run = core.handle, runner.run
    for item in recording:
        if type(item) is Packet:      # the hot path (every packet of a replay): `actions` inlined
            raw = item.raw
            if raw.direction == "in":
                run(handle(item.msg, raw.packet, raw.log_time_ns))
            if on_packet is not None and on_packet(item):
                return
        else:
            run(actions(core, item))
    if finish:
        run(core.finish(recording.clock_ns()))
