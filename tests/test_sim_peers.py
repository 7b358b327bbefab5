"""The simulator against peers we did not write: MAVSDK (a ground station) and MAVProxy (a router).

Each is skipped, with the reason, only where its package cannot be installed:
`pip install mavsdk` (v4: a ctypes binding that ships the MAVSDK C++ library) and
`pip install pyserial` + `pip install --no-deps mavproxy` (enough for routing).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import importlib.util
import math
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from sim.autopilot import DEFAULT_ORIGIN

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sim(port: int, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                             "--speedup", "1000", "--duration-s", "1e6", *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def _mavsdk():
    try:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    except Exception as exc:  # not installed, or its bundled C++ library does not load here
        pytest.skip(f"MAVSDK unavailable (pip install mavsdk failed or cannot load: {exc})")
    return Mavsdk, Configuration, ComponentType, TelemetryAsync, MissionRawAsync, MissionItem


def test_mavsdk_reads_position_and_round_trips_a_mission():
    Mavsdk, Configuration, ComponentType, TelemetryAsync, MissionRawAsync, MissionItem = _mavsdk()
    port = free_udp_port()
    lat0, lon0 = DEFAULT_ORIGIN
    wps = [(lat0 - 0.01, lon0 - 0.01), (lat0 - 0.01, lon0 + 0.01), (lat0 + 0.01, lon0 + 0.01),
           (lat0 + 0.01, lon0 - 0.01)]

    async def session():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await m.first_autopilot(timeout_s=15.0)
            assert system is not None, "MAVSDK saw no autopilot"
            telemetry = TelemetryAsync(system)
            position = None
            async for pos in telemetry.subscribe_position():   # from GLOBAL_POSITION_INT
                if pos.latitude_deg != 0.0:
                    position = pos
                    break
            items = [MissionItem(0, 0, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, round(lat0 * 1e7),
                                 round(lon0 * 1e7), 0.0, 0)]
            for k, (la, lo) in enumerate(wps, 1):
                items.append(MissionItem(k, 3, 16, int(k == 1), 1, 0.0, 0.0, 0.0, math.nan,
                                         round(la * 1e7), round(lo * 1e7), -20.0 - k, 0))
            mission = MissionRawAsync(system)
            await mission.upload_mission(items)
            return position, await mission.download_mission()

    proc = start_sim(port)
    try:
        position, got = asyncio.run(asyncio.wait_for(session(), 45))
    finally:
        stop(proc)
    # the vehicle starts at the origin; by the time MAVSDK has it, it may have moved a little
    assert abs(position.latitude_deg - lat0) < 0.1 and abs(position.longitude_deg - lon0) < 0.1
    assert len(got) == 5
    assert (got[0].x, got[0].y) == (round(lat0 * 1e7), round(lon0 * 1e7))   # home at item 0
    for it, (k, (la, lo)) in zip(got[1:], enumerate(wps, 1)):
        assert (it.seq, it.command, it.frame) == (k, 16, 3)
        assert (it.x, it.y, it.z) == (round(la * 1e7), round(lo * 1e7), -20.0 - k)


def _mavproxy() -> list[str]:
    if importlib.util.find_spec("MAVProxy") is None or importlib.util.find_spec("serial") is None:
        pytest.skip("MAVProxy unavailable (pip install pyserial && pip install --no-deps mavproxy)")
    exe = Path(sys.executable).with_name("mavproxy.py")
    if exe.exists():
        return [sys.executable, str(exe)]
    found = shutil.which("mavproxy.py")
    if found is None:
        pytest.skip("MAVProxy installed but its mavproxy.py script is not on PATH")
    return [sys.executable, found]


def test_mavproxy_routes_simulator_telemetry_to_a_second_endpoint(tmp_path):
    cmd = _mavproxy()
    sim_port, out_port = free_udp_port(), free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{out_port}", source_system=255,
                                          source_component=191, dialect="ardupilotmega")
    sim = start_sim(sim_port)
    router = subprocess.Popen(cmd + [f"--master=udpin:127.0.0.1:{sim_port}",
                                     f"--out=udpout:127.0.0.1:{out_port}", "--non-interactive",
                                     f"--state-basedir={tmp_path}", "--streamrate=-1"],
                              cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    seen: dict[str, int] = {}
    heartbeat = position = None
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end and not (heartbeat and position and seen.get("GPS_RAW_INT", 0) > 20):
            m = listener.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != 1:
                continue
            seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
            if m.get_type() == "HEARTBEAT":
                heartbeat = m
            elif m.get_type() == "GLOBAL_POSITION_INT" and m.lat != 0:
                position = m
    finally:
        stop(router)
        stop(sim)
        listener.close()
    assert heartbeat is not None, "MAVProxy routed no HEARTBEAT from the simulator"
    assert (heartbeat.type, heartbeat.autopilot) == (12, 3)
    assert position is not None and abs(position.lat * 1e-7 - DEFAULT_ORIGIN[0]) < 0.2
    assert seen.get("GPS_RAW_INT", 0) > 20 and seen.get("LOCAL_POSITION_NED", 0) > 0
