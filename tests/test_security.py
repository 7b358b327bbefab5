"""No one in where they don't belong, and no recording failure stops the agent (real processes).

- signing: the simulator and the agent sign; an unsigned spoofer and a wrongly signed one (with
  a far-future timestamp) aimed at the agent's port change nothing: cycles and an accepted
  upload of the simulator's own route, nothing of theirs recorded or answered;
- `--target-system 1` with a stranger (system 7) that heartbeats as an autopilot before the
  real one: the agent speaks only to system 1, and only with its own packets (never forwards);
- an unwritable log directory and a disk that fills up mid-run: one clear error, the agent
  goes on estimating without recording;
- key files: a group/world-readable or malformed key is refused by both CLIs.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import hashlib
import json
import resource
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.tools.demo import drift_error_m, free_udp_port, nearest_truth_cycle, truth_cycles
from agent.recording.readers import decode, iter_mcap_raw
from agent.shell.link import COMPANION_COMPONENT

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
SIM_ARGS = ("--speedup", "2000", "--square-km", "10", "--surface-s", "600", "--autostart", "heartbeat")
KEY = bytes(range(100, 132))
pytestmark = pytest.mark.slow


def agent_cmd(port: int, *extra) -> list[str]:
    return [sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}", *map(str, extra)]


def sim_cmd(port: int, truth: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}", *SIM_ARGS, "--truth", str(truth),
            *map(str, extra)]


def popen(cmd, out: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=open(out, "w"), stderr=subprocess.STDOUT, **kw)


def stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGTERM, as a service manager stops the agent: exit 0 when it stopped cleanly."""
    if proc.poll() is None:
        proc.terminate()
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


def write_key(path: Path, key: bytes = KEY, mode: int = 0o600) -> Path:
    path.write_text(key.hex() + "\n")
    path.chmod(mode)
    return path


def signed_by(buf: bytes, key: bytes) -> bool:
    return len(buf) > 13 and buf[0] == 0xFD and bool(buf[2] & 0x01) and \
        hashlib.sha256(key + buf[:-6]).digest()[:6] == buf[-6:]


def assert_cycles_true(cycles: list[dict], truth: dict) -> None:
    """Every cycle is one of the simulator's, with its true drift (so no spoofed fix got in)."""
    for c in cycles:
        t, off_s = nearest_truth_cycle(c["surface_time_s"], truth)
        assert off_s <= 30.0, c
        err = drift_error_m(c, t)
        assert err < 100.0, (c, t)


FAR_DEG = 10.0  # the spoofers' positions: 1000 km away from anything real


