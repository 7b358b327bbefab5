"""One live session against a real ArduSub SITL: still-water speed calibration, a current, the
agent started as an operator starts it, four dives heading N, W, E, S (tests.support.ardusub_sitl
has the SITL process and the pilot)."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from pymavlink import mavutil

from tests.support.ardusub_sitl import (ALT_HOLD, HOME_LAT_DEG, HOME_LON_DEG, STICK_MAX, Pilot, SitlError, Truth,
                                        free_udp_port, start_sitl, stop_process)

CURRENT_EN_MPS = (-0.30, 0.0)        # the water current: toward west
CURRENT_FROM_DEG = 90.0              # SIM_WIND_DIR: where it comes from (east)
TARGET_SPEED_MPS = 0.5               # through the water, for the pilot's forward stick
DIVE_DEPTH_M = 3.0
GPS_OFF_DEPTH_M = 1.0                # the antenna is under water below this
GPS_ON_DEPTH_M = 0.3                 # ... and out of it above this
LEG_S = 180.0                        # simulated seconds from leaving the surface to starting the ascent
SURFACE_S = 60.0                     # at the surface between dives: fixes, the agent's upload
CALIBRATION_X = 400                  # a first forward stick to measure the speed it gives
CALIBRATION_S = 40.0                 # per calibration leg; the speed is the mean of its second half
HEADINGS_DEG = (0.0, 270.0, 90.0, 180.0)     # N, W, E, S
PLAN_LEG_M = 150.0


@dataclass
class Dive:
    heading_deg: float
    start_s: float                   # the forward stick went on at the surface
    gps_off_s: float = math.nan
    ascent_s: float = math.nan
    surfaced_s: float = math.nan     # back above GPS_ON_DEPTH_M: stick off, GPS on


def mean_speed_mps(samples: list[Truth]) -> float:
    """Mean horizontal speed through still water (SIM_STATE ground velocity, no current)."""
    if not samples:
        raise SitlError("no SIM_STATE samples to measure a speed from")
    return sum(math.hypot(s.north_mps, s.east_mps) for s in samples) / len(samples)


def calibrate_speed(pilot: Pilot) -> tuple[int, float]:
    """(forward stick, through-water speed m/s) in still water at depth, as an operator measures
    it: one leg at CALIBRATION_X, then the stick scaled toward TARGET_SPEED_MPS (thrust and drag
    are both quadratic in the model, so speed is about linear in the stick), measured again."""
    pilot.turn_to(0.0)
    pilot.depth_target_m = DIVE_DEPTH_M
    pilot.wait(lambda: pilot.depth_m > DIVE_DEPTH_M - 0.5, 120.0, f"no dive to {DIVE_DEPTH_M:g} m in ALT_HOLD")
    x = CALIBRATION_X
    for _ in range(2):
        pilot.x = x
        t0 = pilot.now_s
        pilot.hold(CALIBRATION_S, "calibration leg")
        speed = mean_speed_mps(pilot.truth_between(t0 + CALIBRATION_S / 2, pilot.now_s))
        if speed < 0.05:
            raise SitlError(f"forward stick {x} gave {speed:.3f} m/s: the vehicle does not move")
        last_x, x = x, int(max(50, min(STICK_MAX, round(x * TARGET_SPEED_MPS / speed))))
    pilot.x = 0
    pilot.depth_target_m = 0.0
    pilot.wait(lambda: pilot.depth_m < GPS_ON_DEPTH_M, 120.0, "no ascent to the surface")
    return last_x, speed


def fly_dive(pilot: Pilot, heading_deg: float, x: int) -> Dive:
    """Turn at the surface, then forward at `x` for the whole dive: down to DIVE_DEPTH_M, GPS off
    below GPS_OFF_DEPTH_M, up after LEG_S, GPS on and stick off above GPS_ON_DEPTH_M."""
    pilot.x, pilot.depth_target_m = 0, 0.0
    pilot.turn_to(heading_deg)
    dive = Dive(heading_deg, pilot.now_s)
    pilot.x, pilot.depth_target_m = x, DIVE_DEPTH_M
    pilot.wait(lambda: pilot.depth_m > GPS_OFF_DEPTH_M, 60.0, f"no dive below {GPS_OFF_DEPTH_M:g} m")
    pilot.set_param("SIM_GPS1_ENABLE", 0)
    dive.gps_off_s = pilot.now_s
    pilot.wait(lambda: pilot.now_s - dive.start_s >= LEG_S, LEG_S + 10.0, "leg")
    dive.ascent_s = pilot.now_s
    pilot.depth_target_m = 0.0
    pilot.wait(lambda: pilot.depth_m < GPS_ON_DEPTH_M, 120.0, "no ascent to the surface")
    pilot.x = 0
    dive.surfaced_s = pilot.now_s
    pilot.set_param("SIM_GPS1_ENABLE", 1)
    return dive


def plan_items() -> list[tuple[float, float, float]]:
    """A square of PLAN_LEG_M legs from home, flown N, W, E(back), S: the operator's intent."""
    dlat = PLAN_LEG_M / 111_320.0
    dlon = PLAN_LEG_M / (111_320.0 * math.cos(math.radians(HOME_LAT_DEG)))
    la, lo = HOME_LAT_DEG, HOME_LON_DEG
    return [(la + dlat, lo, -DIVE_DEPTH_M), (la + dlat, lo - dlon, -DIVE_DEPTH_M),
            (la + dlat, lo, -DIVE_DEPTH_M), (la, lo, -DIVE_DEPTH_M)]


