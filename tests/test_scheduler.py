"""The mission scheduler and the mission client it drives, against the simulated autopilot's mission
server: what the vehicle ends up holding, the commands the scheduler gives, its errors (the fault
tests fly it end to end)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from agent.core.mavlink import mavlink
from agent.core.plans import home_item, waypoint_item, waypoints
from agent.navigation import scheduler as S
from agent.navigation.mission import CurrentSet, MissionClient
from agent.navigation.plan_watch import PlanWatch
from agent.navigation.steering import SteeringPlan
from sim.mission_server import MissionFaults, MissionServer

PLAN = [home_item(-33.8, 151.4, 0.0)] + [waypoint_item(k, -33.8 + 0.01 * k, 151.4, -20.0) for k in (1, 2, 3)]
MOVED = [PLAN[0], PLAN[1], waypoint_item(2, -33.7, 151.5, -20.0), PLAN[3]]


def steering(items, next_seq=2) -> SteeringPlan:
    return SteeringPlan(items, next_seq, [], [])


def latlon(items) -> list[tuple[float, float]]:
    return [(round(it.lat_deg, 6), round(it.lon_deg, 6)) for it in waypoints(items)]


class Vehicle:
    """The autopilot's mission server (system 1, component 1) on the other end of the scheduler's
    client (the companion, 1/191): what the scheduler transmits reaches it, and its answers come
    back as `Heard`, packed and decoded as on a link, until neither side has more to say."""

    def __init__(self, items, faults: MissionFaults = MissionFaults()):
        self.server = MissionServer(1, 1, items[0], faults=faults, rng=np.random.default_rng(0))
        self.server.items = list(items)
        self._companion = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self._autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent: list[str] = []          # the message types the scheduler transmitted

    def _wire(self, enc, msg):
        return enc.decode(bytearray(msg.pack(enc)))

    def exchange(self, s: S.MissionScheduler, out: list, now_s: float) -> list:
        """Carry `out`'s transmissions to the vehicle and its answers back; every other command
        (Note, UploadOutcome, IntentChanged) of the whole exchange, in order."""
        commands = []
        while out:
            replies = []
            for c in out:
                if isinstance(c, S.Transmit):
                    self.sent.append(c.msg.get_type())
                    replies += self.server.handle(self._wire(self._companion, c.msg), now_s)
                else:
                    commands.append(c)
            out = [x for r in replies for x in s.handle(S.Heard(self._wire(self._autopilot, r)), now_s)]
        return commands

    def step(self, s: S.MissionScheduler, event, now_s: float) -> list:
        return self.exchange(s, s.handle(event, now_s), now_s)

    @property
    def plan(self) -> list[tuple[float, float]]:
        return latlon(self.server.items)


def make(**kw) -> S.MissionScheduler:
    return S.MissionScheduler(MissionClient(1, 1, own_system=1, own_component=191), PlanWatch(1, 1, 191), **kw)


def test_first_download_then_verify_upload_and_set_current():
    s, v = make(upload_retries=2, upload_retry_s=2.0), Vehicle(PLAN)
    notes = v.step(s, S.Tick(), 0.0)
    assert v.sent == ["MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST_INT", "MISSION_REQUEST_INT",
                      "MISSION_REQUEST_INT", "MISSION_ACK"]
    assert latlon(s.intended) == latlon(PLAN) and s.op is S.Op.IDLE
    assert [c.text for c in notes] == ["mission downloaded: 3 waypoints are the intended plan"]
    held = s.handle(S.Surfaced(), 1.0)                                  # verify before steering: asked, not answered
    assert [type(c.msg).__name__ for c in held] == ["MAVLink_mission_request_list_message"]
    assert s.handle(S.PlanReady(steering(MOVED), 1.0, version=0), 1.0) == []   # waits for the check
    v.sent.clear()
    out = v.exchange(s, held, 1.2)                                      # our known plan: verified, then steered
    assert v.sent[:1] == ["MISSION_REQUEST_LIST"] and "MISSION_COUNT" in v.sent and v.sent[-1] == "COMMAND_LONG"
    (landed,) = [c for c in out if isinstance(c, S.UploadOutcome)]
    assert landed.ok and landed.attempt == 1 and s.op is S.Op.IDLE
    assert v.plan == latlon(MOVED) and v.server.current_seq == 2       # what the vehicle holds now


def test_retries_back_off_then_give_up_after_the_set_number():
    s, v = make(upload_retries=1, upload_retry_s=2.0), Vehicle(PLAN, MissionFaults(nack=1.0))
    v.step(s, S.Tick(), 0.0)                                            # known and verified
    out = v.step(s, S.PlanReady(steering(MOVED), 5.0, version=0), 5.0)
    (fail,) = [c for c in out if isinstance(c, S.UploadOutcome)]        # the vehicle cannot store it
    assert not fail.ok and not fail.gave_up and fail.attempt == 1 and "MAV_MISSION_ERROR" in fail.reason
    assert any(isinstance(c, S.Note) and c.level == logging.WARNING and "retrying in 2 s" in c.text for c in out)
    v.sent.clear()
    assert v.step(s, S.Tick(), 6.9) == [] and v.sent == []              # not before the back-off (2 s)
    out = v.step(s, S.Tick(), 7.0)
    assert v.sent[0] == "MISSION_REQUEST_LIST" and v.sent.index("MISSION_COUNT") > 0   # verified again first
    (gave,) = [c for c in out if isinstance(c, S.UploadOutcome)]
    assert gave.gave_up and gave.attempt == 2
    assert any(isinstance(c, S.Note) and "abandoned after 2 attempt(s)" in c.text for c in out)
    assert v.plan == latlon(PLAN)                                        # a refused upload leaves the old plan


def test_a_plan_for_a_replaced_intent_is_dropped():
    s, v = make(), Vehicle(PLAN)
    v.step(s, S.Tick(), 0.0)
    other = PLAN[:2] + [waypoint_item(2, -30.0, 150.0, -20.0)]
    v.server.items = list(other)                                        # an operator's plan lands meanwhile
    out = v.step(s, S.Surfaced(), 1.0)
    assert any(isinstance(c, S.IntentChanged) and c.version == 1 for c in out)
    assert latlon(s.intended) == latlon(other)
    v.sent.clear()
    assert v.step(s, S.PlanReady(steering(PLAN), 1.0, version=0), 1.2) == []   # made for the old intent
    assert v.sent == [] and v.plan == latlon(other)


def test_an_event_the_table_does_not_name_raises_naming_event_and_state():
    s = make()
    with pytest.raises(S.SchedulerError, match="mission scheduler: event CurrentSet has no transition from state IDLE"):
        s.handle(CurrentSet(1), 0.0)