class Injector(threading.Thread):
    """A third MAVLink endpoint aiming mission, command and GPS traffic at the agent's port."""

    def __init__(self, port: int, sysid: int, *, key: bytes | None = None, timestamp: int | None = None,
                 period_s: float = 0.1):
        super().__init__(daemon=True)
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(period_s)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = key, True
            self.mav.signing.timestamp = timestamp
        self.sysid = sysid
        self.sent = self.heard = 0
        self.halt = threading.Event()

    def messages(self, k: int) -> list:
        lat, lon = int((-33.8 + FAR_DEG) * 1e7), int((151.4 + FAR_DEG) * 1e7)
        out = [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 217, 3, 4, 3)]
        for target in (1, self.sysid):
            out += [mavlink.MAVLink_mission_count_message(target, COMPANION_COMPONENT, 3, 0),
                    *[mavlink.MAVLink_mission_item_int_message(
                        target, COMPANION_COMPONENT, s, 3, 16, 0, 1, 0, 0, 0, 0, lat + s * 10000, lon, 0, 0)
                      for s in range(3)],
                    mavlink.MAVLink_mission_request_int_message(target, COMPANION_COMPONENT, 0, 0),
                    mavlink.MAVLink_command_long_message(target, COMPANION_COMPONENT,
                                                         mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 2, 0, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_mission_ack_message(target, COMPANION_COMPONENT, 0, 0)]
        out.append(mavlink.MAVLink_gps_raw_int_message(int(time.time() * 1e6), 3, lat, lon, 0, 80, 80, 0, 0, 14))
        out.append(mavlink.MAVLink_system_time_message(int(time.time() * 1e6), 1000 * k))
        return out

    def run(self) -> None:
        k = 0
        while not self.halt.is_set():
            k += 1
            for m in self.messages(k):
                self.sock.sendto(m.pack(self.mav), self.addr)
                self.sent += 1
            try:
                while True:
                    self.heard += len(self.sock.recv(65535))
            except (socket.timeout, BlockingIOError):
                pass

    def finish(self) -> None:
        self.halt.set()
        self.join(5)
        self.sock.close()


def run_mission(tmp_path: Path, *, cycles: int, agent_extra=(), sim_extra=(), injectors=(), inject_first=False):
    port = free_udp_port()
    logs = tmp_path / "logs"
    paths = {"truth": tmp_path / "truth.json", "summary": tmp_path / "summary.json",
             "agent_log": tmp_path / "agent.log", "sim_log": tmp_path / "sim.log"}
    agent = popen(agent_cmd(port, "--log-dir", logs, "--summary-json", paths["summary"], *agent_extra),
                  paths["agent_log"])
    time.sleep(0.6)
    spies = [Injector(port, **kw) for kw in injectors]
    if inject_first:
        for s in spies:
            s.start()
        time.sleep(0.5)
    sim = popen(sim_cmd(port, paths["truth"], "--cycles", cycles, *sim_extra), paths["sim_log"])
    if not inject_first:
        time.sleep(1.0)
        for s in spies:
            s.start()
    try:
        sim_rc = sim.wait(120)
    finally:
        for s in spies:
            s.finish()
        agent_rc = stop(agent)
        if sim.poll() is None:
            sim.kill()
    mcaps = sorted(logs.glob("driftnav-*.mcap"))
    return {"sim_rc": sim_rc, "agent_rc": agent_rc, "spies": spies, "mcap": mcaps[0] if mcaps else None,
            "log": paths["agent_log"].read_text(), "summary": json.loads(paths["summary"].read_text()),
            "truth_doc": (doc := json.loads(paths["truth"].read_text())), "truth": truth_cycles(doc),
            "route": np.array(doc["route_en_m"])}


def test_signed_link_works_and_spoofers_change_nothing(tmp_path):
    key = write_key(tmp_path / "link.key")
    # three surfacings at 1000x: two plans to land while the spoofers flood the agent's link
    r = run_mission(tmp_path, cycles=3, agent_extra=("--signing-key", key),
                    sim_extra=("--signing-key", key, "--speedup", "1000"),
                    injectors=[{"sysid": 1},                                        # unsigned, the autopilot's id
                               {"sysid": 1, "key": bytes(32), "timestamp": 2**47}])  # wrong key, far future
    assert r["sim_rc"] == 0 and r["agent_rc"] == 0, r["log"][-3000:]
    # signed agent <-> sim works end to end: cycles and an accepted upload of compensated waypoints
    cycles = r["summary"]["cycles"]
    assert len(cycles) >= 1
    assert_cycles_true(cycles, r["truth_doc"])
    assert "waypoints uploaded" in r["log"], r["log"][-3000:]
    # the spoofers were heard and dropped, never answered, never recorded
    assert "dropped unsigned 1/1" in r["log"] and "dropped wrongly signed 1/1" in r["log"]
    assert all(s.sent > 100 and s.heard == 0 for s in r["spies"])
    inbound = [p.packet for p in iter_mcap_raw(r["mcap"])]
    outbound = [p.packet for p in iter_mcap_raw(r["mcap"], directions=("out",))]
    assert inbound and all(signed_by(b, KEY) for b in inbound)
    assert outbound and all(signed_by(b, KEY) for b in outbound)
    assert "adopted as the intended plan" not in r["log"]
    _assert_own_route(r)


def _assert_own_route(r) -> None:
    """Every waypoint the agent aimed for is the simulator's route, compensated by < 5 km."""
    route = r["route"]
    aims = [np.array(c["aim_en_m"]) for c in r["truth"] if c.get("aim_en_m") is not None]
    assert aims
    for aim in aims:
        assert np.min(np.hypot(*(route - aim).T)) < 5000.0, aim


def test_target_system_foreign_traffic_ignored_never_forwarded(tmp_path):
    r = run_mission(tmp_path, cycles=2, agent_extra=("--target-system", 1), injectors=[{"sysid": 7}],
                    inject_first=True)
    assert r["sim_rc"] == 0 and r["agent_rc"] == 0, r["log"][-3000:]
    assert "autopilot is system 1 " in r["log"] and "autopilot is system 7" not in r["log"]
    spy = r["spies"][0]
    assert spy.sent > 100 and spy.heard == 0
    inbound = [m for _, m in decode(iter_mcap_raw(r["mcap"]))]
    assert sum(m.get_srcSystem() == 7 for m in inbound) > 100          # it reached the agent (and the record)
    outbound = [m for _, m in decode(iter_mcap_raw(r["mcap"], directions=("out",)))]
    assert outbound
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in outbound} == {(1, COMPANION_COMPONENT)}
    assert {m.target_system for m in outbound if hasattr(m, "target_system")} <= {0, 1}
    assert {m.get_type() for m in outbound} <= {"HEARTBEAT", "COMMAND_LONG", "MISSION_COUNT", "MISSION_ITEM_INT",
                                                "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_ACK",
                                                "MISSION_SET_CURRENT", "PARAM_REQUEST_READ",   # the acceptance radius
                                                "STATUSTEXT", "NAMED_VALUE_FLOAT"}   # the ground station's report
    cycles = r["summary"]["cycles"]
    assert len(cycles) >= 1
    assert_cycles_true(cycles, r["truth_doc"])
    assert "waypoints uploaded" in r["log"]
    _assert_own_route(r)