def start_agent(run_dir: Path, port: int, speed_mps: float | None, env: dict) -> subprocess.Popen:
    """`python -m agent run` as an operator starts it: a link, a log directory, a summary, and
    nothing else but the vehicle's speed when it is known."""
    cmd = [sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}",
           "--log-dir", str(run_dir / "logs"), "--summary-json", str(run_dir / "summary.json")]
    if speed_mps is not None:
        cmd += ["--speed-mps", f"{speed_mps:.2f}"]
    return subprocess.Popen(cmd, cwd=run_dir, stdout=open(run_dir / "agent.log", "w"), stderr=subprocess.STDOUT,
                            env=env, start_new_session=True)


def fly_session(binary: Path, run_dir: Path, *, speedup: float, give_speed: bool, agent_env: dict) -> dict:
    """One live session: SITL up, still-water speed calibration, the current on, the agent
    started, four dives N, W, E, S, the agent and the SITL stopped (on failure too). Returns
    what the test checks: dives, calibrated stick and speed, SIM_STATE truth, the agent's exit code."""
    run_dir.mkdir(parents=True, exist_ok=True)
    pilot_port = free_udp_port()
    # The agent's port is held (and what arrives dropped) until the agent starts: no other
    # process takes it meanwhile, and the SITL's serial1 never sends into a closed port.
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    agent_port = holder.getsockname()[1]
    sitl = agent = None
    out: dict = {"run_dir": run_dir}
    try:
        sitl = start_sitl(binary, run_dir / "sitl", pilot_port, agent_port, speedup=speedup)
        pilot = Pilot(pilot_port, speedup, sitl)
        out["pilot"] = pilot
        pilot.connect()
        m = mavutil.mavlink
        for msg_id, hz in ((m.MAVLINK_MSG_ID_ATTITUDE, 10), (m.MAVLINK_MSG_ID_SIM_STATE, 10),
                           (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5), (m.MAVLINK_MSG_ID_SYSTEM_TIME, 2)):
            pilot.request_interval(msg_id, hz)
        for name, value in (("FS_PILOT_INPUT", 0), ("FS_GCS_ENABLE", 0), ("SIM_WIND_T", 1),
                            ("SIM_WIND_SPD", 0), ("SIM_WIND_DIR", CURRENT_FROM_DEG)):
            pilot.set_param(name, value)
        out["origin"] = pilot.wait_origin(60.0)
        pilot.upload_mission(plan_items())
        pilot.set_mode(ALT_HOLD)
        pilot.arm()
        x, speed = calibrate_speed(pilot)
        out["stick_x"], out["calibrated_speed_mps"] = x, speed
        pilot.set_param("SIM_WIND_SPD", math.hypot(*CURRENT_EN_MPS))
        holder.close()
        agent = start_agent(run_dir, agent_port, round(speed, 2) if give_speed else None, agent_env)
        out["speed_given_mps"] = round(speed, 2) if give_speed else None
        pilot.hold(SURFACE_S, "waiting at the surface for the agent")
        dives = out["dives"] = []
        for heading in HEADINGS_DEG:
            if agent.poll() is not None:
                raise SitlError(f"the agent exited with code {agent.returncode} (see agent.log)")
            dives.append(fly_dive(pilot, heading, x))
            pilot.hold(SURFACE_S, "at the surface after a dive")
        out["vehicle_mission"], out["vehicle_current_seq"] = pilot.download_mission()
    finally:
        holder.close()
        out["agent_rc"] = stop_process(agent, interrupt=True, timeout_s=60.0)
        out["sitl_rc"] = stop_process(sitl)
        out["agent_log_text"] = (run_dir / "agent.log").read_text() if (run_dir / "agent.log").exists() else ""
    return out
