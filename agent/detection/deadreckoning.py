"""The detector's own dead reckoning: ATTITUDE heading times a speed through the water.

Heading: ATTITUDE yaw (east = sin, north = cos), the midpoint heading of each step, integrated
only while the vehicle is submerged (or, with no depth at all, while DIVING). The track keeps
the time spent along each heading (a unit-speed track), so the speed can be chosen when the
dive ends. A step across an outage of the link or the agent (the boot clock went on, no
ATTITUDE came) is integrated along the last heading: the vehicle is assumed to have held its
course and speed meanwhile, which is what a vehicle on a leg to its next waypoint does.

Speed, never a ground speed (LOCAL_POSITION_NED velocity and ArduSub's VFR_HUD.airspeed are
GPS-aided ground speeds, and contain the current the drift is meant to measure), in order:
1. "dvl": VISION_POSITION_DELTA, the message ArduSub's DVL integrations send (BlueOS's Water
   Linked DVL extension by default: the DVL's velocity times the report interval, body frame,
   metres, over `time_delta_usec`): its horizontal length over the interval is the speed; or
   VISION_SPEED_ESTIMATE (the extension's other mode: the velocity itself). A
   bottom-tracking DVL measures over the ground, like GPS: use this only for a DVL in water
   track (or when the DVL has no bottom lock and reports water-relative velocity).
2. "throttle": `throttle_speed_map` applied to VFR_HUD.throttle or a SERVO_OUTPUT_RAW channel;
   it is 0 when the vehicle is not propelled (e.g. rising at the end of a leg). On ArduSub,
   VFR_HUD.throttle is the vertical (heave) thrust, so map the forward thruster's servo.
3. "speed_mps": the user's speed.  4. "nominal": `nominal_speed_mps`, flagged unknown.
"""

from __future__ import annotations

import math

import numpy as np

from agent.detection.config import DetectorConfig

MAX_WATER_SPEED_MPS = 20.0
ROW_WIDTH = 6            # t, unit east, unit north, rate east, rate north, yaw


def _wrap_half(a: float, b: float) -> float:
    """Heading midway from a to b, the short way round."""
    return a + ((b - a + math.pi) % (2 * math.pi) - math.pi) / 2


