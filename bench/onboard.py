"""Resource budget of the onboard agent: one core, a long simulated mission, as live runs it.

The log: the bundled simulator run for `--cycles` surfacings (bench.replay.generate, the demo's
stream density). The agent: a child process pinned to one core with `taskset`, running the live
arrangement on an asyncio event loop: AgentCore and its ActionRunner with the estimation worker
thread (ThreadSubmit), recording to MCAP, with the status page's sink fed alongside (Fanout). The log's
packets are handed to the agent on the loop in small batches, as the link's reader would; while
the worker is busy (after a surfacing) they keep arriving at a trickle, so the loop must stay
responsive while the worker computes; between surfacings as fast as the core allows.

Measured in the child:
- RSS (VmRSS) at every surfacing and its maximum (VmHWM);
- CPU per surfacing, update and re-learning apart: the worker thread's own CPU time
  (`time.thread_time`) around each job, so waiting for the core or the GIL is not counted;
- event-loop lag: a task asking to sleep LAG_TICK_S; lag = how late it wakes (p50, p99, max);
- a single-threaded 1000 x 1000 Cholesky factorisation on the same core, the yardstick the
  per-surfacing update is compared with (machines differ by 2x; the ratio much less).

    python -m bench.onboard --cycles 300 --json bench/results/onboard.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import yardstick
from bench.report import utc_stamp, write_json

GOALS = {"rss_mb_max": 150.0, "loop_lag_p99_ms": 50.0, "update_over_cholesky": 0.5, "relearn_ms_at_end": 2000.0}
LAG_TICK_S = 0.01
BATCH = 20                 # packets per loop wake-up (the link drains what one read gives)
BUSY_GAP_S = 0.005         # pause between batches while the worker runs: ~4k packets/s keep arriving
END_WINDOW = 10            # "at end": median over the last this many surfacings
CHOLESKY_N = 1000
CHOLESKY_REPEATS = 7
# Raspberry Pi 4 (Cortex-A72, 1.5 GHz): published single-core OpenBLAS DGEMM ~3-4 GFLOP/s against
# ~12-15 on the x86 cores of the machines this runs on; a factor to multiply CPU times by, kept
# here as a stated assumption, not a measurement (the Cholesky ratio below is machine-free).
PI4_SLOWDOWN = 4.0


def rss_mb() -> tuple[float, float]:
    """(VmRSS, VmHWM) of this process in MiB."""
    vals = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            key, kb = line.split()[:2]
            vals[key] = int(kb) / 1024
    return vals["VmRSS:"], vals["VmHWM:"]


def cholesky_ms(n: int = CHOLESKY_N, repeats: int = CHOLESKY_REPEATS) -> float:
    """Median CPU ms of one n x n Cholesky (single BLAS thread): the bench's yardstick."""
    return yardstick.cholesky_ms(n, repeats, clock=time.thread_time)


