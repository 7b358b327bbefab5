"""What the operator sees of a live run, from one shared run of the agent against the bundled
simulator: the status page in headless Chromium while it runs, after the simulator stopped and
after a restart that resumed the mission; the live Foxglove view's channels against the
recording's; and the ground station's view (a pymavlink listener on the simulator's second
link, where ArduPilot's router would put QGroundControl or MAVProxy): the STATUSTEXT headline
and NAMED_VALUE_FLOAT values of each surfacing, none with --quiet-gcs."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("aiohttp", reason="the status page needs the 'web' extra (aiohttp)")
pytestmark = pytest.mark.slow        # a real simulator, agent and browser

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.agentcore.gcs import NAME_CHARS, STATUSTEXT_CHARS  # noqa: E402
from agent.recording import channels  # noqa: E402
from agent.recording.reader import open_recording  # noqa: E402
from tests.support.browser import CHROMIUM, chromium, open_page, read_page, wait_updates  # noqa: E402
from tests.support.cli import cli_env  # noqa: E402
from tests.support.sockets import free_udp_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PHONE_WIDTH_PX = 390
MAX_CYCLES = 40              # the first simulator is stopped by the test long before (a bound on a stuck test)
SIM_RADIUS_M = 30.0           # the simulator's WPNAV_RADIUS; the agent's configured fallback is 100 m
QUIET_S = 4.0                 # the agent's link_quiet_s: "reconnecting" after this long without a packet
SIM_ARGS = ("--speedup", "1000", "--square-km", "2", "--surface-s", "300", "--autostart", "heartbeat",
            "--accept-radius-m", str(SIM_RADIUS_M))
COMPANION = (1, 191)
HEADLINE = re.compile(r"driftnav: current ([\d.]+) m/s to (\d{3}) \+-([\d.]+)")


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def wait_state(port: int, predicate, timeout_s: float, what: str) -> dict:
    """The first /api/state that satisfies `predicate`; on timeout the last one's link and cycles."""
    seen: list = [None]

    def ok():
        s = api_state(port)
        seen[0] = s if s is not None else seen[0]
        return s if s is not None and predicate(s) else None

    try:
        return wait_for(ok, timeout_s, what)
    except AssertionError as exc:
        last = seen[0] or {}
        raise AssertionError(f"{exc}; last state: link {last.get('link')}, {len(last.get('cycles') or [])} "
                             "cycles") from None


def api_state(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=5) as r:
            return json.loads(r.read())
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return None


