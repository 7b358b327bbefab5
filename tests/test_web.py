"""Status page: the sink's state against the agent's own summary of a simulated run, the
HTTP API, and the page itself loaded in headless Chromium (Chrome DevTools protocol)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest

pytest.importorskip("aiohttp", reason="the status page needs the 'web' extra (aiohttp)")

from agent.core.mavlink import mavlink  # noqa: E402
from agent.recording import channels, foxglove  # noqa: E402
from agent.shell import web  # noqa: E402
from agent.shell.sinks import Fanout, feed_recording, one_sink  # noqa: E402
from agent.shell.web import StatusServer, StatusSink, parse_heartbeat  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PHONE_WIDTH_PX = 390
PAGE_WAIT_S = 120.0   # how long the browser may take on a busy machine before the test gives up


@contextlib.contextmanager
def serving(status: StatusSink):
    """The status server on a free loopback port, in a thread with its own event loop."""
    loop = asyncio.new_event_loop()
    server = StatusServer(status, "127.0.0.1", 0)
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    asyncio.run_coroutine_threadsafe(server.start(), loop).result(30)
    try:
        yield f"http://127.0.0.1:{server.port}"
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(30)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


def get_json(url: str):
    with urllib.request.urlopen(url, timeout=30) as r:
        assert r.headers["Content-Type"].startswith("application/json")
        return json.loads(r.read())


@pytest.fixture(scope="module")
def fed(sim_recording):
    status = StatusSink()
    assert feed_recording(sim_recording["mcap"], status) > 0
    return status, sim_recording


def test_state_matches_the_agents_summary(fed):
    status, run = fed
    state = status.state()
    summary = run["summary_data"]["cycles"]
    assert [c["index"] for c in state["cycles"]] == [c["index"] for c in summary]
    for row, ref in zip(state["cycles"], summary):
        for key in channels.SUMMARY_CYCLE_KEYS:
            got, want = row[key], ref[key]
            if isinstance(want, list):      # the forecast's 2 x 2 covariance, row by row
                got, want = [x for r in got for x in r], [x for r in want for x in r]
            assert got == pytest.approx(want), key
        err = ((ref["drift_east_m"] - ref["predicted_drift_east_m"]) ** 2
               + (ref["drift_north_m"] - ref["predicted_drift_north_m"]) ** 2) ** 0.5
        assert row["forecast_error_m"] == pytest.approx(err)
    ap = state["autopilot"]
    assert ap["type"] == "MAV_TYPE_SUBMARINE" and ap["autopilot"] == "MAV_AUTOPILOT_ARDUPILOTMEGA"
    assert state["link"]["packets_in"] > 1000
    layers = state["map"]
    assert {f["properties"]["kind"] for f in layers["field"]} == {"current", "uncertainty"}
    assert {f["properties"]["cycle"] for f in layers["tracks"]} == {c["index"] for c in summary}
    assert layers["intended"] and layers["compensated"] and layers["fixes"]


def test_state_stays_bounded():
    status = StatusSink()
    row = {k: 1.0 for k in channels.SUMMARY_CYCLE_KEYS} | {"index": 0, "em_iterations": 1}
    for i in range(3 * web.MAX_CYCLES):
        status.record(channels.TOPIC_CYCLE, "driftnav.Cycle", row | {"index": i}, i * 10**9)
        status.record(channels.TOPIC_GPS, foxglove.LOCATION_FIX,
                      foxglove.location_fix(i * 10**10, -33.8, 151.2, 0.0, "gps", 1.0, 1.0), i * 10**10)
        status.record(channels.TOPIC_FIELD, foxglove.GEOJSON,
                      foxglove.geojson({"type": "FeatureCollection", "features": [], "i": i}), i * 10**9)
    state = status.state()
    assert len(state["cycles"]) == web.MAX_CYCLES
    assert state["cycles"][-1]["index"] == 3 * web.MAX_CYCLES - 1
    assert len(state["map"]["fixes"]) == web.MAX_FIXES
    oldest_kept = 3 * web.MAX_CYCLES - web.MAX_FIELDS
    assert status.field(oldest_kept * 10**9)["i"] == oldest_kept
    assert status.field((oldest_kept - 1) * 10**9)["i"] == 3 * web.MAX_CYCLES - 1   # gone: the last instead


@pytest.mark.parametrize("version", [1, 2])
def test_heartbeat_parsed_like_pymavlink_encodes_it(version):
    if version == 1:
        from pymavlink.dialects.v10 import ardupilotmega as dialect
    else:
        dialect = mavlink
    mav = dialect.MAVLink(None, srcSystem=7, srcComponent=1)
    msg = dialect.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 19, mavlink.MAV_STATE_ACTIVE, 3)
    packet = msg.pack(mav)
    assert packet[0] == (0xFE if version == 1 else 0xFD)
    hb = parse_heartbeat(packet)
    assert hb == {"system": 7, "component": 1, "custom_mode": 19, "type": mavlink.MAV_TYPE_SUBMARINE,
                  "autopilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, "base_mode": mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                  "system_status": mavlink.MAV_STATE_ACTIVE}
    other = dialect.MAVLink_system_time_message(1, 2).pack(mav)
    assert parse_heartbeat(other) is None


def test_a_failing_sink_does_not_stop_the_others():
    class Broken:
        def record(self, *a):
            raise RuntimeError("disk on fire")

        register_schema = raw = close = record

    good = StatusSink()
    fan = Fanout(Broken(), None, good)
    for i in range(3):
        fan.record(channels.TOPIC_ESTIMATE, "driftnav.Estimate", {"cycles": i}, None)
    fan.close()
    assert good.state()["estimate"] == {"cycles": 2} and good.closed
    lead = StatusSink(name="lead")
    assert Fanout(lead, good).name == "lead"          # the rest is the first sink's
    with pytest.raises(ValueError):
        Fanout(None)


def test_the_status_page_is_fed_without_a_recording():
    """No recording (log_dir=None) but a status page: the views get every cycle, and the
    recording's own calls (metadata, rotation) are skipped rather than failing."""
    from agent.core.config import AgentConfig
    from tests.support.harness import THINNED, Harness, sim_config

    status = StatusSink()
    assert one_sink(None, status, None) is status and one_sink(None, None) is None
    cfg = AgentConfig(log_dir=None, learn_every=0, detector=THINNED)
    sink = one_sink(None, status, StatusSink(name="second view"))
    h = Harness(sim_config(cycles=2), cfg, recorder=sink)
    h.run()
    assert len(h.agent.cycles) >= 1, h.agent.dropped
    sink.add_metadata("driftnav.origin", {"lat": "1"})     # views have no metadata: skipped
    sink.rotate("test")
    state = status.state()
    assert [c["index"] for c in state["cycles"]] == [c["index"] for c in h.agent.cycles]


