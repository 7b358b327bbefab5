"""What the core asks its driver to do: small frozen records, carried out in order.

The core never sends, writes, logs or computes an estimate itself; it returns these and the
driver (live, resume or replay) executes them. A driver may leave out what does not apply to
it (replay sends nothing), but never reorders them. They are named tuples: immutable, and
built for every received packet, so cheap to make (a frozen dataclass costs 4x more).
"""

from __future__ import annotations

from typing import NamedTuple


class Send(NamedTuple):
    """Send this pymavlink message to the autopilot."""

    msg: object


class RecordRaw(NamedTuple):
    """Record this received packet on the raw channel ("in"), stamped with the autopilot's time."""

    direction: str
    packet: bytes
    publish_ns: int | None


class Record(NamedTuple):
    """Record `obj` on a channel (`topic`, schema `schema`). Timing records go to a `/timing` topic."""

    topic: str
    schema: str
    obj: dict
    publish_ns: int | None = None


class AddMetadata(NamedTuple):
    """Write a metadata record into the recording (and every later part of it)."""

    name: str
    data: dict


class Rotate(NamedTuple):
    """Start a new recording part (e.g. one per mission)."""

    reason: str


class Submit(NamedTuple):
    """Run this estimation job (`agent.agentcore.jobs`) and hand its result to `on_result`.

    Jobs must run one at a time in submission order: each one works on the estimate the
    previous one left."""

    job: object


class Log(NamedTuple):
    """A log line for the operator (logging level, text)."""

    level: int
    text: str


class SummaryChanged(NamedTuple):
    """The summary (`AgentCore.summary()`) has news: write it out if the driver keeps one."""
