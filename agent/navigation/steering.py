"""Which mission to hand the autopilot after a surfacing (pure mission editing).

The operator's intended plan stays unchanged; after each surfacing the agent uploads a copy in
which every NAV_WAYPOINT from the next target on is moved to its compensated aim point (legs
chained from the surfacing fix, computed by `agent.estimation.compensate`), and then sets the
autopilot's current item to that next target. Items before the next target, home (seq 0) and
non-waypoint items are kept as planned. This module picks the targets and writes the aims
back; the core composes it with the compensation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.core.geo import LocalFrame
from agent.core.plans import MissionItem, waypoints


@dataclass(frozen=True)
class Targets:
    """The waypoints still to fly: their seqs from the next target on, and where they are."""

    next_seq: int
    seqs: list[int]
    targets_en_m: np.ndarray     # (len(seqs), 2)


@dataclass(frozen=True)
class SteeringPlan:
    items: list[MissionItem]     # the mission to upload (same length and seqs as the intent)
    next_seq: int                # the item to make current after the upload
    aims: list                   # one AimPoint per moved waypoint
    moved_seqs: list[int]        # their seqs


def waypoint_seqs(items: list[MissionItem]) -> list[int]:
    return [it.seq for it in waypoints(items)]


def next_target_seq(items: list[MissionItem], current_seq: int) -> int | None:
    """The seq of the waypoint the vehicle heads for next: the current item if it is a waypoint,
    else the first waypoint after it, wrapping to the first waypoint (a looped mission)."""
    seqs = waypoint_seqs(items)
    if not seqs:
        return None
    after = [s for s in seqs if s >= current_seq]
    return after[0] if after else seqs[0]


def remaining_targets(intended: list[MissionItem], current_seq: int, frame: LocalFrame) -> Targets | None:
    """The waypoints from the next target on, in the local frame; None if no waypoint is left."""
    nxt = next_target_seq(intended, current_seq)
    if nxt is None:
        return None
    seqs = [s for s in waypoint_seqs(intended) if s >= nxt]
    by_seq = {it.seq: it for it in intended}
    en = frame.to_en_m(np.array([by_seq[s].lat_deg for s in seqs]), np.array([by_seq[s].lon_deg for s in seqs]))
    return Targets(nxt, seqs, np.asarray(en, float).reshape(-1, 2))


def steering_plan(intended: list[MissionItem], targets: Targets, aims: list, frame: LocalFrame) -> SteeringPlan:
    """The intended mission with each remaining waypoint moved to its aim point (`aims[k].aim_en_m`)."""
    lat, lon = frame.to_latlon(np.array([a.aim_en_m for a in aims]).reshape(-1, 2))
    moved = {s: (float(la), float(lo)) for s, la, lo in zip(targets.seqs, np.atleast_1d(lat), np.atleast_1d(lon))}
    items = [replace(it, lat_deg=moved[it.seq][0], lon_deg=moved[it.seq][1]) if it.seq in moved else it
             for it in intended]
    return SteeringPlan(items, targets.next_seq, list(aims), list(targets.seqs))
