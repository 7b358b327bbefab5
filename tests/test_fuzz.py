"""Fuzz the MAVLink input path: bytes -> pymavlink parser (as the Link runs it) -> AgentCore.handle
(target filter, sequence filter, mission client, plan watch, telemetry) -> surfacing detector.

10^6 bytes (DRIFTNAV_FUZZ_BYTES to change it), from a seeded generator, in four kinds:
random bytes; real packets of a simulator stream with bytes flipped, inserted, dropped, cut
and spliced (the CRC stops most); real packets decoded, their fields set to hostile values
(NaN, infinities, extremes, random) and packed again with a valid CRC, so they reach the
agent; and messages of random types with random fields. The agent is steering (it answers the
mission protocol) and estimates inline. Nothing may raise - not the parser, and not anything
inside the agent (whose own guard would log and swallow it, so its failure count is checked) -
and no chunk may take long (no hang).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import logging
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.config import AgentConfig
from tests.support.agent_bed import AgentBed
from tests.support.harness import Harness, sim_config

FUZZ_BYTES = int(os.environ.get("DRIFTNAV_FUZZ_BYTES", 10**6))
A = mavlink

_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1), "char": (0, 255),
               "uint8_t_mavlink_version": (0, 255)}
_FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38, -1e38, 3.4e38, 1e-45, 1e30, -1.0]


def corpus() -> list[bytes]:
    """Every packet the simulated autopilot sends over two cycles (telemetry, mission protocol)."""
    packets: list[bytes] = []

    def record(h, m):
        buf = h._pack(h.enc_ap, m)
        packets.append(buf)
        return [buf]

    Harness(sim_config(cycles=2, bad_fix_prob=0.5), tamper=record).run()
    return packets


def hostile_value(rng, ftype: str, length: int):
    if ftype in ("float", "double"):
        v = [float(rng.choice(_FLOATS)) if rng.random() < 0.5 else float(rng.normal(0, 10 ** rng.integers(0, 9)))
             for _ in range(max(length, 1))]
    else:
        lo, hi = _INT_RANGES.get(ftype, (0, 255))
        pick = lambda: int(rng.choice([lo, hi, 0, 1, -1 if lo < 0 else 2])) if rng.random() < 0.5 else \
            int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if hi < 2**63 else np.uint64))  # noqa: E731
        v = [pick() for _ in range(max(length, 1))]
        if ftype == "char":
            return bytes(x & 0xFF for x in v[:length]) if length else bytes([v[0] & 0xFF])
    return v if length else v[0]


def build(cls, rng, base=None):
    """An instance of message class `cls`: `base`'s fields with some set to hostile values, or all random."""
    values = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if base is not None and rng.random() < 0.7:
            values.append(getattr(base, f"_{name}_raw", getattr(base, name)))
        else:
            values.append(hostile_value(rng, ftype, length))
    return cls(*values)


def mutate(rng, buf: bytes, corpus: list[bytes]) -> bytes:
    b = bytearray(buf)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 5))
        if op == 0 and b:                       # flip
            b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
        elif op == 1:                           # insert
            b[int(rng.integers(0, len(b) + 1)):0] = bytes(rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8))
        elif op == 2 and len(b) > 1:            # delete
            i = int(rng.integers(0, len(b)))
            del b[i:i + int(rng.integers(1, 8))]
        elif op == 3 and len(b) > 1:            # truncate
            del b[int(rng.integers(1, len(b))):]
        else:                                   # splice with another packet
            other = corpus[int(rng.integers(0, len(corpus)))]
            b = b[:int(rng.integers(0, len(b) + 1))] + other[int(rng.integers(0, len(other))):]
    return bytes(b)


def test_input_path_survives_a_million_random_and_mutated_bytes(caplog):
    caplog.set_level(logging.ERROR, logger="driftnav")
    rng = np.random.default_rng(20261216)
    real = corpus()
    dec_real = mavlink.MAVLink(None)
    decoded = [m for p in real for m in (dec_real.parse_buffer(p) or [])]
    classes = list(A.mavlink_map.values())
    sent: list = []
    clock = {"t": 0.0}
    bed = AgentBed(AgentConfig(log_dir=None, learn_every=0, detector={"speed_mps": 1.0}),
                   send=sent.append, clock=lambda: clock["t"])
    parser = mavlink.MAVLink(None)          # what the Link's connection parses with
    parser.robust_parsing = True
    encoders = [mavlink.MAVLink(None, srcSystem=s, srcComponent=c) for s, c in ((1, 1), (1, 1), (1, 191), (7, 1))]
    fed = delivered = 0
    while fed < FUZZ_BYTES:
        kind = rng.random()
        if kind < 0.15:
            chunk = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
        elif kind < 0.4:
            chunk = mutate(rng, real[int(rng.integers(0, len(real)))], real)
        else:       # a burst of valid-CRC packets: hostile fields, or messages of random types
            enc = encoders[int(rng.integers(0, len(encoders)))]
            parts = []
            for _ in range(int(rng.integers(1, 9))):
                try:
                    if kind < 0.9:
                        base = decoded[int(rng.integers(0, len(decoded)))]
                        msg = build(type(base), rng, base)
                    else:
                        msg = build(classes[int(rng.integers(0, len(classes)))], rng)
                    parts.append(bytes(msg.pack(enc)))
                except Exception:   # a value the encoder itself refuses never reaches a wire
                    continue
                enc.seq = (enc.seq + int(rng.integers(0, 3))) % 256
            chunk = b"".join(parts)
        fed += len(chunk)
        for m in parser.parse_buffer(chunk) or []:
            if m.get_type() == "BAD_DATA":
                continue
            delivered += 1
            bed.on_message(m, bytes(m.get_msgbuf()))
        clock["t"] += 0.01
        bed.poll()
        sent.clear()
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR
              and ("could not handle" in r.getMessage() or "detector failed" in r.getMessage())]
    assert bed.core.failures == 0 and not errors, errors[:5]
    assert delivered > FUZZ_BYTES / 200           # the valid-CRC share really reached the agent