async def run_agent(log_path: Path, out_dir: Path) -> dict:
    from agent.agentcore import AgentCore, EstimationWorker, LearnResult, UpdateResult
    from agent.agentcore.inputs import Tick
    from agent.core.config import AgentConfig
    from agent.recording.reader import open_recording
    from agent.recording.records import Packet
    from agent.shell.driver import ActionRunner, timed_run
    from agent.shell.feed import core_input
    from agent.shell.runtime import ThreadSubmit
    from agent.shell.sinks import Fanout, close_recorder, open_recorder
    from agent.shell.web import StatusSink

    import dataclasses

    loop = asyncio.get_running_loop()
    recording = open_recording(log_path)
    config = recording.config or AgentConfig()
    config = dataclasses.replace(config, passive=True, log_dir=out_dir, summary_json=None, mission_file=None,
                                 connect=None, resume=False)
    recorder = open_recorder(config)
    status = StatusSink()
    core = AgentCore(config, steering=False)
    worker = EstimationWorker(config.estimator, config.learn_every)
    jobs: list[dict] = []
    series: list[list[float]] = []
    callbacks: list[dict] = []

    def cpu_timed(w, job):
        """The worker's job with its thread CPU time (the update and re-learning costs)."""
        c0 = time.thread_time()
        result, wall_ms = timed_run(w, job)
        name = "update" if isinstance(result, UpdateResult) else "learn" if isinstance(result, LearnResult) \
            else type(job).__name__
        ran = not (isinstance(result, LearnResult) and result.hyperparameters is None)
        jobs.append({"job": name, "cpu_ms": 1e3 * (time.thread_time() - c0), "wall_ms": wall_ms, "ran": ran})
        return result, wall_ms

    class CpuThreadSubmit(ThreadSubmit):
        def __call__(self, job, deliver) -> None:
            self.pending += 1

            def done(fut):
                self.pending -= 1
                result, ms = fut.result()
                t0, c0 = time.perf_counter(), time.thread_time()
                deliver(result, ms)
                name = "update" if isinstance(result, UpdateResult) else "learn" if isinstance(result, LearnResult) \
                    else type(result).__name__
                callbacks.append({"job": name, "loop_ms": 1e3 * (time.perf_counter() - t0),
                                  "loop_cpu_ms": 1e3 * (time.thread_time() - c0)})
                if isinstance(result, UpdateResult):
                    series.append([len(core.cycles), round(rss_mb()[0], 2)])

            self.loop.run_in_executor(self.pool, cpu_timed, self.worker, job).add_done_callback(done)

    threaded = CpuThreadSubmit(loop, worker)
    runner = ActionRunner(core, worker, clock_ns=time.monotonic_ns, recorder=Fanout(recorder, status),
                          submit=threaded)
    lags: list[float] = []
    stop = asyncio.Event()

    async def ticker():
        while not stop.is_set():
            t = loop.time()
            await asyncio.sleep(LAG_TICK_S)
            lags.append(1e3 * max(0.0, loop.time() - t - LAG_TICK_S))

    tick = asyncio.create_task(ticker())
    n = 0   # packets (a recording's items are other vehicles' dives too, where it took some in)
    t0, c0 = time.perf_counter(), time.process_time()
    batch = 0
    for item in recording:      # as a live link hears them: on the host's clock
        given = core_input(item)
        if given is not None:
            runner.run(core.handle(given, time.monotonic_ns()))
        n += type(item) is Packet
        batch += 1
        if batch >= BATCH:
            batch = 0
            runner.run(core.handle(Tick(), time.monotonic_ns()))
            await asyncio.sleep(BUSY_GAP_S if threaded.pending else 0)
    await threaded.drain(timeout_s=600.0)
    stop.set()
    await tick
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    close_recorder(recorder)
    return {"messages": n, "cycles": len(core.cycles), "fleet_dives": len(core.summary().get("fleet") or []),
            "jobs": jobs, "rss_series": series, "lags_ms": lags,
            "wall_s": wall_s, "cpu_s": cpu_s, "callbacks": callbacks, "status_cycles": len(status.state()["cycles"])}


def child(log_path: Path, out_json: Path) -> int:
    with tempfile.TemporaryDirectory(prefix="driftnav-onboard-") as tmp:
        res = asyncio.run(run_agent(log_path, Path(tmp)))
    res["rss_mb_max"] = rss_mb()[1]   # before the yardstick's own 1000 x 1000 matrices
    res["cholesky_1000_ms"] = cholesky_ms()
    res["cholesky_1000_ms_after"] = cholesky_ms()
    res["affinity"] = sorted(os.sched_getaffinity(0))
    out_json.write_text(json.dumps(res))
    return 0


