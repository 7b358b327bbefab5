"""The live driver: a MAVLink link, the recorder and one estimation thread around `AgentCore`.

    link --(msg, packet)--> AgentCore.handle --actions--> ActionRunner: send / record / log / submit
                                  ^                                                  |
                                  +------ on_result <-- worker thread (GP-EM) <-----+

Estimation runs on one worker thread, jobs strictly in order, so the event loop never stalls
and the estimates are the ones replay computes inline. The core gets the host's monotonic
clock (mission deadlines); the recorder stamps log times with the host's Unix clock.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import logging
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from agent.agentcore import AgentCore, EstimationWorker
from agent.agentcore.inputs import FleetDiveReceived, Tick
from agent.core.config import AgentConfig
from agent.recording import channels
from agent.recording.recorder import Recorder
from agent.shell.driver import ActionRunner, timed_run
from agent.shell.files import load_mission
from agent.shell.fleet import FleetFeed, FleetWatch
from agent.shell.link import Link, load_signing_key
from agent.shell.live_view import LiveView
from agent.shell.resume import Resumer
from agent.shell.sinks import attach_log, close_recorder, detach_log, one_sink, open_recorder
from agent.shell.web import StatusServer, StatusSink

log = logging.getLogger("driftnav.shell.runtime")

POLL_INTERVAL_S = 0.02
STATUS_INTERVAL_S = 0.5     # how often the status page gets the link's and the vehicle's state
DRAIN_TIMEOUT_S = 30.0
LINK_DRAIN_S = 20.0         # at shutdown, handle what already arrived (the socket and what was read
                            # ahead of handling: a busy agent may hold seconds of it) before closing


def _malloc_trim():
    """glibc's malloc_trim, or None elsewhere (musl, macOS)."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


MALLOC_TRIM = _malloc_trim()


def run_and_release(worker: EstimationWorker, job):
    """One estimation job, then the C heap's free pages handed back to the system: a learning
    frees tens of MB of temporaries that glibc would otherwise keep, and a long mission's RSS
    would creep up by them."""
    try:
        return timed_run(worker, job)
    finally:
        if MALLOC_TRIM is not None:
            MALLOC_TRIM(0)


class ThreadSubmit:
    """Jobs on one worker thread; results delivered on the event loop in submission order."""

    def __init__(self, loop: asyncio.AbstractEventLoop, worker: EstimationWorker):
        self.loop = loop
        self.worker = worker
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="estimator")
        self.pending = 0

    def __call__(self, job, deliver) -> None:
        self.pending += 1

        def done(fut):
            self.pending -= 1
            exc = fut.exception()
            if exc is not None:
                log.error("estimation job %s failed: %r; keeping the last good estimate", type(job).__name__, exc)
            else:
                deliver(*fut.result())

        fut = self.loop.run_in_executor(self.pool, run_and_release, self.worker, job)
        fut.add_done_callback(done)

    async def drain(self, timeout_s: float = DRAIN_TIMEOUT_S) -> None:
        t0 = time.monotonic()
        while self.pending and time.monotonic() - t0 < timeout_s:
            await asyncio.sleep(0.02)


async def _open_views(config: AgentConfig):
    """(status sink, its HTTP server, live Foxglove view), each None unless its port is set."""
    status = server = live = None
    if config.http_port is not None:
        status = StatusSink()
        for name, schema in channels.SCHEMAS.items():
            status.register_schema(name, schema)
        server = StatusServer(status, port=config.http_port)
        await server.start()
        log.info("status page on http://0.0.0.0:%d/", server.port)
    if config.foxglove_port is not None:
        live = LiveView(port=config.foxglove_port)
        for name, schema in channels.SCHEMAS.items():
            live.register_schema(name, schema)
        log.info("live Foxglove view on ws://0.0.0.0:%d", config.foxglove_port)
    return status, server, live


@dataclass
class LiveRun:
    """What a finished live run leaves: the core, the estimate, and the signal that stopped it."""

    core: AgentCore
    worker: EstimationWorker
    recorder: Recorder | None
    signal: int | None = None


