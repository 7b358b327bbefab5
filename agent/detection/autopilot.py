"""The autopilot's own track: LOCAL_POSITION_NED samples, read in the autopilot's convention.

LOCAL_POSITION_NED is x = north, y = east from the EKF origin (GPS_GLOBAL_ORIGIN), measured
the autopilot's way (`agent.core.geo.autopilot_ned`): ArduPilot's equirectangular sphere,
PX4's azimuthal equidistant projection. Samples are kept raw and taken to lat/lon and into
the agent's frame only when a cycle is built, so the frame and the convention may be learnt
after the samples arrive.

The autopilot may reset its estimate to GPS at the first 3-D fix, so samples stamped at or
after that fix are never used: the track is carried on with the last sample's velocity to the
cut (that fix, or the first surface depth reading), and held from there to the surfacing fix.
A pause of the stream while the EKF still says it aids horizontal position is bridged like a
link outage (the autopilot kept dead reckoning; its next sample is as good).
"""

from __future__ import annotations

import numpy as np

from agent.core.geo import LocalFrame

ROW_WIDTH = 5            # t, north, east, v_north, v_east


def _value_at(t: np.ndarray, x: np.ndarray, v: np.ndarray, tq: float) -> np.ndarray:
    """x at time tq: linear between samples, carried on with the last sample's velocity past the end."""
    i = int(np.searchsorted(t, tq, side="right")) - 1
    if i < 0:
        return x[0] - v[0] * (t[0] - tq)
    if t[i] == tq or i + 1 == len(t):
        return x[i] + v[i] * (tq - t[i])
    a = (tq - t[i]) / (t[i + 1] - t[i])
    return (1.0 - a) * x[i] + a * x[i + 1]


class AutopilotTrack:
    """LOCAL_POSITION_NED samples since (one before) the DR restart point."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float, float, float, float]] = []
        self.rx_s: float | None = None           # clock time of the latest sample
        self.pauses: list[tuple[float, float]] = []
        self.paused_since_s: float | None = None

    def add(self, t: float, north: float, east: float, vn: float, ve: float, rx_s: float) -> None:
        if self.paused_since_s is not None:
            self.pauses.append((self.paused_since_s, t))
            self.paused_since_s = None
        self.samples.append((t, north, east, vn, ve))
        self.rx_s = rx_s

    def pause(self) -> None:
        """The stream stopped while the EKF aids: bridge from the last sample to the next."""
        if self.paused_since_s is None and self.samples:
            self.paused_since_s = self.samples[-1][0]

    def restart(self, t0: float) -> None:
        """Keep one sample at or before t0 to interpolate the start; forget older pauses."""
        k = len(self.samples) - 1
        while k >= 0 and self.samples[k][0] > t0:
            k -= 1
        if k > 0:
            del self.samples[:k]
        self.pauses = []
        self.paused_since_s = None

    def forget(self) -> None:
        self.__init__()

    def ready(self, t0: float, now_s: float, timeout_s: float) -> bool:
        """Streams, and has a sample within `timeout_s` before t0 (after `restart(t0)`)."""
        return (bool(self.samples) and t0 - timeout_s <= self.samples[0][0] <= t0
                and self.rx_s is not None and now_s - self.rx_s <= timeout_s)

    def bridged_s(self, a: np.ndarray, b: np.ndarray, cut: float) -> np.ndarray:
        """Seconds of bridged pause inside each interval [a_i, b_i]: pauses that ended with a
        sample before the cut (one after it may have fused the fix)."""
        out = np.zeros(len(a))
        for t0, t1 in self.pauses:
            if t1 < cut:
                out += np.clip(np.minimum(b, t1) - np.maximum(a, t0), 0.0, None)
        return out

    def unresolved_pause(self, cut: float) -> bool:
        """The stream paused and no sample came back before the cut."""
        return self.paused_since_s is not None or any(t1 >= cut for _, t1 in self.pauses)

    def track(self, t0: float, p0: np.ndarray, ts: float, cut: float, ned, frame: LocalFrame):
        """(times, dr_en_m, sample_times) from t0 to ts in `frame`, or the reason there is none.

        `ned` is the autopilot's convention about its EKF origin (None: unknown yet).
        """
        a = np.asarray(self.samples, dtype=np.float64).reshape(-1, ROW_WIDTH)
        a = a[a[:, 0] < cut]       # a sample stamped with the fix time may already have fused it
        if ned is None or len(a) == 0 or a[0, 0] > t0:
            return "no LOCAL_POSITION_NED sample at the dive start"
        t = a[:, 0]
        lat, lon = ned.to_latlon(a[:, 1], a[:, 2])
        q = frame.to_en_m(lat, lon)
        v = a[:, [4, 3]]
        q0 = _value_at(t, q, v, t0)
        inside = (t > t0) & (t < ts)
        # carried on to the cut, then held: from there on the vehicle is at the surface
        rel = np.vstack([np.zeros(2), q[inside] - q0, _value_at(t, q, v, cut) - q0])
        times = np.concatenate([[t0], t[inside], [ts]])
        sample_times = np.concatenate([t[t <= t0][-1:], t[t > t0], [cut]])
        return times, p0 + rel, sample_times
