"""The command line refuses bad input with one line naming the input and what was expected,
exit code 2 and no traceback; `-` means stdout; Ctrl-C exits 130 without a traceback.

Every case runs `python -m agent` in a subprocess, as a user would.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from tests.support.cli import error_lines, run_cli, start_cli
from tests.support.files import write_foreign_mcap, write_tlog

RUN = ("run", "--connect", "udpin:127.0.0.1:14599")   # a bad input is refused before the port is tried


def refused(proc, *needles: str) -> str:
    """The one stderr line of a refused command, after checking exit 2, no traceback, the needles."""
    lines = error_lines(proc)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _file(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("url, needles", [
    ("udpin:0.0.0.0:99999", ("udpin:0.0.0.0:99999", "port", "65535")),
    ("udpin:0.0.0.0:0", ("port", "[1, 65535]")),
    ("bogus:foo", ("bogus:foo", "udpin:HOST:PORT")),
    ("udpout:256.1.1.1:14550", ("256.1.1.1", "IPv4")),
    ("udpout:bad_host!:14550", ("bad_host!", "host name")),
    ("tcp:127.0.0.1", ("tcp:HOST:PORT",)),
    ("/dev/does-not-exist,57600", ("/dev/does-not-exist", "does not exist")),
    ("/dev/null,1234", ("baud 1234",)),
    ("serial:/dev/ttyUSB0:57600", ("as pymavlink does, /dev/ttyUSB0,57600",)),
    ("udp:0.0.0.0:14550", ("as pymavlink does, udpin:0.0.0.0:14550",)),
])
def test_connect_urls_are_checked_before_pymavlink(url, needles):
    refused(run_cli("run", "--connect", url), "--connect", *needles)


def test_a_port_in_use_is_named():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        refused(run_cli("run", "--connect", f"udpin:127.0.0.1:{port}"), f"port {port}", "in use")


def test_a_busy_status_page_port_is_named():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        port = s.getsockname()[1]
        refused(run_cli(*RUN, "--http-port", port), f"--http-port {port}", "in use")


def test_a_refused_tcp_connection_names_the_url():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]      # bound, never listening: a connection is refused
        proc = run_cli("run", "--connect", f"tcp:127.0.0.1:{port}", timeout=180)
        refused(proc, f"--connect tcp:127.0.0.1:{port}", "refused")
        assert proc.stdout == ""           # pymavlink's own retry lines go to the log, not stdout


def test_a_recorded_file_is_not_a_live_link(tmp_path):
    tlog = tmp_path / "x.tlog"
    write_tlog(tlog, 2)
    refused(run_cli("run", "--connect", tlog), "not a live link", "replay")


@pytest.mark.parametrize("toml, needles", [
    ('speed_mps = "fast"\n', ("speed_mps", "'fast'", "number", "m/s")),
    ("speed_mps = -1.0\n", ("speed_mps", "-1.0", "(0, 10]")),
    ("accept_radius_m = -5\n", ("accept_radius_m", "-5")),
    ("spead_mps = 1.0\n", ("unknown key 'spead_mps'", "speed_mps")),
    ("[detector]\nmin_dive_sec = 60\n", ("[detector]", "min_dive_sec", "min_dive_s")),
    ("[detector]\nconfirm_fixes = 2.5\n", ("[detector]", "confirm_fixes", "integer")),
    ('[detector]\nspeed_source = "gps"\n', ("[detector]", "speed_source", "'dvl'")),
    ("[detector]\nspeed_mps = -1\n", ("[detector]", "speed_mps", "(0, 10]")),
    ('[estimator]\nlength_m = "far"\n', ("[estimator]", "length_m", "number")),
    ("[estimator]\nlengthscale = 3\n", ("[estimator]", "lengthscale", "length_m")),
    ('[estimator]\nkernel = "rbf"\n', ("[estimator]", "kernel", "'incompressible'")),
    ("detector = 3\n", ("detector", "table")),
    ("learn_every = true\n", ("learn_every", "integer")),
])
def test_config_files_are_checked(tmp_path, toml, needles):
    cfg = _file(tmp_path, "agent.toml", toml)
    refused(run_cli(*RUN, "--config", cfg), "agent.toml", *needles)


def test_malformed_toml_names_the_file_and_line(tmp_path):
    cfg = _file(tmp_path, "broken.toml", "speed_mps = 1.0\nx = = 2\nresume = true\n")
    refused(run_cli(*RUN, "--config", cfg), "broken.toml", "TOML", "line 2")
    cut = _file(tmp_path, "cut.toml", "speed_mps = 1.0\nlist = [1,\n")
    refused(run_cli(*RUN, "--config", cut), "cut.toml", "TOML", "line 2")


def test_a_missing_config_file_is_named(tmp_path):
    refused(run_cli(*RUN, "--config", tmp_path / "nope.toml"), "nope.toml", "no such file")


@pytest.mark.parametrize("args, needles", [
    (("--speed-mps", "-2"), ("--speed-mps", "-2", "(0, 10]")),
    (("--speed-mps", "fast"), ("--speed-mps", "'fast'")),
    (("--accept-radius-m", "-1"), ("--accept-radius-m",)),
    (("--target-system", "300"), ("--target-system", "[1, 255]")),
])
def test_command_line_numbers_are_checked(args, needles):
    refused(run_cli(*RUN, *args), *needles)


WPL_HOME = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t{lat}\t151.0\t0\t1\n"
WPL_WP = "{seq}\t0\t3\t16\t0\t0\t0\t0\t{lat}\t151.1\t-5\t1\n"


@pytest.mark.parametrize("text, needles", [
    (WPL_HOME.format(lat=-33.8) + WPL_WP.format(seq=1, lat=-95.0), ("seq 1", "latitude -95", "[-90, 90]")),
    (WPL_HOME.format(lat=-33.8), ("no waypoints",)),
    ("hello\n", ("neither a QGC WPL",)),
])
def test_missions_are_checked(tmp_path, text, needles):
    mission = _file(tmp_path, "m.waypoints", text)
    refused(run_cli(*RUN, "--mission", mission), "--mission", "m.waypoints", *needles)


def test_a_missing_mission_is_named(tmp_path):
    refused(run_cli(*RUN, "--mission", tmp_path / "gone.plan"), "gone.plan", "no such file")


# ----- files that are not recordings
def test_replay_refuses_what_is_not_a_recording(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    noise = tmp_path / "noise.bin"
    noise.write_bytes(os.urandom(50_000))
    text = _file(tmp_path, "notes.txt", "dive log, written by hand\n")
    foreign = tmp_path / "other.mcap"
    write_foreign_mcap(foreign, "/temperature")
    refused(run_cli("replay", empty), "empty.mcap", "not MCAP or MAVLink: an empty file")
    refused(run_cli("replay", noise), "noise.bin", "not MCAP or MAVLink: binary data")
    refused(run_cli("replay", text), "notes.txt", "not MCAP or MAVLink: text starting 'dive log")
    refused(run_cli("replay", foreign), "other.mcap", "MCAP without driftnav/MAVLink channels: it holds /temperature")
    refused(run_cli("replay", tmp_path / "absent.mcap"), "absent.mcap", "no such file")
    refused(run_cli("field", foreign, "--grid", "0,1,0,1,2,2"), "/temperature")
    refused(run_cli("replay", tmp_path), "empty.mcap")      # a directory: each of its MCAP files is checked
    (tmp_path / "none").mkdir()
    refused(run_cli("replay", tmp_path / "none"), "a directory without MCAP recordings")


def test_a_tlog_is_accepted(tmp_path):
    tlog = tmp_path / "surface.tlog"
    n = write_tlog(tlog, 5)
    p = run_cli("replay", tlog)
    assert p.returncode == 0 and "0 cycles replayed" in p.stdout, p.stderr[-2000:]
    assert n > 100


@pytest.mark.parametrize("grid, needles", [
    ("95,100,151,152,3,3", ("LAT0 95", "[-90, 90]")),
    ("-33,-34,151,200,3,3", ("LON1 200", "[-180, 180]")),
    ("-33,-34,151,152,100000,100000", ("10000000000 points", "at most 1000000")),
    ("-33,-34,151,152,0,3", ("NLAT", ">= 1")),
    ("-33,-34,151,152,2.5,3", ("NLAT", "integer")),
    ("-33,x,151,152,3,3", ("LAT1", "not a number")),
    ("1,2,3", ("LAT0,LAT1,LON0,LON1,NLAT,NLON",)),
])
def test_grid_is_checked_and_capped(tmp_path, grid, needles):
    tlog = tmp_path / "a.tlog"
    write_tlog(tlog, 2)
    refused(run_cli("field", tlog, "--grid", grid), "--grid", *needles)


def test_points_and_outputs_are_checked(tmp_path):
    tlog = tmp_path / "a.tlog"
    write_tlog(tlog, 2)
    pts = _file(tmp_path, "p.csv", "lat,lon\n-33.8,151.2\n-99,151.2\n")
    refused(run_cli("field", tlog, "--points", pts), "p.csv", "row 3", "lat -99")
    refused(run_cli("field", tlog, "--points", tmp_path / "none.csv"), "none.csv", "no such file")
    refused(run_cli("field", tlog, "--grid", "0,1,0,1,2,2", "--json", tmp_path / "no" / "o.json"),
            "--json", "does not exist")
    refused(run_cli("field", tlog, "--grid", "0,1,0,1,2,2", "--json", "-", "--csv", "-"), "stdout")


def test_plot_without_matplotlib_names_the_plot_extra(tmp_path):
    tlog = tmp_path / "a.tlog"
    write_tlog(tlog, 2)
    hide = ("import sys; sys.modules['matplotlib'] = None; from agent.__main__ import main; "
            "sys.argv[0] = 'agent'; raise SystemExit(main(sys.argv[1:]))")
    refused(run_cli("plot", tlog, "--png", tmp_path / "m.png", python_code=hide), "matplotlib", "plot")


def test_demo_numbers_are_checked():
    refused(run_cli("demo", "--cycles", "0"), "--cycles", "[1, 1000]")
    refused(run_cli("demo", "--speedup", "-5"), "--speedup")


def test_ctrl_c_during_replay_leaves_no_traceback(tmp_path):
    tlog = tmp_path / "long.tlog"
    write_tlog(tlog, 6000)                  # 180 000 packets: long enough to interrupt
    proc = start_cli("replay", tlog, "--progress", "--summary-json", tmp_path / "s.json")
    try:
        deadline = time.monotonic() + 60
        first = ""
        while not first and time.monotonic() < deadline:  # the progress line says it has started
            first = proc.stderr.read(1)
        assert first, "replay printed nothing"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert "interrupted" in err


def _read_until(stream, needle: str, timeout_s: float) -> str:
    """What `stream` printed up to the line holding `needle` ('' if it ended or time ran out)."""
    seen, deadline = "", time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            return ""
        seen += line
        if needle in line:
            return seen
    return ""


def _interrupt(proc, stream, needle: str, timeout_s: float = 120.0) -> str:
    """Ctrl-C once `needle` is printed; the rest of stderr, after checking exit 130, no traceback."""
    try:
        assert _read_until(stream, needle, timeout_s), f"never printed {needle!r}: {proc.stderr.read()[-2000:]}"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    return err


@pytest.mark.parametrize("command", [("plot", "--png", "map.png"), ("field", "--grid", "0,1,0,1,2,2")])
def test_ctrl_c_during_the_replay_of_field_and_plot_exits_130(tmp_path, command):
    """A partial estimate is no answer: Ctrl-C while `field` or `plot` replays a log ends them."""
    tlog = tmp_path / "long.tlog"
    write_tlog(tlog, 6000)
    name, *rest = command
    proc = start_cli(name, tlog, *[str(tmp_path / r) if r.endswith(".png") else r for r in rest],
                     "--config", _file(tmp_path, "a.toml", ""))
    err = _interrupt(proc, proc.stderr, "replaying it")
    assert "interrupted (Ctrl-C)" in err and not list(tmp_path.glob("*.png"))


def test_ctrl_c_stops_run_with_130(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = start_cli("run", "--connect", f"udpin:127.0.0.1:{port}", "--log-dir", tmp_path)
    err = _interrupt(proc, proc.stderr, "agent running on")
    assert "stopped by Ctrl-C" in err and "recording closed" in err


def test_ctrl_c_stops_demo_with_130_and_its_processes(tmp_path):
    proc = start_cli("demo", "--log-dir", tmp_path, "--cycles", "1")
    _interrupt(proc, proc.stdout, "time compression")
    mine = [d for d in Path("/proc").iterdir() if d.name.isdigit() and str(tmp_path).encode() in _cmdline(d)]
    assert not mine, [_cmdline(d) for d in mine]         # the simulator and the agent are gone too


def _cmdline(proc_dir) -> bytes:
    try:
        return (proc_dir / "cmdline").read_bytes()
    except OSError:
        return b""


# ----- "-" means stdout (needs a recording with cycles: the shared one)
def test_field_json_and_csv_to_stdout(sim_recording, tmp_path):
    mcap = sim_recording["mcap"]
    truth = sim_recording["truth_data"]["origin"]
    lat, lon = truth["lat_deg"], truth["lon_deg"]
    grid = f"{lat - 0.05},{lat + 0.05},{lon - 0.05},{lon + 0.05},3,4"
    j = run_cli("field", mcap, "--grid", grid, "--json", "-")
    assert j.returncode == 0, j.stderr[-2000:]
    points = json.loads(j.stdout)["points"]
    assert len(points) == 12 and not (tmp_path / "-").exists()
    c = run_cli("field", mcap, "--grid", grid, "--csv", "-")
    assert c.returncode == 0, c.stderr[-2000:]
    rows = c.stdout.strip().splitlines()
    assert rows[0].startswith("lat,lon,east_mps") and len(rows) == 13
    assert abs(float(rows[1].split(",")[2]) - points[0]["east_mps"]) < 1e-9