def vehicle_state(core: AgentCore) -> dict:
    """What the status page shows of the vehicle and the estimate beyond the records: the
    detector's phase, the open dive's start (autopilot boot s), the current hyperparameters and
    the acceptance radius the plans use."""
    radius = core.accept_radius()
    return {"phase": core.detector.state.name.lower(), "dive_start_s": core.dive_start_s,
            "surfacings": core.surfacings, "hyperparameters": dict(core.hyperparameters),
            "accept_radius_m": radius.radius_m, "accept_radius_source": radius.source,
            "dropped": list(core.dropped[-5:])}


async def run_live(config: AgentConfig, stop: asyncio.Event | None = None) -> LiveRun:
    """Run the agent on a live link until SIGINT/SIGTERM (or `stop` is set)."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    stopped_by: list[int] = []

    def on_signal(sig: int) -> None:
        stopped_by.append(sig)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig)
        except (NotImplementedError, RuntimeError):
            pass
    key = load_signing_key(config.signing_key_file) if config.signing_key_file else None
    intended = load_mission(config.mission_file) if config.mission_file else None
    recorder = open_recorder(config)
    status, server, live = await _open_views(config)
    out = one_sink(recorder, status, live)   # the views are fed with or without a recording
    views = one_sink(status, live)
    if views is not None:
        attach_log(views)                     # the recorder has its own /log handler
    worker = EstimationWorker(config.estimator, config.learn_every)
    core = AgentCore(config, intended=intended, steering=False)
    link: Link | None = None

    def send(msg):
        if link is not None:
            link.send(msg)

    runner = ActionRunner(core, worker, clock_ns=time.monotonic_ns, send=send, recorder=out,
                          summary_json=config.summary_json, submit=ThreadSubmit(loop, worker))
    resumer = Resumer(core, runner, stop, views=status)

    def on_sent(msg, packet: bytes, host_time_ns: int) -> None:
        if out is not None:
            out.raw("out", packet)

    def on_raw(packet: bytes, host_time_ns: int, msg, shed: bool) -> None:
        if shed and recorder is not None:      # the rest is recorded by the core (or the resumer)
            recorder.raw("shed", packet, core.publish_ns(msg))

    link = Link(config.connect, resumer.on_message, on_sent, on_raw=on_raw if recorder is not None else None,
                target_system=lambda: core.target_system, signing_key=key, quiet_s=config.link_quiet_s)
    fleet = None
    if config.fleet_dir is not None:   # other vehicles' dives (agent.shell.fleet), once the core is live
        def take_fleet(dives) -> None:
            for d in dives:
                runner.run(core.handle(FleetDiveReceived(d), time.monotonic_ns()))

        fleet = FleetFeed(FleetWatch(config.fleet_dir, exclude=(config.log_dir,)), config.fleet_poll_s, take_fleet)
        log.info("fleet: reading other vehicles' dives from %s every %.0f s", config.fleet_dir, config.fleet_poll_s)
    await link.start()
    resumer.start()

    def tell_status() -> None:
        if status is not None:
            status.set_link(link.report() | {"connect": config.connect, "target_system": core.target_system,
                                             "signed": key is not None, "passive": config.passive})
            status.set_vehicle(vehicle_state(core))

    tell_status()
    told_s = time.monotonic()
    log.info("agent running on %s (%s), recording to %s", config.connect, "passive" if config.passive else "steering",
             recorder.path if recorder is not None and recorder.ok else "nowhere (see the recorder's error above)")
    try:
        while not stop.is_set():
            if resumer.live:
                now_ns = time.monotonic_ns()
                runner.run(core.handle(Tick(now_ns - int(link.input_lag_s() * 1e9)), now_ns))
                if fleet is not None:
                    fleet.tick(loop, now_ns / 1e9)
            else:
                resumer.poll()
            if recorder is not None:
                recorder.maybe_flush()
            if time.monotonic() - told_s >= STATUS_INTERVAL_S:
                told_s = time.monotonic()
                tell_status()
            try:
                await asyncio.wait_for(stop.wait(), POLL_INTERVAL_S)
            except asyncio.TimeoutError:
                pass
    finally:
        await link.drain(LINK_DRAIN_S)
        await runner.submit.drain()
        runner.write_summary()
        await link.close()
        tell_status()
        if server is not None:
            await server.close()
        if views is not None:
            detach_log(views)
        if live is not None:
            live.close()
        close_recorder(recorder)
        if recorder is not None and recorder.paths:
            log.info("recording closed: %s", ", ".join(map(str, recorder.paths)))
    return LiveRun(core, worker, recorder, stopped_by[0] if stopped_by else None)
