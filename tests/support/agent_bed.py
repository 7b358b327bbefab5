"""The agent's live wiring without sockets or threads: AgentCore, its worker, an ActionRunner."""

from __future__ import annotations

from typing import Callable

from agent.agentcore import AgentCore, EstimationWorker
from agent.agentcore.inputs import LoggedSurfacing, Telemetry, Tick
from agent.core.config import AgentConfig
from agent.shell.driver import ActionRunner


class AgentBed:
    """Feed messages with `on_message`, timers with `poll` (the core's `Telemetry` and `Tick`);
    estimation runs inline, in order.
    `clock()` is the driver's time in seconds (what live passes as the monotonic clock)."""

    def __init__(self, config: AgentConfig, *, send: Callable | None = None, intended=None, recorder=None,
                 summary_json=None, clock: Callable[[], float] = lambda: 0.0, steering: bool | None = None):
        self.clock = clock
        self.core = AgentCore(config, intended=intended, steering=steering)
        self.worker = EstimationWorker(config.estimator, config.learn_every)
        self.runner = ActionRunner(self.core, self.worker, clock_ns=self.now_ns, send=send, recorder=recorder,
                                   summary_json=summary_json or config.summary_json)

    def now_ns(self) -> int:
        return int(self.clock() * 1e9)

    def on_message(self, msg, packet: bytes) -> None:
        self.runner.run(self.core.handle(Telemetry(msg, packet), self.now_ns()))

    def poll(self) -> None:
        self.runner.run(self.core.handle(Tick(), self.now_ns()))

    def surfaced(self, ev) -> None:
        self.runner.run(self.core.handle(LoggedSurfacing(ev), self.now_ns()))

    @property
    def estimator(self):
        return self.worker.estimator
