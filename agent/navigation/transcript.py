"""What an earlier run's mission traffic says of its plan: the intent, and whether it went up (pure).

Resume rebuilds a core that did not steer from a recording; the plan that run worked with is in
its mission traffic, not in its estimate. `MissionTranscript` reads that traffic -- the
autopilot's messages to us (/mavlink/in) and ours to it (/mavlink/out) -- with the parts the
live agent used. Every transfer is parsed by a `MissionClient`: a download from the autopilot as
the live client took it (items in sequence, a new MISSION_COUNT starting over), and an upload of
ours read back the same way, as a download from us. A `PlanWatch` that heard our uploads
classifies each complete download as the scheduler does: "first" or "operator" make it the
intent, "own" (one of our compensated plans read back) does not. Every MISSION_ACK the autopilot
sends us ends our upload in flight: accepted or not.
"""

from __future__ import annotations

from agent.core.mavlink import COMPANION_COMPONENT, mavlink
from agent.core.plans import MissionItem, waypoints
from agent.navigation.mission import DownloadComplete, MissionClient
from agent.navigation.plan_watch import PlanWatch

_TRANSFER = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"})


def _reader(count_msg, own_system: int, own_component: int) -> MissionClient:
    """A client taking the transfer `count_msg` starts, from its sender to (own_system, own_component)."""
    client = MissionClient(count_msg.get_srcSystem(), count_msg.get_srcComponent(), own_system=own_system,
                           own_component=own_component)
    client.start_download(0.0)
    client.handle(count_msg, 0.0)
    return client


def _complete(client: MissionClient) -> list[MissionItem] | None:
    """The items of the transfer `client` has taken whole, None while it is incomplete."""
    done = [ev for ev in client.take_events() if isinstance(ev, DownloadComplete)]
    return list(done[-1].items) if done else None


class MissionTranscript:
    """The intended plan (`plan`) and whether an upload was accepted (`upload_accepted`), as the
    recorded mission traffic of the autopilot `autopilot` tells them (module docstring)."""

    def __init__(self) -> None:
        self.plan: list[MissionItem] | None = None
        self.upload_accepted = False
        self.watch: PlanWatch | None = None
        self._down: MissionClient | None = None   # the autopilot's transfer to us
        self._up: MissionClient | None = None     # ours to the autopilot

    def handle(self, msg, autopilot: int | None, direction: str) -> None:
        """One recorded message, "in" (received) or "out" (sent), once the autopilot is known."""
        kind = msg.get_type()
        if kind not in _TRANSFER or autopilot is None or \
                getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if self.watch is None:
            self.watch = PlanWatch(autopilot, autopilot, COMPANION_COMPONENT)
        if direction == "out":
            if msg.get_srcComponent() != COMPANION_COMPONENT or msg.target_system != autopilot:
                return
            if kind == "MISSION_COUNT":
                self._up = _reader(msg, autopilot, msg.target_component)
            elif kind != "MISSION_ACK" and self._up is not None:
                self._up.handle(msg, 0.0)
            if self._up is not None and (items := _complete(self._up)) is not None:
                self._up = None
                self.watch.own_upload_started(items)
            return
        if msg.get_srcSystem() != autopilot or msg.target_component not in (0, COMPANION_COMPONENT):
            return
        if kind == "MISSION_ACK":
            accepted = msg.type == mavlink.MAV_MISSION_ACCEPTED
            self.upload_accepted |= accepted
            self.watch.own_upload_finished(accepted)
            return
        if kind == "MISSION_COUNT":
            self._down = _reader(msg, autopilot, COMPANION_COMPONENT)
        elif self._down is not None:
            self._down.handle(msg, 0.0)
        if self._down is not None and (items := _complete(self._down)) is not None:
            self._down = None
            verdict = self.watch.classify(items)
            if verdict in ("first", "operator") and waypoints(items):
                self.plan = items