def summarise(res: dict) -> dict:
    updates = [j for j in res["jobs"] if j["job"] == "update"]
    relearns = [j for j in res["jobs"] if j["job"] == "learn" and j["ran"]]
    lags = np.array(res["lags_ms"]) if res["lags_ms"] else np.zeros(1)
    series = res["rss_series"]
    cb_cpu = np.array([c["loop_cpu_ms"] for c in res["callbacks"] if c["job"] == "update"] or [0.0])
    rss = [r for _, r in series]
    warm = rss[len(rss) // 3] if rss else 0.0
    chol = min(res["cholesky_1000_ms"], res["cholesky_1000_ms_after"])
    upd_end = float(np.median([j["cpu_ms"] for j in updates[-END_WINDOW:]])) if updates else float("nan")
    rel_end = float(np.median([j["cpu_ms"] for j in relearns[-END_WINDOW:]])) if relearns else float("nan")
    r = lambda x, d=2: round(float(x), d)  # noqa: E731
    out = {
        "cycles": res["cycles"], "messages": res["messages"], "fleet_dives": res["fleet_dives"],
        "rss_mb_max": r(res["rss_mb_max"]), "rss_mb_series": series,
        "rss_mb_after_warmup": r(warm), "rss_mb_end": r(rss[-1] if rss else 0.0),
        "rss_growth_after_warmup_mb": r((rss[-1] - warm) if rss else 0.0),
        "loop_lag_p50_ms": r(np.percentile(lags, 50)), "loop_lag_p99_ms": r(np.percentile(lags, 99)),
        "loop_lag_max_ms": r(lags.max()), "loop_lag_samples": int(len(res["lags_ms"])),
        # the loop's own share of the lag: CPU time of the work each finished update hands the loop
        # (records, GeoJSON layers, sinks), free of other processes' load on the core
        "loop_update_cpu_ms_p50": r(np.percentile(cb_cpu, 50)), "loop_update_cpu_ms_max": r(cb_cpu.max()),
        "update_ms_at_end": r(upd_end), "relearn_ms_at_end": r(rel_end, 1),
        "update_ms_series": [[i + 1, r(j["cpu_ms"])] for i, j in enumerate(updates)],
        "relearn_ms_series": [[i + 1, r(j["cpu_ms"], 1)] for i, j in enumerate(relearns)],
        "relearns": len(relearns),
        "cholesky_1000_ms": r(chol), "update_over_cholesky": r(upd_end / chol, 3),
        "agent_cpu_s": r(res["cpu_s"], 1), "agent_wall_s": r(res["wall_s"], 1),
        "cpu_clock": "worker thread CPU time (time.thread_time)", "pinned_to_cpus": res["affinity"],
        "status_page_cycles": res["status_cycles"],
    }
    out["goals"] = {k: {"goal": v, "value": out[k], "met": bool(out[k] <= v)} for k, v in GOALS.items()}
    out["pi4_estimate"] = {
        "assumed_slowdown": PI4_SLOWDOWN,
        "update_ms_at_end": r(upd_end * PI4_SLOWDOWN), "relearn_ms_at_end": r(rel_end * PI4_SLOWDOWN, 1),
        "cholesky_1000_ms": r(chol * PI4_SLOWDOWN),
        "note": "CPU times scale with the core's speed, so the update/Cholesky ratio carries over; RSS "
                "does not scale (same code and data, 64-bit OS); loop lag grows at most by the slowdown "
                "for the loop's own work, and re-learning runs on the worker thread, off the loop",
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--core", type=int, help="CPU to pin the agent to (default: the last one allowed)")
    ap.add_argument("--log", type=Path, help="use this MCAP instead of generating one")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", nargs=2, metavar=("LOG", "OUT_JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(Path(args.child[0]), Path(args.child[1]))
    if shutil.which("taskset") is None:
        print("taskset (util-linux) is needed to pin the agent to one core", file=sys.stderr)
        return 2
    core = args.core if args.core is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})   # the log generation too: this bench uses one core throughout
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="driftnav-bench-") as tmp:
        tmp = Path(tmp)
        log, gen = args.log, None
        if log is None:
            from bench.replay import generate

            log = tmp / "long.mcap"
            gen = generate(log, args.cycles, speedup=2000.0)
            print(f"log: {gen['packets']} packets, {gen['cycles']} cycles, {gen['sim_time_s'] / 86400:.1f} days "
                  f"simulated, generated in {gen['generate_s']:.0f} s", flush=True)
        out = tmp / "child.json"
        cmd = ["taskset", "-c", str(core), sys.executable, "-m", "bench.onboard", "--child", str(log), str(out)]
        subprocess.run(cmd, check=True, cwd=Path(__file__).resolve().parents[1])
        res = json.loads(out.read_text())
    result = {"bench": "onboard", **summarise(res), "log": gen or {"file": args.log.name},
              "loadavg_before": [round(x, 2) for x in load_before],
              "loadavg_after": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
              "machine": platform.machine(), "python": platform.python_version(),
              "seconds": round(time.perf_counter() - t_start, 1),
              "time_utc": utc_stamp()}
    print(f"\n{result['cycles']} cycles, {result['messages']} messages on CPU {core}; "
          f"agent {result['agent_cpu_s']} s CPU in {result['agent_wall_s']} s")
    print(f"{'measure':34} {'value':>10} {'goal':>8}  met   Pi 4 (x{PI4_SLOWDOWN:g}, estimated)")
    pi = result["pi4_estimate"]
    for key, g in result["goals"].items():
        print(f"{key:34} {g['value']:10.3f} {g['goal']:8.3g}  {'yes' if g['met'] else 'NO ':3}   {pi.get(key, '')}")
    for key in ("update_ms_at_end", "cholesky_1000_ms", "rss_mb_after_warmup", "rss_mb_end",
                "rss_growth_after_warmup_mb", "loop_lag_p50_ms", "loop_lag_max_ms", "loop_update_cpu_ms_p50",
                "loop_update_cpu_ms_max"):
        print(f"{key:34} {result[key]:10.3f} {'':8}        {pi.get(key, '')}")
    write_json(args.json, result)
    if args.json:
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
