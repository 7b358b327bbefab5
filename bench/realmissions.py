"""Next-dive drift forecasts on real glider missions: driftnav against persistence and the glider.

Every mission folder under DIR (default: `../shared/real-missions` beside the repository) is
replayed through the public replay path, `agent.shell.replay.replay`, which is what
`python -m agent replay LOG [--cache-dir FOLDER/cac]` runs, with LOG and the cache as
`agent.shell.missions` (and `reprocess`) resolve a mission folder: the folder itself when it holds
glider files, else its only subfolder besides `cac/`, the Slocum sensor-list cache. Per mission:

- format, vehicle, the dives the reader found and the cycles the estimator took;
- the RMS over the scored dives (every cycle but the first) of the next-dive drift forecast error
  of driftnav (the estimator's forecast made before the dive's fix is used), of persistence (the
  previous dive's drift rate times this dive's duration) and of the glider's own estimate where
  the format logs one (`agent.recording.skill`), and driftnav / persistence;
- the 95 % coverage: the fraction of scored dives whose forecast error is within 2.45 x the
  per-axis predicted std, sqrt(trace(cov) / 2) of the forecast's covariance
  (`CycleResult.predicted_drift_cov_m2`); 2.45 is the 95 % radius of a circular 2-D Gaussian;
- honesty checks: cycles that share a surfacing fix or overlap in time (either would let a
  forecast see its own answer); both must be 0;
- the replay's wall and CPU time (on a shared machine both grow with the load, CPU time too:
  OpenBLAS's threads spin while they wait; the load average is recorded).

Then the median ratio over missions and the coverage pooled over all scored dives. Goals
(issue 20): every ratio <= 1.0, median <= 0.85, pooled coverage 85-99 %.

    python -m bench.realmissions [DIR] --json bench/results/realmissions.json
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np

from agent.recording.skill import RADIUS_95 as COVERAGE_RADIUS
from agent.recording.sniff import check_recording
from agent.shell.missions import mission_input
from agent.shell.replay import replay
from bench.report import utc_stamp, write_json

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT.parent / "shared" / "real-missions"
GOALS = {"ratio_max": 1.0, "median_ratio_max": 0.85, "coverage_range": (0.85, 0.99)}


def score(rep) -> dict:
    """Forecast errors, predicted stds and honesty checks of one replay (see the module docstring)."""
    cycles = rep.cycles
    results = [u.result for u in rep.updates if u.result is not None]      # one per accepted cycle
    skill = rep.core.forecast_skill()
    errors, stds = [], []
    for c, r in list(zip(cycles, results))[1:]:
        err = np.hypot(c["predicted_drift_east_m"] - c["drift_east_m"], c["predicted_drift_north_m"] - c["drift_north_m"])
        errors.append(float(err))
        stds.append(float(np.sqrt(max(0.5 * np.trace(np.asarray(r.predicted_drift_cov_m2)), 0.0))))
    errors, stds = np.array(errors), np.array(stds)
    covered = errors <= COVERAGE_RADIUS * stds
    fixes = [c["surface_time_s"] for c in cycles]
    overlaps = sum(b["dive_time_s"] < a["surface_time_s"] for a, b in zip(cycles, cycles[1:]))
    d, p, o = skill.driftnav_rms_m, skill.persistence_rms_m, skill.onboard_rms_m
    return {"scored_dives": skill.n_dives, "rms_m": {"driftnav": d, "persistence": p, "onboard": o},
            "ratio": d / p if d is not None and p else None,
            "onboard_ratio": o / p if o is not None and p else None,
            "coverage95": float(covered.mean()) if covered.size else None,
            "covered": int(covered.sum()), "dives": [
                {"dive": name, "error_m": round(e, 1), "predicted_std_m": round(s, 1), "covered": bool(k)}
                for name, e, s, k in zip(skill.dives, errors, stds, covered)],
            "repeated_fixes": len(fixes) - len(set(fixes)), "overlapping_cycles": int(overlaps)}


def run_mission(folder: Path) -> dict:
    mission = mission_input(folder)
    if mission is None:
        return {"mission": folder.name, "error": "no glider log in it (nor in one subfolder)"}
    cpu, wall = time.process_time(), time.perf_counter()
    try:
        check_recording(mission.log)
        rep = replay(mission.log, cache_dir=mission.cache_dir, progress=False)
    except (ValueError, OSError, ImportError) as exc:
        return {"mission": folder.name, "error": " ".join(str(exc).split())}
    out = {"mission": folder.name, "log": str(mission.log.relative_to(folder.parent)),
           "cache_dir": mission.cache_dir.name if mission.cache_dir else None, "format": rep.mission.format,
           "vehicle": rep.mission.vehicle, "dives_found": len(rep.mission.dives), "cycles": len(rep.cycles),
           "replay_wall_s": round(time.perf_counter() - wall, 2), "replay_cpu_s": round(time.process_time() - cpu, 2)}
    out |= score(rep)
    out["reader_notes"] = list(rep.mission.assumptions)
    return out


def summarise(missions: list[dict]) -> dict:
    ok = [m for m in missions if "error" not in m and m["ratio"] is not None]
    covered = sum(m["covered"] for m in ok)
    scored = sum(len(m["dives"]) for m in ok)
    return {"missions": len(missions), "scored_missions": len(ok),
            "median_ratio": float(np.median([m["ratio"] for m in ok])) if ok else None,
            "pooled_coverage95": covered / scored if scored else None, "pooled_scored_dives": scored,
            "honest": all(m["repeated_fixes"] == 0 and m["overlapping_cycles"] == 0 for m in ok)}


def _fmt(v, spec: str) -> str:
    width = "".join(c for c in spec.split(".")[0] if c.isdigit())
    return f"{'n/a':>{width or 0}}" if v is None else format(v, spec)


def table(missions: list[dict], total: dict) -> str:
    head = (f"{'mission':16} {'format':9} {'vehicle':9} {'dives':>5} {'cycles':>6} {'driftnav m':>10} "
            f"{'persist m':>9} {'onboard m':>9} {'ratio':>6} {'cover95':>7} {'replay s':>8}")
    rows = [head, "-" * len(head)]
    for m in missions:
        if "error" in m:
            rows.append(f"{m['mission']:16} failed: {m['error']}")
            continue
        r = m["rms_m"]
        rows.append(f"{m['mission']:16} {m['format']:9} {m['vehicle']:9} {m['dives_found']:5d} {m['cycles']:6d} "
                    f"{_fmt(r['driftnav'], '10.0f')} {_fmt(r['persistence'], '9.0f')} {_fmt(r['onboard'], '9.0f')} "
                    f"{_fmt(m['ratio'], '6.2f')} {_fmt(m['coverage95'], '7.0%')} {m['replay_wall_s']:8.1f}")
    rows.append(f"median ratio {_fmt(total['median_ratio'], '.2f')} (goal <= {GOALS['median_ratio_max']}), pooled "
                f"95 % coverage {_fmt(total['pooled_coverage95'], '.0%')} over {total['pooled_scored_dives']} dives "
                f"(goal 85-99 %); honest scoring (no shared fix, no overlap): {'yes' if total['honest'] else 'NO'}")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", nargs="?", type=Path, default=DEFAULT_DIR, help="folder of mission folders")
    ap.add_argument("--json", type=Path, help="write the results here (bench/results/realmissions.json)")
    ap.add_argument("-v", "--verbose", action="store_true", help="the replays' own log lines")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)-7s %(name)s: %(message)s")
    if not args.dir.is_dir():
        ap.exit(2, f"{args.dir}: no such folder of missions\n")
    load_before = os.getloadavg()
    missions = [run_mission(f) for f in sorted(args.dir.iterdir()) if f.is_dir()]
    load_after = os.getloadavg()
    total = summarise(missions)
    print(table(missions, total))
    print(f"load average {load_before[0]:.1f} -> {load_after[0]:.1f}")
    write_json(args.json, {"bench": "realmissions", "measured": utc_stamp(), "machine": platform.platform(),
                           "cpus": os.cpu_count(), "loadavg_before": [round(x, 2) for x in load_before],
                           "loadavg_after": [round(x, 2) for x in load_after],
                           "dir": args.dir.name, "goals": GOALS, "summary": total, "missions": missions})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
