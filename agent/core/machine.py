"""The agent's state machines share one shape (after h11's `_state.py`).

The surfacing detector, the mission client and the mission scheduler each have:

- one explicit table (`Table`) of `Transition(state, event, targets, action)` rows: in `state`
  (or in `ANY` state without a row of its own), `event` leads to one of `targets` and runs the
  machine's method named `action`. Everything that changes the machine's state is a row;
- one entry point that looks the row up and fires it (`Table.fire`): a row with one target
  enters it, then runs its action (the action sees the new state); a row with no target keeps
  the state; a row with several runs its action, which enters one of them (what the event
  carries decides: an accepting or a refusing MISSION_ACK), and the table checks that it did;
- `ProtocolError` (its subclass per machine) naming the machine, the event and the state, for
  an event the table has no row for in that state: a bug of whoever fed the machine. A machine
  for which such an event means nothing (a late duplicate on the link) asks `Table.row` first.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable


class _Any:
    def __repr__(self) -> str:
        return "ANY"


ANY = _Any()   # a row's state: every state without a row of its own for that event


def name_of(thing) -> str:
    """How an error names an event or a state: an enum by its value (event) or name (state), a
    class by its name, anything else by repr."""
    if isinstance(thing, enum.Enum):
        return thing.name
    if isinstance(thing, type):
        return thing.__name__
    return repr(thing)


class ProtocolError(RuntimeError):
    """An event a state machine has no transition for in its state (a bug of its caller)."""

    def __init__(self, machine: str, event, state, detail: str = ""):
        self.machine, self.event, self.state = machine, event, state
        what = repr(event.value) if isinstance(event, enum.Enum) else name_of(event)
        super().__init__(f"{machine}: event {what} has no transition from state {name_of(state)}{detail}")


@dataclass(frozen=True)
class Transition:
    """One row: in `state`, `event` leads to one of `targets` and runs the machine's `action`."""

    state: object
    event: object
    targets: tuple
    action: str


class Table:
    """A machine's transitions, indexed by (state, event); the machine's state is its attribute
    `state_attr`, and `error` the ProtocolError subclass it raises."""

    def __init__(self, machine: str, rows: Iterable[Transition], *, state_attr: str = "state",
                 error: type[ProtocolError] = ProtocolError):
        self.machine = machine
        self.rows = tuple(rows)
        self.state_attr = state_attr
        self.error = error
        self._index: dict = {}
        for row in self.rows:
            key = (row.state, row.event)
            if key in self._index:
                raise ValueError(f"{machine}: two rows for event {name_of(row.event)} in state {name_of(row.state)}")
            self._index[key] = row

    def row(self, state, event) -> Transition | None:
        """The row for `event` in `state` (its own, else the ANY row), or None."""
        return self._index.get((state, event)) or self._index.get((ANY, event))

    def step(self, state, event) -> Transition:
        """The row for `event` in `state`; the machine's ProtocolError if there is none."""
        row = self.row(state, event)
        if row is None:
            raise self.error(self.machine, event, state)
        return row

    def fire(self, machine, event, *args, **kwargs):
        """Fire `event` on `machine` (the one way it changes state): look its row up, enter the
        row's target, run its action with `args`; returns what the action returns."""
        return self.run(machine, self.step(getattr(machine, self.state_attr), event), *args, **kwargs)

    def run(self, machine, row: Transition, *args, **kwargs):
        """Fire a row already looked up (`row`), as `fire` does."""
        before = getattr(machine, self.state_attr)
        if len(row.targets) == 1:
            setattr(machine, self.state_attr, row.targets[0])
        out = getattr(machine, row.action)(*args, **kwargs)
        after = getattr(machine, self.state_attr)
        if (after is not before) if not row.targets else after not in row.targets:
            raise self.error(self.machine, row.event, before,
                             f": its action {row.action} moved to {name_of(after)}, not to one of "
                             f"{', '.join(name_of(t) for t in row.targets) or name_of(before)}")
        return out
