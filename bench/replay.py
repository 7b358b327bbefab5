"""Replay throughput against pure decode of the same long simulated log, in one run.

The log: the bundled simulator (sim.autopilot, in process, the demo's settings: a 10 km
square in a double gyre) run for `--cycles` surfacings, its streams thinned as at `--speedup`
(default 200: position, GPS and attitude at 1 Hz of sim time, the density of a real telemetry
log; the demo's 2000x recording is 10x sparser, so there the estimator's per-cycle work
dominates), every packet it would send recorded bit-exact on /mavlink/in by our Recorder, log
time = the simulator's Unix time, a chunk ended every `--speedup` simulated seconds (once a
wall second at that speedup, as the live recorder does). Then, on this machine, one after another:

- pure decode: mcap's reader (`make_reader(...).iter_messages`) + one pymavlink parser
  (`parse_buffer`) over every /mavlink/in packet, nothing else;
- replay: `agent.shell.replay.replay(LOG)`, the full core (detector, estimator, summary), no output
  file; and again with `out_path` (the replay's own MCAP, every channel), as
  `python -m agent replay LOG --out OUT` does.

Throughput is messages per second (decoded MAVLink messages) of process CPU time (wall time
is reported too; on a shared machine it mostly measures the other jobs). Goal:
replay >= 0.8x pure decode. `--profile` adds a cProfile breakdown of one replay by module.

    python -m bench.replay --cycles 8 --json bench/results/replay.json
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.recording.reader import open_recording
from agent.recording.readers import DecodeStats
from agent.recording.recorder import Recorder, versions
from agent.recording.records import Packet
from agent.shell.replay import replay
from bench.report import utc_stamp, write_json
from sim.autopilot import Autopilot, SimConfig

GOAL = 0.8


def generate(path: Path, cycles: int, seed: int = 0, speedup: float = 2000.0) -> dict:
    """Record the simulator's packets for `cycles` surfacings into the MCAP `path`; `speedup`
    sets the stream thinning (a DR sample every speedup/200 s of sim time, at least 0.2 s)."""
    cfg = SimConfig(speedup=speedup, cycles=cycles, seed=seed, square_m=10e3, surface_s=600.0, autostart="boot")
    ap = Autopilot(cfg)
    mav = mavlink.MAVLink(None, srcSystem=Autopilot.SYSTEM_ID, srcComponent=Autopilot.COMPONENT_ID)
    now = [0]
    rec = Recorder(path.parent, metadata={"bench": "replay", "sim_config": repr(cfg)}, path=path,
                   time_ns=lambda: now[0])
    n = 0
    t0 = time.perf_counter()
    next_flush_s = cfg.speedup
    while not ap.finished:
        msgs = ap.step(ap.runner.dt_s)
        now[0] = int(round((cfg.epoch_unix_s + ap.time_s) * 1e9))
        for m in msgs:
            buf = m.pack(mav)
            mav.seq = (mav.seq + 1) % 256
            rec.raw("in", buf)
            n += 1
        if ap.time_s >= next_flush_s:  # once a wall second at that speedup, as the live recorder
            rec.flush()
            next_flush_s += cfg.speedup
    rec.close()
    return {"packets": n, "sim_time_s": ap.time_s, "cycles": ap.runner.cycles_done,
            "bytes": path.stat().st_size, "generate_s": time.perf_counter() - t0}


def pure_decode(path: Path) -> int:
    """mcap read + pymavlink parse of every /mavlink/in packet; the number of messages."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    n = 0
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/mavlink/in"]):
            for _ in mav.parse_buffer(msg.data) or ():
                n += 1
    return n


def our_decode(path: Path) -> int:
    """Our reader and decoder alone (`open_recording`: what replay feeds the agent); the number
    of packets among its items (a recording may also hold other vehicles' dives)."""
    return sum(1 for item in open_recording(path) if type(item) is Packet)


