"""Who changed the vehicle's plan: the agent's own uploads told from an operator's (pure).

The vehicle holds one plan. The mission protocol has no author field and ArduPilot streams no
plan id, so `PlanWatch` infers a change by someone else from the traffic and from downloads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.mavlink import mavlink
from agent.core.plans import NON_LOCATION_COMMANDS, MissionItem

POSITION_TOL_DEG = 1e-5     # float32 degrees (legacy MISSION_ITEM) are this exact at |lon| 180
_ALT_TOL_M = 1e-3


def _same_value(a: float, b: float, tol: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= tol


def same_plan(a: list[MissionItem] | None, b: list[MissionItem] | None) -> bool:
    """Whether the vehicle would hold the same plan: item 0 (home, the vehicle's own on download)
    and the `current` flag are ignored; positions compared to `POSITION_TOL_DEG`, the other
    parameters as the float32 the wire carries."""
    if a is None or b is None or len(a) != len(b):
        return False
    for x, y in zip(a[1:], b[1:]):
        if (x.frame, x.command, x.autocontinue) != (y.frame, y.command, y.autocontinue):
            return False
        for p, q in zip(np.float32([x.param1, x.param2, x.param3, x.param4]),
                        np.float32([y.param1, y.param2, y.param3, y.param4])):
            if not _same_value(float(p), float(q), 0.0):
                return False
        tol = POSITION_TOL_DEG if x.command not in NON_LOCATION_COMMANDS else 0.5
        if not (_same_value(x.lat_deg, y.lat_deg, tol) and _same_value(x.lon_deg, y.lon_deg, tol)
                and _same_value(x.alt_m, y.alt_m, _ALT_TOL_M + 1e-6 * abs(x.alt_m))):
            return False
    return True


@dataclass(frozen=True)
class ChangeSign:
    """Something on the link says another peer may have changed the vehicle's plan."""

    kind: str       # "foreign_ack" | "foreign_upload" | "total"
    text: str


class PlanWatch:
    """Tells an operator's new plan from the agent's own uploads (pure, like `MissionClient`).

    The vehicle holds one plan; `known` is the plan it is believed to hold (the first download,
    then every upload of the agent the vehicle accepted). The mission protocol has no author
    field and ArduPilot streams no plan id (its MISSION_CURRENT carries seq, total, state, mode),
    so a change by someone else is noticed in three ways:

    1. `handle(msg)` on every message from the autopilot returns a `ChangeSign` (and sets
       `check`) for a MISSION_ACK ACCEPTED or a MISSION_REQUEST(_INT) the autopilot addresses to
       another peer (its upload or clear: seen when a router shares the traffic), or a
       MISSION_CURRENT whose `total` differs from the known plan's (and from the upload in
       flight). ArduPilot's "Flight plan received" text goes only to the uploader's link and
       ArduSub sends no "mission changed" text, so neither is relied on.
    2. The shell downloads the plan whenever `check` is set, and before every compensated
       upload: nothing is uploaded over a plan not verified to be the agent's own.
    3. `classify(items)` of that download: "first" (nothing known yet), "own" (the known plan or
       one of the agent's recent uploads, accepted or not: a lost final ACK leaves the vehicle
       with the agent's plan) or "operator" (anything else: the operator's new intent). Either
       way `known` becomes the download and `check` is cleared.
    """

    def __init__(self, target_system: int, own_system: int, own_component: int,
                 mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION, memory: int = 4):
        self.target_system = target_system
        self.own = (own_system, own_component)
        self.mission_type = mission_type
        self.known: list[MissionItem] | None = None
        self.check: str | None = None
        self.uploading: list[MissionItem] | None = None
        self._recent: list[list[MissionItem]] = []
        self._memory = memory
        self._flagged_total: int | None = None

    @staticmethod
    def _total(items: list[MissionItem]) -> int:
        return max(len(items) - 1, 0)

    def request(self, reason: str) -> None:
        """Ask for a check (e.g. at a surfacing); the first pending reason is kept."""
        if self.check is None:
            self.check = reason

    def own_upload_started(self, items: list[MissionItem]) -> None:
        self.uploading = list(items)
        self._recent = (self._recent + [list(items)])[-self._memory:]

    def own_upload_finished(self, accepted: bool) -> None:
        if accepted and self.uploading is not None:
            self.known = self.uploading
            self._flagged_total = None
        self.uploading = None

    def handle(self, msg) -> ChangeSign | None:
        if msg.get_srcSystem() != self.target_system:
            return None
        kind = msg.get_type()
        sign = None
        if kind in ("MISSION_ACK", "MISSION_REQUEST", "MISSION_REQUEST_INT"):
            to = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
            if to[0] == 0 or to == self.own or getattr(msg, "mission_type", 0) != self.mission_type:
                return None
            if kind == "MISSION_ACK" and msg.type == mavlink.MAV_MISSION_ACCEPTED:
                sign = ChangeSign("foreign_ack", f"the autopilot accepted a mission transfer from {to[0]}/{to[1]}")
            elif kind != "MISSION_ACK":
                sign = ChangeSign("foreign_upload", f"{to[0]}/{to[1]} is uploading a mission")
        elif kind == "MISSION_CURRENT" and self.known is not None:
            total = int(msg.total)
            total = 0 if total == 65535 else total
            expected = {self._total(self.known)} | ({self._total(self.uploading)} if self.uploading else set())
            if total not in expected and total != self._flagged_total:
                self._flagged_total = total
                sign = ChangeSign("total", f"MISSION_CURRENT reports {total} items, the known plan has "
                                           f"{self._total(self.known)}")
        if sign is not None:
            self.request(sign.text)
        return sign

    def classify(self, items: list[MissionItem]) -> str:
        items = list(items)
        if self.known is None:
            verdict = "first"
        elif any(same_plan(items, p) for p in [self.known, *self._recent]):
            verdict = "own"
        else:
            verdict = "operator"
            self._recent = []
        self.known = items
        self.check = None
        self._flagged_total = None
        return verdict
