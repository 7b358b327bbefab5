"""Reading and replaying a Seaglider basestation 3 mission (NetCDF 4) of realistic size.

A 24-dive mission is generated with the simulator's basestation writer
(`sim.gliderlogs`): 3 h dives sampled every 5 s (2160 samples on each grid), every
file padded to ~570 variables in the proportions of a real basestation file, of which the reader
needs about fifteen. Measured on this machine, process CPU time and wall time:

- read: `open_glider(folder)` (every dive's cycle, no estimator), per mission and per dive;
- replay: `agent.shell.replay.replay(folder)`, what `python -m agent replay FOLDER` runs (the
  reader, then the estimator on every dive).

Goal: the replay in <= 10 s (wall time). Before the readers read only what they need, reading
took 1.04 s of CPU a dive and the replay 41 s (28 s CPU), on the same machine.

    python -m bench.glider_read --json bench/results/glider_read.json
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from agent.recording.gliders import open_glider
from agent.shell.replay import replay
from bench.report import utc_stamp, write_json
from sim.gliderlogs import simulate_mission, write_seaglider_mission

GOAL_REPLAY_S = 10.0


def _timed(call):
    cpu, wall = time.process_time(), time.perf_counter()
    out = call()
    return out, time.process_time() - cpu, time.perf_counter() - wall


def run(dives: int, variables: int, sample_s: float, netcdf4: bool) -> dict:
    mission = simulate_mission(n_dives=dives, seed=0, sample_s=sample_s)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "sg"
        paths = write_seaglider_mission(folder, mission, netcdf4=netcdf4, variables_total=variables)
        size_mb = sum(p.stat().st_size for p in paths) / 1e6
        m, read_cpu, read_wall = _timed(lambda: open_glider(folder))
        rep, replay_cpu, replay_wall = _timed(lambda: replay(folder, progress=False))
    return {"dives": dives, "variables_per_file": variables, "samples_per_dive": int(mission.dives[0].sample_time_s.size),
            "format": "NetCDF 4" if netcdf4 else "NetCDF 3", "mission_mb": round(size_mb, 1),
            "dives_read": len(m.dives), "cycles": len(rep.cycles),
            "read_cpu_s": round(read_cpu, 3), "read_wall_s": round(read_wall, 3),
            "read_cpu_per_dive_s": round(read_cpu / dives, 4),
            "replay_cpu_s": round(replay_cpu, 2), "replay_wall_s": round(replay_wall, 2),
            "goal_replay_s": GOAL_REPLAY_S, "meets_goal": replay_wall <= GOAL_REPLAY_S}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dives", type=int, default=24)
    ap.add_argument("--variables", type=int, default=570)
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--netcdf3", action="store_true", help="write NetCDF 3 (older basestations) instead")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    load_before = os.getloadavg()
    r = run(args.dives, args.variables, args.sample_s, not args.netcdf3)
    r["loadavg_before"], r["loadavg_after"] = [round(x, 2) for x in load_before], [round(x, 2) for x in os.getloadavg()]
    print(f"{r['format']} mission: {r['dives']} dives x {r['variables_per_file']} variables, "
          f"{r['samples_per_dive']} samples a dive, {r['mission_mb']} MB")
    print(f"{'':8} {'CPU s':>8} {'wall s':>8}")
    print(f"{'read':8} {r['read_cpu_s']:8.2f} {r['read_wall_s']:8.2f}   ({r['read_cpu_per_dive_s'] * 1e3:.1f} ms CPU a dive)")
    print(f"{'replay':8} {r['replay_cpu_s']:8.2f} {r['replay_wall_s']:8.2f}   goal <= {GOAL_REPLAY_S:g} s: "
          f"{'met' if r['meets_goal'] else 'NOT met'}; load {r['loadavg_before'][0]:.1f} -> {r['loadavg_after'][0]:.1f}")
    write_json(args.json, {"bench": "glider_read", "measured": utc_stamp(), "machine": platform.platform(), **r})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