def test_http_api():
    status = StatusSink()
    status.set_link({"state": "up", "connect": "tcp:127.0.0.1:5777"})
    with serving(status) as base:
        state = get_json(base + "/api/state")
        assert state["link"]["state"] == "up" and state["cycles"] == []
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/api/field", timeout=30)
        assert e.value.code == 404
        for t_s, name in ((100, "early"), (200, "late")):
            status.record(channels.TOPIC_FIELD, foxglove.GEOJSON, foxglove.geojson(
                {"type": "FeatureCollection", "features": [], "name": name}), t_s * 10**9)
        assert get_json(base + "/api/field")["name"] == "late"
        assert get_json(base + "/api/field?time_s=150")["name"] == "early"
        assert get_json(base + f"/api/field?time_ns={200 * 10**9}")["name"] == "late"
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/api/field?time_s=soon", timeout=30)
        assert e.value.code == 400
        service = get_json(base + "/register_service")
        assert {"name", "description", "icon", "company", "version", "webpage", "api"} <= set(service)
        assert re.fullmatch(r"\d+\.\d+\.\d+", service["version"])
        with urllib.request.urlopen(base + "/", timeout=30) as r:
            html = r.read().decode()
        assert not re.search(r"""(src|href)=["']?(https?:)?//""", html), "the page must not load from the internet"


# ----------------------------------------------------------------------------- the browser

