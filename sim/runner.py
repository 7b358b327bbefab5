"""The vehicle behind the autopilot on a simulated clock: the mission, the dives, the truth.

`MissionRunner` is pure (no sockets, no clocks). Physics comes from `sim.vehicle.Vehicle`
(RK4 truth in the current, dead reckoning with the water-relative velocity); the runner adds
what an autopilot with a surface GPS does around it: the mission (dive, navigate by DR,
surface within the acceptance radius, wait for a fix, stay `surface_s`, continue, loop), the
depth profile, the GPS receiver (`sim.gps`), the navigation filter (`sim.ekf`), arming and
modes. `step()` advances one physics step and returns `Event`s; it records the ground truth
of every cycle (dive to first fix) in `cycles`, in truth-frame metres (`sim.geodesy`).

Determinism: fixed physics steps, events on that grid (or on an exactly solved arrival time),
every random draw from one generator seeded by `seed`, in simulation order.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np

from agent.core.mavlink import mavlink
from sim.config import MAX_SPEED_MPS, MODE_AUTO, MODE_MANUAL, MODE_SURFACE, SUB_MODES, FIRMWARE_VERSION, SimConfig
from sim.ekf import Ekf
from sim.events import Event
from sim.geodesy import TruthFrame
from sim.gps import GPS_DEPTH_M, Fix, GpsReceiver
from sim.vehicle import Vehicle, VehicleConfig

BUOYANT_ASCENT_MPS = 0.1     # a disarmed vehicle floats up
MAX_FIXES_RECORDED = 20      # per surfacing, in the truth JSON
TRACK_SAMPLE_S = 120.0       # truth/DR track samples in the truth JSON
TIME_EPS_S = 1e-9


def _r(x) -> float:
    return float(round(float(x), 6))


def _pt(p) -> list[float]:
    return [_r(p[0]), _r(p[1])]


class MissionRunner:
    """The vehicle behind the autopilot, on a simulated clock (module docstring).

    `mission` is any object with `items` (item 0 = home), `current_seq` and `version`; the
    runner reads the item to fly when a dive starts and advances `current_seq` on arrival.
    """

    def __init__(self, config: SimConfig, flow, frame: TruthFrame, mission,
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
        self.intended_en_m: np.ndarray | None = None   # the operator's route (seq 0 = home), for the baseline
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
        self.gps = GpsReceiver(config.first_fix_delay_s, config.bad_fix_prob,
                               config.gps_glitch_prob, self.rng)
        self.pre_fix_dr = None            # (time, DR, velocity, aided) just before the first fix
        self.prev_time_s = 0.0
        self.ekf = Ekf(config.nav, config.origin_delay_s)
        self.ekf.est_en_m = self.vehicle.dr_en_m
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
        self.ekf.reboot()
        self.gps.fix_since_boot = False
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

    def _uncompensated_arrival(self, seq: int) -> np.ndarray | None:
        """Where a copy of the vehicle steering straight at intended waypoint `seq` from here and
        now would surface: the baseline that shows what compensation bought (None: no such waypoint)."""
        route = self.intended_en_m
        if route is None or not 0 < seq < len(route):
            return None
        shadow = copy.deepcopy(self.vehicle)
        shadow.run_leg(np.asarray(route[seq], dtype=np.float64))
        return shadow.true_en_m

    def _following_seq(self, seq: int) -> int | None:
        n = len(self.mission.items)
        if seq + 1 < n:
            return seq + 1
        return 1 if (self.config.loop and n > 1) else None

    # ------------------------------------------------------------------ GPS and EKF

    def _gps(self, ev: list[Event]) -> None:
        veh = self.vehicle
        if self.depth_m > GPS_DEPTH_M or self.phase == "transit":
            self.gps.submerge()  # the antenna goes under as the vehicle pitches down to dive
            return
        true = veh.true_en_m
        ground_v = self.water_v + np.asarray(self.flow.velocity(true, self.time_s)[0])
        fix = self.gps.update(self.time_s, veh.gps_fix, true, ground_v)
        if fix is None:
            return
        dr_before = veh.dr_en_m
        if fix.first:
            self.pre_fix_dr = (self.prev_time_s, dr_before, self.ekf.est_v.copy(), self.ekf.aided)
        if not fix.glitch:
            veh.reset_dr(fix.en_m)
        o = self._open if self._open is not None else self._surface_rec
        if o is not None and o.get("surface_time_s") is not None:
            fixes = o.setdefault("fixes", [])
            if len(fixes) < MAX_FIXES_RECORDED:
                fixes.append({"time_s": _r(fix.time_s), "fix_en_m": _pt(fix.en_m),
                              "true_en_m": _pt(true), "hdop": _r(fix.hdop), "sats": fix.sats,
                              "bad": fix.bad, "glitch": fix.glitch})
            if fix.first:
                self._close_cycle(fix, dr_before, ev)
        if fix.first:
            ev.append(Event("fix", fix.time_s, f"GPS: 3D fix, HDOP {fix.hdop:.1f}, {fix.sats} satellites"))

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
        ev += self.ekf.update(self.time_s, self.boot_s, self.gps, self.vehicle.dr_en_m, self.water_v)

    # ------------------------------------------------------------------ what the rest reads

    @property
    def fix(self) -> Fix | None:
        return self.gps.fix

    @property
    def last_fix(self) -> Fix | None:
        return self.gps.last_fix

    @property
    def origin_set(self) -> bool:
        return self.ekf.origin_set

    @property
    def aided(self) -> bool:
        return self.ekf.aided

    @property
    def est_en_m(self) -> np.ndarray:
        return self.ekf.est_en_m

    @property
    def est_v(self) -> np.ndarray:
        return self.ekf.est_v

    # ------------------------------------------------------------------ surface and dives

    def _surface_phases(self, ev: list[Event]) -> None:
        t = self.time_s
        if self.phase == "wait_fix" and self.fix is not None:
            self.phase = "hold"
            self.hold_until_s = self.fix.time_s + self.config.surface_s
        if self.phase == "hold" and self.propelled and t >= self.hold_until_s - TIME_EPS_S \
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
        baseline = self._uncompensated_arrival(seq)
        if baseline is not None:
            self._open["uncompensated_arrive_true_en_m"] = _pt(baseline)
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
        return max(self.dt_s, TRACK_SAMPLE_S)

    def _track(self) -> None:
        o = self._open
        if o is None:
            return
        t = self.time_s
        if t >= self._track_next_s - TIME_EPS_S and o["dr_track"][-1][0] < _r(t):
            o["true_track"].append([_r(t), *_pt(self.vehicle.true_en_m)])
            o["dr_track"].append([_r(t), *_pt(self.vehicle.dr_en_m)])
            self._track_next_s = t + self._track_dt()

    @property
    def dive_time_s(self) -> float | None:
        """When the open cycle's dive started (None between cycles)."""
        return None if self._open is None else self._open["dive_time_s"]

    @property
    def submerged(self) -> bool:
        return self.depth_m > GPS_DEPTH_M

    @property
    def boot_time_s(self) -> float:
        return self.time_s - self.boot_s
