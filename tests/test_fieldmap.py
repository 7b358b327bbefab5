"""`python -m agent field` and `plot` on the shared recording of the demo's mission, against the
simulator's true current.

Truth: the simulator's truth grid (its exact current at known lat/lon) and its flow's analytic
velocity; the PNG format's signature and IHDR chunk.
"""

from __future__ import annotations

import csv
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from agent.core.geo import LocalFrame
from sim.flows import DoubleGyre

ROOT = Path(__file__).parents[1]


def cli(*args):
    return subprocess.Popen([sys.executable, "-m", "agent", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def normalized_error(est: np.ndarray, true: np.ndarray) -> float:
    """method.md's field error: RMS vector error over RMS true speed."""
    return float(np.sqrt(np.mean(np.sum((est - true) ** 2, 1)) / np.mean(np.sum(true**2, 1))))


@pytest.fixture(scope="module")
def outputs(sim_recording, tmp_path_factory):
    """field --points (CSV of truth points) on a .tlog of the run, field --grid on the MCAP with
    --json and --csv, plot on the MCAP; run side by side."""
    tmp = tmp_path_factory.mktemp("field")
    truth = sim_recording["truth_data"]
    g = truth["grid"]
    idx = np.arange(0, len(g["east_m"]), 2)  # method.md's 15 x 15 grid
    lat = np.array(g["lat_deg"])[np.ix_(idx, idx)].ravel()
    lon = np.array(g["lon_deg"])[np.ix_(idx, idx)].ravel()
    w = np.column_stack([np.array(g["east_mps"])[np.ix_(idx, idx)].ravel(),
                         np.array(g["north_mps"])[np.ix_(idx, idx)].ravel()])
    with open(tmp / "points.csv", "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["name", "lat", "lon"])
        out.writerows([f"p{i}", repr(float(a)), repr(float(b))] for i, (a, b) in enumerate(zip(lat, lon)))
    tlog = tmp / "run.tlog"
    with open(sim_recording["mcap"], "rb") as f, open(tlog, "wb") as t:
        for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"]):
            t.write(struct.pack(">Q", m.log_time // 1000) + m.data)
    all_lat, all_lon = np.array(g["lat_deg"]), np.array(g["lon_deg"])
    spec = (float(all_lat.min()), float(all_lat.max()), float(all_lon.min()), float(all_lon.max()), 11, 13)
    grid = ",".join(map(repr, spec[:4])) + f",{spec[4]},{spec[5]}"
    config = ["--config", sim_recording["config_toml"]]   # a .tlog names no configuration
    procs = [cli("field", tlog, "--points", tmp / "points.csv", "--json", tmp / "points.json", *config),
             cli("field", sim_recording["mcap"], "--grid", grid, "--json", tmp / "grid.json", "--csv", tmp / "grid.csv"),
             cli("plot", sim_recording["mcap"], "--png", tmp / "map.png")]
    results = [p.communicate(timeout=240) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err[-3000:]
    return {"tmp": tmp, "lat": lat, "lon": lon, "w": w, "spec": spec, "truth": truth}


def test_field_at_points_matches_the_true_current(outputs, sim_recording):
    pts = json.loads((outputs["tmp"] / "points.json").read_text())["points"]
    assert len(pts) == len(outputs["lat"])
    assert all(set(p) == {"lat", "lon", "east_mps", "north_mps", "std_east_mps", "std_north_mps"} for p in pts)
    np.testing.assert_allclose([p["lat"] for p in pts], outputs["lat"], rtol=0, atol=1e-12)
    np.testing.assert_allclose([p["lon"] for p in pts], outputs["lon"], rtol=0, atol=1e-12)
    est = np.array([[p["east_mps"], p["north_mps"]] for p in pts])
    std = np.array([[p["std_east_mps"], p["std_north_mps"]] for p in pts])
    assert normalized_error(est, outputs["w"]) < 0.1
    assert np.all(np.isfinite(std)) and np.all(std > 0)
    # a useless estimate (zero current) would score 1.0: the error above is real information
    assert normalized_error(np.zeros_like(est), outputs["w"]) == pytest.approx(1.0)


def test_field_on_a_grid_as_json_and_csv(outputs):
    lat0, lat1, lon0, lon1, nlat, nlon = outputs["spec"]
    pts = json.loads((outputs["tmp"] / "grid.json").read_text())["points"]
    assert len(pts) == nlat * nlon
    lat = np.array([p["lat"] for p in pts]).reshape(nlat, nlon)
    lon = np.array([p["lon"] for p in pts]).reshape(nlat, nlon)
    np.testing.assert_allclose(lat[:, 0], np.linspace(lat0, lat1, nlat), atol=1e-12)
    np.testing.assert_allclose(lon[0], np.linspace(lon0, lon1, nlon), atol=1e-12)
    assert np.ptp(lat, axis=1).max() == 0 and np.ptp(lon, axis=0).max() == 0
    # the true current there, from the simulator's flow in its own frame
    truth = outputs["truth"]
    params = truth["flow"]["params"]
    assert truth["flow"]["type"] == "DoubleGyre"
    flow = DoubleGyre(params["peak_speed_mps"], params["length_m"], params["rotation_rad"],
                      tuple(params["offset_en_m"]))
    frame = LocalFrame(truth["origin"]["lat_deg"], truth["origin"]["lon_deg"])
    w_true = flow.velocity(frame.to_en_m(lat.ravel(), lon.ravel()))
    est = np.array([[p["east_mps"], p["north_mps"]] for p in pts])
    assert normalized_error(est, w_true) < 0.1
    assert all(p["std_east_mps"] > 0 and p["std_north_mps"] > 0 for p in pts)
    with open(outputs["tmp"] / "grid.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["lat", "lon", "east_mps", "north_mps", "std_east_mps", "std_north_mps"]
    assert [{k: float(v) for k, v in r.items()} for r in rows] == pts


def test_plot_writes_a_png(outputs):
    data = (outputs["tmp"] / "map.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    length, kind = struct.unpack(">I4s", data[8:16])
    width, height = struct.unpack(">II", data[16:24])
    assert (length, kind) == (13, b"IHDR") and (width, height) == (880, 770)
    assert len(data) > 30_000 and data[-8:-4] == b"IEND"


def test_field_errors_are_reported_not_raised(sim_recording, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    p = cli("field", sim_recording["mcap"], "--points", bad, "--json", tmp_path / "o.json")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "lat" in err and "Traceback" not in err
    p = cli("field", sim_recording["mcap"], "--grid", "1,2,3", "--json", tmp_path / "o.json")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "LAT0,LAT1,LON0,LON1,NLAT,NLON" in err