class GroundStation:
    """A ground station on its own UDP port: sends a GCS HEARTBEAT each second (so the router
    learns it) and keeps what the companion computer (1/191) broadcasts."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="ardupilotmega")
        self.got: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        beat = 0.0
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == COMPANION and \
                    msg.get_type() in ("STATUSTEXT", "NAMED_VALUE_FLOAT"):
                self.got.append(msg)
            if time.monotonic() >= beat:
                beat = time.monotonic() + 1.0
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()


def _start(args, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=ROOT, env=cli_env(), stdout=open(out, "w"),
                            stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _foxglove_topics(port: int, want: set[str], wait_s: float = 30.0) -> set[str]:
    """The topics a Foxglove WebSocket client is offered (until all of `want` or `wait_s`)."""
    from websockets.sync.client import connect

    topics: set[str] = set()
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=30, max_size=None) as ws:
        deadline = time.monotonic() + wait_s
        while not want <= topics and time.monotonic() < deadline:
            try:
                msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                topics |= {c["topic"] for c in json.loads(msg)["channels"]}
    return topics


@pytest.fixture(scope="module")
def operator_run(tmp_path_factory) -> dict:
    """The shared run (see the module docstring); the page is read at phone width."""
    tmp = tmp_path_factory.mktemp("operator")
    port, gcs_port, http, fox = (free_udp_port() for _ in range(4))
    config = tmp / "agent.toml"
    config.write_text(f"link_quiet_s = {QUIET_S}\n")
    agent_args = ["-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}", "--log-dir", tmp,
                  "--http-port", http, "--config", config]
    sim_args = ["-m", "sim", "--connect", f"udpout:127.0.0.1:{port}", "--out", f"udpout:127.0.0.1:{gcs_port}",
                *SIM_ARGS]
    fox_args = ["--foxglove-port", fox] if _has("foxglove") and _has("websockets") else []
    browse = CHROMIUM is not None and _has("websockets")
    out: dict = {"pages": {}, "browse": browse, "live_view": bool(fox_args)}
    agent = sim = gcs = None
    tools_cm = chromium(tmp) if browse else None
    tools = tools_cm.__enter__() if tools_cm is not None else None
    try:
        agent = _start(agent_args + ["--summary-json", tmp / "s1.json"] + fox_args, tmp / "agent1.log")
        out["before"] = wait_state(http, lambda s: s["link"]["state"] != "unknown", 60, "the status page")
        if tools is not None:              # loaded before the simulator starts; each later read waits for redraws
            open_page(tools, f"http://127.0.0.1:{http}/", PHONE_WIDTH_PX, min_updates=1)
            out["pages"]["before"] = (read_page(tools), api_state(http))
        gcs = GroundStation(gcs_port)
        sim = _start(sim_args + ["--cycles", MAX_CYCLES], tmp / "sim1.log")
        # the first cycle; the simulator runs on until the page is read and the ground station heard it
        out["running"] = wait_state(http, lambda s: s["cycles"] and s["link"]["state"] == "up", 180,
                                    "the first cycle")
        if tools is not None:
            wait_updates(tools, 2)         # the second redraw asked for the state after the cycle
            out["pages"]["running"] = (read_page(tools), api_state(http))
            out["page_errors"] = tools.errors()
        wait_for(lambda: any(m.get_type() == "STATUSTEXT" for m in gcs.got), 120, "the ground station's headline")
        _stop(sim)
        out["stopped"] = wait_state(http, lambda s: s["link"]["state"] == "reconnecting", 60,
                                    "the link to say reconnecting")
        if tools is not None:
            wait_updates(tools, 2)
            out["pages"]["stopped"] = (read_page(tools), api_state(http))
        if fox_args:
            out["advertised"] = _foxglove_topics(fox, {"/log", "/mavlink/out"})
        _stop(agent)
        out["gcs_first"] = list(gcs.got)
        out["summary1"] = json.loads((tmp / "s1.json").read_text())
        out["mcap1"] = sorted(tmp.glob("driftnav-*.mcap"))
        # the restart: resumes the mission (same simulated vehicle), tells the ground station nothing
        agent = _start(agent_args + ["--summary-json", tmp / "s2.json", "--quiet-gcs"], tmp / "agent2.log")
        wait_state(http, lambda s: True, 60, "the restarted status page")
        sim = _start(sim_args + ["--cycles", 1], tmp / "sim2.log")
        n1 = len(out["summary1"]["cycles"])
        out["resumed"] = wait_state(http, lambda s: len(s["cycles"]) > n1, 180,
                                  "the resumed mission and a new cycle")
        if tools is not None:
            wait_updates(tools, 2)
            out["pages"]["resumed"] = (read_page(tools), api_state(http))
        sim.wait(120)
        _stop(agent)
        out["gcs_all"] = list(gcs.got)
        out["log1"], out["log2"] = (tmp / "agent1.log").read_text(), (tmp / "agent2.log").read_text()
    finally:
        for p in (sim, agent):
            _stop(p)
        if gcs is not None:
            gcs.close()
        if tools_cm is not None:
            tools_cm.__exit__(None, None, None)
    return out


def _has(module: str) -> bool:
    try:
        __import__(module)
        return True
    except ImportError:
        return False


def _array_length(cls, field: str) -> int:
    """A MAVLink field's array length as pymavlink generated it from the message definitions."""
    return dict(zip(cls.ordered_fieldnames, cls.array_lengths))[field]


def _estimates(mcaps) -> list[dict]:
    return open_recording(list(mcaps)).records(channels.TOPIC_ESTIMATE)


