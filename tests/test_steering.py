"""agent.navigation.steering: the compensated mission, checked by flying it with the simulator's physics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.core.geo import LocalFrame
from agent.core.plans import MissionItem, build_mission, home_item
from agent.agentcore.jobs import PlanRequest, plan_after_surfacing
from agent.navigation.steering import next_target_seq
from sim.flows import UniformFlow
from sim.unsteady import TidalEllipse, WithTide
from sim.vehicle import Vehicle, VehicleConfig

FRAME = LocalFrame(-33.8, 151.4)
CURRENT = np.array([0.25, -0.15])
DO_CHANGE_SPEED = 178


class KnownField:
    """The true uniform current, known exactly (zero uncertainty)."""

    def predict(self, points_en_m):
        p = np.atleast_2d(points_en_m)
        return np.tile(CURRENT, (len(p), 1)), np.zeros((len(p), 2, 2))


class KnownTide:
    """A true uniform current with an M2 tide, known exactly at every time (zero uncertainty)."""

    def __init__(self):
        self.flow = WithTide(UniformFlow(*CURRENT), TidalEllipse(0.3, ("M2",)))

    def predict(self, points_en_m, time_s=None):
        p = np.atleast_2d(points_en_m)
        t = np.broadcast_to(0.0 if time_s is None else np.asarray(time_s, float), (len(p),))
        return np.vstack([self.flow.velocity(q[None], float(tq)) for q, tq in zip(p, t)]), np.zeros((len(p), 2, 2))


def mission(points_en_m, with_speed_item=False) -> list[MissionItem]:
    lat, lon = FRAME.to_latlon(np.asarray(points_en_m, float))
    items = build_mission(home_item(-33.8, 151.4, 0.0), [(a, b, -20.0) for a, b in zip(lat, lon)])
    if with_speed_item:   # a DO_CHANGE_SPEED between waypoints 1 and 2, renumbered after it
        speed = MissionItem(2, 2, DO_CHANGE_SPEED, 0, 1, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0)
        items = items[:2] + [speed] + [replace(it, seq=it.seq + 1) for it in items[2:]]
    return items


def en_of(item: MissionItem) -> np.ndarray:
    return FRAME.to_en_m(item.lat_deg, item.lon_deg)[0]


def test_next_target_seq_skips_non_waypoints_and_wraps():
    items = mission([[0, 5000], [5000, 5000], [5000, 0]], with_speed_item=True)   # seqs 1, 3, 4 are waypoints
    assert next_target_seq(items, 0) == 1
    assert next_target_seq(items, 2) == 3
    assert next_target_seq(items, 4) == 4
    assert next_target_seq(items, 9) == 1                 # past the end of a looped mission
    assert next_target_seq(items[:1], 0) is None           # home only


def test_plan_keeps_the_intent_and_moves_only_what_is_ahead():
    intended = mission([[0, 5000], [5000, 5000], [5000, 0]], with_speed_item=True)
    plan = plan_after_surfacing(PlanRequest(intended, 3, FRAME, 1.0, 100.0, 0), np.array([100.0, 4900.0]), KnownField())
    assert plan.next_seq == 3 and plan.moved_seqs == [3, 4]
    assert [it.seq for it in plan.items] == [it.seq for it in intended]
    for before, after in zip(intended, plan.items):
        if after.seq in plan.moved_seqs:
            assert (after.command, after.frame, after.alt_m, after.param1) == \
                   (before.command, before.frame, before.alt_m, before.param1)
            assert np.hypot(*(en_of(after) - en_of(before))) > 500.0     # ~current x 5000 s
        else:
            assert after == before                 # home, the speed item and waypoint 1 untouched
    assert intended[3].lat_deg != plan.items[3].lat_deg    # the intent itself is not modified


@pytest.mark.parametrize("speed_mps", [0.6, 1.0])
def test_flying_the_plan_in_the_true_current_reaches_every_target(speed_mps):
    """Fly the uploaded aims with the simulator's vehicle in the true current: each leg ends
    within the acceptance radius of its intended target (uncompensated: kilometres off)."""
    targets = np.array([[-4000.0, -4000.0], [4000.0, -4000.0], [4000.0, 4000.0]])
    start = np.array([0.0, 0.0])
    plan = plan_after_surfacing(PlanRequest(mission(targets), 1, FRAME, speed_mps, 100.0, 0), start, KnownField())
    aims = np.array([en_of(it) for it in plan.items[1:]])
    cfg = VehicleConfig(speed_mps=speed_mps, accept_radius_m=100.0, dt_s=10.0)
    for fly, label in ((aims, "compensated"), (targets, "uncompensated")):
        veh = Vehicle(UniformFlow(*CURRENT), start, cfg)
        misses = []
        for aim, target in zip(fly, targets):
            veh.reset_dr(veh.true_en_m)                 # a perfect fix at each surfacing
            veh.run_leg(aim)
            misses.append(math.hypot(*(veh.true_en_m - target)))
        if label == "compensated":
            assert max(misses) < 5.0, misses
        else:
            assert min(misses) > 1000.0, misses
    # the predicted drifts are the true ones: current x leg duration
    for a in plan.aims:
        assert np.allclose(a.predicted_drift_en_m, CURRENT * a.duration_s, rtol=1e-6, atol=1e-3)


def test_a_plan_in_a_tide_is_flown_at_the_times_it_was_planned_for():
    """A field that changes in time is integrated along each leg at the times the vehicle flies
    it: the aims, flown from the plan's start time with the simulator's vehicle in the true tidal
    current, reach every target; the same field read at one time only misses by kilometres."""
    targets = np.array([[-4000.0, -4000.0], [4000.0, -4000.0], [4000.0, 4000.0]])
    start, t0 = np.array([0.0, 0.0]), 5 * 3600.0
    field = KnownTide()
    request = PlanRequest(mission(targets), 1, FRAME, 1.0, 100.0, 0)
    timed = plan_after_surfacing(request, start, field, start_time_s=t0)
    frozen = plan_after_surfacing(request, start, field)
    cfg = VehicleConfig(speed_mps=1.0, accept_radius_m=100.0, dt_s=10.0)
    for plan, label in ((timed, "timed"), (frozen, "frozen")):
        veh = Vehicle(field.flow, start, cfg, time_s=t0)
        misses = []
        for item, target in zip(plan.items[1:], targets):
            veh.reset_dr(veh.true_en_m)
            veh.run_leg(en_of(item))
            misses.append(math.hypot(*(veh.true_en_m - target)))
        if label == "timed":
            assert max(misses) < 20.0, misses
        else:
            assert max(misses) > 1000.0, misses