def test_unwritable_log_dir_and_full_disk_do_not_stop_the_agent(tmp_path):
    """Two passive agents on one simulator: one cannot create its log directory, the other's
    disk 'fills up' mid-run (RLIMIT_FSIZE: writes past 300 kB fail with EFBIG, as on a full disk)."""
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a regular file where the log directory should be\n")
    limit = 300_000
    p1, p2 = free_udp_port(), free_udp_port()
    out = {k: tmp_path / f"{k}.log" for k in ("a", "b", "sim")}
    full = tmp_path / "full"
    a = popen(agent_cmd(p1, "--passive", "--log-dir", blocker / "logs", "--summary-json", tmp_path / "a.json"), out["a"])
    b = popen(agent_cmd(p2, "--passive", "--log-dir", full, "--summary-json", tmp_path / "b.json"), out["b"],
              preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    # the simulator waits for a's heartbeat; b, only copied to, must be listening before it starts
    deadline = time.monotonic() + 120.0
    while not all("link open on" in out[k].read_text() for k in ("a", "b")) and time.monotonic() < deadline:
        time.sleep(0.1)
    sim = popen(sim_cmd(p1, tmp_path / "truth.json", "--cycles", 2, "--out", f"udpout:127.0.0.1:{p2}"), out["sim"])
    try:
        sim_rc = sim.wait(120)
    finally:
        rc = [stop(a), stop(b)]
        if sim.poll() is None:
            sim.kill()
    logs = {k: out[k].read_text() for k in ("a", "b")}
    assert sim_rc == 0 and rc == [0, 0], logs
    doc = json.loads((tmp_path / "truth.json").read_text())
    truth = truth_cycles(doc)
    # the unwritable directory: one clear error naming it and why, then estimation as usual
    assert "recorder: opening" in logs["a"] and "ENOTDIR" in logs["a"] and str(blocker) in logs["a"]
    assert "recording stopped, the agent carries on" in logs["a"]
    # the disk filling up: one clear error, cycles after it, and what was written stays readable
    err_at = logs["b"].find("failed (EFBIG")
    assert err_at >= 0 and "recording stopped, the agent carries on" in logs["b"], logs["b"][-3000:]
    assert "surfaced t=" in logs["b"][err_at:], "no cycle after the disk filled up"
    mcaps = sorted(full.glob("driftnav-*.mcap"))
    assert len(mcaps) == 1 and mcaps[0].stat().st_size <= limit
    assert sum(1 for _ in iter_mcap_raw(mcaps[0])) > 100
    for name in ("a", "b"):
        cycles = json.loads((tmp_path / f"{name}.json").read_text())["cycles"]
        assert len(cycles) == len(truth) >= 2, (name, logs[name][-2000:])
        assert_cycles_true(cycles, doc)
        assert logs[name].count("ERROR") == 1, logs[name]


def test_cli_refuses_exposed_or_malformed_key_files(tmp_path):
    exposed = write_key(tmp_path / "exposed.key", mode=0o644)
    group = write_key(tmp_path / "group.key", mode=0o640)
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    short.chmod(0o600)
    port = free_udp_port()
    runs = {
        "agent-exposed": agent_cmd(port, "--signing-key", exposed, "--log-dir", tmp_path / "l1"),
        "agent-group": agent_cmd(port, "--signing-key", group, "--log-dir", tmp_path / "l2"),
        "agent-short": agent_cmd(port, "--signing-key", short, "--log-dir", tmp_path / "l3"),
        "sim-exposed": [sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                        "--signing-key", str(exposed), "--duration-s", "10"],
    }
    procs = {k: subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for k, cmd in runs.items()}
    outs = {k: (p.communicate(timeout=60)[0], p.returncode) for k, p in procs.items()}
    for k in ("agent-exposed", "agent-group", "sim-exposed"):
        text, rc = outs[k]
        assert rc == 2, (k, text)
        assert "readable or writable by group/others" in text and "chmod 600" in text, (k, text)
    text, rc = outs["agent-short"]
    assert rc == 2 and "expected 32 raw bytes or 64 hex characters" in text, text
    # refused before anything else happens: no recording started
    assert not any((tmp_path / d).exists() and any((tmp_path / d).iterdir()) for d in ("l1", "l2", "l3"))