# ------------------------------------------------------------------------------ the page
@pytest.fixture
def pages(operator_run) -> dict:
    """The pages the shared run read in the browser, by phase; skips where there is no browser."""
    if CHROMIUM is None:
        pytest.skip("no chromium on this machine (.ci/run installs Debian's)")
    if not operator_run["browse"]:
        pytest.skip("the DevTools client needs the websockets package")
    return operator_run["pages"]


def test_state_follows_the_link(operator_run):
    """Before any packet: waiting, no target; while the simulator runs: up, the latched system,
    packets both ways, fresh ages in host seconds; after it stopped: reconnecting, ages growing."""
    r = operator_run
    before, running, stopped = r["before"]["link"], r["running"]["link"], r["stopped"]["link"]
    assert before["state"] == "waiting" and before["target_system"] is None and before["packets_in"] == 0
    assert running["state"] == "up" and running["target_system"] == 1
    assert running["packets_in"] > 100 and running["packets_out"] > 10
    # ages in host seconds: since the link heard the packet, not the vehicle's clock against the host's;
    # what was newest when the simulator ran arrived no later than what is newest after it stopped
    between_s = (r["stopped"]["now_ns"] - r["running"]["now_ns"]) / 1e9
    for age in ("last_packet_age_s", "heartbeat_age_s"):
        assert 0 <= running[age] < 60, running
        assert QUIET_S <= stopped[age] <= running[age] + between_s + 0.2, (age, running, stopped, between_s)
    assert stopped["packets_out"] > running["packets_out"] and stopped["reconnects"] >= 1
    assert r["running"]["autopilot"]["heartbeat_age_s"] == running["heartbeat_age_s"]   # one owner: the link
    vehicle = r["running"]["vehicle"]
    assert vehicle["accept_radius_m"] == pytest.approx(SIM_RADIUS_M)
    assert vehicle["accept_radius_source"] == "WPNAV_RADIUS"
    assert vehicle["phase"] in ("diving", "surface", "confirming") and vehicle["position"]["lat"] is not None


def test_warnings_reach_the_state(operator_run):
    """The simulator's end is a warning ("link quiet ... reconnecting") in /api/state's log."""
    log = operator_run["stopped"]["log"]
    assert any(x["level"] == "WARNING" and "link quiet" in x["message"] for x in log), log


def test_the_acceptance_radius_is_the_autopilots_and_the_log_says_so(operator_run):
    assert f"acceptance radius {SIM_RADIUS_M:g} m from the autopilot's WPNAV_RADIUS" in operator_run["log1"]


def test_the_page_says_waiting_before_any_packet(operator_run, pages):
    page, _ = pages["before"]
    assert page["link"]["state"] == "waiting" and page["link_class"] == "waiting"
    assert page["link"]["target system"] == "not latched" and page["link"]["last packet"] == "–"
    assert page["link"]["packets in / out"].startswith("0 / ") and page["rows"] == []


def test_the_page_shows_the_running_vehicle(operator_run, pages):
    page, state = pages["running"]
    assert page["link"]["state"] == "up" and page["link_class"] == "up"
    assert page["link"]["target system"] == "1"
    n_in, n_out = (int(x) for x in page["link"]["packets in / out"].split(" / "))
    assert n_in > 100 and n_out > 10
    for card in ("link", "autopilot"):         # host seconds since it arrived (test_state_follows_the_link)
        assert re.fullmatch(r"\d+ s ago", page[card]["heartbeat"]) and int(page[card]["heartbeat"].split()[0]) < 60
    assert page["vehicle"]["acceptance radius"] == f"{SIM_RADIUS_M:.0f} m (from the autopilot's WPNAV_RADIUS)"
    assert page["vehicle"]["state"] in ("diving", "at the surface", "surfacing (confirming the fix)")
    assert page["vehicle_marker"] == 1 and re.search(r"last fix \d+ s ago", page["map_caption"])
    assert page["estimate"]["current"].endswith("°") and "cm/s" in page["estimate"]["± (1σ)"]
    w = page["widths"]
    assert w["page"] == w["window"] == PHONE_WIDTH_PX and w["table"] <= w["table_box"], w
    assert operator_run["page_errors"] == [], operator_run["page_errors"]


