"""The simulated autopilot: an underwater vehicle that speaks MAVLink like ArduSub, on a simulated clock.

Layers, innermost first:
- `sim.vehicle` (physics), `sim.gps` (receiver), `sim.ekf` (navigation filter) and
  `sim.runner.MissionRunner` (mission, dives, truth): pure, no sockets, no clocks.
- `Autopilot` (this module, pure too): the MAVLink face. `step(sim_dt, wall_s)` advances the
  runner in whole physics steps and returns the messages due (telemetry streams from
  `sim.telemetry`, STATUSTEXT on events, mission-protocol re-requests); `handle(msg, wall_s)`
  (`sim.commands`) answers one received message.
- `sim.loop.run`: the socket loop; paces sim time against wall time by `speedup` and writes
  the truth JSON at every cycle event.

Rules
-----
- Determinism: wall-clock pacing only decides how many steps run per loop and which telemetry
  samples go out, so the truth JSON is identical for identical options. Link faults draw
  from their own generator.
- Geometry: the physics and the truth are WGS84 tangent-plane metres about the origin
  (`sim.geodesy`); mission items are placed with it; what the autopilot reports follows its
  own convention (`sim.navframe`, chosen by `autopilot`), as the real one does.
- Message times: `time_boot_ms` is simulated boot time; GPS `time_usec` is Unix time
  (`epoch_unix_s` + simulated time) once the receiver has had a fix since boot, else boot time.
- Telemetry rates are sim-time rates (`STREAM_DEFAULT_HZ`, changed by SET_MESSAGE_INTERVAL /
  REQUEST_DATA_STREAM). `speedup` starts at the configured one; a PARAM_SET of SIM_SPEEDUP (as
  on ArduPilot SITL) changes the pace while running. At high speedup a stream is thinned so its
  wall rate stays at most `max_wall_hz` (position, GPS and attitude streams) or half that (the
  rest): its sim-time interval is max(requested, speedup / cap). At 1000x with the default cap
  of 200 Hz the agent sees a DR sample every 5 s of sim time. Events (STATUSTEXT,
  MISSION_ITEM_REACHED, the fix at surfacing and the last DR sample before it) and replies are
  never thinned.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, replace

import numpy as np

from agent.core.mavlink import mavlink
from agent.core.plans import MissionItem, home_item, waypoint_item
from sim.commands import CommandHandlers
from sim.config import (DEFAULT_ORIGIN, FIRMWARE_VERSION, MODE_AUTO, MODE_GUIDED, SimConfig,
                        make_flow)
from sim.ekf import EKF_AIDED, EKF_CONST_POS, EKF_DEGRADED, EKF_GPS_GLITCH, EKF_STOPPED_AIDING
from sim.events import Event
from sim.geodesy import TruthFrame
from sim.loop import run, write_truth
from sim.mission_server import MissionFaults, MissionServer
from sim.navframe import nav_frame
from sim.runner import MissionRunner
from sim.telemetry import DVL_HZ, FAST_STREAMS, STREAM_DEFAULT_HZ, TelemetryEncoders, statustext
from sim.vehicle import square_route

__all__ = ["Autopilot", "SimConfig", "DEFAULT_ORIGIN", "EKF_AIDED", "EKF_CONST_POS", "EKF_DEGRADED",
           "EKF_GPS_GLITCH", "EKF_STOPPED_AIDING", "MODE_AUTO", "MODE_GUIDED", "default_route"]

log = logging.getLogger("sim")
MISSION_SERVER_STREAM = 0x4D15   # second seed word of the mission server's fault generator
MAX_STEPS_PER_CALL = 100000
STOP_GRACE_S = 60.0


def default_route(frame: TruthFrame, square_m: float, depth_m: float) -> list[MissionItem]:
    """Home at the origin plus four NAV_WAYPOINTs on a square about it (counter-clockwise from SW)."""
    corners = square_route(square_m, (0.0, 0.0))
    lat, lon = frame.to_latlon(corners)
    items = [home_item(frame.lat0_deg, frame.lon0_deg, 0.0)]
    for k in range(len(corners)):
        items.append(waypoint_item(k + 1, float(lat[k]), float(lon[k]), -float(depth_m)))
    return items


def _r(x) -> float:
    return float(round(float(x), 6))


def _pt(p) -> list[float]:
    return [_r(p[0]), _r(p[1])]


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
    if hasattr(obj, "__dataclass_fields__"):
        return {"type": type(obj).__name__, **_jsonable(_params(obj))}
    return obj


def _params(flow) -> dict:
    if not hasattr(flow, "__dataclass_fields__"):
        return {}
    return {k: getattr(flow, k) for k in flow.__dataclass_fields__ if not k.startswith("_")}


class Autopilot(TelemetryEncoders, CommandHandlers):
    """The simulated autopilot's MAVLink behaviour on a simulated clock (module docstring)."""

    SYSTEM_ID = 1
    COMPONENT_ID = 1

    def __init__(self, config: SimConfig):
        self.config = config
        self.speedup = float(config.speedup)     # SIM_SPEEDUP may change it while running
        items = config.mission_items
        self.frame = TruthFrame(config.origin_lat_deg, config.origin_lon_deg)
        self.nav = nav_frame(config.autopilot, config.origin_lat_deg, config.origin_lon_deg)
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
                                    rng=np.random.default_rng([int(config.seed), MISSION_SERVER_STREAM]))
        self.server.items = [self.server.items[0]] + [replace(it, seq=k)
                                                      for k, it in enumerate(items[1:], 1)]
        self.server.current_seq = 1 if len(self.server.items) > 1 else 0
        self.runner = MissionRunner(config, self.flow, self.frame, self.server, start_en_m)
        self.route_en_m = self._route_en_m()
        self.runner.intended_en_m = self.route_en_m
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
        self._dvl_last = (0.0, 0.0)   # (time, heading) of the previous DVL report
        self._reset_streams()
        self._pending.append(statustext(f"ArduSub V{'.'.join(map(str, FIRMWARE_VERSION))} (driftnav sim)"))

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

    def step(self, sim_dt: float, wall_s: float | None = None, max_steps: int = MAX_STEPS_PER_CALL) -> list:
        """Advance the simulated clock by sim_dt; return the messages that fell due."""
        self._clock_s += max(0.0, float(sim_dt))
        return self.advance_to(self._clock_s, wall_s, max_steps)

    def advance_to(self, target_s: float, wall_s: float | None = None,
                   max_steps: int = MAX_STEPS_PER_CALL) -> list:
        """Run whole physics steps up to target_s (at most max_steps); return due messages."""
        self._clock_s = max(self._clock_s, target_s)
        if wall_s is None:
            wall_s = self.time_s / self.speedup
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
            grace = min(STOP_GRACE_S, max(0.0, cfg.surface_s - 2.0 * r.dt_s))  # stop before the next dive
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
                    out.append(self._local_ned(self.boot_ms, r.vehicle.dr_en_m, r.gps.velocity_en_mps))
            elif e.kind == "origin":
                out.append(self._gps_global_origin())
                out.append(self._home_position())
            elif e.kind in ("cycle", "dive", "surfaced"):
                self.truth_dirty = True
            elif e.kind in ("autostart", "complete"):
                out.append(self._heartbeat())
                out.append(self._mission_current())
            if e.text:
                out.append(statustext(e.text, e.severity))
                log.info("t=%9.1f s  %s", e.time_s, e.text)
        return out

    # ------------------------------------------------------------------ streams

    def _reset_streams(self) -> None:
        self.intervals: dict[str, float | None] = {
            name: (1.0 / hz if hz > 0 else None) for name, hz in STREAM_DEFAULT_HZ.items()}
        if self.config.dvl:
            self.intervals["VISION_POSITION_DELTA"] = 1.0 / DVL_HZ
        self._next_due = {name: self.time_s for name in STREAM_DEFAULT_HZ}

    def effective_interval_s(self, name: str) -> float | None:
        """Sim-time interval a stream actually gets: requested, thinned to the wall-rate cap."""
        iv = self.intervals.get(name)
        if iv is None:
            return None
        cap = self.config.max_wall_hz if name in FAST_STREAMS else 0.5 * self.config.max_wall_hz
        return max(iv, self.speedup / cap)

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
        grid_time_s = self.runner.last_cycle_fix_s or 0.0
        pts_grid = np.column_stack([E.ravel(), N.ravel()])
        w = self.flow.velocity(pts_grid, grid_time_s).reshape(n, n, 2)
        lat, lon = self.frame.to_latlon(pts_grid)
        params = _params(self.flow)
        steady = bool(getattr(self.flow, "steady", True))
        cycles = []
        for c in self.runner.cycles:
            rec = {k: v for k, v in c.items() if not k.startswith("_")}
            if not steady and rec.get("first_fix_time_s") is not None:   # the field as it was at this fix
                wc = self.flow.velocity(pts_grid, rec["first_fix_time_s"]).reshape(n, n, 2)
                rec["grid_at_fix"] = {"east_mps": np.round(wc[:, :, 0], 9).tolist(),
                                      "north_mps": np.round(wc[:, :, 1], 9).tolist()}
            cycles.append(rec)
        conf = {k: v for k, v in asdict(cfg).items() if k != "mission_items"}
        conf["reboot_at_s"] = list(cfg.reboot_at_s)
        conf["silence_at_s"] = list(cfg.silence_at_s)
        return {
            "format": "driftnav-sim-truth",
            "version": 1,
            "frame": "WGS84 tangent-plane ENU metres about origin; *_en_m = [east_m, north_m]; "
                     "times in simulated seconds since start (boot time = sim time - last reboot "
                     "before it); grid current at grid.time_s (the last cycle's first fix), and for "
                     "a flow that changes in time at each cycle's first fix (cycles[].grid_at_fix)",
            "origin": {"lat_deg": self.frame.lat0_deg, "lon_deg": self.frame.lon0_deg},
            "flow": {"name": cfg.flow, "type": type(self.flow).__name__,
                     "params": _jsonable(params)},
            "seed": cfg.seed,
            "nav": cfg.nav,
            "autopilot": cfg.autopilot,
            "steady": steady,
            "config": _jsonable(conf),
            "physics_dt_s": self.runner.dt_s,
            "epoch_unix_s": cfg.epoch_unix_s,
            "route_en_m": [_pt(p) for p in self.route_en_m],
            "reboots_s": [_r(t) for t in self.reboots_done],
            "silences_s": [[_r(t), _r(t + cfg.silence_s)] for t in sorted(cfg.silence_at_s)],
            "grid": {
                "time_s": _r(grid_time_s),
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
        """Write the truth JSON atomically (`sim.loop.write_truth`)."""
        write_truth(self, path)

    def run(self, transport, truth_path=None, should_stop=lambda: False) -> str:
        """Serve `transport` until a stop condition (`sim.loop.run`)."""
        return run(self, transport, truth_path, should_stop)

    def in_silence(self) -> bool:
        """Whether the link is down now (a `silence_at_s` window)."""
        t = self.time_s
        return any(t0 <= t < t0 + self.config.silence_s for t0 in self.config.silence_at_s)
