"""From a dead-reckoned track and a surfacing fix to a `Cycle`, or the reason there is none."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core.records import Cycle
from agent.detection.config import DetectorConfig
from agent.detection.fixes import Fix


@dataclass(frozen=True, eq=False)
class DrTrack:
    """A DR track from the start fix: times, positions, and the through-water speed it used."""

    times_s: np.ndarray
    dr_en_m: np.ndarray
    speed_source: str
    speed_mps: float


def hole_problem(source: str, sample_times_s: np.ndarray, bridged_s: np.ndarray, max_gap_s: float) -> str | None:
    """A hole between samples, less what is bridged (outages, aided pauses), longer than max_gap_s."""
    gap = float(np.max(np.diff(sample_times_s) - bridged_s))
    if gap > max_gap_s:
        return f"gap of {gap:.1f} s in the {source} DR track (> max_gap_s {max_gap_s:g} s)"
    return None


def duration_problem(start_s: float, surface_s: float, config: DetectorConfig) -> str | None:
    duration = surface_s - start_s
    if duration <= 0 or duration < config.min_dive_s:
        return f"dive of {duration:.1f} s is shorter than min_dive_s {config.min_dive_s:g} s"
    return None


def make_cycle(fix: Fix, track: DrTrack, config: DetectorConfig) -> Cycle | str:
    """The cycle from the track's start to `fix`; refused when non-finite or too fast a drift."""
    times, dr = track.times_s, track.dr_en_m
    duration = fix.time_s - times[0]
    if not np.all(np.isfinite(dr)):
        return "non-finite DR track"
    drift = float(np.hypot(*(fix.en_m - dr[-1])))
    if drift / duration > config.max_drift_speed_mps:
        return (f"drift of {drift:.0f} m in {duration:.0f} s implies {drift / duration:.2f} m/s "
                f"> max_drift_speed_mps {config.max_drift_speed_mps:g}")
    return Cycle(time_s=times, dr_en_m=dr, fix_en_m=fix.en_m, start_std_m=config.fix_std_m, fix_std_m=config.fix_std_m)
