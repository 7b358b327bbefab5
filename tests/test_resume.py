"""Nothing lost: `kill -9` of the real agent mid-dive, then a restart on the same --log-dir.

The simulator keeps flying through the kill. The killed agent's MCAP must read back up to its
last flush (<= 1 s before the kill); the restarted agent must rebuild every cycle from it
(agent.shell.resume) and end with every cycle of the mission, checked against the simulator's truth.
Plus the resume rule itself (agent.shell.resume.plan_resume) on hand-made directories.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.recording import channels
from agent.tools.demo import drift_error_m, free_udp_port, nearest_truth_cycle, stop_agent, truth_cycles
from agent.recording.readers import iter_mcap_json, iter_mcap_raw
from agent.recording.recorder import Recorder
from agent.core.identity import AutopilotIdentity
from agent.shell.resume import RESUME_METADATA_NAME, plan_resume

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
SIM_ARGS = ("--speedup", "2000", "--square-km", "25", "--surface-s", "600", "--autostart", "heartbeat")


def start_agent(port: int, log_dir: Path, out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}",
                             "--log-dir", str(log_dir), *extra], cwd=ROOT, env=ENV,
                            stdout=open(out, "w"), stderr=subprocess.STDOUT)


def start_sim(port: int, truth: Path, out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}", *SIM_ARGS,
                             "--truth", str(truth), *extra], cwd=ROOT, env=ENV,
                            stdout=open(out, "w"), stderr=subprocess.STDOUT)


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.05):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        got = predicate()
        if got:
            return got
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def matched(cycle: dict, truth: dict) -> dict | None:
    """The truth cycle whose first fix is this cycle's surfacing fix (same time within 30 s)."""
    best, off_s = nearest_truth_cycle(cycle["surface_time_s"], truth)
    return best if off_s <= 30.0 else None


def _strip(c: dict) -> dict:
    """A cycle's summary fields but the host-measured update time (recorded cycles carry more)."""
    return {k: c[k] for k in channels.SUMMARY_CYCLE_KEYS if k != "update_ms"}


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory) -> dict:
    """Agent + simulator; kill -9 the agent 1 s into the dive after its 2nd cycle; restart it.
    25 km legs at 2000x: the restarted agent must be listening before that dive ends (12 s
    later), and a busy machine can take several seconds to start a Python process."""
    tmp_path = tmp_path_factory.mktemp("kill9")
    port = free_udp_port()
    log1, log2, sim_log = tmp_path / "agent1.log", tmp_path / "agent2.log", tmp_path / "sim.log"
    truth_path, s1, s2 = tmp_path / "truth.json", tmp_path / "summary1.json", tmp_path / "summary2.json"
    agent = start_agent(port, tmp_path, log1, "--summary-json", str(s1))
    time.sleep(0.5)
    sim = start_sim(port, truth_path, sim_log, "--cycles", "4")
    try:
        def mid_dive():
            text = log1.read_text()
            if text.count("estimate updated") < 2:
                return False
            return "dive from t=" in text[text.rfind("surfaced t="):]
        wait_for(mid_dive, 90, "two cycles and the next dive")
        time.sleep(1.0)  # 2000 simulated seconds into the dive: surely under water
        kill_ns = time.time_ns()
        agent.send_signal(signal.SIGKILL)
        assert agent.wait(10) == -signal.SIGKILL
        before = json.loads(s1.read_text())["cycles"]
        mcap1 = sorted(tmp_path.glob("driftnav-*.mcap"))
        agent = start_agent(port, tmp_path, log2, "--summary-json", str(s2))
        sim_rc = sim.wait(120)
        # a loaded machine can take longer to rebuild than the simulator to finish: stopping
        # before the rebuild ends would stop the rebuild too
        wait_for(lambda: "resumed " in log2.read_text(), 180, "the restarted agent's rebuild")
    finally:
        rc2 = stop_agent(agent)
        if sim.poll() is None:
            sim.kill()
    truth = json.loads(truth_path.read_text())
    return {"kill_ns": kill_ns, "before": before, "mcap1": mcap1, "sim_rc": sim_rc, "rc2": rc2,
            "log2": log2.read_text(), "after": json.loads(s2.read_text())["cycles"],
            "truth_doc": truth, "truth": truth_cycles(truth),
            "sim_log": sim_log.read_text()}


@pytest.mark.slow
def test_kill9_recording_readable_to_last_flush(killed_run):
    r = killed_run
    assert len(r["mcap1"]) == 1
    last_ns = max(p.log_time_ns for p in iter_mcap_raw(r["mcap1"][0], directions=("in", "out")))
    lost_s = (r["kill_ns"] - last_ns) / 1e9
    print(f"\nkilled recording: last message {lost_s:.3f} s before the kill")
    assert 0 <= lost_s <= 2.0       # a flush each second, plus what a loaded machine makes the event loop late
    recorded = [rec for _, rec in iter_mcap_json(r["mcap1"][0], channels.TOPIC_CYCLE)]
    assert len(recorded) == len(r["before"]) >= 2
    assert [_strip(c) for c in recorded] == [_strip(c) for c in r["before"]]