class OwnDeadReckoning:
    """A unit-speed heading track since the DR restart point, and the speed samples to scale it."""

    def __init__(self) -> None:
        self.cursor_s: float | None = None
        self.yaw: float | None = None
        self.moving = False
        self._u = (0.0, 0.0)
        self.rows: list[tuple[float, ...]] = []
        self.dvl: list[tuple[float, float]] = []        # (clock s, speed m/s)
        self.throttle: list[tuple[float, float]] = []   # (clock s, raw throttle value)

    # ---------------------------------------------------------------- heading
    def rate(self) -> tuple[float, float]:
        if self.yaw is None or not self.moving:
            return (0.0, 0.0)
        return (math.sin(self.yaw), math.cos(self.yaw))

    def restart(self, t0: float) -> None:
        """Restart at the DR restart point (a fix at t0); keep one speed sample before it."""
        self._u = (0.0, 0.0)
        self.cursor_s = t0 if self.cursor_s is None else max(self.cursor_s, t0)
        self.rows = [(t0, 0.0, 0.0, *self.rate(), math.nan if self.yaw is None else self.yaw)]
        for samples in (self.dvl, self.throttle):
            k = len(samples) - 1
            while k >= 0 and samples[k][0] > t0:
                k -= 1
            if k > 0:
                del samples[:k]

    def forget_track(self) -> None:
        """Drop the track (no DR restart point); heading and speed samples stay."""
        self._u = (0.0, 0.0)
        self.rows = []

    def attitude(self, t: float, yaw: float, moving_next: bool, bridge: bool) -> None:
        """A heading sample at t. `bridge`: the step since the last one spans an outage."""
        cursor = self.cursor_s
        if self.yaw is not None and self.moving and cursor is not None and t > cursor:
            mid = self.yaw if bridge else _wrap_half(self.yaw, yaw)
            dt = t - cursor
            self._u = (self._u[0] + dt * math.sin(mid), self._u[1] + dt * math.cos(mid))
        self.cursor_s = t if cursor is None else max(cursor, t)
        self.yaw = yaw
        self.moving = moving_next
        if self.rows and t > self.rows[-1][0]:
            self.rows.append((t, *self._u, *self.rate(), yaw))

    def moving_since_restart(self) -> None:
        """Re-integrate as if submerged since the restart point: a dive noticed only by the
        fixes stopping, with no depth known, began (best guess) at the last fix."""
        rows = self.rows
        yaws = [r[5] for r in rows]
        if not math.isfinite(yaws[0]) and len(rows) > 1:
            yaws[0] = yaws[1]
        u = (0.0, 0.0)
        new = []
        for k, r in enumerate(rows):
            if k and math.isfinite(yaws[k - 1]) and math.isfinite(yaws[k]):
                mid = _wrap_half(yaws[k - 1], yaws[k])
                dt = r[0] - rows[k - 1][0]
                u = (u[0] + dt * math.sin(mid), u[1] + dt * math.cos(mid))
            rate = (math.sin(yaws[k]), math.cos(yaws[k])) if math.isfinite(yaws[k]) else (0.0, 0.0)
            new.append((r[0], *u, *rate, r[5]))
        self.rows = new
        self._u = u
        self.moving = True

    # ---------------------------------------------------------------- speed
    def dvl_delta(self, t: float, dx_m: float, dy_m: float, dt_us: float) -> None:
        """A VISION_POSITION_DELTA at clock time t."""
        if math.isfinite(dx_m) and math.isfinite(dy_m) and math.isfinite(dt_us) and dt_us > 0:
            self.dvl_speed(t, math.hypot(dx_m, dy_m) / (dt_us / 1e6))

    def dvl_speed(self, t: float, speed_mps: float) -> None:
        """A DVL's horizontal speed at clock time t (VISION_SPEED_ESTIMATE, or from a delta)."""
        if math.isfinite(speed_mps) and 0.0 <= speed_mps < MAX_WATER_SPEED_MPS and (not self.dvl or t > self.dvl[-1][0]):
            self.dvl.append((t, speed_mps))

    def throttle_sample(self, t: float, value: float) -> None:
        if math.isfinite(value) and (not self.throttle or t > self.throttle[-1][0]):
            self.throttle.append((t, value))

    def _choose(self, config: DetectorConfig, t0: float, ts: float) -> str:
        seen = lambda s: any(t0 <= t <= ts for t, _ in s)
        order = ("dvl", "throttle", "speed_mps", "nominal")
        if config.speed_source != "auto":
            order = order[order.index(config.speed_source):]
        for name in order:
            if name == "dvl" and seen(self.dvl):
                return name
            if name == "throttle" and config.throttle_speed_map is not None and seen(self.throttle):
                return name
            if name == "speed_mps" and config.speed_mps is not None:
                return name
        return "nominal"

    def _speeds(self, source: str, config: DetectorConfig, mid_s: np.ndarray) -> np.ndarray:
        if source in ("dvl", "throttle"):
            s = np.asarray(self.dvl if source == "dvl" else self.throttle, dtype=np.float64).reshape(-1, 2)
            v = s[:, 1]
            if source == "throttle":
                table = np.asarray(config.throttle_speed_map, dtype=np.float64)
                v = np.interp(v, table[:, 0], table[:, 1])
            return np.interp(mid_s, s[:, 0], v)
        speed = config.speed_mps if source == "speed_mps" else config.nominal_speed_mps
        return np.full(len(mid_s), float(speed))

    def track(self, t0: float, p0: np.ndarray, ts: float, config: DetectorConfig):
        """(times, dr_en_m, sample_times, speed_source, mean_speed_mps) from t0 to ts, or a reason."""
        o = np.asarray(self.rows, dtype=np.float64).reshape(-1, ROW_WIDTH)
        o = o[o[:, 0] <= ts]
        if len(o) == 0 or o[0, 0] != t0:
            return "no own DR since the dive start"
        t = o[:, 0]
        inside = (t > t0) & (t < ts)
        end = o[-1, 1:3] + o[-1, 3:5] * (ts - o[-1, 0])
        unit = np.vstack([np.zeros(2), o[inside, 1:3], end])     # time spent moving along each heading
        times = np.concatenate([[t0], t[inside], [ts]])
        source = self._choose(config, t0, ts)
        speed = self._speeds(source, config, 0.5 * (times[1:] + times[:-1]))
        steps = np.diff(unit, axis=0)
        rel = np.vstack([np.zeros(2), np.cumsum(steps * speed[:, None], axis=0)])
        moved = np.hypot(*steps.T)
        mean = float(np.sum(moved * speed) / np.sum(moved)) if np.sum(moved) > 0 else float(np.mean(speed))
        return times, p0 + rel, np.concatenate([t, [ts]]), source, mean
