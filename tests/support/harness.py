"""The pure simulated autopilot and the agent's core in one process, wired message by message."""

from __future__ import annotations

import fcntl
import json
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.config import AgentConfig
from agent.navigation.mission import MissionClient
from sim.autopilot import Autopilot, SimConfig
from tests.support.agent_bed import AgentBed

A = mavlink
GCS = (255, 190)
TOL_M = 20.0          # drift vs truth: GPS noise at both ends plus the surface drift before the fix
# Telemetry every 5-10 s (a simulator at 1000-2000x, or a slow radio) with 30 % loss (and late
# packets dropped) has holes of a minute or two (12 samples lost in a row: p ~ 6e-6 per sample,
# a few % of runs): the detector must wait longer than that before it calls a stream stopped or
# a track broken (at 2 Hz the defaults, 5 s and 30 s, are ample).
LOSSY_LINK = {"frozen_timeout_s": 240.0, "max_gap_s": 300.0}
# The simulated vehicle reports its through-water speed in VFR_HUD (as the demo configures it):
# the agent's own dead reckoning then knows when the vehicle is not propelled.
SPEED_LOG = {"speed_mps": 1.0}     # the simulated vehicle's through-water speed, as a user gives it
# The harness streams telemetry every 10 s (5 s for some tests): a stream counts as stopped after
# three missing samples, not after the 5 s floor meant for 2 Hz.
THINNED = SPEED_LOG | {"frozen_timeout_s": 30.0}


# ============================================================================ the in-process bed
class Harness:
    """The pure simulated autopilot and an AgentCore, wired message by message (see module docstring).

    The agent's clock is sim time / `rate`; the mission server's wall clock is the same. A
    ground station (`gcs`, a MissionClient as 255/190) can talk to the autopilot on its own
    link: what the autopilot addresses to it goes to it alone, as ArduPilot routes it.
    """

    def __init__(self, sim: SimConfig, config: AgentConfig | None = None, *, rate: float = 100.0, tamper=None,
                 recorder=None):
        self.ap = Autopilot(sim)
        self.rate = rate
        self.tamper = tamper
        self.enc_ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.enc_ag = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.enc_gcs = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self.to_ap: list = []
        config = config or AgentConfig(log_dir=None, learn_every=0, detector=THINNED)
        self.bed = AgentBed(config, send=self.to_ap.append, clock=self.wall, recorder=recorder)
        self.recorder = recorder
        self.agent = self.bed.core
        self.gcs: MissionClient | None = None
        self.gcs_events: list = []
        self.sent: list = []
        self._hb = -1.0

    def wall(self) -> float:
        return self.ap.time_s / self.rate

    def _pack(self, enc, msg) -> bytes:
        buf = bytes(msg.pack(enc))
        enc.seq = (enc.seq + 1) % 256
        return buf

    def to_agent(self, msgs) -> None:
        for m in msgs:
            if m.get_type() != "BAD_DATA" and getattr(m, "target_system", 0) == GCS[0] and \
                    m.get_type().startswith("MISSION_"):
                self._to_gcs(m)
                continue
            for t in (self.tamper(self, m) if self.tamper else [m]):
                buf = t if isinstance(t, bytes) else self._pack(self.enc_ap, t)
                for d in self.dec.parse_buffer(buf) or []:
                    if d.get_type() != "BAD_DATA":
                        self.bed.on_message(d, bytes(d.get_msgbuf()))

    def _to_gcs(self, m) -> None:
        d = self.dec.parse_buffer(self._pack(self.enc_ap, m))[0]
        self._to_ap(self.enc_gcs, self.gcs.handle(d, self.wall()))
        self.gcs_events += self.gcs.take_events()

    def _to_ap(self, enc, msgs) -> None:
        for m in msgs:
            buf = self._pack(enc, m)
            if enc is self.enc_ag and self.recorder is not None:
                self.recorder.raw("out", buf)       # as the live link records what it sends
            for d in self.dec.parse_buffer(buf) or []:
                self.to_agent(self.ap.handle(d, wall_s=self.wall()))

    def gcs_upload(self, items) -> None:
        self.gcs = self.gcs or MissionClient(1, 1, own_system=GCS[0], own_component=GCS[1])
        self._to_ap(self.enc_gcs, self.gcs.start_upload(items, self.wall()))

    def run(self, until=None, max_s: float = 1e6):
        ap = self.ap
        while not ap.finished and ap.time_s < max_s and not (until is not None and until(self)):
            out = ap.step(ap.runner.dt_s, wall_s=self.wall())
            if self.wall() - self._hb >= 1.0:
                self._hb = self.wall()
                self.to_ap.append(A.MAVLink_heartbeat_message(A.MAV_TYPE_ONBOARD_CONTROLLER, A.MAV_AUTOPILOT_INVALID,
                                                              0, 0, A.MAV_STATE_ACTIVE, 3))
            self.to_agent(out)
            if self.gcs is not None:
                self._to_ap(self.enc_gcs, self.gcs.poll(self.wall()))
                self.gcs_events += self.gcs.take_events()
            self.bed.poll()
            for _ in range(100):
                if not self.to_ap:
                    break
                out, self.to_ap[:] = list(self.to_ap), []
                self.sent += out
                self._to_ap(self.enc_ag, out)
        return self


