"""Status page: the sink's state against the agent's own summary of a simulated run, the
HTTP API, and the page itself loaded in headless Chromium (Chrome DevTools protocol)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import threading
import urllib.error
import urllib.request

import pytest

pytest.importorskip("aiohttp", reason="the status page needs the 'web' extra (aiohttp)")

from agent.core.mavlink import mavlink  # noqa: E402
from agent.recording import channels, foxglove  # noqa: E402
from agent.shell import web  # noqa: E402
from agent.shell.sinks import Fanout, feed_recording, one_sink  # noqa: E402
from agent.shell.web import StatusServer, StatusSink, parse_heartbeat  # noqa: E402
from tests.support.browser import CHROMIUM, chromium, open_page, read_page  # noqa: E402

PHONE_WIDTH_PX = 390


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

@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (.ci/run installs Debian's)")
def test_page_renders_the_run_in_a_real_browser(fed, tmp_path):
    """A recorded run on a phone-wide page: every cycle, the map's layers, the estimate in a
    person's units (against the state's own numbers), internals folded away, nothing cut off."""
    pytest.importorskip("websockets", reason="the DevTools client needs the websockets package")
    status, run = fed
    status.set_link({"state": "up", "connect": "udpin:0.0.0.0:14550"})
    summary = run["summary_data"]["cycles"]
    state = status.state()
    with serving(status) as base, chromium(tmp_path) as tools:
        open_page(tools, base + "/", PHONE_WIDTH_PX)
        page = read_page(tools)
        view = page["view"]
        assert view["lastError"] is None and view["cycles"] == len(summary) and view["drawn"] > 0, view
        assert len(page["rows"]) == len(summary)
        assert [int(r[0]) for r in page["rows"]] == [c["index"] for c in reversed(summary)]
        assert sorted(map(int, page["cycle_labels"])) == [c["index"] for c in summary]
        n_arrows = sum(f["properties"]["kind"] == "current" for f in state["map"]["field"])
        assert tools.evaluate("document.querySelectorAll('#layer-current path').length") == n_arrows
        assert tools.evaluate("document.querySelectorAll('#layer-uncertainty path').length") == n_arrows
        assert tools.evaluate("document.querySelectorAll('#layer-waypoints > *').length") > 0
        assert page["link"]["state"] == "up" and page["link_class"] == "up"
        assert page["autopilot"]["type"] == "MAV_TYPE_SUBMARINE"
        check_estimate_panel(page, state)
        peak_cms = 100 * max(f["properties"]["speed_mps"] for f in state["map"]["field"]
                             if f["properties"]["kind"] == "current")
        assert page["speed_scale"] == f"0{peak_cms:.1f} cm/s", page["speed_scale"]
        assert page["vehicle_marker"] == 1 and "last fix" in page["map_caption"]
        # readable on a phone: a mobile browser widens the layout to fit content; it must not need
        # to, and the cycles table fits its card without scrolling
        w = page["widths"]
        assert w["page"] == w["window"] == PHONE_WIDTH_PX and w["table"] <= w["table_box"], w
        assert all(len(r) == 5 for r in page["rows"]), page["rows"][:2]   # the narrow layout's columns
        tools.evaluate("1")   # flush events that arrived meanwhile
        assert tools.errors() == [], tools.errors()


def check_estimate_panel(page: dict, state: dict) -> None:
    """The estimate card in a person's units, against the numbers of `state` (api/state)."""
    e, hp, weights = state["estimate"], state["hyperparameters"], state["weights"]
    shown = page["estimate"]
    speed = math.hypot(e["east_mps"], e["north_mps"])
    toward = math.degrees(math.atan2(e["east_mps"], e["north_mps"])) % 360
    m = re.fullmatch(r"([\d.]+) cm/s toward (\d{3})°", shown["current"])
    assert m, shown
    assert float(m.group(1)) == pytest.approx(100 * speed, abs=0.051)
    assert min(abs(int(m.group(2)) - toward), 360 - abs(int(m.group(2)) - toward)) <= 0.51
    sd = math.sqrt((e["std_east_mps"] ** 2 + e["std_north_mps"] ** 2) / 2)
    assert shown["± (1σ)"] == f"{100 * sd:.1f} cm/s"
    assert shown["length scale"] == f"{hp['length_m'] / 1000:.1f} km"
    assert weights and set(weights) == {k[len("weight_"):] for k in hp if k.startswith("weight_")}
    for member, w in weights.items():
        assert f"{member} {100 * w:.0f} %" in shown["models"], (member, shown["models"])
    assert not any(k in shown for k in hp), shown                     # no raw internals on the card
    assert set(page["internals"]) == set(hp) and not page["internals_open"] and not page["internals_shown"]
