"""Whose dives an estimate holds: each vehicle's pair of linear unknowns and its part of the noise.

A fleet's dives sample one field, but every vehicle dead-reckons with its own flight model and
compass and waits for its own GPS. So each vehicle has
- its own speed-scale error and heading bias: a pair of the GP's linear unknowns, i.e. a pair of
  columns of the design matrix, `F_i = [D_i, R90 D_i]` in the columns of dive i's vehicle and
  zeros in every other vehicle's (docs/estimation.md, "The vehicle's own errors");
- its own drift-noise scales: a part of a `FleetNoise`, chosen by a last feature column.

The vehicle the agent runs on is "" and keeps today's model exactly: a pair only when its speed
scale is learned, one `DriftNoise` as long as no other vehicle's dive arrives. Another vehicle
always gets its pair (nothing is known of its dead reckoning) and its own noise part. A vehicle
joins an estimate without changing anything already in it: its columns are zero for every
stored drift, and the stored drifts keep their noise (`FunctionalGP.extended`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.estimation.noise import DriftNoise, FleetNoise


@dataclass(frozen=True)
class Vehicles:
    """The vehicles of an estimate: `linear` those with a pair of linear unknowns (in column
    order), `noise` those with a noise part (in part order; empty while one DriftNoise serves)."""

    linear: tuple[str, ...] = ()
    noise: tuple[str, ...] = ()

    def pair(self, vehicle: str) -> int | None:
        """The first of the vehicle's two columns, None if it has none."""
        return 2 * self.linear.index(vehicle) if vehicle in self.linear else None

    def design(self, seg_design: np.ndarray, vehicle: str) -> np.ndarray:
        """(2, P) F of a dive of `vehicle` whose own pair is `seg_design` (`Segments.design`)."""
        out = np.zeros((2, 2 * len(self.linear)))
        k = self.pair(vehicle)
        if k is not None:
            out[:, k:k + 2] = seg_design
        return out

    def features(self, features, vehicle: str) -> np.ndarray:
        """A dive's noise features, with its vehicle's part index when there are parts."""
        f = np.asarray(features, dtype=np.float64).reshape(-1)
        return np.append(f, float(self.noise.index(vehicle))) if self.noise else f

    def admit(self, vehicle: str, gp, noise0, own_linear: bool, linear_var) -> tuple["Vehicles", object, object]:
        """(vehicles, gp, noise prior centre) once `vehicle` is in: its pair of linear unknowns
        (prior variances `linear_var`) and its noise part (starting at the configured centre,
        `noise0`'s own vehicle part). Unchanged when it is in already."""
        out = self
        extra = ()
        if vehicle not in self.linear and (vehicle or own_linear):
            out, extra = replace(out, linear=self.linear + (vehicle,)), tuple(linear_var)
        noise = None
        if vehicle not in self.noise and (vehicle or self.noise):
            centre = noise0 if isinstance(noise0, DriftNoise) else noise0.parts[0]
            if not self.noise:   # the first other vehicle: the own model becomes part 0 of a FleetNoise
                owners = ("",) if gp.n_obs else ()
                noise = FleetNoise(tuple(replace(gp.noise, label="") for _ in owners))
                noise0 = FleetNoise(tuple(replace(centre, label="") for _ in owners))
            else:
                owners, noise = self.noise, gp.noise
            part = replace(centre, label=vehicle)
            noise = replace(noise, parts=noise.parts + (part,))
            noise0 = replace(noise0, parts=noise0.parts + (part,))
            out = replace(out, noise=owners + (vehicle,))
        if extra or noise is not None:
            gp = gp.extended(noise, extra)
        return out, gp, noise0
