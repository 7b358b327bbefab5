"""The simulator's socket loop: pace simulated time against the wall clock, serve the links.

`run(autopilot, transport)` advances the autopilot to `speedup` x the wall time elapsed (a
changed `speedup`, SIM_SPEEDUP, paces from the moment of the change on), in bounded bursts
when it falls behind, sends what falls due, answers what arrives, brings the link down and up
for `silence_at_s` windows, and writes the truth JSON whenever a cycle event made it stale. The only module of the simulator that reads a clock or waits on sockets.
"""

from __future__ import annotations

import json
import logging
import os
import select
import time
from pathlib import Path

log = logging.getLogger("sim")
MAX_STEPS_PER_LOOP = 50          # bounded bursts when catching up
BEHIND_WARN_WALL_S = 2.0
MAX_WAIT_S = 0.05


def write_truth(ap, path) -> None:
    """Write `ap.truth_document()` atomically (a kill leaves the previous complete file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(ap.truth_document(), separators=(",", ":")), encoding="utf-8")
    os.replace(tmp, path)
    ap.truth_dirty = False


def run(ap, transport, truth_path=None, should_stop=lambda: False) -> str:
    """Serve `transport` until a stop condition; paces sim time at `speedup` x wall time."""
    speed = float(ap.speedup)
    wall0 = time.monotonic()
    sim0 = ap.time_s
    fds = transport.filenos()
    behind_warned = False
    if truth_path is not None:
        write_truth(ap, truth_path)
    while not ap.finished and not should_stop():
        now = time.monotonic()
        if ap.speedup != speed:
            sim0, wall0, speed = sim0 + (now - wall0) * speed, now, float(ap.speedup)
        target = sim0 + (now - wall0) * speed
        out = ap.advance_to(target, wall_s=now, max_steps=MAX_STEPS_PER_LOOP)
        silent = ap.in_silence()
        if silent != getattr(transport, "silent", False):
            transport.silent = silent
            log.warning("t=%9.1f s  link %s", ap.time_s, "down (silence)" if silent else "back up")
        if out:
            transport.send(out)
        for msg in transport.receive():
            try:
                replies = ap.handle(msg, wall_s=time.monotonic())
            except Exception:  # a peer must never stop the autopilot
                log.exception("ignoring %s that could not be handled", msg.get_type())
                continue
            if replies:
                transport.send(replies)
        if truth_path is not None and ap.truth_dirty:
            write_truth(ap, truth_path)
        lag_wall_s = (target - ap.time_s) / speed
        if lag_wall_s > BEHIND_WARN_WALL_S and not behind_warned:
            log.warning("simulation runs %.1f s (wall) behind the requested speedup", lag_wall_s)
            behind_warned = True
        if ap.next_step_s() <= target:
            continue  # catching up: no sleep
        wait = (ap.next_step_s() - sim0) / speed - (time.monotonic() - wall0)
        deadline = ap.server.next_deadline_s
        if deadline is not None:
            wait = min(wait, deadline - time.monotonic())
        wait = min(max(wait, 0.0), MAX_WAIT_S)
        if fds:
            select.select(fds, [], [], wait)
        elif wait > 0:
            time.sleep(wait)
    transport.send(ap.advance_to(ap.time_s, wall_s=time.monotonic()))
    if ap.stop_reason is None:
        ap.stop_reason = "stopped"
    if truth_path is not None:
        write_truth(ap, truth_path)
    return ap.stop_reason
