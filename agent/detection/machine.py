"""The detector's states and its one transition table (h11 style; see agent.core.machine).

Helpers compute facts (a fix is valid, the stream stopped, the vehicle is submerged) and
name a trigger; this table alone says which state follows and which action runs. A trigger
with no row from the current state is a bug: `DetectorError` names both.

    WAITING --fix--> SURFACE --submerged | fixes_stopped--> DIVING --fix--> CONFIRMING
                        ^                                                     |
                        +----------------------decided------------------------+
    any state --reboot | origin_changed--> WAITING
"""

from __future__ import annotations

import enum

from agent.core.machine import ANY, ProtocolError, Table, Transition


class DetectorError(ProtocolError):
    """A trigger with no transition from the current state (a bug in the detector)."""


class State(enum.Enum):
    WAITING = "WAITING"          # no accepted fix yet (start, reboot, EKF origin change)
    SURFACE = "SURFACE"          # valid fixes arriving; the latest is the DR restart point
    DIVING = "DIVING"            # submerged, dead reckoning
    CONFIRMING = "CONFIRMING"    # back at the surface, collecting fixes to pick one


# The states as module names: on Python 3.11 `State.DIVING` is an attribute lookup through the
# enum's metaclass (several times a global's cost), and the detector tests its state on every message.
WAITING, SURFACE, DIVING, CONFIRMING = State.WAITING, State.SURFACE, State.DIVING, State.CONFIRMING


class Trigger(enum.Enum):
    FIX = "fix"                          # a valid, consistent GPS fix
    SUBMERGED = "submerged"              # the newest fresh depth is below the surface
    FIXES_STOPPED = "fixes_stopped"      # no valid fix for the GPS stream's timeout
    DECIDED = "decided"                  # enough fixes, timeout, back under, or end of log
    REBOOT = "reboot"                    # the boot clock stepped back
    ORIGIN_CHANGED = "origin_changed"    # GPS_GLOBAL_ORIGIN moved


TABLE = Table("surfacing detector", (
    Transition(State.WAITING, Trigger.FIX, (State.SURFACE,), "_do_anchor"),
    Transition(State.SURFACE, Trigger.FIX, (State.SURFACE,), "_do_anchor"),
    Transition(State.SURFACE, Trigger.SUBMERGED, (State.DIVING,), "_do_start_dive"),
    Transition(State.SURFACE, Trigger.FIXES_STOPPED, (State.DIVING,), "_do_start_dive"),
    Transition(State.DIVING, Trigger.FIX, (State.CONFIRMING,), "_do_first_candidate"),
    Transition(State.CONFIRMING, Trigger.FIX, (State.CONFIRMING,), "_do_add_candidate"),
    Transition(State.CONFIRMING, Trigger.DECIDED, (State.SURFACE,), "_do_decide"),
    Transition(ANY, Trigger.REBOOT, (State.WAITING,), "_do_forget_boot"),
    Transition(ANY, Trigger.ORIGIN_CHANGED, (State.WAITING,), "_do_forget_dive"),
), error=DetectorError)
TRANSITIONS = TABLE.rows
