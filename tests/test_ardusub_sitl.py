"""Live against a real ArduSub SITL: the agent as an operator runs it, the autopilot's own code.

Runs only when ARDUSUB_SITL names a built `ardusub` binary (docs/ardusub-sitl.md), since a
build takes tens of minutes and cannot happen here on its own. The scripted pilot
(tests.support.ardusub_sitl) measures the vehicle's speed through still water, turns a
0.3 m/s westward current on, and flies four dives heading N, W, E, S at about 0.5 m/s with
GPS off under water. Truth: the current is uniform and steady, so the drift of a dive from its
start fix at t0 to its surfacing fix at ts is the current times ts - t0, whatever the vehicle
did; SIM_STATE's ground velocity on opposite legs (c + u and c - u) checks that the SITL's current is that one.

Checked: the agent latches, every surfacing becomes a cycle, each drift is within 15 m of
truth when the speed is given, the current estimate is within 0.05 m/s of (-0.30, 0) after
four dives, the compensated uploads are accepted, and a replay of the recording reproduces the
live cycles. A second run gives no speed: the agent must fall back to a nominal speed and say so.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.recording.channels import SUMMARY_CYCLE_KEYS
from tests.support import ardusub_dives as dives
from tests.support import ardusub_sitl as sitl
from tests.support.cli import cli_env

SKIP = sitl.skip_reason()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(SKIP is not None, reason=SKIP or "")]

SPEEDUP = float(os.environ.get("ARDUSUB_SITL_SPEEDUP", "10"))
DRIFT_TOLERANCE_M = 15.0
CURRENT_TOLERANCE_MPS = 0.05
SITL_CURRENT_TOLERANCE_MPS = 0.02       # the SITL's own current, measured from opposite legs
LEG_SETTLE_S = 20.0                     # a leg's speed is steady this long after the dive began


def _cli(*args, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agent", *map(str, args)], capture_output=True, text=True,
                          check=False, timeout=timeout, env=cli_env(), cwd=Path(__file__).resolve().parents[1])


def _session(tmp_path_factory, name: str, give_speed: bool) -> dict:
    run_dir = tmp_path_factory.mktemp(name)
    try:
        run = dives.fly_session(Path(os.environ[sitl.ENV_BINARY]), run_dir, speedup=SPEEDUP, give_speed=give_speed,
                               agent_env=cli_env())
    except sitl.SitlError as exc:
        log = (run_dir / "agent.log").read_text()[-1500:] if (run_dir / "agent.log").exists() else ""
        pytest.fail(f"{exc} (run in {run_dir}; agent log ends: {log})", pytrace=False)
    summary_path = run_dir / "summary.json"
    assert summary_path.exists(), f"the agent wrote no summary; its log ends: {run['agent_log_text'][-2000:]}"
    run["summary"] = json.loads(summary_path.read_text())
    run["logs"] = run_dir / "logs"
    run["truth_rows"] = truth_rows(run)
    run["field"] = final_current(run)
    print_report(name, run)
    (run_dir / "figures.json").write_text(json.dumps(figures(run), indent=1))
    return run


@pytest.fixture(scope="module")
def known_speed(tmp_path_factory) -> dict:
    return _session(tmp_path_factory, "ardusub-speed", give_speed=True)


@pytest.fixture(scope="module")
def unknown_speed(tmp_path_factory) -> dict:
    return _session(tmp_path_factory, "ardusub-nospeed", give_speed=False)


# ----------------------------------------------------------------------------- truth and figures
def truth_rows(run: dict) -> list[dict]:
    """Per agent cycle: the dive it belongs to, the true drift c x (ts - t0), the agent's drift
    and its error, and the SIM_STATE-derived through-water displacement of the dive."""
    rows = []
    c = np.array(dives.CURRENT_EN_MPS)
    for cyc in run["summary"]["cycles"]:
        t0, ts = cyc["dive_time_s"], cyc["surface_time_s"]
        dive = next((d for d in run["dives"] if t0 <= d.start_s + 30.0 and d.surfaced_s <= ts), None)
        true = c * (ts - t0)
        got = np.array([cyc["drift_east_m"], cyc["drift_north_m"]])
        a, b = run["pilot"].truth_at(t0), run["pilot"].truth_at(ts)
        ground = _en_m(a, b)
        rows.append({"index": cyc["index"], "heading_deg": None if dive is None else dive.heading_deg,
                     "duration_s": ts - t0, "dr_source": cyc["dr_source"],
                     "true_drift_en_m": true.tolist(), "drift_en_m": got.tolist(),
                     "error_m": float(np.hypot(*(got - true))),
                     "through_water_en_m": (ground - true).tolist(),
                     "truth_sample_offsets_s": [abs(a.time_s - t0), abs(b.time_s - ts)]})
    return rows


def _en_m(a: sitl.Truth, b: sitl.Truth) -> np.ndarray:
    """b - a in metres east/north (equirectangular; the legs are ~100 m)."""
    r = 6378137.0
    lat = math.radians(0.5 * (a.lat_deg + b.lat_deg))
    return np.array([math.radians(b.lon_deg - a.lon_deg) * r * math.cos(lat), math.radians(b.lat_deg - a.lat_deg) * r])


def leg_velocity(run: dict, dive) -> np.ndarray:
    """Mean SIM_STATE ground velocity (east, north) over the steady middle of a dive's leg."""
    samples = run["pilot"].truth_between(dive.gps_off_s + LEG_SETTLE_S, dive.ascent_s - LEG_SETTLE_S)
    if not samples:
        pytest.fail(f"no SIM_STATE samples in the leg heading {dive.heading_deg:g}", pytrace=False)
    return np.array([np.mean([s.east_mps for s in samples]), np.mean([s.north_mps for s in samples])])


