"""The bundled simulator's autopilot: an underwater vehicle that speaks MAVLink like ArduSub.

Theory of operation
-------------------
Three layers, outermost last:

- `MissionRunner` (pure, no sockets, no clocks): the vehicle's behaviour on a simulated clock.
  Physics comes from `sim.vehicle.Vehicle` (RK4 truth in the current, dead reckoning with the
  water-relative velocity). The runner adds what an autopilot with a surface GPS does around
  it: the mission (dive, navigate by DR, surface within the acceptance radius, wait for a fix,
  stay `surface_s`, continue, loop), the depth profile, the GPS receiver (fixes only at the
  surface, the first one a few seconds after breaking the surface, optionally bad), the EKF
  origin and the navigation estimate it reports (`nav="dr"` or `"ardusub"`), arming and
  modes. `step()` advances one physics step and returns `Event`s; it records the ground
  truth of every cycle (dive to first fix) in `cycles`.
- `Autopilot` (pure too): the MAVLink face. `step(sim_dt, wall_s)` advances the runner in whole
  physics steps and returns the messages due (telemetry streams, STATUSTEXT on events,
  mission-protocol re-requests); `handle(msg, wall_s)` answers one received message
  (commands, parameters, mission protocol via `sim.mission_server.MissionServer`). The
  mission protocol's timeouts run on `wall_s` because its peer lives in wall time.
- `Autopilot.run(transport)`: the socket loop; paces sim time against wall time by
  `speedup` and writes the truth JSON at every cycle event.

Rules
-----
- Determinism: physics steps have a fixed size (`dt_s`, by default chosen from the speedup),
  events fall on that grid (or on an exactly solved arrival time), and every random draw of the
  simulation comes from one generator seeded by `seed` in simulation order. Wall-clock pacing
  only decides how many steps run per loop and which telemetry samples go out, so the truth
  JSON is identical for identical options. Link faults draw from their own generator.
- Message times: `time_boot_ms` is simulated boot time; GPS `time_usec` is Unix time
  (`epoch_unix_s` + simulated time) once the receiver has had a fix since boot, else boot time.
- Telemetry rates are sim-time rates (`STREAM_DEFAULT_HZ`, changed by SET_MESSAGE_INTERVAL /
  REQUEST_DATA_STREAM). At high speedup a stream is thinned so its wall rate stays at most
  `max_wall_hz` (position, GPS and attitude streams) or half that (the rest): its sim-time
  interval is max(requested, speedup / cap). At 1000x with the default cap of 200 Hz the agent
  sees a DR sample every 5 s of sim time. Events (STATUSTEXT, MISSION_ITEM_REACHED, the fix at
  surfacing and the last DR sample before it) and replies are never thinned.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import json
import logging
import math
import select
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.core.geo import LocalFrame
from agent.core.plans import MissionItem, home_item, load_mission, waypoint_item
from sim.flows import flow_from_name
from sim.mission_server import MissionFaults, MissionServer
from sim.vehicle import Vehicle, VehicleConfig, square_route

log = logging.getLogger("sim")

# ArduSub custom modes (ArduSub/mode.h).
SUB_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
             "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19}
MODE_AUTO, MODE_GUIDED, MODE_SURFACE, MODE_MANUAL = 3, 4, 9, 19

# EKF_STATUS_REPORT flags as ArduSub 4.7 SITL reports them (measured; see the issue).
EKF_AIDED = 0x33F            # attitude, velocities, horizontal rel/abs, vertical, predicted
EKF_STOPPED_AIDING = 0x027   # the first report after "EKF3 IMU0 stopped aiding"
EKF_CONST_POS = 0x0A7        # constant-position mode
EKF_GPS_GLITCH = 0x8000

GPS_DEPTH_M = 0.2            # the antenna is out of the water above this depth
GPS_PERIOD_S = 0.2           # receiver solution rate (at most one per physics step)
ARDUSUB_AIDING_TIMEOUT_S = 15.0
ARDUSUB_SNAP_S = 0.5
BUOYANT_ASCENT_MPS = 0.1     # a disarmed vehicle floats up
FORCE_ARM_MAGIC = 21196
MAX_SPEED_MPS = 10.0
FIRMWARE_VERSION = (4, 7, 0)

DEFAULT_ORIGIN = (-33.80, 151.40)   # off Sydney, in the East Australian Current
DEFAULT_EPOCH_UNIX_S = 1767225600.0  # 2026-01-01T00:00:00Z: fixed so runs are reproducible


def auto_dt_s(speedup: float) -> float:
    """Physics step for a speedup: fine in real time, coarse (cheap) when accelerated."""
    return float(min(10.0, max(0.05, 0.002 * float(speedup))))


@dataclass
class SimConfig:
    """Every option of `python -m sim` (see sim/__main__.py for the CLI spelling)."""

    origin_lat_deg: float = DEFAULT_ORIGIN[0]
    origin_lon_deg: float = DEFAULT_ORIGIN[1]
    flow: str = "double-gyre"
    flow_params: dict = field(default_factory=dict)
    seed: int = 0
    speedup: float = 1.0
    dt_s: float | None = None            # physics step; None: auto_dt_s(speedup)
    speed_mps: float = 1.0
    accept_radius_m: float = 100.0
    gps_std_m: float = 3.0
    surface_s: float = 300.0             # time at the surface after the first fix
    depth_m: float = 30.0                # dive depth (a waypoint with alt < -0.5 m overrides)
    descent_mps: float = 0.2
    ascent_mps: float = 0.3
    first_fix_delay_s: float = 5.0
    bad_fix_prob: float = 0.1            # first fix after surfacing off by 30-300 m, HDOP 3-10
    gps_glitch_prob: float = 0.0         # any later surface fix off by 50-500 m (EKF rejects it)
    origin_delay_s: float = 25.0         # boot to EKF origin (ArduSub: ~25 s)
    nav: str = "dr"                      # "dr" or "ardusub"
    loop: bool = True
    square_m: float = 25e3               # default route: square of this side about the origin
    mission_items: list | None = None    # a loaded mission (item 0 = home); None: default route
    autostart: str = "boot"              # "boot", "heartbeat" (a peer's) or "off"
    cycles: int | None = None
    duration_s: float | None = None
    reboot_at_s: tuple = ()
    silence_at_s: tuple = ()             # the link goes down at these sim times ...
    silence_s: float = 600.0             # ... for this long (both directions)
    mission_nack_prob: float = 0.0       # mission-protocol faults (sim.mission_server.MissionFaults)
    mission_wrong_seq_prob: float = 0.0
    mission_ignore_prob: float = 0.0
    epoch_unix_s: float = DEFAULT_EPOCH_UNIX_S
    max_wall_hz: float = 200.0
    truth_grid_n: int = 29               # 29 = 2*14+1: method.md's 15x15 grid is every other point
    truth_margin_m: float = 5e3

    def __post_init__(self) -> None:
        if self.nav not in ("dr", "ardusub"):
            raise ValueError(f"nav must be 'dr' or 'ardusub', got {self.nav!r}")
        if self.autostart not in ("boot", "heartbeat", "off"):
            raise ValueError(f"autostart must be 'boot', 'heartbeat' or 'off', got {self.autostart!r}")
        for name in ("speedup", "speed_mps", "descent_mps", "ascent_mps", "max_wall_hz", "square_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        for name in ("accept_radius_m", "gps_std_m", "surface_s", "depth_m", "first_fix_delay_s",
                     "origin_delay_s", "silence_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        for name in ("bad_fix_prob", "gps_glitch_prob", "mission_nack_prob", "mission_wrong_seq_prob",
                     "mission_ignore_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if self.dt_s is not None and not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {self.dt_s!r}")
        if self.cycles is not None and self.cycles < 0:
            raise ValueError(f"cycles must be >= 0, got {self.cycles!r}")

    @property
    def physics_dt_s(self) -> float:
        return self.dt_s if self.dt_s is not None else auto_dt_s(self.speedup)


def make_flow(config: SimConfig):
    """The configured current field (`random` draws its gyre from the seed)."""
    params = dict(config.flow_params)
    if config.flow == "random":
        params.setdefault("seed", config.seed)
    elif config.flow == "double-gyre":
        params.setdefault("peak_speed_mps", 0.3)
        params.setdefault("length_m", 100e3)
        params.setdefault("offset_en_m", (-35e3, -40e3))
    elif config.flow == "uniform":
        params.setdefault("east_mps", 0.2)
        params.setdefault("north_mps", 0.1)
    elif config.flow == "eddy":
        params.setdefault("center_en_m", (5e3, 5e3))
        params.setdefault("radius_m", 20e3)
        params.setdefault("peak_speed_mps", 0.3)
    return flow_from_name(config.flow, **params)


def default_route(frame: LocalFrame, square_m: float, depth_m: float) -> list[MissionItem]:
    """Home at the origin plus four NAV_WAYPOINTs on a square about it (counter-clockwise from SW)."""
    corners = square_route(square_m, (0.0, 0.0))
    lat, lon = frame.to_latlon(corners)
    items = [home_item(frame.lat0_deg, frame.lon0_deg, 0.0)]
    for k in range(len(corners)):
        items.append(waypoint_item(k + 1, float(lat[k]), float(lon[k]), -float(depth_m)))
    return items


@dataclass(frozen=True)
class Event:
    """Something the autopilot announces: `kind` plus a STATUSTEXT-ready `text`."""

    kind: str
    time_s: float
    text: str = ""
    severity: int = mavlink.MAV_SEVERITY_INFO
    seq: int = -1          # mission item, for "reached"
    next_seq: int = -1


@dataclass
class Fix:
    time_s: float
    en_m: np.ndarray       # what the receiver reports (noisy, maybe bad or glitched)
    true_en_m: np.ndarray
    hdop: float
    sats: int
    bad: bool = False
    glitch: bool = False


def _r(x) -> float:
    return float(round(float(x), 6))


def _pt(p) -> list[float]:
    return [_r(p[0]), _r(p[1])]


class MissionRunner:
    """The vehicle behind the autopilot, on a simulated clock (module docstring).

    `mission` is any object with `items` (item 0 = home), `current_seq` and `version`; the
    runner reads the item to fly when a dive starts and advances `current_seq` on arrival.
    """

    def __init__(self, config: SimConfig, flow, frame: LocalFrame, mission,
                 start_en_m=(0.0, 0.0)):
        self.config = config
        self.flow = flow
        self.frame = frame
        self.mission = mission
        self.dt_s = config.physics_dt_s
        vcfg = VehicleConfig(speed_mps=config.speed_mps, accept_radius_m=config.accept_radius_m,
                             gps_std_m=config.gps_std_m, dt_s=self.dt_s)
        self.vehicle = Vehicle(flow, np.asarray(start_en_m, dtype=np.float64), vcfg,
                               rng=np.random.default_rng(int(config.seed)), time_s=0.0)
        self.rng = self.vehicle.rng
        self.time_s = 0.0
        self.boot_s = 0.0                 # sim time of the last boot
        self.depth_m = 0.0
        self.vz_mps = 0.0                 # down positive
        self.water_v = np.zeros(2)        # through-water velocity (east, north)
        self.heading_rad = 0.0
        self.armed = False
        self.mode = MODE_MANUAL
        self.phase = "wait_fix"           # wait_fix, hold, transit, ascend, idle
        self.hold_until_s = math.inf
        self.peer_seen = False
        self.mission_state = "not_started"
        # leg
        self.leg_seq = -1
        self.aim_en_m: np.ndarray | None = None
        self.leg_depth_m = config.depth_m
        self.leg_start_s = 0.0
        self._jumps: dict[int, int] = {}
        self._mission_version = getattr(mission, "version", 0)
        # GPS receiver
        self.surf_since_s: float | None = 0.0
        self.fix: Fix | None = None       # the latest solution while it is current
        self.last_fix: Fix | None = None  # the latest solution ever (stale when submerged)
        self.fixes_this_surfacing = 0
        self.fix_since_boot = False
        self.gps_v = np.zeros(2)
        self.pre_fix_dr = None            # (time, DR, velocity, aided) just before the first fix
        self.prev_time_s = 0.0
        # EKF / reported estimate
        self.origin_set = False
        self.aided = False
        self.ekf_flags = EKF_CONST_POS
        self.glitching = False
        self._stopped_at_s: float | None = None
        self.est_en_m = self.vehicle.dr_en_m
        self.est_v = np.zeros(2)
        # truth
        self.cycles: list[dict] = []
        self._open: dict | None = None
        self._track_next_s = 0.0
        self.cycles_done = 0
        self.last_cycle_fix_s: float | None = None
        self._autostarted_boot: float | None = None
        self._done_marker: tuple[int, int] | None = None  # (seq, version) of a finished mission
        self._surface_rec: dict | None = None

    # ------------------------------------------------------------------ controls

    @property
    def propelled(self) -> bool:
        return self.armed and self.mode == MODE_AUTO

    def arm(self, armed: bool, force: bool = False) -> tuple[bool, str]:
        """Arm or disarm; arming needs the EKF origin unless forced."""
        if armed and not self.origin_set and not force:
            return False, "PreArm: EKF origin not set (waiting for GPS)"
        self.armed = bool(armed)
        self._on_control_change()
        return True, "Armed" if armed else "Disarmed"

    def set_mode(self, mode: int) -> tuple[bool, str]:
        """Change ArduSub mode; AUTO needs an EKF origin and a mission."""
        if mode not in SUB_MODES.values():
            return False, f"Mode {mode} not supported"
        if mode == MODE_AUTO:
            if not self.origin_set:
                return False, "AUTO: EKF origin not set"
            if len(self.mission.items) <= 1:
                return False, "AUTO: no mission"
        previous = self.mode
        self.mode = int(mode)
        if mode == MODE_AUTO and previous != MODE_AUTO and self.phase == "idle":
            self._resume_from_idle()
        self._on_control_change()
        return True, f"Mode {self.mode_name}"

    @property
    def mode_name(self) -> str:
        return next((k for k, v in SUB_MODES.items() if v == self.mode), str(self.mode))

    def _resume_from_idle(self) -> None:
        self._jumps.clear()
        if self.mission_state == "complete":
            self._done_marker = None
            self.mission.current_seq = 1
            self.mission_state = "active"
        if self.depth_m > GPS_DEPTH_M:
            self.phase = "ascend"
        else:
            self.phase = "hold"
            self.hold_until_s = self.time_s

    def _on_control_change(self) -> None:
        if self.propelled and self.mission_state in ("not_started", "paused"):
            self.mission_state = "active"
        elif not self.propelled and self.mission_state == "active":
            self.mission_state = "paused"

    def reboot(self) -> list[Event]:
        """The autopilot restarts: clock, EKF origin, arming and mode; the vehicle goes on drifting."""
        self.boot_s = self.time_s
        self.origin_set = False
        self.aided = False
        self._stopped_at_s = None
        self.ekf_flags = EKF_CONST_POS
        self.fix_since_boot = False
        self.armed = False
        self.mode = MODE_MANUAL
        self._on_control_change()
        if self._open is not None:
            self._open["reboot_s"] = _r(self.time_s)
        return [Event("boot", self.time_s, f"ArduSub V{'.'.join(map(str, FIRMWARE_VERSION))} "
                      "(driftnav sim) rebooted", mavlink.MAV_SEVERITY_WARNING)]

    def mission_changed(self) -> None:
        """A new mission landed: it is used from the next dive on."""
        self._jumps.clear()
        self._done_marker = None

    # ------------------------------------------------------------------ the step

    def step(self) -> list[Event]:
        """Advance one physics step (shorter if the vehicle arrives within it)."""
        ev: list[Event] = []
        veh = self.vehicle
        self.prev_time_s = self.time_s
        h = self.dt_s
        v = np.zeros(2)
        if self.phase == "transit" and self.propelled:
            h = max(0.0, min(h, veh.time_to_arrive_s(self.aim_en_m)))
            v = veh.water_velocity_towards(self.aim_en_m)
            if h <= 0.0:
                h, v = 0.0, np.zeros(2)
        veh.step(h, v)
        self.time_s = veh.time_s
        self.water_v = v
        if np.any(v != 0.0):
            self.heading_rad = math.atan2(v[0], v[1])
        self._vertical(h)
        self._transitions(ev)
        self._gps(ev)
        self._ekf(ev)
        self._surface_phases(ev)
        self._autostart(ev)
        self._track()
        return ev

    def _vertical(self, h: float) -> None:
        cfg = self.config
        if not self.armed:
            target, rate_down, rate_up = 0.0, 0.0, BUOYANT_ASCENT_MPS
        elif self.mode == MODE_SURFACE:
            target, rate_down, rate_up = 0.0, 0.0, cfg.ascent_mps
        elif self.mode != MODE_AUTO:
            target, rate_down, rate_up = self.depth_m, 0.0, 0.0
        elif self.phase == "transit":
            target, rate_down, rate_up = self.leg_depth_m, cfg.descent_mps, cfg.ascent_mps
        else:
            target, rate_down, rate_up = 0.0, cfg.descent_mps, cfg.ascent_mps
        d0 = self.depth_m
        dz = min(max(target - d0, -rate_up * h), rate_down * h)
        self.depth_m = max(0.0, d0 + dz)
        self.vz_mps = (self.depth_m - d0) / h if h > 0 else 0.0

    def _transitions(self, ev: list[Event]) -> None:
        veh = self.vehicle
        t = self.time_s
        if self.phase == "transit" and self.propelled:
            if veh.dr_arrived(self.aim_en_m):
                self._arrive(ev)
            elif t - self.leg_start_s > veh.config.max_leg_s:
                ev.append(Event("leg_timeout", t, f"Leg to WP {self.leg_seq} timed out, surfacing",
                                mavlink.MAV_SEVERITY_WARNING))
                self.phase = "ascend"
                if self._open is not None:
                    self._open["arrive_time_s"] = _r(t)
        if self.phase in ("transit", "ascend") and self.depth_m <= GPS_DEPTH_M and \
                (self.phase == "ascend" or not self.propelled):
            self.phase = "wait_fix"
            self.depth_m = 0.0
            o = self._open
            if o is not None:
                o["surface_time_s"] = _r(t)
                o["surface_true_en_m"] = _pt(veh.true_en_m)
                o["surface_dr_en_m"] = _pt(veh.dr_en_m)
            ev.append(Event("surfaced", t, "Surfaced, waiting for GPS"))

    def _arrive(self, ev: list[Event]) -> None:
        t = self.time_s
        seq = self.leg_seq
        nxt = self._following_seq(seq)
        if self.mission.current_seq == seq:
            if nxt is not None:
                self.mission.current_seq = nxt
            else:
                self._done_marker = (seq, getattr(self.mission, "version", 0))
        self.phase = "ascend"
        o = self._open
        if o is not None:
            o["arrive_time_s"] = _r(t)
            o["arrive_true_en_m"] = _pt(self.vehicle.true_en_m)
            o["arrive_dr_en_m"] = _pt(self.vehicle.dr_en_m)
            o["true_track"].append([_r(t), *_pt(self.vehicle.true_en_m)])
            o["dr_track"].append([_r(t), *_pt(self.vehicle.dr_en_m)])
        ev.append(Event("reached", t, f"Reached command #{seq}", seq=seq,
                        next_seq=-1 if nxt is None else nxt))

    def _following_seq(self, seq: int) -> int | None:
        n = len(self.mission.items)
        if seq + 1 < n:
            return seq + 1
        return 1 if (self.config.loop and n > 1) else None

    # ------------------------------------------------------------------ GPS and EKF

    def _gps(self, ev: list[Event]) -> None:
        t = self.time_s
        veh = self.vehicle
        if self.depth_m > GPS_DEPTH_M or self.phase == "transit":
            # the antenna goes under as the vehicle pitches down to dive
            self.surf_since_s = None
            self.fix = None
            self.fixes_this_surfacing = 0
            return
        if self.surf_since_s is None:
            self.surf_since_s = t
        if t - self.surf_since_s < self.config.first_fix_delay_s - 1e-9:
            return
        if self.fix is not None and t - self.fix.time_s < GPS_PERIOD_S - 1e-9:
            return
        cfg = self.config
        true = veh.true_en_m
        fix_en = veh.gps_fix()  # truth + N(0, σ²), from the simulation's generator
        u = self.rng.random(6)  # always drawn, so the probabilities never shift the sequence
        first = self.fixes_this_surfacing == 0
        bad = first and u[0] < cfg.bad_fix_prob
        glitch = (not first) and u[1] < cfg.gps_glitch_prob
        angle = 2.0 * math.pi * u[3]
        if bad:
            dist = 30.0 + 270.0 * u[2]
            hdop, sats = 3.0 + 7.0 * u[4], 4 + int(3 * u[5])
        else:
            dist = 50.0 + 450.0 * u[2] if glitch else 0.0
            hdop, sats = 0.7 + 0.5 * u[4], 10 + int(6 * u[5])
        fix_en = fix_en + dist * np.array([math.sin(angle), math.cos(angle)])
        fix = Fix(t, fix_en, true, float(hdop), int(sats), bool(bad), bool(glitch))
        self.fix = fix
        self.last_fix = fix
        self.fixes_this_surfacing += 1
        self.fix_since_boot = True
        self.gps_v = self.water_v + np.asarray(self.flow.velocity(true)[0])
        self.glitching = glitch
        dr_before = veh.dr_en_m
        if first:
            self.pre_fix_dr = (self.prev_time_s, dr_before, self.est_v.copy(), self.aided)
        if not glitch:
            veh.reset_dr(fix_en)
        o = self._open if self._open is not None else self._surface_rec
        if o is not None and o.get("surface_time_s") is not None:
            fixes = o.setdefault("fixes", [])
            if len(fixes) < 20:
                fixes.append({"time_s": _r(t), "fix_en_m": _pt(fix_en), "true_en_m": _pt(true),
                              "hdop": _r(hdop), "sats": int(sats), "bad": bool(bad),
                              "glitch": bool(glitch)})
            if first:
                self._close_cycle(fix, dr_before, ev)
        if first:
            ev.append(Event("fix", t, f"GPS: 3D fix, HDOP {hdop:.1f}, {sats} satellites"))

    def _close_cycle(self, fix: Fix, dr_end: np.ndarray, ev: list[Event]) -> None:
        o = self._open
        o["first_fix_time_s"] = _r(fix.time_s)
        o["first_fix_en_m"] = _pt(fix.en_m)
        o["first_fix_bad"] = bool(fix.bad)
        o["fix_true_en_m"] = _pt(fix.true_en_m)
        o["dr_at_fix_en_m"] = _pt(dr_end)
        o["true_drift_en_m"] = _pt(fix.true_en_m - dr_end)
        start_true = np.asarray(o["start_true_en_m"])
        start_dr = np.asarray(o["start_dr_en_m"])
        o["current_drift_en_m"] = _pt((fix.true_en_m - start_true) - (dr_end - start_dr))
        for key in ("start_true_en_m", "start_dr_en_m", "fix_true_en_m", "dr_at_fix_en_m",
                    "first_fix_en_m", "aim_en_m"):
            lat, lon = self.frame.to_latlon(np.asarray(o[key]))
            o[key.replace("_en_m", "_latlon_deg")] = [round(float(lat[0]), 9), round(float(lon[0]), 9)]
        o["true_track"].append([_r(fix.time_s), *_pt(fix.true_en_m)])
        o["dr_track"].append([_r(fix.time_s), *_pt(dr_end)])
        o["closed"] = True
        self._surface_rec = o   # later fixes of this surfacing are still recorded
        self._open = None
        self.cycles_done += 1
        self.last_cycle_fix_s = fix.time_s
        ev.append(Event("cycle", fix.time_s, ""))

    def _ekf(self, ev: list[Event]) -> None:
        t = self.time_s
        veh = self.vehicle
        cfg = self.config
        has_fix = self.fix is not None
        if not self.origin_set:
            if has_fix and t - self.boot_s >= cfg.origin_delay_s - 1e-9:
                self.origin_set = True
                self.aided = True
                ev.append(Event("origin", t, "EKF3 IMU0 origin set"))
                ev.append(Event("aiding", t, "EKF3 IMU0 is using GPS"))
            else:
                self.ekf_flags = EKF_CONST_POS
                self.est_en_m = veh.dr_en_m
                self.est_v = np.zeros(2)
                return
        if cfg.nav == "dr":
            self.aided = True
            self.est_en_m = veh.dr_en_m
        else:
            if self.aided and not has_fix and self.last_fix is not None and \
                    t - self.last_fix.time_s >= ARDUSUB_AIDING_TIMEOUT_S - 1e-9:
                self.aided = False
                self._stopped_at_s = t
                ev.append(Event("aiding_lost", t, "EKF3 IMU0 stopped aiding",
                                mavlink.MAV_SEVERITY_INFO))
            elif not self.aided and has_fix and t - self._first_fix_time() >= ARDUSUB_SNAP_S - 1e-9:
                self.aided = True
                self._stopped_at_s = None
                ev.append(Event("aiding", t, "EKF3 IMU0 is using GPS"))
            if self.aided:
                self.est_en_m = veh.dr_en_m
        if self.aided:
            self.ekf_flags = EKF_AIDED
            self.est_v = self.gps_v if has_fix else self.water_v.copy()
        else:
            self.ekf_flags = EKF_STOPPED_AIDING if t - self._stopped_at_s < 1.0 else EKF_CONST_POS
            self.est_v = np.zeros(2)
        if has_fix and self.glitching:
            self.ekf_flags |= EKF_GPS_GLITCH

    def _first_fix_time(self) -> float:
        """Time of the first fix of this surfacing (when the receiver came back)."""
        return self.surf_since_s + self.config.first_fix_delay_s if self.surf_since_s is not None \
            else math.inf

    # ------------------------------------------------------------------ surface and dives

    def _surface_phases(self, ev: list[Event]) -> None:
        t = self.time_s
        if self.phase == "wait_fix" and self.fix is not None:
            self.phase = "hold"
            self.hold_until_s = self.fix.time_s + self.config.surface_s
        if self.phase == "hold" and self.propelled and t >= self.hold_until_s - 1e-9 \
                and self.fix is not None:
            self._start_leg(ev)

    def _start_leg(self, ev: list[Event]) -> None:
        """Dive toward the current mission item (read now: a new mission counts from here)."""
        veh = self.vehicle
        t = self.time_s
        for _ in range(len(self.mission.items) + 1):
            done = self._done_marker == (self.mission.current_seq, getattr(self.mission, "version", 0))
            target = None if done else self._select_target()
            if target is None:
                self.phase = "idle"
                self.mission_state = "complete"
                ev.append(Event("complete", t, "Mission complete"))
                return
            seq, aim, depth = target
            self.leg_seq, self.aim_en_m, self.leg_depth_m = seq, aim, depth
            if not veh.dr_arrived(aim):
                break
            self._arrive(ev)  # already within the radius: counts as reached at once
            self.phase = "hold"
        else:
            self.phase = "idle"
            return
        self.phase = "transit"
        self.leg_start_s = t
        self.mission_state = "active"
        self._open = {
            "index": len(self.cycles),
            "seq": int(seq),
            "aim_en_m": _pt(aim),
            "depth_m": _r(depth),
            "dive_time_s": _r(t),
            "boot_s": _r(self.boot_s),
            "start_true_en_m": _pt(veh.true_en_m),
            "start_dr_en_m": _pt(veh.dr_en_m),
            "surface_time_s": None,
            "true_track": [[_r(t), *_pt(veh.true_en_m)]],
            "dr_track": [[_r(t), *_pt(veh.dr_en_m)]],
            "closed": False,
        }
        self.cycles.append(self._open)
        self._surface_rec = None
        self._track_next_s = t + self._track_dt()
        ev.append(Event("dive", t, f"Diving to WP {seq} at {depth:.0f} m"))

    def _select_target(self):
        """(seq, aim_en_m, depth_m) of the next nav item from current_seq, or None at the end."""
        items = self.mission.items
        n = len(items)
        seq = self.mission.current_seq if self.mission.current_seq >= 1 else 1
        for _ in range(4 * n + 4):
            if seq >= n:
                if not self.config.loop or n <= 1:
                    return None
                seq = 1
                self._jumps.clear()
                continue
            it = items[seq]
            cmd = it.command
            if cmd in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT,
                       mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
                       mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
                self.mission.current_seq = seq
                if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH or (it.lat_deg == 0 and it.lon_deg == 0):
                    ref = items[0] if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH else None
                    aim = (self.frame.to_en_m(ref.lat_deg, ref.lon_deg)[0] if ref is not None
                           else self.vehicle.dr_en_m)
                else:
                    aim = self.frame.to_en_m(it.lat_deg, it.lon_deg)[0]
                depth = -it.alt_m if (math.isfinite(it.alt_m) and it.alt_m < -0.5) else self.config.depth_m
                return seq, np.asarray(aim, dtype=np.float64), float(depth)
            if cmd == mavlink.MAV_CMD_DO_JUMP:
                count = self._jumps.get(seq, 0)
                repeat = int(it.param2) if math.isfinite(it.param2) else 0
                if repeat < 0 or count < repeat:
                    self._jumps[seq] = count + 1
                    seq = max(1, int(it.param1))
                    continue
            elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and \
                    0 < it.param2 <= MAX_SPEED_MPS:
                self.set_speed(float(it.param2))
            seq += 1
        return None

    def set_speed(self, speed_mps: float) -> None:
        self.vehicle.config = replace(self.vehicle.config, speed_mps=float(speed_mps))

    def set_accept_radius(self, radius_m: float) -> None:
        self.vehicle.config = replace(self.vehicle.config, accept_radius_m=float(radius_m))

    def _autostart(self, ev: list[Event]) -> None:
        cfg = self.config
        if cfg.autostart == "off" or not self.origin_set or self.propelled:
            return
        if self._autostarted_boot == self.boot_s:
            return
        if cfg.autostart == "heartbeat" and not self.peer_seen:
            return
        if len(self.mission.items) <= 1:
            return
        self._autostarted_boot = self.boot_s
        self.arm(True)
        ok, _ = self.set_mode(MODE_AUTO)
        if ok:
            ev.append(Event("autostart", self.time_s, "Armed, mode AUTO: mission started"))

    # ------------------------------------------------------------------ truth

    def _track_dt(self) -> float:
        return max(self.dt_s, 120.0)

    def _track(self) -> None:
        o = self._open
        if o is None:
            return
        t = self.time_s
        if t >= self._track_next_s - 1e-9 and o["dr_track"][-1][0] < _r(t):
            o["true_track"].append([_r(t), *_pt(self.vehicle.true_en_m)])
            o["dr_track"].append([_r(t), *_pt(self.vehicle.dr_en_m)])
            self._track_next_s = t + self._track_dt()

    @property
    def submerged(self) -> bool:
        return self.depth_m > GPS_DEPTH_M

    @property
    def boot_time_s(self) -> float:
        return self.time_s - self.boot_s


# ====================================================================== the MAVLink face

STREAM_DEFAULT_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "LOCAL_POSITION_NED": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 2.0,
    "MISSION_CURRENT": 1.0,
    "EKF_STATUS_REPORT": 1.0,
    "GPS_GLOBAL_ORIGIN": 0.0,   # on request and when the origin is set (as ArduSub)
    "HOME_POSITION": 0.0,
}
_FAST = {"GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE"}
# REQUEST_DATA_STREAM groups (ArduPilot's stream mapping, reduced to what we send).
_DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "MISSION_CURRENT"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "EKF_STATUS_REPORT"),
}

_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)


def _status(text: str, severity: int = mavlink.MAV_SEVERITY_INFO):
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


def _ack(msg, command: int, result: int):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent())


def _i32(x: float) -> int:
    return int(max(-2**31, min(2**31 - 1, round(x))))


class Autopilot:
    """The simulated autopilot's MAVLink behaviour on a simulated clock (module docstring)."""

    SYSTEM_ID = 1
    COMPONENT_ID = 1

    def __init__(self, config: SimConfig):
        self.config = config
        items = config.mission_items
        self.frame = LocalFrame(config.origin_lat_deg, config.origin_lon_deg)
        if items is None:
            items = default_route(self.frame, config.square_m, config.depth_m)
        if not items:
            raise ValueError("mission has no items (not even home)")
        # the vehicle starts (and home is) at the mission's home, or the origin if it has none
        h0 = items[0]
        if (h0.lat_deg, h0.lon_deg) != (0.0, 0.0) and math.isfinite(h0.lat_deg + h0.lon_deg):
            home = home_item(h0.lat_deg, h0.lon_deg, 0.0)
        else:
            home = home_item(config.origin_lat_deg, config.origin_lon_deg, 0.0)
        start_en_m = self.frame.to_en_m(home.lat_deg, home.lon_deg)[0]
        self.flow = make_flow(config)
        faults = MissionFaults(config.mission_nack_prob, config.mission_wrong_seq_prob, config.mission_ignore_prob)
        self.server = MissionServer(self.SYSTEM_ID, self.COMPONENT_ID, home, faults=faults,
                                    rng=np.random.default_rng([int(config.seed), 0x4D15]))
        self.server.items = [self.server.items[0]] + [replace(it, seq=k)
                                                      for k, it in enumerate(items[1:], 1)]
        self.server.current_seq = 1 if len(self.server.items) > 1 else 0
        self.runner = MissionRunner(config, self.flow, self.frame, self.server, start_en_m)
        self.route_en_m = self._route_en_m()
        self.params = self._default_params()
        self._param_names = list(self.params)
        self._reboots = sorted(float(s) for s in config.reboot_at_s)
        self.reboots_done: list[float] = []
        self._clock_s = 0.0
        self._pending: list = []
        self._version = self.server.version
        self.truth_dirty = True
        self.stop_reason: str | None = None
        self._last_wall_s = 0.0
        self._reset_streams()
        self._pending.append(_status(f"ArduSub V{'.'.join(map(str, FIRMWARE_VERSION))} (driftnav sim)"))

    # ------------------------------------------------------------------ clock

    @property
    def time_s(self) -> float:
        return self.runner.time_s

    @property
    def boot_ms(self) -> int:
        return int(round(self.runner.boot_time_s * 1000.0)) & 0xFFFFFFFF

    @property
    def finished(self) -> bool:
        return self.stop_reason is not None

    def step(self, sim_dt: float, wall_s: float | None = None, max_steps: int = 100000) -> list:
        """Advance the simulated clock by sim_dt; return the messages that fell due."""
        self._clock_s += max(0.0, float(sim_dt))
        return self.advance_to(self._clock_s, wall_s, max_steps)

    def advance_to(self, target_s: float, wall_s: float | None = None,
                   max_steps: int = 100000) -> list:
        """Run whole physics steps up to target_s (at most max_steps); return due messages."""
        self._clock_s = max(self._clock_s, target_s)
        if wall_s is None:
            wall_s = self.time_s / self.config.speedup
        self._last_wall_s = wall_s
        out, self._pending = self._pending, []
        out += self.server.poll(wall_s)
        r = self.runner
        steps = 0
        while not self.finished and steps < max_steps and r.time_s + r.dt_s <= target_s + 1e-9:
            steps += 1
            if self._reboots and r.time_s + r.dt_s >= self._reboots[0]:
                self._reboots.pop(0)
                self.reboots_done.append(r.time_s)
                out += self._events(r.reboot())
                self._reset_streams()
            events = r.step()
            out += self._events(events)
            out += self._telemetry()
            self._check_stop()
        return out

    def _check_stop(self) -> None:
        cfg, r = self.config, self.runner
        if cfg.duration_s is not None and r.time_s >= cfg.duration_s - 1e-9:
            self.stop_reason = f"duration {cfg.duration_s:g} s reached"
        if cfg.cycles is not None and r.cycles_done >= cfg.cycles:
            grace = min(60.0, max(0.0, cfg.surface_s - 2.0 * r.dt_s))  # stop before the next dive
            if cfg.cycles == 0 or r.time_s >= r.last_cycle_fix_s + grace - 1e-9:
                self.stop_reason = f"{cfg.cycles} cycles done"

    def next_step_s(self) -> float:
        return self.runner.time_s + self.runner.dt_s

    # ------------------------------------------------------------------ events

    def _events(self, events: list[Event]) -> list:
        out = []
        r = self.runner
        for e in events:
            if e.kind == "reached":
                out.append(mavlink.MAVLink_mission_item_reached_message(e.seq))
                out.append(self._mission_current())
            elif e.kind == "fix":
                # the last DR sample before the reset and the fix itself, never thinned
                pre = r.pre_fix_dr
                if pre is not None and pre[3] and r.origin_set:
                    boot_ms = int(round((pre[0] - r.boot_s) * 1000.0)) & 0xFFFFFFFF
                    out.append(self._local_ned(boot_ms, pre[1], pre[2]))
                out.append(self._gps_raw_int())
                if r.aided and r.origin_set:
                    out.append(self._local_ned(self.boot_ms, r.vehicle.dr_en_m, r.gps_v))
            elif e.kind == "origin":
                out.append(self._gps_global_origin())
                out.append(self._home_position())
            elif e.kind in ("cycle", "dive", "surfaced"):
                self.truth_dirty = True
            elif e.kind in ("autostart", "complete"):
                out.append(self._heartbeat())
                out.append(self._mission_current())
            if e.text:
                out.append(_status(e.text, e.severity))
                log.info("t=%9.1f s  %s", e.time_s, e.text)
        return out

    # ------------------------------------------------------------------ streams

    def _reset_streams(self) -> None:
        self.intervals: dict[str, float | None] = {
            name: (1.0 / hz if hz > 0 else None) for name, hz in STREAM_DEFAULT_HZ.items()}
        self._next_due = {name: self.time_s for name in STREAM_DEFAULT_HZ}

    def effective_interval_s(self, name: str) -> float | None:
        """Sim-time interval a stream actually gets: requested, thinned to the wall-rate cap."""
        iv = self.intervals.get(name)
        if iv is None:
            return None
        cap = self.config.max_wall_hz if name in _FAST else 0.5 * self.config.max_wall_hz
        return max(iv, self.config.speedup / cap)

    def _telemetry(self) -> list:
        out = []
        t = self.time_s
        for name in STREAM_DEFAULT_HZ:
            iv = self.effective_interval_s(name)
            if iv is None:
                continue
            due = self._next_due[name]
            if t < due - 1e-9:
                continue
            nxt = due + iv
            self._next_due[name] = nxt if nxt > t else t + iv
            msg = self._build(name)
            if msg is not None:
                out.append(msg)
        return out

    def _build(self, name: str):
        return getattr(self, "_" + name.lower())()

    def _latlon_e7(self, en) -> tuple[int, int]:
        lat, lon = self.frame.to_latlon(np.asarray(en, dtype=np.float64))
        return _i32(lat[0] * 1e7), _i32(lon[0] * 1e7)

    def _unix_us(self, t_s: float) -> int:
        return int(round((self.config.epoch_unix_s + t_s) * 1e6))

    def _heartbeat(self):
        r = self.runner
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if r.mode in (MODE_AUTO, MODE_GUIDED, 7, 16):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if r.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if r.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE,
                                                 mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, r.mode,
                                                 state, 3)

    def _sys_status(self):
        r = self.runner
        health = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE  # no fence, never breached (ArduPilot)
        if r.fix is None:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not r.aided:
            health &= ~mavlink.MAV_SYS_STATUS_AHRS
        remaining = max(5, 100 - int(self.time_s / 8640.0))  # ~1 %/2.4 h of sim
        return mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 250, 16000, 120,
                                                  remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def _system_time(self):
        unix = self._unix_us(self.time_s) if self.runner.fix_since_boot else 0
        return mavlink.MAVLink_system_time_message(unix, self.boot_ms)

    def _gps_raw_int(self):
        r = self.runner
        f = r.fix
        if f is not None:
            lat, lon = self._latlon_e7(f.en_m)
            gv = r.gps_v
            vel = int(min(65534, round(math.hypot(gv[0], gv[1]) * 100)))
            cog = int(round(math.degrees(math.atan2(gv[0], gv[1])) % 360.0 * 100)) % 36000
            h_acc = int(round(self.config.gps_std_m * f.hdop * 1000))
            return mavlink.MAVLink_gps_raw_int_message(
                self._unix_us(f.time_s), mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, 0,
                int(round(f.hdop * 100)), int(round(f.hdop * 150)), vel, cog, f.sats,
                0, h_acc, 2 * h_acc, 300, 0, 0)
        # no fix: zeros as the issue (and a receiver without a solution) says; in ardusub mode
        # the last solution's lat/lon linger, as measured - only fix_type is to be trusted
        lat = lon = 0
        if self.config.nav == "ardusub" and r.last_fix is not None:
            lat, lon = self._latlon_e7(r.last_fix.en_m)
        sats = 0 if r.submerged else 3
        t_us = self._unix_us(self.time_s) if r.fix_since_boot else int(round(r.boot_time_s * 1e6))
        return mavlink.MAVLink_gps_raw_int_message(
            t_us, mavlink.GPS_FIX_TYPE_NO_FIX, lat, lon, 0, 65535, 65535, 0, 0, sats,
            0, 0, 0, 0, 0, 0)

    def _global_position_int(self):
        r = self.runner
        if r.origin_set:
            lat, lon = self._latlon_e7(r.est_en_m)
        else:
            lat = lon = 0
        depth_mm = _i32(r.depth_m * 1000)
        vn, ve = r.est_v[1], r.est_v[0]
        hdg = int(round(math.degrees(r.heading_rad) % 360.0 * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.boot_ms, lat, lon, -depth_mm, -depth_mm, _i16(vn * 100), _i16(ve * 100),
            _i16(r.vz_mps * 100), hdg)

    def _local_position_ned(self):
        r = self.runner
        if not r.origin_set or not r.aided:
            return None
        return self._local_ned(self.boot_ms, r.est_en_m, r.est_v)

    def _local_ned(self, boot_ms: int, en, v):
        r = self.runner
        return mavlink.MAVLink_local_position_ned_message(
            boot_ms, float(en[1]), float(en[0]), float(r.depth_m), float(v[1]), float(v[0]),
            float(r.vz_mps))

    def _attitude(self):
        r = self.runner
        pitch = -0.35 if r.vz_mps > 0.01 else (0.35 if r.vz_mps < -0.01 else 0.0)
        yaw = math.atan2(math.sin(r.heading_rad), math.cos(r.heading_rad))
        return mavlink.MAVLink_attitude_message(self.boot_ms, 0.0, pitch, yaw, 0.0, 0.0, 0.0)

    def _vfr_hud(self):
        r = self.runner
        water = float(np.hypot(*r.water_v))
        ground = float(np.hypot(*r.est_v))
        heading = int(round(math.degrees(r.heading_rad))) % 360
        throttle = int(round(100 * water / max(r.vehicle.config.speed_mps, 1e-9) * 0.6))
        return mavlink.MAVLink_vfr_hud_message(water, ground, heading, min(100, throttle),
                                               -float(r.depth_m), -float(r.vz_mps))

    def _mission_current(self):
        r = self.runner
        total = len(self.server.items) - 1
        if total <= 0:
            state = mavlink.MISSION_STATE_NO_MISSION
        else:
            state = {"not_started": mavlink.MISSION_STATE_NOT_STARTED,
                     "active": mavlink.MISSION_STATE_ACTIVE,
                     "paused": mavlink.MISSION_STATE_PAUSED,
                     "complete": mavlink.MISSION_STATE_COMPLETE}[r.mission_state]
        mode = 1 if r.mode == MODE_AUTO else 2
        return mavlink.MAVLink_mission_current_message(self.server.current_seq, total, state, mode)

    def _ekf_status_report(self):
        r = self.runner
        horiz = 0.02
        if r.submerged and r._open is not None:
            horiz = min(1.0, 0.02 + 2e-5 * (self.time_s - r._open["dive_time_s"]))
        if not r.aided:
            horiz = 1.0
        return mavlink.MAVLink_ekf_status_report_message(r.ekf_flags, 0.02, horiz, 0.01, 0.03,
                                                         0.0, 0.0)

    def _gps_global_origin(self):
        if not self.runner.origin_set:
            return None
        return mavlink.MAVLink_gps_global_origin_message(
            _i32(self.frame.lat0_deg * 1e7), _i32(self.frame.lon0_deg * 1e7), 0,
            self._unix_us(self.time_s))

    def _home_position(self):
        if not self.runner.origin_set:
            return None
        home = self.server.items[0]
        en = self.frame.to_en_m(home.lat_deg, home.lon_deg)[0]
        return mavlink.MAVLink_home_position_message(
            _i32(home.lat_deg * 1e7), _i32(home.lon_deg * 1e7), _i32(home.alt_m * 1000),
            float(en[1]), float(en[0]), 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            self._unix_us(self.time_s))

    def _autopilot_version(self):
        major, minor, patch = FIRMWARE_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        custom = list(b"d1f7na5e")
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES, sw, 0, 0, 0, custom, [0] * 8, [0] * 8, 0x1209, 0x5741,
            0x00D1F7_0000_0001 + int(self.config.seed) % 1000, [0] * 18)

    # ------------------------------------------------------------------ parameters

    def _default_params(self) -> dict[str, list]:
        c = self.config
        f, i8 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT8
        return {
            "SYSID_THISMAV": [float(self.SYSTEM_ID), i8],
            "WPNAV_RADIUS": [c.accept_radius_m * 100.0, f],      # cm
            "WPNAV_SPEED": [c.speed_mps * 100.0, f],             # cm/s
            "WPNAV_SPEED_DN": [c.descent_mps * 100.0, f],
            "WPNAV_SPEED_UP": [c.ascent_mps * 100.0, f],
            "SURFACE_DEPTH": [-10.0, f],                         # cm
            "GPS_TYPE": [1.0, i8],
            "EK3_SRC1_VELXY": [0.0 if c.nav == "ardusub" else 6.0, i8],
            "FS_EKF_ACTION": [0.0, i8],
            "SIM_SPEEDUP": [float(c.speedup), f],
        }

    def _param_value(self, name: str):
        value, ptype = self.params[name]
        return mavlink.MAVLink_param_value_message(name.encode(), float(value), ptype,
                                                   len(self._param_names),
                                                   self._param_names.index(name))

    def _set_param(self, name: str, value: float) -> bool:
        """Set a parameter; values a vehicle could not take are refused (False)."""
        limits = {"WPNAV_RADIUS": (1.0, 1e7), "WPNAV_SPEED": (1.0, MAX_SPEED_MPS * 100)}
        lo, hi = limits.get(name, (-1e9, 1e9))
        if not lo <= value <= hi or name in ("SYSID_THISMAV", "SIM_SPEEDUP"):
            return False
        ptype = self.params[name][1]
        if ptype != mavlink.MAV_PARAM_TYPE_REAL32:
            value = float(int(round(value)))
        self.params[name][0] = float(value)
        if name == "WPNAV_RADIUS":
            self.runner.set_accept_radius(value / 100.0)
        elif name == "WPNAV_SPEED":
            self.runner.set_speed(value / 100.0)
        return True

    # ------------------------------------------------------------------ receiving

    def handle(self, msg, wall_s: float | None = None) -> list:
        """Answer one received message; returns the replies (the caller sends them to all links)."""
        if wall_s is None:
            wall_s = self._last_wall_s
        kind = msg.get_type()
        if msg.get_srcSystem() == self.SYSTEM_ID and msg.get_srcComponent() == self.COMPONENT_ID:
            return []  # our own packets echoed by a router
        if kind == "HEARTBEAT":
            if msg.type != mavlink.MAV_TYPE_SUBMARINE or msg.get_srcSystem() != self.SYSTEM_ID:
                self.runner.peer_seen = True
            return []
        if getattr(msg, "target_system", 0) not in (0, self.SYSTEM_ID):
            return []
        if kind.startswith("MISSION_") or (kind in ("COMMAND_LONG", "COMMAND_INT") and
                                           msg.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT):
            if getattr(msg, "target_component", 0) not in (0, self.COMPONENT_ID):
                return []
            out = self.server.handle(msg, wall_s)
            if self.server.version != self._version:
                self._version = self.server.version
                self.runner.mission_changed()
                n = len(self.server.items) - 1
                text = f"Mission accepted: {n} items" if n else "Mission cleared"
                out.append(_status(text))
                log.info("t=%9.1f s  %s", self.time_s, text)
            return out
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is None:
            return []
        if getattr(msg, "target_component", 0) not in (0, self.COMPONENT_ID):
            return []
        return handler(msg)

    def _on_command_long(self, msg) -> list:
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg) -> list:
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.x, msg.y, msg.z))

    def _command(self, msg, command: int, p) -> list:
        A = mavlink
        r = self.runner
        if command in (A.MAV_CMD_REQUEST_MESSAGE, A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = A.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != A.MAV_CMD_REQUEST_MESSAGE \
                else _int(p[0])
            reply = self._one_shot(msg_id)
            if reply is None:
                known = msg_id in (A.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, A.MAVLINK_MSG_ID_HOME_POSITION,
                                   A.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
                return [_ack(msg, command, A.MAV_RESULT_TEMPORARILY_REJECTED if known
                             else A.MAV_RESULT_FAILED)]
            return [reply, _ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = self._stream_name(p[0])
            if name is None:
                return [_ack(msg, command, A.MAV_RESULT_FAILED)]
            us = p[1]
            if not math.isfinite(us):
                return [_ack(msg, command, A.MAV_RESULT_DENIED)]
            if us == 0:
                hz = STREAM_DEFAULT_HZ[name]
                self.intervals[name] = 1.0 / hz if hz > 0 else None
            elif us < 0:
                self.intervals[name] = None
            else:
                self.intervals[name] = max(float(us) * 1e-6, 1e-3)
            self._next_due[name] = self.time_s
            return [_ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._stream_name(p[0])
            if name is None:
                return [_ack(msg, command, A.MAV_RESULT_FAILED)]
            iv = self.intervals[name]
            us = -1 if iv is None else int(round(iv * 1e6))
            return [A.MAVLink_message_interval_message(_int(p[0]), us),
                    _ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_DO_SET_MODE:
            if _int(p[0]) < 0 or not (_int(p[0]) & A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return [_ack(msg, command, A.MAV_RESULT_DENIED)]
            return self._set_mode(msg, command, _int(p[1]))
        if command == A.MAV_CMD_COMPONENT_ARM_DISARM:
            if _int(p[0]) not in (0, 1):
                return [_ack(msg, command, A.MAV_RESULT_DENIED)]
            ok, text = r.arm(_int(p[0]) == 1, force=_int(p[1]) == FORCE_ARM_MAGIC)
            out = [_ack(msg, command, A.MAV_RESULT_ACCEPTED if ok else A.MAV_RESULT_FAILED)]
            out.append(_status(text, A.MAV_SEVERITY_INFO if ok else A.MAV_SEVERITY_CRITICAL))
            self._pending.append(self._heartbeat())
            return out
        if command == A.MAV_CMD_MISSION_START:
            if len(self.server.items) <= 1:
                return [_ack(msg, command, A.MAV_RESULT_FAILED)]
            first = _int(p[0])
            if 1 <= first < len(self.server.items):
                self.server.current_seq = first
            return self._set_mode(msg, command, MODE_AUTO)
        if command == A.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p[1]) and 0 < p[1] <= MAX_SPEED_MPS):
                return [_ack(msg, command, A.MAV_RESULT_DENIED)]
            r.set_speed(float(p[1]))
            self.params["WPNAV_SPEED"][0] = float(p[1]) * 100.0
            return [_ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        if command == A.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and _int(p[0]) == 1:
            self._reboots.insert(0, self.time_s)  # at the next step, after the ACK went out
            return [_ack(msg, command, A.MAV_RESULT_ACCEPTED)]
        return [_ack(msg, command, A.MAV_RESULT_UNSUPPORTED)]

    def _set_mode(self, msg, command: int, mode: int) -> list:
        ok, text = self.runner.set_mode(mode)
        out = [_ack(msg, command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)]
        if not ok:
            out.append(_status(text, mavlink.MAV_SEVERITY_WARNING))
        self._pending.append(self._heartbeat())
        return out

    def _one_shot(self, msg_id: int):
        A = mavlink
        if msg_id == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        names = {getattr(A, "MAVLINK_MSG_ID_" + n): n for n in STREAM_DEFAULT_HZ}
        name = names.get(msg_id)
        return None if name is None else self._build(name)

    def _stream_name(self, msg_id) -> str | None:
        if not math.isfinite(msg_id):
            return None
        msg_id = int(msg_id)
        for name in STREAM_DEFAULT_HZ:
            if getattr(mavlink, "MAVLINK_MSG_ID_" + name) == msg_id:
                return name
        return None

    def _on_set_mode(self, msg) -> list:
        if not (msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return [_ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAV_RESULT_DENIED)]
        return self._set_mode(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, int(msg.custom_mode))

    def _on_request_data_stream(self, msg) -> list:
        groups = list(_DATA_STREAMS) if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL \
            else [msg.req_stream_id]
        for g in groups:
            for name in _DATA_STREAMS.get(g, ()):
                if msg.start_stop == 0 or msg.req_message_rate == 0:
                    self.intervals[name] = None
                else:
                    self.intervals[name] = 1.0 / float(msg.req_message_rate)
                self._next_due[name] = self.time_s
        return []

    def _on_param_request_list(self, msg) -> list:
        return [self._param_value(n) for n in self._param_names]

    def _on_param_request_read(self, msg) -> list:
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                return []
            name = self._param_names[msg.param_index]
        return [self._param_value(name)] if name in self.params else []

    def _on_param_set(self, msg) -> list:
        name = _param_name(msg.param_id)
        if name not in self.params or not math.isfinite(msg.param_value):
            return []
        self._set_param(name, float(msg.param_value))
        return [self._param_value(name)]   # the value now in force (unchanged if refused)

    def _on_timesync(self, msg) -> list:
        if msg.tc1 != 0:
            return []
        return [mavlink.MAVLink_timesync_message(int(self.runner.boot_time_s * 1e9), msg.ts1)]

    # ------------------------------------------------------------------ truth

    def _route_en_m(self) -> np.ndarray:
        pts = [self.frame.to_en_m(it.lat_deg, it.lon_deg)[0] for it in self.server.items
               if it.command == mavlink.MAV_CMD_NAV_WAYPOINT and not (it.lat_deg == 0 and it.lon_deg == 0)]
        return np.array(pts).reshape(-1, 2)

    def truth_document(self) -> dict:
        """Ground truth for scoring (never sent over MAVLink): cycles and the current on a grid."""
        cfg = self.config
        pts = self.route_en_m
        if len(pts) == 0:
            pts = np.zeros((1, 2))
        lo = pts.min(axis=0) - cfg.truth_margin_m
        hi = pts.max(axis=0) + cfg.truth_margin_m
        n = int(cfg.truth_grid_n)
        ge = np.linspace(lo[0], hi[0], n)
        gn = np.linspace(lo[1], hi[1], n)
        E, N = np.meshgrid(ge, gn)  # rows: north index, columns: east index
        w = self.flow.velocity(np.column_stack([E.ravel(), N.ravel()])).reshape(n, n, 2)
        lat, lon = self.frame.to_latlon(np.column_stack([E.ravel(), N.ravel()]))
        params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.flow).items()
                  if not k.startswith("_")} if hasattr(self.flow, "__dataclass_fields__") else {}
        cycles = []
        for c in self.runner.cycles:
            cycles.append({k: v for k, v in c.items() if not k.startswith("_")})
        conf = {k: v for k, v in asdict(cfg).items() if k != "mission_items"}
        conf["reboot_at_s"] = list(cfg.reboot_at_s)
        conf["silence_at_s"] = list(cfg.silence_at_s)
        return {
            "format": "driftnav-sim-truth",
            "version": 1,
            "frame": "ENU metres about origin; *_en_m = [east_m, north_m]; times in simulated "
                     "seconds since start (boot time = sim time - last reboot before it)",
            "origin": {"lat_deg": self.frame.lat0_deg, "lon_deg": self.frame.lon0_deg},
            "flow": {"name": cfg.flow, "type": type(self.flow).__name__,
                     "params": _jsonable(params)},
            "seed": cfg.seed,
            "nav": cfg.nav,
            "config": _jsonable(conf),
            "physics_dt_s": self.runner.dt_s,
            "epoch_unix_s": cfg.epoch_unix_s,
            "route_en_m": [_pt(p) for p in self.route_en_m],
            "reboots_s": [_r(t) for t in self.reboots_done],
            "silences_s": [[_r(t), _r(t + cfg.silence_s)] for t in sorted(cfg.silence_at_s)],
            "grid": {
                "east_m": [_r(x) for x in ge],
                "north_m": [_r(y) for y in gn],
                "lat_deg": np.round(lat.reshape(n, n), 9).tolist(),
                "lon_deg": np.round(lon.reshape(n, n), 9).tolist(),
                "east_mps": np.round(w[:, :, 0], 9).tolist(),
                "north_mps": np.round(w[:, :, 1], 9).tolist(),
            },
            "cycles": cycles,
            "cycles_done": self.runner.cycles_done,
            "sim_time_s": _r(self.time_s),
            "finished": self.finished,
            "stop_reason": self.stop_reason,
        }

    def write_truth(self, path) -> None:
        """Write the truth JSON atomically (a kill leaves the previous complete file)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.truth_document(), separators=(",", ":")), encoding="utf-8")
        os.replace(tmp, path)
        self.truth_dirty = False

    # ------------------------------------------------------------------ the socket loop

    def in_silence(self) -> bool:
        """Whether the link is down now (a `silence_at_s` window)."""
        t = self.time_s
        return any(t0 <= t < t0 + self.config.silence_s for t0 in self.config.silence_at_s)

    def run(self, transport, truth_path=None, should_stop=lambda: False) -> str:
        """Serve `transport` until a stop condition; paces sim time at `speedup` x wall time."""
        speed = float(self.config.speedup)
        wall0 = time.monotonic()
        sim0 = self.time_s
        fds = transport.filenos()
        behind_warned = False
        if truth_path is not None:
            self.write_truth(truth_path)
        while not self.finished and not should_stop():
            now = time.monotonic()
            target = sim0 + (now - wall0) * speed
            out = self.advance_to(target, wall_s=now, max_steps=50)  # bounded bursts when catching up
            silent = self.in_silence()
            if silent != getattr(transport, "silent", False):
                transport.silent = silent
                log.warning("t=%9.1f s  link %s", self.time_s, "down (silence)" if silent else "back up")
            if out:
                transport.send(out)
            for msg in transport.receive():
                try:
                    replies = self.handle(msg, wall_s=time.monotonic())
                except Exception:  # a peer must never stop the autopilot
                    log.exception("ignoring %s that could not be handled", msg.get_type())
                    continue
                if replies:
                    transport.send(replies)
            if truth_path is not None and self.truth_dirty:
                self.write_truth(truth_path)
            lag_wall_s = (target - self.time_s) / speed
            if lag_wall_s > 2.0 and not behind_warned:
                log.warning("simulation runs %.1f s (wall) behind the requested speedup", lag_wall_s)
                behind_warned = True
            if self.next_step_s() <= target:
                continue  # catching up: no sleep
            wait = (self.next_step_s() - sim0) / speed - (time.monotonic() - wall0)
            deadline = self.server.next_deadline_s
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
            wait = min(max(wait, 0.0), 0.05)
            if fds:
                select.select(fds, [], [], wait)
            elif wait > 0:
                time.sleep(wait)
        transport.send(self.advance_to(self.time_s, wall_s=time.monotonic()))
        if self.stop_reason is None:
            self.stop_reason = "stopped"
        if truth_path is not None:
            self.write_truth(truth_path)
        return self.stop_reason


def _int(x) -> int:
    """A command parameter as an int; -1 for NaN, infinities and absurd values."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return -1
    if not math.isfinite(x) or abs(x) > 2**31:
        return -1
    return int(round(x))


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def load_config_mission(path, config: SimConfig, origin_given: bool) -> SimConfig:
    """Config with the mission file's items; its home becomes the origin unless one was given."""
    items = load_mission(path)
    if not items:
        raise ValueError(f"{path}: no mission items")
    home = items[0]
    if not origin_given:
        ref = home if (home.lat_deg, home.lon_deg) != (0.0, 0.0) else next(
            (it for it in items[1:] if (it.lat_deg, it.lon_deg) != (0.0, 0.0)), None)
        if ref is None:
            raise ValueError(f"{path}: no item with a position to take the origin from")
        config = replace(config, origin_lat_deg=float(ref.lat_deg), origin_lon_deg=float(ref.lon_deg))
    return replace(config, mission_items=items)