class DevTools:
    """A minimal Chrome DevTools protocol client over the `websockets` package (sync API)."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, **params):
        self.next_id += 1
        my_id = self.next_id
        self.ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r["result"].get("value")

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"])[:300])
            elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(json.dumps(p.get("args"))[:300])
            elif e.get("method") == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
        return out


@contextlib.contextmanager
def chromium(tmp_path):
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions",
            f"--user-data-dir={tmp_path / 'profile'}", "--remote-debugging-port=0",
            "about:blank"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + PAGE_WAIT_S
        port = None
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            port = int(m.group(1)) if m else None
        assert port is not None, f"chromium did not start its DevTools server (exit {proc.poll()})"
        threading.Thread(target=proc.stderr.read, daemon=True).start()   # keep its pipe drained
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30).read())
        page = next(p for p in pages if p["type"] == "page")
        from websockets.sync.client import connect

        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            yield DevTools(ws)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (.ci/run installs Debian's)")
def test_page_renders_the_run_in_a_real_browser(fed, tmp_path):
    pytest.importorskip("websockets", reason="the DevTools client needs the websockets package")
    status, run = fed
    status.set_link({"state": "up", "connect": "udpin:0.0.0.0:14550"})
    n_cycles = len(run["summary_data"]["cycles"])
    with serving(status) as base, chromium(tmp_path) as tools:
        for domain in ("Runtime", "Log", "Page"):
            tools.call(f"{domain}.enable")
        tools.call("Emulation.setDeviceMetricsOverride", width=PHONE_WIDTH_PX, height=844,
                   deviceScaleFactor=1, mobile=True)
        tools.call("Page.navigate", url=base + "/")
        deadline = time.monotonic() + PAGE_WAIT_S
        view = None
        while time.monotonic() < deadline:
            view = tools.evaluate("window.driftnavView && JSON.stringify(window.driftnavView)")
            if view and json.loads(view)["updates"] >= 2:
                break
            time.sleep(0.25)
        assert view, "the page never ran its script"
        view = json.loads(view)
        assert view["updates"] >= 2, f"the page did not refresh itself: {view}"   # it polls api/state
        assert view["lastError"] is None and view["cycles"] == n_cycles and view["drawn"] > 0, view
        rows = tools.evaluate("document.querySelectorAll('#cycles tbody tr').length")
        assert rows == n_cycles, (rows, view)
        labels = tools.evaluate("[...document.querySelectorAll('#map .cycle-label')].map(e => e.textContent)")
        assert sorted(map(int, labels)) == [c["index"] for c in run["summary_data"]["cycles"]], labels
        n_arrows = sum(f["properties"]["kind"] == "current" for f in status.state()["map"]["field"])
        assert tools.evaluate("document.querySelectorAll('#layer-current path').length") == n_arrows
        assert tools.evaluate("document.querySelectorAll('#layer-uncertainty path').length") == n_arrows
        assert tools.evaluate("document.querySelectorAll('#layer-waypoints > *').length") > 0
        link = tools.evaluate("document.getElementById('link').textContent")
        assert link.startswith("stateup"), link
        assert "SUBMARINE" in tools.evaluate("document.getElementById('autopilot').textContent")
        # readable on a phone: a mobile browser widens the layout to fit content; it must not need to
        assert tools.evaluate("[document.documentElement.scrollWidth, window.innerWidth]") == [PHONE_WIDTH_PX] * 2
        tools.evaluate("1")   # flush events that arrived meanwhile
        assert tools.errors() == [], tools.errors()


def test_the_agent_serves_its_status_page_while_it_runs(tmp_path):
    """`run --http-port`: the live agent, fed by a real simulator, answers /api/state with its
    link and, after the first surfacing, the cycle it measured."""
    from agent.tools.demo import free_udp_port

    port, http = free_udp_port(), free_udp_port()
    agent = subprocess.Popen([sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}",
                              "--log-dir", str(tmp_path), "--http-port", str(http), "--no-resume"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sim = None
    try:
        deadline = time.monotonic() + 60
        state = None
        while time.monotonic() < deadline and state is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/state", timeout=2) as r:
                    state = json.loads(r.read())
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.3)
        assert state is not None, "the status page never answered"
        assert state["link"]["connect"] == f"udpin:127.0.0.1:{port}" and state["cycles"] == []
        sim = subprocess.Popen([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}", "--speedup",
                                "1000", "--cycles", "2", "--square-km", "2", "--surface-s", "300", "--autostart",
                                "heartbeat"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not state["cycles"]:
            time.sleep(1.0)
            with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/state", timeout=5) as r:
                state = json.loads(r.read())
        assert state["cycles"], "no cycle reached the status page"
        c = state["cycles"][0]
        assert c["index"] == 0 and math.isfinite(c["drift_east_m"]) and math.isfinite(c["forecast_error_m"])
    finally:
        for p in (sim, agent):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