def sim_config(**kw) -> SimConfig:
    base = dict(speedup=1000.0, dt_s=2.0, max_wall_hz=100.0, square_m=2000.0, surface_s=120.0, cycles=3, seed=1,
                bad_fix_prob=0.0, autostart="heartbeat", flow="uniform", flow_params=dict(east_mps=0.2, north_mps=-0.1))
    base.update(kw)
    return SimConfig(**base)


def recorded_run(sim: SimConfig, config: AgentConfig, mcap_path) -> Harness:
    """`Harness(sim, config).run()` with the agent's recorder writing `mcap_path` (the live
    wiring's recording, on the harness's clock counted from the simulator's epoch: a host's Unix
    clock, as a .tlog written from the recording needs)."""
    from agent.shell.sinks import close_recorder, open_recorder

    box: list[Harness] = []
    rec = open_recorder(config, path=mcap_path,
                        clock_ns=lambda: int((sim.epoch_unix_s + (box[0].wall() if box else 0.0)) * 1e9))
    try:
        box.append(Harness(sim, config, recorder=rec))
        box[0].run()
    finally:
        close_recorder(rec)
    return box[0]


def demo_recording(run_dir: Path, cycles: int = 6) -> dict:
    """The demo's mission (`python -m agent demo`: a 10 km square in the simulator's default
    double gyre, 600 s at the surface, seed 0) flown by the pure simulated autopilot against the
    agent's core and recorded as the live agent records it, with the configuration read from a
    TOML file (`--config` for the replays of a .tlog, which names none), the summary JSON the
    agent writes and the simulator's truth as its --truth JSON holds it. Made once in `run_dir`:
    a later call, from this process or another one (parallel test workers), reads it back.
    Keys: mcap, truth_data, summary_data, log_dir, config_toml."""
    run_dir.mkdir(parents=True, exist_ok=True)
    paths = {"mcap": run_dir / "run.mcap", "truth": run_dir / "truth.json", "summary": run_dir / "summary.json",
             "toml": run_dir / "agent.toml"}
    with open(run_dir / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # released when the file closes
        if not paths["truth"].exists():
            _record_demo(paths, run_dir, cycles)
    return {"mcap": paths["mcap"], "truth_data": json.loads(paths["truth"].read_text()),
            "summary_data": json.loads(paths["summary"].read_text()), "log_dir": run_dir,
            "config_toml": paths["toml"]}


def _record_demo(paths: dict, run_dir: Path, cycles: int) -> None:
    from agent.shell.config import load_config
    from agent.tools.demo import SQUARE_KM, SURFACE_S

    paths["toml"].write_text("[detector]\n" + "".join(f"{k} = {v!r}\n" for k, v in THINNED.items()))
    config = load_config(paths["toml"], log_dir=str(run_dir), summary_json=str(paths["summary"]))
    sim = SimConfig(speedup=1000.0, dt_s=2.0, max_wall_hz=100.0, square_m=SQUARE_KM * 1e3, surface_s=SURFACE_S,
                    cycles=cycles, seed=0, autostart="heartbeat")
    h = recorded_run(sim, config, paths["mcap"])
    paths["truth"].write_text(json.dumps(h.ap.truth_document()))     # last: it marks the recording made
