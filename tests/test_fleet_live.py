"""The live agent's fleet feed: other vehicles' recordings in a folder, their dives in this estimate."""

import asyncio
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.agentcore.inputs import FleetDiveReceived
from agent.core.config import AgentConfig
from agent.core.geo import LocalFrame
from agent.recording import channels
from agent.recording.readers import iter_mcap_json, mcap_metadata
from agent.shell.fleet import FleetFeed, FleetWatch
from agent.shell.replay import replay
from agent.shell.runtime import close_recorder, open_recorder
from sim.gliderlogs import simulate_mission, write_seaglider_mission
from tests.support.harness import THINNED, Harness, sim_config


@pytest.fixture(scope="module")
def fleet_folder(sim_recording, tmp_path_factory):
    """A fleet folder: the demo's recording as vehicle "alpha", a Seaglider's log folder, and an
    entry that is neither."""
    root = tmp_path_factory.mktemp("fleet")
    shutil.copy(sim_recording["mcap"], root / "alpha.mcap")
    write_seaglider_mission(root / "sg541", simulate_mission(n_dives=4, seed=2), vehicle=541)
    (root / "junk").mkdir()
    (root / "junk" / "notes.txt").write_text("not a mission\n")
    return root


def test_the_watch_hands_in_each_vehicles_dives_once_and_reads_an_entry_again_when_it_changes(
        fleet_folder, sim_recording, caplog):
    watch = FleetWatch(fleet_folder)
    with caplog.at_level(logging.WARNING, logger="driftnav.shell.fleet"):
        first = watch.poll()
    assert "junk" in caplog.text and "not read" in caplog.text   # reported, the others read all the same
    by_vehicle = {v: [d for d in first if d.vehicle == v] for v in {d.vehicle for d in first}}
    assert set(by_vehicle) == {"alpha", "sg541"} and len(by_vehicle["sg541"]) == 4
    assert [d.surface_unix_s for d in first] == sorted(d.surface_unix_s for d in first)
    # alpha's dives are the ones its own summary reports: the same fixes and drifts
    own = sim_recording["summary_data"]["cycles"]
    alpha = by_vehicle["alpha"]
    assert len(alpha) == len(own)
    origin = mcap_metadata(sim_recording["mcap"])[channels.ORIGIN_METADATA_NAME]
    frame = LocalFrame(float(origin["lat_deg"]), float(origin["lon_deg"]))   # the recording's own
    for d, c in zip(alpha, own):
        assert d.fix_lat_deg == pytest.approx(c["gps_lat"], abs=1e-9)
        assert d.fix_lon_deg == pytest.approx(c["gps_lon"], abs=1e-9)
        np.testing.assert_allclose(d.to_cycle(frame).drift_en_m, [c["drift_east_m"], c["drift_north_m"]], atol=0.05)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="driftnav.shell.fleet"):
        assert watch.poll() == []                 # nothing changed: nothing read, nothing reported again
    assert caplog.text == ""
    glider = fleet_folder / "sg541"
    newest = max(glider.iterdir(), key=lambda p: p.stat().st_mtime_ns)
    os.utime(newest, ns=(newest.stat().st_atime_ns, newest.stat().st_mtime_ns + 10**9))   # the entry changed ...
    assert watch.poll() == []                     # ... read again, but its dives were handed in already
    write_seaglider_mission(glider, simulate_mission(n_dives=5, seed=2), vehicle=541)    # a fifth dive came in
    fifth = watch.poll()
    assert [d.vehicle for d in fifth] == ["sg541"]
    assert fifth[0].surface_unix_s > max(d.surface_unix_s for d in by_vehicle["sg541"])


@pytest.fixture(scope="module")
def fleet_member(fleet_folder, tmp_path_factory):
    """A vehicle's 3-cycle run with alpha's dives handed in before its first surfacing, recorded:
    (its harness, alpha's dives, its MCAP, whether the dives waited for the frame)."""
    dives = [d for d in FleetWatch(fleet_folder).poll() if d.vehicle == "alpha"]
    config = AgentConfig(log_dir=None, learn_every=0, detector=THINNED)
    sim = sim_config(cycles=3)
    mcap = tmp_path_factory.mktemp("member") / "beta.mcap"
    box: list[Harness] = []
    rec = open_recorder(config, path=mcap,
                        clock_ns=lambda: int((sim.epoch_unix_s + (box[0].wall() if box else 0.0)) * 1e9))
    try:
        box.append(Harness(sim, config, recorder=rec))
        h = box[0]
        for d in dives:
            h.bed.runner.run(h.agent.handle(FleetDiveReceived(d), 0))
        waited = h.agent.summary().get("fleet") is None     # no frame, no Unix time yet: they wait
        h.run()
    finally:
        close_recorder(rec)
    return h, dives, mcap, waited


