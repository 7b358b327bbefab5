"""A real ArduSub SITL, a scripted pilot on its first serial port, and the truth it reports.

The binary is ArduPilot's `build/sitl/bin/ardusub` (docs/ardusub-sitl.md says how to build
one). It is launched the way ArduPilot's autotest launches it: its own working directory (for
its eeprom.bin and logs), the sub's default parameters, the built-in `vectored` frame, one
MAVLink port for the pilot (serial0) and one for the agent (serial1, MAVLink 2 by default).

The pilot flies as a person with a joystick would: ALT_HOLD (ArduSub's depth hold, which needs
no position), MANUAL_CONTROL sticks (x forward, z vertical with 500 neutral, r yaw), the
vehicle's heading from ATTITUDE and its depth from SIM_STATE. The simulation's water current is
ArduPilot's simulated wind (SIM_WIND_SPD from SIM_WIND_DIR, the direction it comes from; with
SIM_WIND_T=1 it is not scaled down below the surface); the submarine model's drag acts on the
velocity relative to it, so the vehicle drifts with it. A dive without GPS is SIM_GPS1_ENABLE=0.
Ground truth: SIM_STATE (true position and ground velocity), paired with the boot clock
(time_boot_ms of the messages around it).
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink import mavutil

ENV_BINARY = "ARDUSUB_SITL"
ENV_DEFAULTS = "ARDUSUB_SITL_DEFAULTS"
DEFAULTS_RELATIVE = Path("Tools/autotest/default_params/sub.parm")   # in the ArduPilot tree
HOME_LAT_DEG, HOME_LON_DEG = 44.0, -30.0     # North Atlantic: far from (0, 0) and from the equator
ALT_HOLD = 2                                 # ArduSub's mode numbers (ArduSub/mode.h)
SITL_BASE_TCP_PORT = 5760                    # SITL's TCP ports: 5760 + 10 x instance (+ serial index)
PILOT_SYSTEM_ID = 255                        # a ground station's customary system id
STICK_NEUTRAL_Z = 500                        # MANUAL_CONTROL.z: 0..1000, 500 = no vertical thrust
STICK_MAX = 1000
FORCE_ARM_MAGIC = 21196                      # MAV_CMD_COMPONENT_ARM_DISARM param2: skip pre-arm checks
CONTROL_PERIOD_S = 0.2                       # simulated seconds between MANUAL_CONTROL messages
# ArduSub turns sticks into RC overrides of 1500 + 0.4 x gain x stick us (JS_GAIN_DEFAULT 0.5),
# then ignores the yaw channel's 40 x gain us and THR_DZ (100) x gain us about the centre
# (ArduSub/joystick.cpp, radio.cpp, Attitude.cpp): a stick must be past these to act.
YAW_STICK_DEADBAND = 100
YAW_GAIN = 15.0                              # stick units per degree of heading error, past the deadband
YAW_STICK_MAX = 400
YAW_HOLD_DEG = 0.5                           # closer than this: sticks off, ALT_HOLD holds the heading
Z_DOWN, Z_UP_SLOW, Z_SURFACE = 300, 650, 800 # descend, rise a little, stay pinned at the surface
DEPTH_BAND_M = 0.3                           # within this of the target depth: hold it


class SitlError(AssertionError):
    """The SITL or the pilot could not do what a step needed; the message says which and why."""


def skip_reason(env=os.environ) -> str | None:
    """Why a live ArduSub test cannot run here (no binary named, or not an executable file)."""
    path = env.get(ENV_BINARY)
    if not path:
        return f"{ENV_BINARY} does not name a built ardusub binary (see docs/ardusub-sitl.md)"
    if not Path(path).is_file() or not os.access(path, os.X_OK):
        return f"{ENV_BINARY}={path} is not an executable file (see docs/ardusub-sitl.md)"
    return None


def defaults_file(binary: Path, env=os.environ) -> Path:
    """The sub's default parameters: ARDUSUB_SITL_DEFAULTS, else next to the binary's tree
    (<root>/build/sitl/bin/ardusub -> <root>/Tools/autotest/default_params/sub.parm)."""
    given = env.get(ENV_DEFAULTS)
    path = Path(given) if given else Path(binary).resolve().parents[3] / DEFAULTS_RELATIVE
    if not path.is_file():
        raise SitlError(f"the sub's default parameters {path} do not exist; set {ENV_DEFAULTS} to "
                        f"{DEFAULTS_RELATIVE} of the ArduPilot tree the binary was built from")
    return path


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(max_instance: int = 30) -> int:
    """A SITL instance number whose TCP ports (the serials not given a UDP link) are free."""
    for i in range(max_instance):
        if all(_tcp_free(SITL_BASE_TCP_PORT + 10 * i + k) for k in range(4)):
            return i
    raise SitlError(f"no SITL instance 0..{max_instance - 1} has its TCP ports free")


def start_sitl(binary: Path, run_dir: Path, pilot_port: int, agent_port: int, *, speedup: float) -> subprocess.Popen:
    """The SITL process, run in `run_dir`, sending to the pilot's and the agent's UDP ports."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [str(Path(binary).resolve()), "--model", "vectored", "--speedup", f"{speedup:g}",
           "-I", str(free_instance()), "--defaults", str(defaults_file(binary)),
           "--home", f"{HOME_LAT_DEG},{HOME_LON_DEG},0,0",
           "--serial0", f"udpclient:127.0.0.1:{pilot_port}", "--serial1", f"udpclient:127.0.0.1:{agent_port}"]
    log = open(run_dir / "sitl.log", "w")
    return subprocess.Popen(cmd, cwd=run_dir, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop_process(proc: subprocess.Popen | None, *, interrupt: bool = False, timeout_s: float = 20.0) -> int | None:
    """Stop one process we started (SIGINT first when `interrupt`, else SIGTERM; SIGKILL after
    `timeout_s`); its exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        if interrupt:
            proc.send_signal(2)
        else:
            proc.terminate()
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@dataclass(frozen=True)
class Truth:
    """One SIM_STATE sample: the true position, depth and ground velocity at boot time `time_s`."""

    time_s: float
    lat_deg: float
    lon_deg: float
    depth_m: float
    north_mps: float
    east_mps: float
    yaw_deg: float


def wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class Pilot:
    """A ground station on the SITL's serial0 that sets parameters, uploads a plan, arms and
    flies with sticks, keeping every SIM_STATE sample as ground truth."""

    def __init__(self, port: int, speedup: float, sitl: subprocess.Popen):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=PILOT_SYSTEM_ID,
                                               source_component=mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER,
                                               dialect="ardupilotmega")
        self.speedup = speedup
        self.sitl = sitl
        self.target = 1
        self.now_s = 0.0              # the autopilot's boot clock, from time_boot_ms
        self.yaw_deg: float | None = None
        self.truth: list[Truth] = []
        self.params: dict[str, float] = {}
        self.acks: dict[int, int] = {}
        self.origin = None
        self.mode: int | None = None
        self.armed = False
        self.texts: list[str] = []
        self.x = 0
        self.depth_target_m: float | None = None
        self.heading_deg: float | None = None
        self._last_control_s = -math.inf
        self._last_heartbeat_wall = 0.0
        self._pending: list = []

    # ---------------------------------------------------------------- state
    @property
    def depth_m(self) -> float:
        return self.truth[-1].depth_m if self.truth else 0.0

    def _note(self, msg) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.target and kind != "BAD_DATA":
            return
        t_ms = getattr(msg, "time_boot_ms", None)
        if isinstance(t_ms, int) and t_ms / 1e3 > self.now_s:
            self.now_s = t_ms / 1e3
        if kind == "ATTITUDE":
            self.yaw_deg = math.degrees(msg.yaw) % 360.0
        elif kind == "SIM_STATE":
            self.truth.append(Truth(self.now_s, msg.lat_int / 1e7, msg.lon_int / 1e7, -float(msg.alt),
                                    float(msg.vn), float(msg.ve), math.degrees(msg.yaw) % 360.0))
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.mode = msg.custom_mode
            self.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude / 1e7, msg.longitude / 1e7)
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind.startswith("MISSION_"):
            self._pending.append(msg)

    def pump(self, wait_s: float = 0.01) -> None:
        """Read what has arrived, send the sticks when due and a 1 Hz heartbeat."""
        if self.sitl.poll() is not None:
            raise SitlError(f"the SITL exited with code {self.sitl.returncode} (see sitl.log)")
        msg = self.conn.recv_match(blocking=True, timeout=wait_s)
        while msg is not None:
            self._note(msg)
            msg = self.conn.recv_match(blocking=False)
        wall = time.monotonic()
        if wall - self._last_heartbeat_wall >= 1.0:
            self._last_heartbeat_wall = wall
            self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if self.now_s - self._last_control_s >= CONTROL_PERIOD_S:     # a joystick sends always
            self._last_control_s = self.now_s
            self._send_sticks()

    def _send_sticks(self) -> None:
        r = 0
        if self.heading_deg is not None and self.yaw_deg is not None:
            err = wrap_deg(self.heading_deg - self.yaw_deg)
            if abs(err) > YAW_HOLD_DEG:
                r = int(math.copysign(min(YAW_STICK_MAX, YAW_STICK_DEADBAND + YAW_GAIN * abs(err)), err))
        z = STICK_NEUTRAL_Z
        if self.depth_target_m is not None:
            err = self.depth_target_m - self.depth_m
            if self.depth_target_m <= 0.0:
                z = Z_SURFACE
            elif err > DEPTH_BAND_M:
                z = Z_DOWN
            elif err < -DEPTH_BAND_M:
                z = Z_UP_SLOW
        self.conn.mav.manual_control_send(self.target, int(self.x), 0, z, r, 0)

    def wait(self, done, sim_s: float, what: str, wall_s: float | None = None) -> None:
        """Fly on until `done()` holds; SitlError naming `what` after `sim_s` simulated seconds
        (or `wall_s` wall seconds: a SITL that stopped advancing its clock)."""
        start_sim, start_wall = self.now_s, time.monotonic()
        wall_limit = wall_s if wall_s is not None else 60.0 + 5.0 * sim_s / self.speedup
        while not done():
            self.pump()
            if self.now_s - start_sim > sim_s:
                raise SitlError(f"{what}: not within {sim_s:g} s of simulated time")
            if time.monotonic() - start_wall > wall_limit:
                raise SitlError(f"{what}: not within {wall_limit:.0f} s of wall time (the SITL's clock "
                                f"went {self.now_s - start_sim:.1f} s)")

    def hold(self, sim_s: float, what: str = "holding") -> None:
        until = self.now_s + sim_s
        self.wait(lambda: self.now_s >= until, sim_s + 5.0, what)

    # ---------------------------------------------------------------- set-up
    def connect(self, wall_s: float = 60.0) -> None:
        start = time.monotonic()
        while True:
            if self.sitl.poll() is not None:
                raise SitlError(f"the SITL exited with code {self.sitl.returncode} before its first heartbeat")
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcComponent() == 1 and msg.type == mavutil.mavlink.MAV_TYPE_SUBMARINE:
                self.target = msg.get_srcSystem()
                self._note(msg)
                return
            if time.monotonic() - start > wall_s:
                raise SitlError(f"SITL sent no submarine HEARTBEAT within {wall_s:g} s")

    def request_interval(self, msg_id: int, hz: float) -> None:
        self.conn.mav.command_long_send(self.target, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        msg_id, 1e6 / hz, 0, 0, 0, 0, 0)

    def set_param(self, name: str, value: float, sim_s: float = 20.0) -> None:
        """PARAM_SET until the autopilot echoes the value."""
        self.params.pop(name, None)
        last = [-math.inf]

        def echoed() -> bool:
            if self.now_s - last[0] > 1.0:
                last[0] = self.now_s
                self.conn.mav.param_set_send(self.target, 1, name.encode(), float(value),
                                             mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            return name in self.params and abs(self.params[name] - value) <= 1e-6 * max(1.0, abs(value))

        self.wait(echoed, sim_s, f"parameter {name}={value:g} not acknowledged")

    def wait_origin(self, sim_s: float = 60.0) -> tuple[float, float]:
        last = [-math.inf]

        def known() -> bool:
            if self.now_s - last[0] > 1.0:
                last[0] = self.now_s
                self.conn.mav.command_long_send(self.target, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                mavutil.mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
            return self.origin is not None

        self.wait(known, sim_s, "SITL gave no EKF origin (GPS_GLOBAL_ORIGIN)")
        return self.origin

    def set_mode(self, mode: int, sim_s: float = 20.0) -> None:
        last = [-math.inf]

        def in_mode() -> bool:
            if self.now_s - last[0] > 1.0:
                last[0] = self.now_s
                self.conn.mav.set_mode_send(self.target, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
            return self.mode == mode

        self.wait(in_mode, sim_s, f"SITL did not enter mode {mode}")

    def arm(self, sim_s: float = 60.0) -> None:
        """Arm, with the pre-arm checks for half of `sim_s`, then without them (a SITL's checks
        can wait on sensors a bench vehicle does not need)."""
        start, last = self.now_s, [-math.inf]

        def armed() -> bool:
            if self.now_s - last[0] > 2.0:
                last[0] = self.now_s
                force = FORCE_ARM_MAGIC if self.now_s - start > sim_s / 2 else 0
                self.conn.mav.command_long_send(self.target, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                1, force, 0, 0, 0, 0, 0)
            return self.armed

        self.wait(armed, sim_s, "SITL would not arm (" + "; ".join(self.texts[-3:]) + ")")

    def upload_mission(self, items: list[tuple[float, float, float]], sim_s: float = 30.0) -> None:
        """Home plus NAV_WAYPOINTs at (lat, lon, alt m) by the mission protocol (the autopilot
        asks for each item; ArduSub uses the legacy MISSION_REQUEST); SitlError unless accepted."""
        m = mavutil.mavlink
        rows = [(HOME_LAT_DEG, HOME_LON_DEG, 0.0)] + list(items)
        self._pending.clear()
        self.conn.mav.mission_count_send(self.target, 1, len(rows), m.MAV_MISSION_TYPE_MISSION)
        result: list[int] = []

        def answered() -> bool:
            while self._pending:
                msg = self._pending.pop(0)
                if msg.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
                    lat, lon, alt = rows[msg.seq]
                    frame = m.MAV_FRAME_GLOBAL if msg.seq == 0 else m.MAV_FRAME_GLOBAL_RELATIVE_ALT
                    self.conn.mav.mission_item_int_send(self.target, 1, msg.seq, frame, m.MAV_CMD_NAV_WAYPOINT,
                                                        0, 1, 0, 0, 0, 0, round(lat * 1e7),
                                                        round(lon * 1e7), alt, m.MAV_MISSION_TYPE_MISSION)
                elif msg.get_type() == "MISSION_ACK":
                    result.append(msg.type)
            return bool(result)

        self.wait(answered, sim_s, "SITL did not answer the mission upload")
        if result[0] != m.MAV_MISSION_ACCEPTED:
            raise SitlError(f"SITL refused the mission upload: MISSION_ACK type {result[0]}")

    def download_mission(self, sim_s: float = 30.0) -> tuple[list[tuple[float, float]], int | None]:
        """(lat, lon) of every item the autopilot holds (item 0 = home) and its current item
        (MISSION_CURRENT.seq), read back by the mission protocol as a ground station does."""
        m = mavutil.mavlink
        self._pending.clear()
        count: list[int] = []
        items: dict[int, tuple[float, float]] = {}
        current: list[int] = []
        last = [-math.inf]

        def complete() -> bool:
            news = False
            while self._pending:
                msg = self._pending.pop(0)
                if msg.get_type() == "MISSION_COUNT" and not count:
                    count.append(msg.count)
                    news = True
                elif msg.get_type() == "MISSION_ITEM_INT" and msg.seq not in items:
                    items[msg.seq] = (msg.x / 1e7, msg.y / 1e7)
                    news = True
                elif msg.get_type() == "MISSION_CURRENT":
                    current.append(msg.seq)
            missing = [k for k in range(count[0]) if k not in items] if count else None
            if news or self.now_s - last[0] > 1.0:          # the next request, or a repeat of a lost one
                last[0] = self.now_s
                if not count:
                    self.conn.mav.mission_request_list_send(self.target, 1, m.MAV_MISSION_TYPE_MISSION)
                elif missing:
                    self.conn.mav.mission_request_int_send(self.target, 1, missing[0], m.MAV_MISSION_TYPE_MISSION)
            return bool(count) and not missing and bool(current)

        self.wait(complete, sim_s, "SITL did not send its mission back")
        self.conn.mav.mission_ack_send(self.target, 1, m.MAV_MISSION_ACCEPTED, m.MAV_MISSION_TYPE_MISSION)
        return [items[k] for k in range(count[0])], current[-1]

    # ---------------------------------------------------------------- flying
    def turn_to(self, heading_deg: float, tolerance_deg: float = 2.0, sim_s: float = 60.0) -> None:
        self.heading_deg = heading_deg
        self.wait(lambda: self.yaw_deg is not None and abs(wrap_deg(heading_deg - self.yaw_deg)) < tolerance_deg,
                  sim_s, f"no turn to heading {heading_deg:g}")

    def truth_between(self, t0: float, t1: float) -> list[Truth]:
        return [s for s in self.truth if t0 <= s.time_s <= t1]

    def truth_at(self, t: float) -> Truth:
        """The SIM_STATE sample nearest boot time t."""
        if not self.truth:
            raise SitlError("SITL sent no SIM_STATE (ground truth)")
        return min(self.truth, key=lambda s: abs(s.time_s - t))
