"""The state machines' one shape: one table each, rows run by methods of their machine, and one
error base naming the machine, the event and the state."""

import pytest

from agent.agentcore.core import TABLE as CORE, AgentCore, CoreError
from agent.core.machine import ANY, ProtocolError, Table, Transition
from agent.detection import SurfacingDetector
from agent.detection.machine import TABLE as DETECTOR, DetectorError
from agent.navigation.mission import TABLE as CLIENT, CurrentSet, MissionClient, MissionError, State
from agent.navigation.scheduler import TABLE as SCHEDULER, MissionScheduler, Op, SchedulerError, Tick
from agent.navigation.plan_watch import PlanWatch


@pytest.mark.parametrize("table, machine, error", [
    (DETECTOR, SurfacingDetector, DetectorError),
    (CLIENT, MissionClient, MissionError),
    (SCHEDULER, MissionScheduler, SchedulerError),
    (CORE, AgentCore, CoreError),
], ids=["detector", "mission client", "scheduler", "agent core"])
def test_every_row_is_run_by_a_method_of_its_machine(table, machine, error):
    assert issubclass(error, ProtocolError) and table.error is error
    assert all(isinstance(row, Transition) and callable(getattr(machine, row.action)) for row in table.rows)
    assert len({(row.state, row.event) for row in table.rows}) == len(table.rows)


def test_an_event_without_a_row_names_machine_event_and_state():
    s = MissionScheduler(MissionClient(1), PlanWatch(1, 1, 191))
    s.handle(Tick(), 0.0)                          # nothing known: it starts a download
    assert s.op is Op.DOWNLOAD
    with pytest.raises(SchedulerError) as info:
        s.handle(CurrentSet(3), 0.1)
    assert (info.value.machine, info.value.event, info.value.state) == ("mission scheduler", CurrentSet, Op.DOWNLOAD)
    assert str(info.value) == "mission scheduler: event CurrentSet has no transition from state DOWNLOAD"


class Door:
    """A two-state machine whose action may break its row's promise (to test the table's check)."""

    def __init__(self):
        self.state = "shut"
        self.jump_to = None

    def _open(self):
        if self.jump_to is not None:
            self.state = self.jump_to


DOOR = Table("door", (Transition("shut", "push", ("shut", "open"), "_open"),
                      Transition(ANY, "knock", (), "_open")))


def test_the_table_checks_where_an_action_went():
    door = Door()
    door.jump_to = "open"
    DOOR.fire(door, "push")                       # an action chooses among its row's targets
    assert door.state == "open"
    with pytest.raises(ProtocolError, match="door: event 'push' has no transition from state 'open'"):
        DOOR.fire(door, "push")
    door.jump_to = "ajar"
    with pytest.raises(ProtocolError, match="its action _open moved to 'ajar'"):
        DOOR.fire(door, "knock")                  # a row without a target keeps the state
    with pytest.raises(ValueError, match="two rows"):
        Table("twice", (Transition("a", "e", (), "x"), Transition("a", "e", (), "y")))


def test_a_command_while_another_runs_is_refused_not_raised():
    client = MissionClient(1)
    assert client.start_download(0.0)
    assert client.start_clear(0.1) == [] and client.state is State.DOWNLOAD_COUNT
    (refused,) = client.take_events()
    assert refused.op == "clear" and refused.reason.startswith("busy: download in progress")
    client.cancel(0.2)
    (cancelled,) = client.take_events()
    assert (cancelled.op, cancelled.reason, client.state) == ("download", "cancelled", State.IDLE)
