"""Faults the agent must survive, checked against the simulator's ground truth.

Two test beds:
- `Harness`: the simulator's pure `Autopilot` and a real `AgentCore` (with its worker and action runner) in one process, every message
  packed and parsed by pymavlink as on the wire, no sockets; faults are the simulator's own
  (bad fixes, mission-server NACKs...) or a `tamper(harness, msg) -> [msgs]` hook that edits
  the autopilot's stream (GPS, position, link faults). Deterministic and fast.
- real processes (`python -m sim` against `python -m agent run` over UDP loopback, slow
  marker) for the faults only the wire has: loss, duplicates, reordering, corruption,
  silence, reboots, a ground station on a second endpoint.

Truth: the simulator's truth cycles (true drift of each dive); a uniform current makes the
true drift exact. A cycle is matched to the truth by the boot time of its surfacing fix.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import json
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.tools.demo import drift_error_m, nearest_truth_cycle, truth_cycles
from agent.core.geo import LocalFrame
from agent.core.mavlink import COMPANION_COMPONENT
from agent.recording.readers import iter_mcap_raw
from agent.navigation.mission import MissionClient, UploadComplete
from agent.core.plans import home_item, waypoint_item, waypoints
from agent.agentcore.jobs import LearnJob
from agent.agentcore.telemetry import SequenceFilter
from agent.core.config import AgentConfig
from tests.support.agent_bed import AgentBed
from agent.detection import Surfaced
from agent.core.records import Cycle
from sim.mission_server import MissionFaults

from tests.support.harness import (A, GCS, LOSSY_LINK, SPEED_LOG, THINNED, TOL_M, Harness,  # noqa: F401
                                   sim_config)


def match(cycles: list[dict], doc: dict, tol_s: float = 200.0) -> list[tuple[dict, dict]]:
    """(agent cycle, truth cycle) by the boot time of the surfacing fix (the agent's may be a later
    fix than the first, lost or rejected ones before it); each truth cycle once."""
    pairs, used = [], set()
    for c in cycles:
        t, off_s = nearest_truth_cycle(c["surface_time_s"], doc)
        assert off_s < tol_s, (c["surface_time_s"], off_s)
        assert t["index"] not in used, f"truth cycle {t['index']} detected twice"
        used.add(t["index"])
        pairs.append((c, t))
    return pairs


def assert_estimating(bed: AgentBed, doc: dict, *, at_least: int, tol_m: float = TOL_M) -> list:
    """At least `at_least` truth cycles detected, every detected one matches its truth drift,
    and the estimate is finite."""
    pairs = match(bed.core.cycles, doc)
    assert len(pairs) >= at_least, (len(pairs), len(truth_cycles(doc)))
    errors = [drift_error_m(c, t) for c, t in pairs]
    assert max(errors) < tol_m, errors
    mean, cov = bed.estimator.predict(np.array([[0.0, 0.0], [1000.0, -500.0]]))
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))
    return pairs


def log_text(caplog) -> str:
    return "\n".join(r.getMessage() for r in caplog.records)


@pytest.fixture(autouse=True)
def _info_logs(caplog):
    caplog.set_level(logging.INFO, logger="driftnav")


# ============================================================================ GPS
def _gps_faults(h: Harness, m):
    """At each surfacing, after the simulator's bad first fix (few satellites, high HDOP): an
    80 m outlier with a good HDOP, then a (0, 0) fix, an HDOP-99 fix and a fix stamped 1 h ahead;
    mid-dive a 3-D fix although the depth says over 10 m; once, SYSTEM_TIME's Unix time a
    day ahead."""
    kind = m.get_type()
    r = h.ap.runner
    if kind == "GPS_RAW_INT":
        if m.fix_type < 3:
            h.n_surf = 0
            if r.depth_m > 10 and not getattr(h, "dived_fix", False):
                h.dived_fix = True
                lat, lon = h.ap.frame.to_latlon(r.vehicle.true_en_m)
                return [replace_fields(m, fix_type=3, lat=int(lat[0] * 1e7), lon=int(lon[0] * 1e7), eph=90,
                                       satellites_visible=12)]
            return [m]
        h.dived_fix = False
        h.n_surf = n = getattr(h, "n_surf", 0) + 1
        if n == 2:
            lat, lon = h.ap.frame.to_latlon(h.ap.frame.to_en_m(m.lat / 1e7, m.lon / 1e7)[0] + [80.0, 0.0])
            m = replace_fields(m, lat=int(lat[0] * 1e7), lon=int(lon[0] * 1e7))
        elif n == 5:
            m = replace_fields(m, lat=0, lon=0)
        elif n == 6:
            m = replace_fields(m, eph=9900)
        elif n == 7:
            m = replace_fields(m, time_usec=m.time_usec + 3_600_000_000)
    elif kind == "SYSTEM_TIME" and m.time_unix_usec and not getattr(h, "jumped", False) and r.time_s > 3000:
        h.jumped = True
        m = replace_fields(m, time_unix_usec=m.time_unix_usec + 86_400_000_000)
    return [m]


def replace_fields(msg, **fields):
    """A copy of a pymavlink message with some fields changed."""
    cls = type(msg)
    values = {n: getattr(msg, n) for n in cls.fieldnames}
    values.update(fields)
    return cls(*[values[n] for n in cls.fieldnames])


def test_gps_outliers_zero_fixes_hdop_99_submerged_fixes_and_time_jumps(caplog):
    caplog.set_level(logging.DEBUG, logger="driftnav")     # single rejections are debug lines
    h = Harness(sim_config(bad_fix_prob=1.0, max_wall_hz=200.0), tamper=_gps_faults).run()
    doc = h.ap.truth_document()
    assert all(c["first_fix_bad"] for c in truth_cycles(doc))       # every first fix 30-300 m off
    assert_estimating(h.bed, doc, at_least=3)
    text = log_text(caplog)
    for needle in ("satellites 4 < min_satellites 6", "outlier first fix", "lat/lon is (0, 0)", "HDOP 99.00 > max_hdop", "fix while submerged",
                   "Unix (GPS) time jumped"):
        assert needle in text, needle
    summaries = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO and "fixes rejected" in r.getMessage()]
    assert len(summaries) >= 3       # once per surfacing, counts by reason


def test_fix_type_flapping_at_the_surface(caplog):
    def flap(h, m):
        if m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3:
            h.flap = getattr(h, "flap", 0) + 1
            if h.flap % 3:                      # two of every three fixes fall back to 2-D / none
                return [replace_fields(m, fix_type=2 if h.flap % 3 == 1 else 1)]
        return [m]

    h = Harness(sim_config(cycles=3, surface_s=240.0), tamper=flap).run()
    doc = h.ap.truth_document()
    pairs = assert_estimating(h.bed, doc, at_least=2)
    assert [t["index"] for _, t in pairs][:2] == [0, 1]


# ============================================================================ position
def test_late_origin_origin_change_and_nan_fields(caplog):
    """No LOCAL_POSITION_NED for the first 10 minutes; after the first cycle the EKF origin moves
    1.2 km (LOCAL_POSITION_NED follows it); NaN in position, velocity, depth, yaw and speed."""
    frame0 = None
    moved = LocalFrame(-33.80 + 0.006, 151.40 - 0.008)
    nan = float("nan")
    seen: dict[str, int] = {}

    def faults(h, m):
        nonlocal frame0
        kind = m.get_type()
        seen[kind] = k = seen.get(kind, 0) + 1
        out = [m]
        shift = len(h.agent.cycles) >= 1
        if kind == "GPS_GLOBAL_ORIGIN":
            frame0 = LocalFrame(m.latitude / 1e7, m.longitude / 1e7)
        if kind == "LOCAL_POSITION_NED":
            if shift:
                if not getattr(h, "announced", False):
                    h.announced = True
                    out.insert(0, A.MAVLink_gps_global_origin_message(int(moved.lat0_deg * 1e7),
                                                                      int(moved.lon0_deg * 1e7), 0, 0))
                en = moved.to_en_m(*frame0.to_latlon(np.array([m.y, m.x])))[0]
                out[-1] = m = replace_fields(m, x=float(en[1]), y=float(en[0]))
            if k % 10 == 0:
                out[-1] = replace_fields(m, x=nan, y=nan, vx=nan, vy=nan, z=nan)
        elif kind == "ATTITUDE" and k % 5 == 0:
            out[-1] = replace_fields(m, yaw=nan)
        elif kind == "VFR_HUD" and k % 3 == 0:
            out[-1] = replace_fields(m, airspeed=nan, groundspeed=nan)
        return out

    h = Harness(sim_config(cycles=4, origin_delay_s=600.0), tamper=faults).run()
    doc = h.ap.truth_document()
    assert doc["cycles"][0]["dive_time_s"] > 600.0
    pairs = assert_estimating(h.bed, doc, at_least=2)
    assert pairs[-1][1]["index"] == truth_cycles(doc)[-1]["index"]    # still estimating at the end
    assert "EKF origin changed" in log_text(caplog) or len(pairs) == 4


# ============================================================================ link faults (in process)
def test_loss_duplicates_reordering_and_corruption_in_the_stream(caplog):
    """30 % loss, 20 % duplicates, 10 % of packets overtaken by the next 1-3, 5 % corrupted.
    Without the agent's sequence filter the reordered samples would make the detector drop
    every cycle for non-increasing time stamps."""
    rng = np.random.default_rng(7)
    held: list = []

    def wire(h, m):
        buf = h._pack(h.enc_ap, m)
        out = []
        if rng.random() < 0.3:
            return out
        if rng.random() < 0.05:
            b = bytearray(buf)
            b[int(rng.integers(0, len(b)))] ^= 0x5A
            buf = bytes(b)
        copies = 2 if rng.random() < 0.2 else 1
        if rng.random() < 0.1:
            held.append([int(rng.integers(1, 4)), buf, copies])
            return out
        out += [buf] * copies
        for x in held:
            x[0] -= 1
        for x in [x for x in held if x[0] <= 0]:
            held.remove(x)
            out += [x[1]] * x[2]
        return out

    config = AgentConfig(log_dir=None, learn_every=0, detector=LOSSY_LINK | SPEED_LOG)
    h = Harness(sim_config(cycles=3, max_wall_hz=200.0), config, tamper=wire).run()
    assert h.agent.dropped_packets > 100
    assert_estimating(h.bed, h.ap.truth_document(), at_least=3)


def test_sequence_filter_duplicates_late_packets_and_restarts():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = mavlink.MAVLink(None)

    def pkt(seq, t):
        enc.seq = seq
        buf = bytes(A.MAVLink_attitude_message(t, 0, 0, 0, 0, 0, 0).pack(enc))
        return dec.parse_buffer(buf)[0], buf

    f = SequenceFilter(window=32)
    kept = [t for seq, t in [(10, 1), (11, 2), (11, 2), (13, 4), (12, 3), (14, 5), (200, 6), (201, 7), (0, 8)]
            if not f.drop(*pkt(seq, t))]
    # the repeat of 11 and 12 (late, behind 13) dropped; 200 = a restarted count; 201; 0 = a wrap
    assert kept == [1, 2, 4, 5, 6, 7, 8]
    f = SequenceFilter()
    # a sender that never advances its count loses only byte-identical repeats
    assert [f.drop(*pkt(0, t)) for t in (1, 2, 2, 3)] == [False, False, True, False]


# ============================================================================ mission
def _nack_first(h: Harness, n: int, code: int):
    """The autopilot answers the next `n` MISSION_COUNTs from the agent with a NACK `code`."""
    server, handle = h.ap.server, h.ap.server.handle
    left = {"n": n}

    def patched(msg, now_s):
        if msg.get_type() == "MISSION_COUNT" and msg.get_srcComponent() == 191 and left["n"] > 0:
            left["n"] -= 1
            return [A.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), code, 0)]
        return handle(msg, now_s)

    server.handle = patched


def test_nacked_upload_is_retried_with_backoff_and_lands(caplog):
    h = Harness(sim_config(cycles=3))
    h.run(until=lambda h: len(h.agent.uploads) > 0)
    _nack_first(h, 2, A.MAV_MISSION_ERROR)
    h.run()
    ups = h.agent.uploads
    fails = [u for u in ups if not u["ok"]]
    assert len(fails) >= 2 and all("MAV_MISSION_ERROR" in u["reason"] and not u["gave_up"] for u in fails[:2])
    landed = [u for u in ups if u["ok"] and u["time_s"] == fails[0]["time_s"]]
    assert len(landed) == 1 and landed[0]["attempt"] == 3
    assert "retrying in 2 s" in log_text(caplog) and "retrying in 4 s" in log_text(caplog)
    assert h.agent.intent_version == 0            # its own uploads never count as the operator's
    assert_estimating(h.bed, h.ap.truth_document(), at_least=2)


def test_permanent_nack_is_not_retried(caplog):
    h = Harness(sim_config(cycles=2))
    _nack_first(h, 100, A.MAV_MISSION_NO_SPACE)
    h.run()
    ups = h.agent.uploads
    assert ups and all(not u["ok"] and u["gave_up"] and u["attempt"] == 1 for u in ups)
    assert "abandoned after 1 attempt(s)" in log_text(caplog) and "MAV_MISSION_NO_SPACE" in log_text(caplog)
    assert_estimating(h.bed, h.ap.truth_document(), at_least=2)


def test_autopilot_that_stops_answering_and_wrong_sequence_numbers(caplog):
    """Wrong item numbers in the vehicle's requests and answers are recovered within a transfer;
    after the first cycle the mission server goes silent: every attempt times out, the agent
    gives up on that plan after 1 + upload_retries attempts and keeps estimating."""
    h = Harness(sim_config(cycles=3, mission_wrong_seq_prob=0.4), rate=10.0)
    h.run(until=lambda h: any(u["ok"] for u in h.agent.uploads))
    assert all(u["ok"] for u in h.agent.uploads)
    h.ap.server.faults = MissionFaults(ignore=1.0)
    h.run()
    ups = h.agent.uploads
    fails = [u for u in ups if not u["ok"]]
    gave_up = [u for u in fails if u["gave_up"]]     # a later surfacing's plan may be failing too
    assert gave_up and gave_up[0]["attempt"] == 4
    assert all("timeout" in u["reason"] for u in fails)
    assert "abandoned after 4 attempt(s)" in log_text(caplog)
    assert_estimating(h.bed, h.ap.truth_document(), at_least=3)


def _new_plan(h: Harness, side_m: float, n: int):
    """A plan of `n` waypoints on a circle of radius side_m/2 about the origin (not near the default
    square's corners), depth 25 m."""
    ang = 2 * np.pi * np.arange(n) / n
    pts = 0.5 * side_m * np.column_stack([np.cos(ang), np.sin(ang)])
    lat, lon = h.ap.frame.to_latlon(pts)
    return [home_item(h.ap.frame.lat0_deg, h.ap.frame.lon0_deg, 0.0)] + \
        [waypoint_item(k + 1, float(lat[k]), float(lon[k]), -25.0) for k in range(n)], pts


@pytest.mark.parametrize("n_waypoints", [4, 3])
def test_operator_plan_uploaded_on_another_link_is_adopted(caplog, n_waypoints):
    """A ground station on its own link uploads a new plan mid-dive; the agent sees none of that
    transfer. Same number of items: noticed by the check before the next compensated upload.
    Another number: noticed at once from MISSION_CURRENT.total. Either way the new plan becomes
    the intended plan, compensated from then on; the agent's own uploads never count."""
    h = Harness(sim_config(cycles=4))
    h.run(until=lambda h: any(u["ok"] for u in h.agent.uploads) and h.ap.runner.phase == "transit")
    items, pts = _new_plan(h, 3000.0, n_waypoints)
    h.gcs_upload(items)
    t_upload = h.ap.time_s
    surfacings = h.agent.surfacings
    h.run(until=lambda h: h.agent.intent_version > 0 or h.agent.surfacings > surfacings + 1)
    assert h.gcs_events == [UploadComplete(len(items))]
    assert h.agent.intent_version == 1
    if n_waypoints != 4:
        assert h.agent.surfacings == surfacings and h.ap.time_s - t_upload < 100   # before the next surfacing
    assert "adopted as the intended plan" in log_text(caplog)
    targets = np.array([h.ap.frame.to_en_m(it.lat_deg, it.lon_deg)[0] for it in waypoints(h.agent.intended)])
    np.testing.assert_allclose(targets, pts, atol=0.05)
    h.run()
    assert h.agent.intent_version == 1
    later = [u for u in h.agent.uploads if u["ok"] and u["time_s"] > t_upload]
    assert later
    for u in later:       # the compensated uploads now move the new plan's waypoints
        got = np.array([h.ap.frame.to_en_m(a["target_lat"], a["target_lon"])[0] for a in u["aims"]])
        assert min(np.min(np.hypot(*(pts - g).T)) for g in got) < 0.5
    doc = h.ap.truth_document()
    legs = [c for c in truth_cycles(doc) if c["dive_time_s"] > later[0]["time_s"]]
    assert legs
    for c in legs:      # flying the new plan: arriving (truly, compensated) at its targets
        p = np.array(c["arrive_true_en_m"])
        assert np.min(np.hypot(*(pts - p).T)) < 300.0, (c["index"], p)
    assert_estimating(h.bed, doc, at_least=3)


# ============================================================================ estimator abuse
def _surfaced(t0: float, start, drift, duration_s: float, n: int = 30) -> Surfaced:
    t = t0 + np.linspace(0.0, duration_s, n)
    start = np.asarray(start, float)
    leg = np.array([700.0, 300.0]) / duration_s
    dr = start + (t - t0)[:, None] * leg
    cycle = Cycle(t, dr, dr[-1] + np.asarray(drift, float), 3.0, 3.0)
    return Surfaced(cycle, "autopilot", 0.0, 0.0, 0.0, 0.0, 1.0, 12)


def _abuse_agent(tmp_path, **kw) -> AgentBed:
    return AgentBed(AgentConfig(log_dir=None, passive=True, summary_json=tmp_path and tmp_path / "summary.json", **kw))


def test_near_duplicate_dives_and_a_50_km_drift_never_give_nan(tmp_path, caplog):
    agent = _abuse_agent(tmp_path, learn_every=1)
    w = np.array([0.2, -0.1])
    for k in range(6):       # the same dive six times, 1e-9 m apart
        agent.surfaced(_surfaced(1000.0 * k, [1e-9 * k, 0.0], w * 3000.0, 3000.0))
    agent.surfaced(_surfaced(1e5, [5000.0, 0.0], [50e3, 0.0], 20 * 3600.0))   # 50 km in 20 h: 0.69 m/s
    agent.worker.learn_every = 0
    before = agent.worker.estimator.predict(np.zeros((1, 2)))[0].copy()
    agent.surfaced(_surfaced(2e5, [9000.0, 0.0], [50e3, 0.0], 2 * 3600.0))    # 50 km in 2 h: refused
    assert "estimator refused cycle 7" in log_text(caplog) and "6.94 m/s" in log_text(caplog)
    np.testing.assert_array_equal(agent.worker.estimator.predict(np.zeros((1, 2)))[0], before)
    summary = json.loads((tmp_path / "summary.json").read_text())    # written with allow_nan=False
    assert len(summary["cycles"]) == len(agent.core.cycles) >= 6 and len(agent.core.summary()["dropped"]) == 1
    for c in summary["cycles"]:
        assert all(math.isfinite(v) for v in c.values() if isinstance(v, float))


@pytest.mark.slow
def test_hundreds_of_cycles_and_estimator_failures_keep_the_last_good_estimate(caplog, monkeypatch):
    agent = _abuse_agent(None, learn_every=150)          # one learning, on the last 60 of 150 dives
    w = np.array([0.2, -0.1])
    rng = np.random.default_rng(3)
    for k in range(150):
        start = rng.uniform(-10e3, 10e3, 2)
        agent.surfaced(_surfaced(4000.0 * k, start, w * 3000.0 + rng.normal(0, 3, 2), 3000.0, n=10))
    assert len(agent.core.cycles) == 150
    mean = agent.worker.estimator.predict(np.array([[0.0, 0.0], [5e3, 5e3]]))[0]
    np.testing.assert_allclose(mean, [w, w], atol=0.01)
    good = agent.worker.estimator.predict(np.zeros((1, 2)))[0].copy()
    hyper = dict(agent.worker.estimator.hyperparameters_)

    def boom(*a, **k):
        raise RuntimeError("simulated estimator bug")

    monkeypatch.setattr(type(agent.worker.estimator), "add_cycle", boom)
    agent.surfaced(_surfaced(1e6, [0.0, 0.0], w * 3000.0, 3000.0))
    monkeypatch.undo()
    assert "RuntimeError: simulated estimator bug" in log_text(caplog)

    def nan_learn(self, *a, **k):
        self.gp_.set_hyperparameters(self.gp_.kernel.with_theta(self.gp_.kernel.theta * np.nan), self.gp_.noise)
        return self.hyperparameters_

    monkeypatch.setattr(type(agent.worker.estimator), "learn_hyperparameters", nan_learn)
    agent.runner.deliver(agent.worker.run(LearnJob(150)))
    monkeypatch.undo()
    assert "re-learning the hyperparameters failed" in log_text(caplog)
    np.testing.assert_allclose(agent.worker.estimator.predict(np.zeros((1, 2)))[0], good, rtol=1e-6)
    assert agent.worker.estimator.hyperparameters_ == hyper
    agent.surfaced(_surfaced(2e6, [0.0, 0.0], w * 3000.0, 3000.0))     # and it goes on
    assert len(agent.core.cycles) == 151


# ============================================================================ real processes
def _agent_config(run_dir: Path, **top) -> Path:
    """A TOML --config for the agent: the demo's speed log, the lossy-link detector timeouts."""
    lines = [f"{k} = {v!r}" for k, v in top.items()]
    lines += ["[detector]"] + [f"{k} = {json.dumps(v)}" for k, v in (LOSSY_LINK | SPEED_LOG).items()]
    path = run_dir / "faults.toml"
    run_dir.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(tmp_path, cycles: int, extra_sim=(), agent_top=None, **kw) -> dict:
    from tests.support.demo import run_demo_processes

    run_dir = tmp_path / "run"
    config = _agent_config(run_dir, **(agent_top or {}))
    out = run_demo_processes(run_dir, cycles=cycles, extra_sim=list(extra_sim),
                             extra_agent=["--config", str(config)], **kw)
    assert out["sim_rc"] == 0, out["sim_log"].read_text()[-3000:]
    assert out["agent_rc"] == 0, out["agent_log_text"][-3000:]
    return out


@pytest.mark.slow
def test_process_loss_duplicates_reordering_corruption_and_bad_fixes(tmp_path):
    """The simulator's wire drops 30 % both ways, duplicates 20 %, reorders 10 %, corrupts 10 %;
    30 % of first fixes are bad (30-300 m off, high HDOP). Every
    surfacing is still detected and every drift matches the truth. (A transfer at 30 % loss takes
    seconds of wall time, about one surfacing interval at 2000x, so most plans are superseded by
    the next one before they land.)"""
    # 1000x (0.6 s of wall time at the surface): a transfer at 30 % loss needs retries of 0.25-1.5 s
    out = _run(tmp_path, 5, ["--loss", "0.3", "--duplicate", "0.2", "--reorder", "0.1", "--corrupt", "0.1",
                             "--bad-fix-prob", "0.3"], speedup=1000.0)
    doc, summary = out["truth_data"], out["summary_data"]
    pairs = match(summary["cycles"], doc)
    assert len(pairs) >= len(truth_cycles(doc)) - 1, (len(pairs), len(truth_cycles(doc)))
    errors = [drift_error_m(c, t) for c, t in pairs]
    assert max(errors) < 2 * TOL_M, errors
    # Uploads are attempted; whether one lands is the simulator's business at this loss and speed
    # (its mission server times out in simulated time, a millisecond of wall time at 1000x): every
    # attempt that did not land says why.
    assert summary["uploads"] and all(u["ok"] or u["reason"] for u in summary["uploads"])
    assert "Traceback" not in out["agent_log_text"]


@pytest.mark.slow
def test_process_reboot_mid_dive_and_link_silent_for_an_hour(tmp_path):
    """The autopilot reboots mid-dive (boot time restarts); later the link is down for 6000 s of
    simulated time (3 s of wall time, longer than the agent's 2 s link watchdog: it reconnects).
    The dive with the reboot and the one spanning the silence give no cycle; all others do.
    Which dives the faults fall on depends on the legs the agent's plans set (they land in wall
    time): a faulted cycle and the next can cover all of the first five, so a sixth is flown."""
    reboot_s, silence_s, silence_len = 14000.0, 22000.0, 6000.0
    out = _run(tmp_path, 6, ["--reboot-at", str(reboot_s), "--silence-at", str(silence_s),
                             "--silence-s", str(silence_len)], agent_top={"link_quiet_s": 2.0})
    doc, summary, text = out["truth_data"], out["summary_data"], out["agent_log_text"]
    assert doc["reboots_s"] and doc["silences_s"] == [[silence_s, silence_s + silence_len]]
    assert "autopilot rebooted" in text and "link quiet" in text
    pairs = match(summary["cycles"], doc)
    hit = {t["index"] for t in truth_cycles(doc)
           if t.get("reboot_s") is not None or (t["dive_time_s"] < silence_s + silence_len
                                                and t["first_fix_time_s"] > silence_s)}
    clean = [t for t in truth_cycles(doc) if t["index"] not in hit and t["index"] - 1 not in hit]
    found = {t["index"] for _, t in pairs}
    assert clean and {t["index"] for t in clean} <= found, (sorted(found), [t["index"] for t in clean], hit)
    assert max(t["index"] for t in truth_cycles(doc)) in found         # estimating after both faults
    assert max(drift_error_m(c, t) for c, t in pairs) < TOL_M


def _mission_errors_to_agent(run_dir: Path) -> int:
    """MISSION_ACKs refusing an upload that the autopilot sent the agent, from its recordings."""
    parser, n = mavlink.MAVLink(None), 0
    for path in sorted(run_dir.glob("driftnav-*.mcap")):
        for p in iter_mcap_raw(path):
            for m in parser.parse_buffer(p.packet) or []:
                n += (m.get_type() == "MISSION_ACK" and m.type == mavlink.MAV_MISSION_ERROR
                      and m.target_component == COMPANION_COMPONENT)
    return n


def _gcs_upload(url: str, items, stop: threading.Event, log: list) -> None:
    """A ground station on the simulator's second endpoint: upload `items` (retrying until it lands)."""
    conn = mavutil.mavlink_connection(url, source_system=GCS[0], source_component=GCS[1], dialect="ardupilotmega")
    client = MissionClient(1, 1, own_system=GCS[0], own_component=GCS[1])
    try:
        while not stop.is_set():
            now = time.monotonic()
            if not client.busy:
                for m in client.start_upload(items, now):
                    conn.mav.send(m)
            m = conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() != "BAD_DATA":
                for r in client.handle(m, now):
                    conn.mav.send(r)
            for r in client.poll(time.monotonic()):
                conn.mav.send(r)
            for ev in client.take_events():
                log.append(ev)
                if isinstance(ev, UploadComplete):
                    return
    finally:
        conn.close()


@pytest.mark.slow
def test_process_operator_uploads_a_new_plan_while_the_autopilot_nacks_and_confuses_sequences(tmp_path):
    """LOCAL_POSITION_NED only 15 min after boot; the mission server NACKs 40 % of uploads and asks
    for the wrong item 20 % of the time. After the agent's first compensated upload a ground
    station on the simulator's second endpoint uploads a new plan. The agent notices (the
    autopilot's MISSION_ACK to the ground station, or its check), adopts it exactly once, and
    steers the vehicle to the new plan's targets."""
    from agent.tools.demo import free_udp_port

    port = free_udp_port()
    run_dir = tmp_path / "run"
    stop, events = threading.Event(), []
    frame = LocalFrame(-33.80, 151.40)
    ang = 2 * np.pi * np.arange(4) / 4      # a diamond, >= 7 km from the default square's corners
    pts = 9900.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    old = np.array([[-5000.0, -5000.0], [5000.0, -5000.0], [5000.0, 5000.0], [-5000.0, 5000.0]])
    lat, lon = frame.to_latlon(pts)
    items = [home_item(-33.80, 151.40, 0.0)] + [waypoint_item(k + 1, float(lat[k]), float(lon[k]), -25.0)
                                                for k in range(4)]

    def gcs():  # wait for the agent's first compensated upload (in its summary), then upload
        summary = run_dir / "summary.json"
        while not stop.is_set():
            try:
                if any(u["ok"] for u in json.loads(summary.read_text())["uploads"]):
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        _gcs_upload(f"udpin:127.0.0.1:{port}", items, stop, events)

    th = threading.Thread(target=gcs, daemon=True)
    th.start()
    try:
        out = _run(tmp_path, 5, ["--origin-delay-s", "900", "--mission-nack", "0.4", "--mission-wrong-seq", "0.2",
                                 "--out", f"udpout:127.0.0.1:{port}"])
    finally:
        stop.set()
        th.join(5)
    doc, summary, text = out["truth_data"], out["summary_data"], out["agent_log_text"]
    assert any(isinstance(e, UploadComplete) for e in events), events
    assert text.count("adopted as the intended plan") == 1, text[-3000:]
    # each refusal the autopilot sent the agent (in its recording) is reported and retried, or
    # left for a newer plan; how many come depends on how many uploads a loaded machine makes
    nacks = _mission_errors_to_agent(tmp_path / "run")
    assert text.count("MAV_MISSION_ERROR") >= nacks
    if nacks:
        assert "retrying in" in text or "superseded by a newer one" in text, text[-3000:]
    adopted_at = next(u["time_s"] for u in summary["uploads"]
                      if any(min(np.hypot(*(pts - frame.to_en_m(a["target_lat"], a["target_lon"])[0]).T))
                             < 1.0 for a in u["aims"]))                 # the first plan made for the new intent
    legs = [t for t in doc["cycles"] if t["dive_time_s"] > adopted_at]
    assert legs
    for t in legs:      # heading for the new plan's targets (moved by at most the ~2 km of drift)
        aim = np.array(t["aim_en_m"])
        assert np.min(np.hypot(*(pts - aim).T)) < min(2500.0, np.min(np.hypot(*(old - aim).T))), t["index"]
    assert len(match(summary["cycles"], doc)) >= len(truth_cycles(doc)) - 1

