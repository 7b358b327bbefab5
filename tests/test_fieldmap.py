"""`python -m agent field` and `plot` on the shared recording of the demo's mission, against the
simulator's true current.

Truth: the simulator's truth grid (its exact current at known lat/lon) and its flow's analytic
velocity; the PNG format's signature and IHDR chunk.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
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


@pytest.fixture(scope="module")
def drawn(sim_recording, tmp_path_factory):
    """The map of the shared recording under a long file name, at +3 h (the longest title),
    drawn and laid out as it is saved."""
    from agent.tools.fieldmap import draw_log, parse_time

    long_name = tmp_path_factory.mktemp("plot") / ("driftnav-" + "a-very-long-mission-name-" * 5 + "part0.mcap")
    shutil.copy(sim_recording["mcap"], long_name)
    fig = draw_log(long_name, when=parse_time("+3h"))
    fig.canvas.draw()
    yield fig
    import matplotlib.pyplot as plt

    plt.close(fig)


def _box(artist, fig):
    return artist.get_window_extent(fig.canvas.get_renderer())


def test_plot_title_key_and_labels_do_not_overlap(drawn, sim_recording):
    from matplotlib.quiver import QuiverKey

    fig = drawn
    ax = fig.axes[0]
    page = fig.bbox
    title = _box(ax.title, fig)
    key = next(a for a in ax.get_children() if isinstance(a, QuiverKey))
    key_box = _box(key.text, fig)
    legend = _box(fig.legends[0], fig)
    axes = ax.get_window_extent()
    for name, box in (("title", title), ("key", key_box), ("legend", legend)):
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and box.y1 <= page.y1, (name, box)
    assert not key_box.overlaps(title) and not key_box.overlaps(legend) and not key_box.overlaps(axes)
    assert not legend.overlaps(axes) and not title.overlaps(axes)
    ticks = [_box(t, fig) for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
    gaps_pt = [(b.x0 - a.x1) * 72 / fig.dpi for a, b in zip(ticks, ticks[1:])]
    assert len(ticks) >= 2 and min(gaps_pt) >= 4.0, gaps_pt      # the longitudes read apart, not run together
    # one label per place: fixes at a shared corner read "1, 5", never "15"; numbered as the summary
    labels = [t for t in ax.texts if t.get_gid() == "cycle-label"]
    boxes = [_box(t, fig) for t in labels]
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    numbers = sorted(int(n) for t in labels for n in t.get_text().split(", "))
    assert numbers == [c["index"] for c in sim_recording["summary_data"]["cycles"]] == list(range(6))
    assert any(", " in t.get_text() for t in labels)     # the looped square comes back to its corners


def test_field_far_from_every_dive_says_so(sim_recording, tmp_path, caplog):
    """Near the dives the answer is a measurement and nothing is said; 2000 km away the
    estimate is the prior's, and a warning says how many points are that far."""
    from agent.__main__ import main

    origin = sim_recording["truth_data"]["origin"]
    lat, lon = origin["lat_deg"], origin["lon_deg"]
    near = f"{lat - 0.05},{lat + 0.05},{lon - 0.05},{lon + 0.05},2,2"
    far = f"{lat + 18},{lat + 18.1},{lon},{lon + 0.1},2,3"
    with caplog.at_level(logging.WARNING):
        assert main(["field", str(sim_recording["mcap"]), "--grid", near, "--json", str(tmp_path / "near.json")]) == 0
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert main(["field", str(sim_recording["mcap"]), "--grid", far, "--json", str(tmp_path / "far.json")]) == 0
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and warned[0].startswith("6 of 6 points are more than 105 km from every dive"), warned
    assert "prior" in warned[0]
    assert len(json.loads((tmp_path / "far.json").read_text())["points"]) == 6


def test_plot_refuses_an_unknown_image_format_before_drawing(sim_recording, tmp_path, caplog):
    from agent.__main__ import main

    assert main(["plot", str(sim_recording["mcap"]), "--png", str(tmp_path / "map.jpgg")]) == 2
    line = caplog.records[-1].getMessage()
    assert "--png" in line and "map.jpgg" in line and ".jpgg is not an image format" in line and ".png" in line
    assert main(["plot", str(sim_recording["mcap"]), "--png", str(tmp_path / "map")]) == 2
    assert "no file name ending" in caplog.records[-1].getMessage()
    assert list(tmp_path.iterdir()) == []


def test_plot_of_a_glider_mission_read_directly(tmp_path):
    """A glider log has no uploads to draw: its map comes straight from its dives."""
    from agent.tools.fieldmap import plot_log

    png = plot_log(ROOT / "tests" / "data" / "sg005-demo", tmp_path / "sg005.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