def test_a_fleet_members_estimate_takes_the_other_vehicles_dives_and_its_replay_reproduces_it(fleet_member):
    """A vehicle running with the fleet's dives handed in before its own first surfacing: they
    wait until it knows its frame and Unix time, go into its estimate each with its vehicle's
    own unknowns, are recorded, and a replay of its recording rebuilds the same estimate."""
    h, dives, mcap, waited = fleet_member
    assert waited
    summary = h.agent.summary()
    rows = summary["fleet"]
    assert [r["vehicle"] for r in rows] == ["alpha"] * len(dives) and all(r["accepted"] for r in rows)
    assert len(summary["cycles"]) == 3                    # they are not this vehicle's cycles
    est = h.bed.estimator
    assert est.vehicles_ == ("alpha",) and est.n_cycles_ == 3 + len(dives)
    # the drift of each, in this vehicle's frame, is the one alpha flew (the same water, lat/lon kept)
    frame = h.agent.frame
    for r, d in zip(rows, dives):
        np.testing.assert_allclose([r["drift_east_m"], r["drift_north_m"]], d.to_cycle(frame).drift_en_m, atol=1e-6)
    recorded = [rec for _, rec in iter_mcap_json(mcap, channels.TOPIC_FLEET)]
    assert [r["vehicle"] for r in recorded] == ["alpha"] * len(dives)
    again = replay(mcap, progress=False)
    assert again.estimator.n_cycles_ == est.n_cycles_ and again.estimator.vehicles_ == ("alpha",)
    pts = np.array([[0.0, 0.0], [1500.0, -800.0], [5e3, 5e3]])
    np.testing.assert_allclose(again.estimator.predict(pts)[0], est.predict(pts)[0], rtol=1e-9, atol=1e-12)
    assert again.core.summary()["fleet"] == rows


def test_the_feed_polls_on_a_worker_thread_and_hands_the_dives_to_the_loop(fleet_folder):
    """`FleetFeed.tick`: at most one poll at a time, none before `poll_s` has passed since the last."""
    got: list = []

    async def drive():
        loop = asyncio.get_running_loop()
        feed = FleetFeed(FleetWatch(fleet_folder), 60.0, lambda dives: got.append((threading.get_ident(), dives)))
        feed.tick(loop, 0.0)
        feed.tick(loop, 1.0)            # busy, and not due: no second poll
        for _ in range(500):
            await asyncio.sleep(0.01)
            if got:
                break
        feed.tick(loop, 30.0)           # not due
        await asyncio.sleep(0.1)
        return threading.get_ident()

    loop_thread = asyncio.run(drive())
    assert len(got) == 1 and got[0][0] == loop_thread
    assert {d.vehicle for d in got[0][1]} == {"alpha", "sg541"}


def test_run_refuses_a_fleet_that_is_no_folder(tmp_path, caplog):
    from agent.__main__ import main

    (tmp_path / "one.mcap").write_bytes(b"")
    for bad in (tmp_path / "missing", tmp_path / "one.mcap"):
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(["run", "--connect", "udpin:127.0.0.1:14550", "--fleet", str(bad)]) == 2
        assert [r.getMessage() for r in caplog.records] == [f"--fleet {bad}: expected a folder of other vehicles' "
                                                             f"recordings"]


def test_the_replay_and_onboard_benches_read_a_recording_with_fleet_dives(fleet_member, tmp_path):
    """`python -m bench.replay` and `python -m bench.onboard` on a recording that holds other
    vehicles' dives: every packet (as many as mcap's reader and pymavlink find) and, onboard,
    alpha's dives into the agent's estimate."""
    h, dives, mcap, _ = fleet_member
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    with open(mcap, "rb") as f:
        packets = sum(len(mav.parse_buffer(m.data) or ()) for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"]))
    root = Path(__file__).resolve().parents[1]
    benches = ["bench.replay"] + (["bench.onboard"] if shutil.which("taskset") else [])
    for name in benches:
        out = tmp_path / f"{name}.json"
        subprocess.run([sys.executable, "-m", name, "--log", str(mcap), "--json", str(out)], check=True, cwd=root,
                       timeout=600, capture_output=True)
        res = json.loads(out.read_text())
        assert res["messages"] == packets > 0 and res["cycles"] == 3, name
        if name == "bench.onboard":
            assert res["fleet_dives"] == len(dives)
