"""The mission scheduler alone: its table, its commands, its errors (the fault tests fly it end to end)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from agent.core.plans import home_item, waypoint_item
from agent.navigation import scheduler as S
from agent.navigation.mission import CurrentSet, DownloadComplete, OperationFailed, UploadComplete
from agent.navigation.plan_watch import PlanWatch
from agent.navigation.steering import SteeringPlan

PLAN = [home_item(-33.8, 151.4, 0.0)] + [waypoint_item(k, -33.8 + 0.01 * k, 151.4, -20.0) for k in (1, 2, 3)]


def steering(items, next_seq=2) -> SteeringPlan:
    return SteeringPlan(items, next_seq, [], [])


def make(**kw) -> S.MissionScheduler:
    return S.MissionScheduler(PlanWatch(1, 1, 191), **kw)


def kinds(out) -> list[str]:
    return [type(c).__name__ for c in out]


def test_first_download_then_verify_upload_and_set_current():
    s = make(upload_retries=2, upload_retry_s=2.0)
    assert kinds(s.handle(S.Tick(), 0.0)) == ["StartDownload"] and s.op is S.Op.DOWNLOAD
    out = s.handle(DownloadComplete(PLAN), 0.1)
    assert s.intended == PLAN and "Note" in kinds(out) and s.op is S.Op.IDLE
    moved = [PLAN[0], PLAN[1], waypoint_item(2, -33.7, 151.5, -20.0), PLAN[3]]
    assert kinds(s.handle(S.Surfaced(), 1.0)) == ["StartDownload"]          # verify before steering
    s.handle(S.PlanReady(steering(moved), 1.0, version=0), 1.0)            # waits for the check
    out = s.handle(DownloadComplete(PLAN), 1.2)                             # our known plan: verified
    assert isinstance(out[-1], S.StartUpload) and out[-1].items == moved
    out = s.handle(UploadComplete(len(moved)), 1.5)
    assert out == [S.StartSetCurrent(2)] and s.op is S.Op.SET_CURRENT
    out = s.handle(CurrentSet(2), 1.6)
    assert any(isinstance(c, S.UploadOutcome) and c.ok and c.attempt == 1 for c in out) and s.op is S.Op.IDLE


def test_retries_back_off_then_give_up_after_the_set_number():
    s = make(upload_retries=1, upload_retry_s=2.0)
    s.handle(S.Tick(), 0.0)
    s.handle(DownloadComplete(PLAN), 0.1)                                   # known and verified
    out = s.handle(S.PlanReady(steering(PLAN), 5.0, version=0), 5.0)
    assert kinds(out) == ["StartUpload"]
    out = s.handle(OperationFailed("upload", "MAV_MISSION_ERROR", transient=True), 6.0)
    fail = [c for c in out if isinstance(c, S.UploadOutcome)][0]
    assert not fail.ok and not fail.gave_up and fail.attempt == 1
    assert any(isinstance(c, S.Note) and c.level == logging.WARNING and "retrying in 2 s" in c.text for c in out)
    assert kinds(s.handle(S.Tick(), 7.0)) == []                            # not before the back-off
    assert kinds(s.handle(S.Tick(), 8.0)) == ["StartDownload"]             # verified again first
    out = s.handle(DownloadComplete(PLAN), 8.1)
    assert kinds(out)[-1] == "StartUpload"
    out = s.handle(OperationFailed("upload", "MAV_MISSION_ERROR", transient=True), 9.0)
    gave = [c for c in out if isinstance(c, S.UploadOutcome)][0]
    assert gave.gave_up and gave.attempt == 2
    assert any(isinstance(c, S.Note) and "abandoned after 2 attempt(s)" in c.text for c in out)


def test_a_plan_for_a_replaced_intent_is_dropped():
    s = make()
    s.handle(S.Tick(), 0.0)
    s.handle(DownloadComplete(PLAN), 0.1)
    other = PLAN[:2] + [waypoint_item(2, -30.0, 150.0, -20.0)]
    s.handle(S.Surfaced(), 1.0)
    out = s.handle(DownloadComplete(other), 1.1)                           # an operator's plan
    assert any(isinstance(c, S.IntentChanged) and c.version == 1 for c in out) and s.intended == other
    assert s.handle(S.PlanReady(steering(PLAN), 1.0, version=0), 1.2) == []   # made for the old intent


def test_an_event_the_table_does_not_name_raises_naming_event_and_state():
    s = make()
    with pytest.raises(S.SchedulerError, match="mission scheduler: event CurrentSet has no transition from state IDLE"):
        s.handle(CurrentSet(1), 0.0)
    assert np.isfinite(0.0)
