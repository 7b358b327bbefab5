"""Keeping up on a busy computer: the demo (simulator + live agent over UDP loopback) idle and
beside four CPU-bound processes, at 1000x and 2000x, in one run.

    python -m bench.load --json bench/results/load.json

Per run: truth cycles vs cycles the agent detected (matched by the boot time of the surfacing
fix), the surfacing-to-upload latency (median, max: wall time from the agent's receipt of the
first telemetry stamped at or after the surfacing fix's boot time to its compensated upload
landing, both host times from the agent's recording), how many legs flew a compensated aim, and the link's worst processing and
event-loop lag when it said it fell behind, how often it asked the autopilot for other telemetry
intervals, the agent socket's largest receive queue and the datagrams the kernel dropped on it
(Linux /proc/net/udp, sampled every 0.2 s), and the 1-minute load average at the end (the
"idle" runs are only as idle as the machine). The busy runs start four `while 1: pass`
processes (on a 2-core machine: three processes for every core) and stop them afterwards.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.recording.channels import TOPIC_UPLOAD  # noqa: E402
from agent.recording.readers import iter_mcap_json, iter_mcap_raw  # noqa: E402
from agent.tools.demo import (nearest_truth_cycle, score, start_processes, stop_agent, truth_cycles,
                              udp_socket_figures)  # noqa: E402
from bench.report import write_json  # noqa: E402

HOGS = 4
SPEEDUPS = (1000.0, 2000.0)
CYCLES = 4
SIM_TIMEOUT_S = 240.0


def start_hogs(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    for h in hogs:
        h.send_signal(signal.SIGKILL)
        h.wait()


def boot_log_times(mcap: Path) -> tuple[np.ndarray, np.ndarray]:
    """(boot s, host log time s) of every received GLOBAL_POSITION_INT (it carries time_boot_ms),
    in order; a reboot starts the boot clock again, so only the last boot's are kept."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    boot, host = [], []
    for raw in iter_mcap_raw(mcap):
        for m in parser.parse_buffer(raw.packet) or []:
            if m.get_type() == "GLOBAL_POSITION_INT":
                if boot and m.time_boot_ms / 1e3 < boot[-1] - 1.0:
                    boot, host = [], []
                boot.append(m.time_boot_ms / 1e3)
                host.append(raw.log_time_ns / 1e9)
    return np.array(boot), np.array(host)


def upload_latencies_s(mcap: Path) -> list[float]:
    """Wall s from the first telemetry at/after each surfacing to the landing of its compensated upload."""
    boot, host = boot_log_times(mcap)
    out = []
    for log_ns, rec in iter_mcap_json(mcap, TOPIC_UPLOAD):
        if not rec.get("ok") or boot.size == 0:
            continue
        k = int(np.searchsorted(boot, rec["time_s"] - 1e-6))
        if k < boot.size:
            out.append(log_ns / 1e9 - host[k])
    return out


class SocketWatch:
    """Samples the agent socket's receive queue and drop count every 0.2 s on a thread."""

    def __init__(self, port: int):
        self.port, self.max_queue, self.drops = port, 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            got = udp_socket_figures(self.port)
            if got is not None:
                self.max_queue, self.drops = max(self.max_queue, got[0]), max(self.drops, got[1])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _lags(log_text: str) -> dict:
    lags = [(float(a), float(b)) for a, b in
            re.findall(r"falling behind .*?handling packets ([\d.]+) s after they arrived, event loop ([\d.]+) s",
                       log_text)]
    return {"behind_warnings": len(lags), "worst_processing_lag_s": max((a for a, _ in lags), default=0.0),
            "worst_loop_lag_s": max((b for _, b in lags), default=0.0),
            "interval_requests": len(re.findall(r"telemetry intervals asked for", log_text))}