def sitl_current(run: dict) -> np.ndarray:
    """The SITL's current from SIM_STATE alone: on opposite legs flown at one speed through the
    water the ground velocities are c + u and c - u, so their mean is c (N with S, W with E)."""
    v = {d.heading_deg: leg_velocity(run, d) for d in run["dives"]}
    if set(v) != set(dives.HEADINGS_DEG):
        pytest.fail(f"the session flew legs {sorted(v)}, not {dives.HEADINGS_DEG}", pytrace=False)
    return np.array([(v[0.0] + v[180.0]) / 2, (v[270.0] + v[90.0]) / 2])


def final_current(run: dict) -> dict | None:
    """`python -m agent field` at the last surfacing fix: the agent's final current estimate."""
    cycles = run["summary"]["cycles"]
    if not cycles:
        return None
    pts = run["run_dir"] / "points.csv"
    pts.write_text(f"lat,lon\n{cycles[-1]['gps_lat']},{cycles[-1]['gps_lon']}\n")
    out = run["run_dir"] / "field.json"
    proc = _cli("field", run["logs"], "--points", pts, "--json", out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(out.read_text())["points"][0]


def figures(run: dict) -> dict:
    f = run["field"] or {}
    return {"speedup": SPEEDUP, "stick_x": run["stick_x"], "calibrated_speed_mps": run["calibrated_speed_mps"],
            "speed_given_mps": run["speed_given_mps"], "cycles": run["truth_rows"],
            "current_en_mps": [f.get("east_mps"), f.get("north_mps")],
            "current_std_en_mps": [f.get("std_east_mps"), f.get("std_north_mps")],
            "sitl_current_en_mps": {"from N+S legs": sitl_current(run)[0].tolist(),
                                    "from W+E legs": sitl_current(run)[1].tolist()},
            "leg_speed_through_water_mps": {d.heading_deg: float(np.hypot(*(leg_velocity(run, d)
                                                                           - np.array(dives.CURRENT_EN_MPS))))
                                            for d in run["dives"]},
            "uploads": [{k: u.get(k) for k in ("time_s", "ok", "count", "next_seq", "reason")}
                        for u in run["summary"]["uploads"]],
            "hyperparameters": run["summary"]["hyperparameters"], "dropped": run["summary"]["dropped"]}


def print_report(name: str, run: dict) -> None:
    print(f"\n[{name}] speed-up {SPEEDUP:g}; stick x {run['stick_x']} = {run['calibrated_speed_mps']:.3f} m/s in "
          f"still water; --speed-mps {run['speed_given_mps']}")
    for r in run["truth_rows"]:
        print(f"  cycle {r['index']} heading {r['heading_deg']} {r['duration_s']:.0f} s ({r['dr_source']}): "
              f"drift E{r['drift_en_m'][0]:+.1f} N{r['drift_en_m'][1]:+.1f}, truth E{r['true_drift_en_m'][0]:+.1f} "
              f"N{r['true_drift_en_m'][1]:+.1f}, error {r['error_m']:.1f} m; through water (SIM_STATE) "
              f"E{r['through_water_en_m'][0]:+.1f} N{r['through_water_en_m'][1]:+.1f}")
    f = run["field"]
    if f:
        print(f"  current at the last fix: E{f['east_mps']:+.3f} ± {f['std_east_mps']:.3f}, "
              f"N{f['north_mps']:+.3f} ± {f['std_north_mps']:.3f} m/s")
    print(f"  SITL current from opposite legs (SIM_STATE): N+S {sitl_current(run)[0].round(3).tolist()}, "
          f"W+E {sitl_current(run)[1].round(3).tolist()}; leg speeds through the water: "
          f"{[round(float(np.hypot(*(leg_velocity(run, d) - dives.CURRENT_EN_MPS))), 3) for d in run['dives']]}")
    print(f"  uploads: {[(round(u['time_s']), u['ok']) for u in run['summary']['uploads']]}; "
          f"dropped: {run['summary']['dropped']}; hyperparameters: {run['summary']['hyperparameters']}")


def comparable(cycles: list[dict]) -> list[dict]:
    """A summary's cycles without what is measured on the host (update_ms)."""
    return [{k: c.get(k) for k in SUMMARY_CYCLE_KEYS if k != "update_ms"} for c in cycles]


def check_vehicle_holds_last_upload(run: dict, upload: dict) -> None:
    """Read back from the autopilot by the pilot: its plan is the agent's last upload (each moved
    waypoint at its aim, the others at the intended targets) and its current item the one the
    agent set."""
    held, current = run["vehicle_mission"], run["vehicle_current_seq"]
    intended = [(lat, lon) for lat, lon, _ in dives.plan_items()]
    assert len(held) == 1 + len(intended), held
    expected = dict(enumerate(intended, start=1)) | {a["seq"]: (a["aim_lat"], a["aim_lon"]) for a in upload["aims"]}
    for seq, (lat, lon) in expected.items():
        assert abs(held[seq][0] - lat) < 2e-7 and abs(held[seq][1] - lon) < 2e-7, (seq, held[seq], (lat, lon))
    assert current == upload["next_seq"], (current, upload)


def check_session(run: dict) -> None:
    """What both runs must show: a clean stop by Ctrl-C (exit 130), every surfacing a cycle, accepted uploads, an
    exact replay, and a SITL current that is the one the truth assumes."""
    text = run["agent_log_text"]
    assert run["agent_rc"] == 130, f"the agent exited with {run['agent_rc']}, not 130 (Ctrl-C): {text[-2000:]}"
    assert f"autopilot is system {run['pilot'].target} (MAV_TYPE_SUBMARINE)" in text, \
        f"the agent never latched: {text[-2000:]}"
    assert np.allclose(sitl_current(run), dives.CURRENT_EN_MPS, atol=SITL_CURRENT_TOLERANCE_MPS), \
        f"the SITL's current from SIM_STATE is {sitl_current(run)}, not {dives.CURRENT_EN_MPS}: the truth is wrong"
    cycles = run["summary"]["cycles"]
    assert len(cycles) == len(run["dives"]) == 4, (cycles, run["summary"]["dropped"], text[-3000:])
    headings = [r["heading_deg"] for r in run["truth_rows"]]
    assert headings == list(dives.HEADINGS_DEG), f"cycles do not match the dives one to one: {headings}"
    assert all(c["dr_source"] == "own" for c in cycles), [c["dr_source"] for c in cycles]
    # one plan per surfacing at least from the second on, each accepted by ArduSub's mission protocol
    done = [u for u in run["summary"]["uploads"] if u["ok"] is not None]
    assert len([u for u in done if u["ok"]]) >= 3 and all(u["ok"] for u in done), run["summary"]["uploads"]
    check_vehicle_holds_last_upload(run, [u for u in done if u["ok"]][-1])
    rep_json = run["run_dir"] / "replay.json"
    proc = _cli("replay", run["logs"], "--summary-json", rep_json)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert comparable(json.loads(rep_json.read_text())["cycles"]) == comparable(cycles), \
        "the replay of the recording does not reproduce the live cycles"


def test_live_ardusub_with_the_speed_given(known_speed):
    run = known_speed
    check_session(run)
    assert run["agent_log_text"].count("(speed_mps)") >= 4, run["agent_log_text"][-3000:]
    errors = [r["error_m"] for r in run["truth_rows"]]
    assert max(errors) < DRIFT_TOLERANCE_M, run["truth_rows"]
    f = run["field"]
    assert math.hypot(f["east_mps"] - dives.CURRENT_EN_MPS[0], f["north_mps"] - dives.CURRENT_EN_MPS[1]) \
        < CURRENT_TOLERANCE_MPS, f


def test_live_ardusub_without_a_speed_learns_one(unknown_speed):
    """No speed at all: every dive dead-reckons at the nominal speed, flagged, and the estimator
    learns a speed scale with the field; the current still comes out within tolerance."""
    run = unknown_speed
    check_session(run)
    assert run["agent_log_text"].count("(nominal)") >= 4, run["agent_log_text"][-3000:]
    f = run["field"]
    assert math.hypot(f["east_mps"] - dives.CURRENT_EN_MPS[0], f["north_mps"] - dives.CURRENT_EN_MPS[1]) \
        < CURRENT_TOLERANCE_MPS, (f, run["summary"]["hyperparameters"])