def timed(fn, *args, **kwargs):
    """(result, wall s, CPU s of this process): CPU time is what other jobs on a shared machine
    disturb least, so the ratios use it."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


ENTRY_POINTS = [  # (label, file suffix, function): cumulative times of the replay's stages
    ("AgentCore.handle (all per-message work)", "agent/agentcore/core.py", "handle"),
    ("  detector: SurfacingDetector.handle", "agent/detection/surfacing.py", "handle"),
    ("  recorder: Recorder.raw + record", "agent/recording/recorder.py", ("raw", "record")),
    ("  estimation: EstimationWorker.run", "agent/agentcore/jobs.py", "run"),
    ("read + decode: agent.recording.readers.decode", "agent/recording/readers.py", "decode"),
]


def profile(path: Path, out: Path | None) -> dict:
    """Cumulative time of the replay's stages under cProfile (seconds; profiling inflates them)."""
    prof = cProfile.Profile()
    prof.enable()
    replay(path, out_path=out, progress=False)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values())
    stages = {}
    for label, suffix, names in ENTRY_POINTS:
        names = (names,) if isinstance(names, str) else names
        stages[label] = round(sum(v[3] for (f, _, fn), v in stats.items() if f.endswith(suffix) and fn in names), 3)
    return {"total_s": round(total, 3), "cumulative_s": stages}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--speedup", type=float, default=200.0,
                    help="the simulated log's stream thinning: 200 gives 1 Hz DR/GPS/attitude as an "
                         "autopilot's telemetry link; 2000 is the demo's sparse recording")
    ap.add_argument("--log", type=Path, help="use this MCAP instead of generating one")
    ap.add_argument("--profile", action="store_true", help="also profile one replay by module")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="driftnav-bench-") as tmp:
        tmp = Path(tmp)
        log = args.log
        gen = None
        if log is None:
            log = tmp / "long.mcap"
            gen = generate(log, args.cycles, speedup=args.speedup)
            print(f"log: {gen['packets']} packets, {gen['cycles']} cycles, {gen['sim_time_s'] / 3600:.1f} h simulated, "
                  f"{gen['bytes'] / 2**20:.1f} MiB (generated in {gen['generate_s']:.1f} s)", flush=True)
        load_before = os.getloadavg()
        n_pure, *t_pure = timed(pure_decode, log)
        n_ours, *t_ours = timed(our_decode, log)
        stats = DecodeStats()
        agent, *t_replay = timed(replay, log, progress=False, stats=stats)
        _, *t_out = timed(replay, log, out_path=tmp / "out.mcap", progress=False)
        n_pure2, *t_pure2 = timed(pure_decode, log)  # again, to bracket the load
        load_after = os.getloadavg()
        if not (n_pure == n_ours == stats.messages == n_pure2):
            print(f"message counts differ: pure {n_pure}, ours {n_ours}, replay {stats.messages}", file=sys.stderr)
            return 1
        pure = [min(a, b) for a, b in zip(t_pure, t_pure2)]  # (wall, cpu)
        rows = [("pure decode (mcap reader + pymavlink parse_buffer)", pure),
                ("our read + decode (agent.recording.readers)", t_ours),
                ("replay, no output", t_replay), ("replay --out OUT.mcap", t_out)]
        print(f"\n{'':52} {'CPU s':>7} {'msg/s':>8} {'x pure':>7} {'wall s':>8}")
        for name, (wall, cpu) in rows:
            print(f"{name:52} {cpu:7.2f} {n_pure / cpu:8.0f} {pure[1] / cpu:7.2f} {wall:8.2f}")
        ratio = pure[1] / t_replay[1]
        print(f"\nreplay / pure decode = {ratio:.2f} by CPU time, {pure[0] / t_replay[0]:.2f} by wall time "
              f"(goal >= {GOAL}); {len(agent.cycles)} cycles; load {load_before[0]:.1f} -> {load_after[0]:.1f} "
              f"on {os.cpu_count()} CPUs")
        r = lambda x: round(x, 3)  # noqa: E731
        result = {
            "bench": "replay", "log": gen or {"path": str(log)}, "messages": n_pure, "clock": "process CPU time",
            "pure_decode_cpu_s": [r(t_pure[1]), r(t_pure2[1])], "pure_decode_wall_s": [r(t_pure[0]), r(t_pure2[0])],
            "pure_decode_mps": round(n_pure / pure[1]),
            "our_decode_cpu_s": r(t_ours[1]), "our_decode_mps": round(n_pure / t_ours[1]),
            "replay_cpu_s": r(t_replay[1]), "replay_wall_s": r(t_replay[0]), "replay_mps": round(n_pure / t_replay[1]),
            "replay_out_cpu_s": r(t_out[1]), "replay_out_wall_s": r(t_out[0]),
            "replay_out_mps": round(n_pure / t_out[1]),
            "replay_vs_pure": r(ratio), "replay_vs_pure_wall": r(pure[0] / t_replay[0]),
            "replay_out_vs_pure": r(pure[1] / t_out[1]),
            "goal": GOAL, "goal_met": ratio >= GOAL, "cycles": len(agent.cycles),
            "loadavg_before": [round(x, 2) for x in load_before], "loadavg_after": [round(x, 2) for x in load_after],
            "cpus": os.cpu_count(), "platform": platform.platform(), "versions": versions(),
            "time_utc": utc_stamp(),
        }
        if args.profile:
            result["profile"] = profile(log, None)
            prof = result["profile"]
            print(f"\nprofile of one replay without output ({prof['total_s']:.1f} s under cProfile), cumulative:")
            for k, v in prof["cumulative_s"].items():
                print(f"  {k:50} {v:7.2f} s {100 * v / prof['total_s']:5.0f}%")
    write_json(args.json, result)
    if args.json:
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
