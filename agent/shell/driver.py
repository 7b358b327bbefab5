"""Carrying out the core's actions: the one place live, resume and replay share.

A driver feeds `AgentCore.handle` its typed inputs (`agent.agentcore.inputs`) and hands every
list of actions it gets back to `ActionRunner.run`; an estimation job's result goes back in as
`EstimationDone`.
What differs between drivers is only what the runner is given: a `send` (live) or none, a
recorder or none, and how estimation jobs run (`run_inline` here, or on a worker thread).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

from agent.agentcore import actions as A
from agent.agentcore import AgentCore, EstimationWorker
from agent.agentcore.inputs import EstimationDone
from agent.shell.files import write_json_atomic

core_log = logging.getLogger("driftnav.core")
log = logging.getLogger("driftnav.shell.driver")


def timed_run(worker: EstimationWorker, job):
    """(result, elapsed ms): the job, timed on the host (timings go to the /timing channel only)."""
    t0 = time.perf_counter()
    result = worker.run(job)
    return result, (time.perf_counter() - t0) * 1e3


class ActionRunner:
    """Executes actions for one core. `submit(job, deliver)` runs a job and calls
    `deliver(result, elapsed_ms)` later (or at once); default: inline, in order."""

    def __init__(self, core: AgentCore, worker: EstimationWorker, *, clock_ns: Callable[[], int],
                 send: Callable | None = None, recorder=None, summary_json=None,
                 submit: Callable | None = None, on_result: Callable | None = None,
                 min_log_level: int = logging.NOTSET):
        self.core = core
        self.worker = worker
        self.clock_ns = clock_ns
        self.send = send
        self.recorder = recorder
        self.summary_json = summary_json
        self.submit = submit or self.run_inline
        self.on_result = on_result
        self.min_log_level = min_log_level
        self.record_raw_in = True
        self.suppressed_logs = 0
        self.in_progress = False    # a replay under way: the summaries it writes are marked partial

    def run(self, actions: list) -> None:
        for a in actions:
            kind = type(a)
            if kind is A.RecordRaw:
                if self.recorder is not None and (self.record_raw_in or a.direction != "in"):
                    self.recorder.raw(a.direction, a.packet, a.publish_ns)
            elif kind is A.Record:
                if self.recorder is not None:
                    self.recorder.record(a.topic, a.schema, a.obj, a.publish_ns)
            elif kind is A.Send:
                if self.send is not None:
                    self.send(a.msg)
            elif kind is A.Log:
                if a.level >= self.min_log_level:
                    core_log.log(a.level, "%s", a.text)
                else:
                    self.suppressed_logs += 1
            elif kind is A.Submit:
                self.submit(a.job, self.deliver)
            elif kind is A.AddMetadata:
                if self.recorder is not None:
                    self.recorder.add_metadata(a.name, a.data)
            elif kind is A.Rotate:
                if self.recorder is not None:
                    self.recorder.rotate(a.reason)
            elif kind is A.SummaryChanged:
                flush = getattr(self.recorder, "flush", None)  # views have none
                if flush is not None:
                    flush()  # the recording holds at least what the summary says, even after a kill -9
                self.write_summary()
            else:
                raise TypeError(f"unknown action {kind.__name__}")

    def run_inline(self, job, deliver) -> None:
        deliver(*timed_run(self.worker, job))

    def deliver(self, result, elapsed_ms: float | None = None) -> None:
        if self.on_result is not None:
            self.on_result(result)
        self.run(self.core.handle(EstimationDone(result, elapsed_ms), self.clock_ns()))

    def write_summary(self, *, partial: bool | None = None) -> None:
        """The summary JSON now; `partial` defaults to whether a replay is still under way."""
        if self.summary_json is None:
            return
        try:
            write_json_atomic(self.summary_json, self.core.summary(
                partial=self.in_progress if partial is None else partial))
        except (OSError, ValueError) as exc:
            log.error("cannot write summary %s: %s", self.summary_json, exc)
