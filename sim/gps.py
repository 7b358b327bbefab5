"""The surface GPS receiver: no fix underwater, the first one a few seconds after surfacing.

A fix is the truth plus N(0, σ²) noise; the first fix of a surfacing may be bad (30-300 m off,
HDOP 3-10, few satellites) and any later one may glitch (50-500 m off, which the EKF rejects).
Every fix draws the same random numbers whatever the probabilities, so changing one never
shifts the simulation's random sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GPS_DEPTH_M = 0.2            # the antenna is out of the water above this depth
GPS_PERIOD_S = 0.2           # receiver solution rate (at most one per physics step)
BAD_FIX_MIN_M, BAD_FIX_SPAN_M = 30.0, 270.0
GLITCH_MIN_M, GLITCH_SPAN_M = 50.0, 450.0
BAD_HDOP, BAD_HDOP_SPAN, BAD_SATS, BAD_SATS_SPAN = 3.0, 7.0, 4, 3
GOOD_HDOP, GOOD_HDOP_SPAN, GOOD_SATS, GOOD_SATS_SPAN = 0.7, 0.5, 10, 6
TIME_EPS_S = 1e-9


@dataclass
class Fix:
    time_s: float
    en_m: np.ndarray       # what the receiver reports (noisy, maybe bad or glitched)
    true_en_m: np.ndarray
    hdop: float
    sats: int
    bad: bool = False
    glitch: bool = False
    first: bool = False    # the first fix of this surfacing


class GpsReceiver:
    """The receiver's state across surfacings; `update` once per physics step."""

    def __init__(self, first_fix_delay_s: float, bad_fix_prob: float, gps_glitch_prob: float, rng):
        self.first_fix_delay_s = float(first_fix_delay_s)
        self.bad_fix_prob = float(bad_fix_prob)
        self.gps_glitch_prob = float(gps_glitch_prob)
        self.rng = rng
        self.surf_since_s: float | None = 0.0
        self.fix: Fix | None = None          # the latest solution while it is current
        self.last_fix: Fix | None = None     # the latest solution ever (stale when submerged)
        self.fixes_this_surfacing = 0
        self.fix_since_boot = False
        self.velocity_en_mps = np.zeros(2)   # ground velocity of the latest solution

    def submerge(self) -> None:
        """The antenna is under water: no solution until it has been up for the fix delay."""
        self.surf_since_s = None
        self.fix = None
        self.fixes_this_surfacing = 0

    @property
    def first_fix_time_s(self) -> float:
        """When the first fix of this surfacing came (or comes); inf while submerged."""
        return math.inf if self.surf_since_s is None else self.surf_since_s + self.first_fix_delay_s

    def update(self, time_s: float, draw_fix, true_en_m: np.ndarray,
               ground_velocity_en_mps: np.ndarray) -> Fix | None:
        """At the surface: a new solution when one is due (`draw_fix()` = truth + noise)."""
        t = time_s
        if self.surf_since_s is None:
            self.surf_since_s = t
        if t - self.surf_since_s < self.first_fix_delay_s - TIME_EPS_S:
            return None
        if self.fix is not None and t - self.fix.time_s < GPS_PERIOD_S - TIME_EPS_S:
            return None
        fix_en = draw_fix()
        u = self.rng.random(6)  # always drawn, so the probabilities never shift the sequence
        first = self.fixes_this_surfacing == 0
        bad = first and u[0] < self.bad_fix_prob
        glitch = (not first) and u[1] < self.gps_glitch_prob
        angle = 2.0 * math.pi * u[3]
        if bad:
            dist = BAD_FIX_MIN_M + BAD_FIX_SPAN_M * u[2]
            hdop, sats = BAD_HDOP + BAD_HDOP_SPAN * u[4], BAD_SATS + int(BAD_SATS_SPAN * u[5])
        else:
            dist = GLITCH_MIN_M + GLITCH_SPAN_M * u[2] if glitch else 0.0
            hdop, sats = GOOD_HDOP + GOOD_HDOP_SPAN * u[4], GOOD_SATS + int(GOOD_SATS_SPAN * u[5])
        fix_en = fix_en + dist * np.array([math.sin(angle), math.cos(angle)])
        fix = Fix(t, fix_en, np.asarray(true_en_m, dtype=np.float64), float(hdop), int(sats),
                  bool(bad), bool(glitch), first)
        self.fix = fix
        self.last_fix = fix
        self.fixes_this_surfacing += 1
        self.fix_since_boot = True
        self.velocity_en_mps = np.asarray(ground_velocity_en_mps, dtype=np.float64).copy()
        return fix