@pytest.mark.slow
def test_kill9_restart_resumes_every_cycle(killed_run):
    r = killed_run
    assert r["sim_rc"] == 0, r["sim_log"][-2000:]
    assert r["rc2"] == 0, r["log2"][-3000:]
    # the restart rebuilt exactly what the killed agent had, said so, and kept the open dive
    m = re.search(r"resumed (\d+) cycles .* detector (\w+) since the fix at t=([0-9.]+) s", r["log2"])
    assert m, r["log2"][:3000]
    assert int(m.group(1)) == len(r["before"])
    assert m.group(2) in ("DIVING", "CONFIRMING")
    after, before = r["after"], r["before"]
    assert [_strip(c) for c in after[:len(before)]] == [_strip(c) for c in before]
    assert len(after) > len(before)
    # every cycle is a real one: its drift is the simulator's true drift
    for c in after:
        t = matched(c, r["truth_doc"])
        assert t is not None, f"cycle at t={c['surface_time_s']} s matches no truth cycle"
        err = drift_error_m(c, t)
        assert err < 100.0, (c, t)
    times = [c["surface_time_s"] for c in after]
    assert times == sorted(times) and len(set(times)) == len(times)
    # every surfacing after the restart is there but the one ending the dive cut by the kill
    # (before the kill: exactly what the killed agent had, checked above; a cycle its detector
    # dropped live is dropped again, identically)
    dive_s = float(m.group(3))
    found = {id(matched(c, r["truth_doc"])) for c in after}
    cut = min((t for t in r["truth"] if t["first_fix_time_s"] > dive_s), key=lambda t: t["first_fix_time_s"])
    missing = [t["first_fix_time_s"] for t in r["truth"]
               if id(t) not in found and t is not cut and t["first_fix_time_s"] > dive_s]
    assert len(before) >= 2
    print(f"\ntruth cycles {len(r['truth'])}, agent cycles {len(after)} ({len(before)} before the kill); "
          f"the cut dive surfaced at t={cut['first_fix_time_s']:.0f} s: "
          f"{'found' if id(cut) in found else 'lost'}")
    assert not missing, r["log2"][-4000:]


@pytest.mark.slow
def test_kill9_dive_in_progress_is_detected_after_restart(killed_run):
    r = killed_run
    dive_s = float(re.search(r"since the fix at t=([0-9.]+) s", r["log2"]).group(1))
    cut = min((t for t in r["truth"] if t["first_fix_time_s"] > dive_s), key=lambda t: t["first_fix_time_s"])
    assert any(matched(c, r["truth_doc"]) is cut for c in r["after"])


def _messages(autopilot: int = 1, uid: int | None = None, simulator: bool = False) -> list:
    """What an autopilot says first: HEARTBEAT, then (optionally) AUTOPILOT_VERSION and SIMSTATE."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    out = [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                             4, 3)]
    if uid is not None:
        out.append(mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x2DAE,
                                                             0x1016, uid, [0] * 18))
    if simulator:
        out.append(mavlink.MAVLink_simstate_message(*[0.0] * 9, 0, 0))
    return out


def _session_file(log_dir: Path, *, resumed: list[str] = (), **who) -> Recorder:
    """A closed recording with a session record and its autopilot's first messages (`_messages`)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    rec = Recorder(log_dir, metadata={"config": "{}"})
    if resumed:
        rec.add_metadata(RESUME_METADATA_NAME, {"sessions": ",".join(resumed)})
    mav = mavlink.MAVLink(None, srcSystem=who.get("autopilot", 1), srcComponent=1)
    for m in _messages(**who):
        rec.raw("in", m.pack(mav))
    rec.close()
    time.sleep(1.05)  # distinct file names (one-second stamps) and modification times
    return rec


def _identity(**who) -> AutopilotIdentity:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    ident, mav = AutopilotIdentity(), mavlink.MAVLink(None, srcSystem=who.get("autopilot", 1), srcComponent=1)
    for m in _messages(**who):
        ident.observe(mav.decode(bytearray(m.pack(mav))))
    return ident


def test_resume_rule_newest_session_of_the_same_autopilot_and_its_chain(tmp_path, caplog):
    a = _session_file(tmp_path, uid=7)                              # an old mission
    b = _session_file(tmp_path, uid=7)                              # today's, first run
    c = _session_file(tmp_path, uid=7, resumed=[b.session_id])      # today's, resumed once
    now = time.time()
    me = _identity(uid=7)
    plan = plan_resume(tmp_path, now_s=now, identity=me)
    assert plan.session_ids == [b.session_id, c.session_id]       # a is not in c's chain
    assert plan.files == [b.paths[0], c.paths[0]] and "uid 0000000000000007" in plan.reason
    # the session being written now is never its own predecessor
    assert plan_resume(tmp_path, now_s=now, exclude_session=c.session_id, identity=me).session_ids == [b.session_id]
    # too old: a fresh start
    assert plan_resume(tmp_path, now_s=now + 7 * 3600, identity=me) is None
    # another board, another system id, or nothing heard yet: a fresh start
    assert plan_resume(tmp_path, now_s=now, identity=_identity(uid=8)) is None
    assert plan_resume(tmp_path, now_s=now, identity=_identity(autopilot=2, uid=7)) is None
    assert plan_resume(tmp_path, now_s=now, identity=AutopilotIdentity()) is None
    assert a.session_id not in plan.session_ids
    # a newer simulator recording of system 1 is left out, with the reason on one line
    sim = _session_file(tmp_path, uid=7, simulator=True)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="driftnav"):
        assert plan_resume(tmp_path, now_s=time.time(), identity=me).session_ids == [b.session_id, c.session_id]
    skipped = [r.getMessage() for r in caplog.records if "left out" in r.getMessage()]
    assert len(skipped) == 1 and sim.paths[0].name in skipped[0] and "simulator" in skipped[0]
    # ... and a simulator run resumes only the simulator's recording
    assert plan_resume(tmp_path, now_s=time.time(), identity=_identity(uid=7, simulator=True)).session_ids[-1] == \
        sim.session_id
    # an empty directory, or files that are not the agent's: nothing to resume
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "other.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(20))
    assert plan_resume(tmp_path / "sub", now_s=now, identity=me) is None