def test_the_page_says_the_link_went_quiet(operator_run, pages):
    page, _ = pages["stopped"]
    assert page["link"]["state"] == "reconnecting" and page["link_class"] == "reconnecting"
    assert int(page["link"]["last packet"].split()[0]) >= QUIET_S
    assert any("WARNING: link quiet" in e for e in page["events"]), page["events"]


def test_the_page_shows_the_whole_resumed_mission(operator_run, pages):
    r = operator_run
    page, state = pages["resumed"]
    first = [c["index"] for c in r["summary1"]["cycles"]]
    shown = sorted(int(row[0]) for row in page["rows"])
    assert shown[:len(first)] == first and len(shown) > len(first), (shown, first)
    assert shown == sorted(c["index"] for c in state["cycles"])


# ------------------------------------------------------------------------------ the live view
def test_the_live_view_carries_the_recordings_channels(operator_run):
    r = operator_run
    if not r["live_view"]:
        pytest.skip("the live view needs the 'live' extra and the test client the websockets package")
    from mcap.reader import make_reader

    recorded = set()
    for path in r["mcap1"]:
        with open(path, "rb") as f:
            recorded |= {c.topic for c in make_reader(f).get_summary().channels.values()}
    recorded.discard("/mavlink/in/shed")          # what the agent skipped goes to the recording alone
    assert {"/log", "/mavlink/out"} <= r["advertised"]
    assert recorded <= r["advertised"], recorded - r["advertised"]


# ------------------------------------------------------------------------------ the ground station
def test_the_ground_station_hears_each_surfacings_estimate(operator_run):
    """STATUSTEXT headlines and NAMED_VALUE_FLOAT values reach a ground station on the simulator's
    other link; their numbers are the recorded estimates' (matched by the surfacing's boot time)."""
    r = operator_run
    got = r["gcs_first"]
    texts = [m.text for m in got if m.get_type() == "STATUSTEXT"]
    assert texts and all(m.severity == mavlink.MAV_SEVERITY_INFO for m in got if m.get_type() == "STATUSTEXT")
    assert all(len(t.encode()) <= STATUSTEXT_CHARS for t in texts)
    assert STATUSTEXT_CHARS == _array_length(mavlink.MAVLink_statustext_message, "text")          # common.xml char[50]
    assert NAME_CHARS == _array_length(mavlink.MAVLink_named_value_float_message, "name")         # common.xml char[10]
    estimates = {round(e["time_s"] * 1000) & 0xFFFFFFFF: e for e in _estimates(r["mcap1"])}
    values: dict[int, dict] = {}
    for m in got:
        if m.get_type() == "NAMED_VALUE_FLOAT":
            assert len(m.name.encode()) <= NAME_CHARS
            values.setdefault(m.time_boot_ms, {})[m.name] = m.value
    assert values and len(values) <= len(r["summary1"]["cycles"])     # at most one report per surfacing
    for ms, named in values.items():
        e = estimates[ms]
        assert named["DN_CUR_E"] == pytest.approx(e["east_mps"], abs=1e-6)
        assert named["DN_CUR_N"] == pytest.approx(e["north_mps"], abs=1e-6)
        sd = math.sqrt((e["std_east_mps"] ** 2 + e["std_north_mps"] ** 2) / 2)
        assert named["DN_CUR_SD"] == pytest.approx(sd, abs=1e-6)
    heads = [HEADLINE.match(t) for t in texts if t.startswith("driftnav: current")]
    assert heads and all(heads), texts
    speeds = sorted(round(e["speed_mps"], 2) for e in estimates.values())
    assert all(float(h.group(1)) in speeds for h in heads), (texts, speeds)


def test_quiet_gcs_tells_the_ground_station_nothing(operator_run):
    r = operator_run
    assert r["gcs_all"] == r["gcs_first"], [m.to_dict() for m in r["gcs_all"][len(r["gcs_first"]):]]
    assert "resumed" in r["log2"]
