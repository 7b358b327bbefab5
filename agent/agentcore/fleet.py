"""Other vehicles' dives into this vehicle's estimate: a fleet member steers by the fleet's field.

A driver hands the core each dive another vehicle flew (`agent.core.fleet.FleetDive`: Unix
times and lat/lon, read from that vehicle's recordings or a shore feed by `agent.shell.fleet`)
as a `FleetDiveReceived` input. `FleetIntake` decides what becomes of it: a dive seen
before is dropped; one that comes before this vehicle knows its frame and its Unix time waits;
otherwise it is put into this vehicle's frame and onto its clock and goes the estimation path
of a surfacing (an `UpdateJob`, run in order with the vehicle's own) as a cycle named by its
vehicle, so the estimate learns that vehicle's own speed scale, heading bias and noise. It is
recorded on `/driftnav/fleet` when it is taken in, so a replay feeds it at the same point and
reproduces the estimate. It is never one of this vehicle's cycles: no plan, no forecast score.
"""

from __future__ import annotations

import logging
import math

from agent.agentcore.actions import Log, Record, Submit, SummaryChanged
from agent.agentcore.jobs import UpdateJob, UpdateResult
from agent.core.fleet import FleetDive
from agent.detection import Surfaced
from agent.recording import presenter

FLEET_SOURCE = "fleet"   # a fleet dive's dr_source and speed_source


class FleetIntake:
    """What the core knows of the fleet's dives (module docstring)."""

    def __init__(self) -> None:
        self._pending: list[FleetDive] = []
        self._seen: set = set()
        self.dives: list[dict] = []    # one summary row per dive taken in

    def take(self, dive: FleetDive, core) -> list:
        """Actions for one dive handed in (and any that waited); none for one seen before."""
        key = (dive.vehicle, round(dive.surface_unix_s, 3))
        if key in self._seen:
            return []
        self._seen.add(key)
        self._pending.append(dive)
        return self.flush(core)

    def flush(self, core) -> list:
        """The waiting dives' actions once `core` (an AgentCore) knows its frame and Unix time."""
        frame, unix_offset_s = core.frame, core.unix_offset_s
        if not self._pending or frame is None or unix_offset_s is None:
            return []
        out: list = []
        for d in sorted(self._pending, key=lambda x: x.surface_unix_s):
            cycle = d.to_cycle(frame, unix_offset_s)
            dr_lat, dr_lon = frame.to_latlon(cycle.dr_en_m[-1])
            ev = Surfaced(cycle, FLEET_SOURCE, d.fix_lat_deg, d.fix_lon_deg, float(dr_lat[0]), float(dr_lon[0]),
                          math.nan, -1, speed_source=FLEET_SOURCE)
            if core.recording:
                out.append(Record(*presenter.fleet_dive(d)))
            out.append(Submit(UpdateJob(-1, ev, None, core.origin_lat_deg(), fleet=True)))
        self._pending = []
        return out

    def on_update(self, up: UpdateResult, frame) -> list:
        """The estimate's answer to a fleet dive: a log line, the new field, the summary row."""
        cycle = up.surfaced.cycle
        row = {"vehicle": cycle.vehicle, "surface_time_s": cycle.surface_time_s,
               "drift_east_m": float(cycle.drift_en_m[0]), "drift_north_m": float(cycle.drift_en_m[1]),
               "accepted": up.result is not None, "error": up.error}
        self.dives.append(row)
        if up.result is None:
            return [Log(logging.WARNING, f"fleet dive of {cycle.vehicle} refused: {up.error}"), SummaryChanged()]
        out: list = [Log(logging.INFO, f"fleet dive of {cycle.vehicle} taken into the estimate: drift "
                                       f"{math.hypot(*cycle.drift_en_m):.0f} m over {cycle.duration_s / 3600:.1f} h "
                                       f"({len(self.dives)} fleet dives so far)")]
        if frame is not None and up.grid_en_m is not None:
            out.append(Record(*presenter.field(frame, up.grid_en_m, up.grid_mean, up.grid_cov)))
        return out + [SummaryChanged()]
