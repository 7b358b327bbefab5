"""Which mission to hand the autopilot after a surfacing (pure).

The operator's intended plan stays unchanged; after each surfacing the agent uploads a copy in
which every NAV_WAYPOINT from the next target on is moved to its compensated aim point, the
legs chained from the surfacing fix (each leg starts where the previous one is predicted to
end), and then sets the autopilot's current item to that next target. Items before the next
target, home (seq 0) and non-waypoint items are kept as planned.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.estimation.compensate import AimPoint, compensate_plan
from agent.core.geo import LocalFrame
from agent.core.plans import MissionItem

NAV_WAYPOINT = 16


@dataclass(frozen=True)
class SteeringPlan:
    items: list[MissionItem]     # the mission to upload (same length and seqs as the intent)
    next_seq: int                # the item to make current after the upload
    aims: list[AimPoint]         # one per moved waypoint
    moved_seqs: list[int]        # their seqs


def waypoint_seqs(items: list[MissionItem]) -> list[int]:
    return [it.seq for it in items if it.seq > 0 and it.command == NAV_WAYPOINT]


def next_target_seq(items: list[MissionItem], current_seq: int) -> int | None:
    """The seq of the waypoint the vehicle heads for next: the current item if it is a waypoint,
    else the first waypoint after it, wrapping to the first waypoint (a looped mission)."""
    seqs = waypoint_seqs(items)
    if not seqs:
        return None
    after = [s for s in seqs if s >= current_seq]
    return after[0] if after else seqs[0]


def plan_after_surfacing(intended: list[MissionItem], current_seq: int, start_en_m, frame: LocalFrame,
                         field, speed_mps: float, accept_radius_m: float = 100.0) -> SteeringPlan | None:
    """The compensated mission to upload after a surfacing at `start_en_m`, or None if no waypoint is left."""
    nxt = next_target_seq(intended, current_seq)
    if nxt is None:
        return None
    seqs = [s for s in waypoint_seqs(intended) if s >= nxt]
    by_seq = {it.seq: it for it in intended}
    targets = frame.to_en_m(np.array([by_seq[s].lat_deg for s in seqs]), np.array([by_seq[s].lon_deg for s in seqs]))
    aims = compensate_plan(field, np.asarray(start_en_m, float), targets, speed_mps, accept_radius_m)
    lat, lon = frame.to_latlon(np.array([a.aim_en_m for a in aims]))
    moved = {s: (float(la), float(lo)) for s, la, lo in zip(seqs, np.atleast_1d(lat), np.atleast_1d(lon))}
    items = [replace(it, lat_deg=moved[it.seq][0], lon_deg=moved[it.seq][1]) if it.seq in moved else it
             for it in intended]
    return SteeringPlan(items, nxt, aims, seqs)
