"""Data records shared by the pure core: one dive cycle in, one estimate update out.

Frame: local ENU metres about the mission origin (column 0 = east, column 1 = north).
Clock: seconds of the autopilot's boot time (or the simulator's time), never the wall clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# No ocean current a vehicle meets is faster: a drift implying more is a bad fix or a bad track.
MAX_DRIFT_SPEED_MPS = 5.0


@dataclass(frozen=True)
class Cycle:
    """One dive: the dead-reckoned track from the dive's start fix to surfacing, and the fix there.

    `dr_en_m[0]` is where dead reckoning was restarted (the last accepted GPS fix before the
    dive); `dr_en_m[-1]` is the dead-reckoned position at `time_s[-1]`, the time of the
    surfacing fix `fix_en_m`. The drift `fix - dr[-1]` is what the current did to the vehicle.
    `vehicle` names whose dive it is when an estimate holds several vehicles' dives ("": the
    vehicle the agent runs on); each vehicle has its own noise, speed scale and heading bias.
    """

    time_s: np.ndarray
    dr_en_m: np.ndarray
    fix_en_m: np.ndarray
    start_std_m: float = 10.0
    fix_std_m: float = 10.0
    vehicle: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_s", np.asarray(self.time_s, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "dr_en_m", np.asarray(self.dr_en_m, dtype=np.float64).reshape(-1, 2))
        object.__setattr__(self, "fix_en_m", np.asarray(self.fix_en_m, dtype=np.float64).reshape(2))

    @property
    def drift_en_m(self) -> np.ndarray:
        return self.fix_en_m - self.dr_en_m[-1]

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def dive_time_s(self) -> float:
        return float(self.time_s[0])

    @property
    def surface_time_s(self) -> float:
        return float(self.time_s[-1])


@dataclass(frozen=True)
class CycleResult:
    """What the estimator learned from one cycle.

    Segment arrays have one row per EM segment; `trajectory_en_m` holds the corrected (true)
    track at the M+1 segment boundaries. `predicted_drift_en_m` is the estimator's forecast of
    this dive's drift before the fix was used (zeros for the first cycle).
    """

    index: int
    segment_dt_s: np.ndarray
    segment_en_m: np.ndarray
    current_en_mps: np.ndarray
    trajectory_en_m: np.ndarray
    drift_en_m: np.ndarray
    predicted_drift_en_m: np.ndarray
    predicted_drift_cov_m2: np.ndarray
    em_iterations: int
    update_ms: float
    hyperparameters: dict = field(default_factory=dict)
