"""What a driver hands the core: small frozen records, each with `AgentCore.handle(input, t_ns)`.

The inputs are to the core what the actions (`agent.agentcore.actions`) are to its drivers: the
whole vocabulary between them. Every driver (live, resume, replay, the estimate behind `field`
and `plot`, the in-process test bed) feeds the core with these and nothing else, at its own
time `t_ns`. Which input the core takes in which phase is its table (`agent.agentcore.core`);
one it has no row for raises `CoreError` naming the input and the phase. Named tuples, as the
actions are: a `Telemetry` is built for every received packet.
"""

from __future__ import annotations

from typing import NamedTuple


class Telemetry(NamedTuple):
    """A received MAVLink message (decoded) and its packet's bytes."""

    msg: object
    raw: bytes


class EstimationDone(NamedTuple):
    """The result of a `Submit`ted estimation job (`agent.agentcore.jobs`), and how long the host
    took to run it (ms, for the timing channel; None when not measured)."""

    result: object
    elapsed_ms: float | None = None


class LoggedSurfacing(NamedTuple):
    """A surfacing that did not come through the detector (a glider log's dive, a recorded cycle,
    a test): the detector's `Surfaced` event for it. `onboard_current_en_mps`: the vehicle's own
    current estimate in force during the dive, and `dive` the vehicle's own name for it (a
    glider's dive number), for the forecast skill."""

    surfaced: object
    onboard_current_en_mps: object = None
    dive: int | str | None = None


class RecordedMeasurements(NamedTuple):
    """Direct, time-stamped current measurements (a glider archive's depth-averaged currents):
    (N,) times in seconds, (N, 2) points in ENU metres, (N, 2) currents in m/s, one sigma."""

    time_s: object
    points_en_m: object
    currents_en_mps: object
    std_mps: float


class FleetDiveReceived(NamedTuple):
    """Another vehicle's dive (`agent.core.fleet.FleetDive`), for the estimate (`agentcore.fleet`)."""

    dive: object


class FrameGiven(NamedTuple):
    """The local ENU frame, for input that does not come through the detector (a glider log)."""

    frame: object


class AutopilotSeen(NamedTuple):
    """A message a driver holds back (resume, until it knows what to resume): only what it tells
    of the autopilot's identity is taken; the message itself comes again as `Telemetry`."""

    msg: object


class RecordedPlan(NamedTuple):
    """What recordings of an earlier run say of the plan (resume): its intent (unless a mission
    file gave one), whether that intent already went up, and the uploads made."""

    intended: list | None
    intent_uploaded: bool
    uploads: list


class Tick(NamedTuple):
    """Time passed (timers: mission deadlines and retries, asking the autopilot). `heard_until_ns`
    (the core's clock): everything that arrived before it has been handled; mission deadlines
    pass by it (`MissionClient.poll`). None: the driver is caught up."""

    heard_until_ns: int | None = None


class GoLive(NamedTuple):
    """A rebuilt core carries on with the vehicle: steer unless passive."""


class EndOfLog(NamedTuple):
    """The log ended (replay): a surfacing still being confirmed is decided with the fixes it has."""