def one_run(run_dir: Path, speedup: float, cycles: int, busy: bool) -> dict:
    hogs = start_hogs(HOGS) if busy else []
    t0 = time.monotonic()
    try:
        agent, sim, paths = start_processes(run_dir, cycles=cycles, seed=0, speedup=speedup)
        watch = SocketWatch(paths["port"])
        try:
            sim_rc = sim.wait(timeout=SIM_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim_rc = None
        agent_rc = stop_agent(agent, port=paths["port"])
        watch.stop()
    finally:
        stop_hogs(hogs)
    wall_s = time.monotonic() - t0
    row = {"speedup": speedup, "busy": busy, "hogs": len(hogs), "sim_rc": sim_rc, "agent_rc": agent_rc,
           "wall_s": round(wall_s, 1), "load_avg_1min": round(os.getloadavg()[0], 2),
           "max_socket_queue_bytes": watch.max_queue, "kernel_drops": watch.drops}
    truth = json.loads(paths["truth"].read_text()) if paths["truth"].exists() else {"cycles": []}
    summary = json.loads(paths["summary"].read_text()) if paths["summary"].exists() else {"cycles": [], "uploads": []}
    tcs = truth_cycles(truth)
    matched = {nearest_truth_cycle(c["surface_time_s"], truth)[0]["index"] for c in summary["cycles"]
               if tcs and nearest_truth_cycle(c["surface_time_s"], truth)[1] < 30.0}
    row |= {"truth_cycles": len(tcs), "cycles_detected": len(matched),
            "uploads_ok": sum(bool(u["ok"]) for u in summary.get("uploads", []))}
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    lat = upload_latencies_s(mcaps[0]) if mcaps else []
    row |= {"upload_latency_median_s": float(np.median(lat)) if lat else math.nan,
            "upload_latency_max_s": float(np.max(lat)) if lat else math.nan, "latencies_s": [round(x, 3) for x in lat]}
    if mcaps and tcs:
        rows = score(mcaps[0], truth)["rows"]
        legs = [r for r in rows if "compensated" in r]
        row |= {"legs": len(legs), "compensated_legs": sum(r["compensated"] for r in legs)}
    row |= _lags(paths["agent_log"].read_text())
    return row


def print_table(rows: list[dict]) -> None:
    print(f"{'speedup':>7} {'machine':>8} {'cycles':>9} {'uploads':>7} {'latency med s':>13} {'max s':>7} "
          f"{'comp legs':>9} {'behind':>6} {'proc lag s':>10} {'loop lag s':>10} {'slowed':>6} {'queue MB':>8} "
          f"{'drops':>6} {'wall s':>7} {'load':>5}")
    for r in rows:
        print(f"{r['speedup']:7.0f} {'busy' if r['busy'] else 'idle':>8} "
              f"{r['cycles_detected']:>4}/{r['truth_cycles']:<4} {r['uploads_ok']:>7} "
              f"{r['upload_latency_median_s']:13.3f} {r['upload_latency_max_s']:7.3f} "
              f"{r.get('compensated_legs', 0):>4}/{r.get('legs', 0):<4} {r['behind_warnings']:>6} "
              f"{r['worst_processing_lag_s']:10.1f} {r['worst_loop_lag_s']:10.1f} {r['interval_requests']:>6} "
              f"{r['max_socket_queue_bytes'] / 2**20:8.1f} {r['kernel_drops']:>6} {r['wall_s']:7.0f} {r['load_avg_1min']:5.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--cycles", type=int, default=CYCLES)
    ap.add_argument("--keep", type=Path, help="keep the runs' files in this directory")
    ap.add_argument("--only", choices=["idle", "busy"], help="run one machine state only")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="driftnav-load-") as tmp:
        tmp = args.keep or tmp
        for speedup in SPEEDUPS:
            for busy in [b for b in (False, True) if args.only is None or args.only == ("busy" if b else "idle")]:
                row = one_run(Path(tmp) / f"{speedup:.0f}-{'busy' if busy else 'idle'}", speedup, args.cycles, busy)
                rows.append(row)
                print_table([row])
    print()
    print_table(rows)
    write_json(args.json, {"cpu_count": os.cpu_count(), "hogs": HOGS, "cycles": args.cycles, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
