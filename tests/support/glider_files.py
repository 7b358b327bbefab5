"""Slocum logs of simulated glider missions (`sim.gliderlogs`), as dbdreader returns them.

The Seaglider and IOOS writers are the simulator's own (`sim.gliderlogs`); the Slocum series here
uses the reader's own grid geometry, which the simulator may not import.
"""

from __future__ import annotations

import numpy as np

from sim.gliderlogs import SimMission


def to_nmea(deg) -> np.ndarray:
    """NMEA DDMM.MMMM (DDDMM.MMMM) from decimal degrees, as Slocum logs positions."""
    d = np.asarray(deg, dtype=np.float64)
    a = np.abs(d)
    whole = np.floor(a)
    return np.sign(d) * (whole * 100.0 + (a - whole) * 60.0)


def slocum_series(mission: SimMission, *, correction_on: bool, with_flag: bool, first_estimate_en_mps=(0.0, 0.0)):
    """A Slocum log of `mission` as dbdreader would return it (NMEA positions, grid-frame currents).

    Currents are in the grid of the UTM zone of the first fix for the whole mission. The
    onboard dead reckoning adds the current estimate in force (rotated to the UTM grid)
    while underwater when `correction_on`; each new estimate after a dive is `old + drift/T`
    (on) or `drift/T` (off), with T the fix-to-fix time. Returns (series dict, estimates used
    per dive in true east/north).
    """
    from agent.recording.gliders.slocum import (UNDERWATER_DEPTH_M, grid_convergence_deg, grid_to_true_en,
                                                utm_central_meridian_deg)

    frame = mission.frame
    cols = {k: ([], []) for k in ("m_gps_lat", "m_gps_lon", "m_lat", "m_lon", "m_depth", "m_water_vx", "m_water_vy",
                                  "u_use_current_correction")}

    def put(name, t, v):
        cols[name][0].extend(np.atleast_1d(t).tolist())
        cols[name][1].extend(np.atleast_1d(v).tolist())

    est_true = np.asarray(first_estimate_en_mps, dtype=np.float64)
    lat0, lon0 = frame.to_latlon(mission.dives[0].gps_meas_en_m[0])
    zone_meridian = float(utm_central_meridian_deg(lon0[0]))  # the glider keeps its first zone
    used_per_dive = []
    for d in mission.dives:
        lat, lon = frame.to_latlon(d.gps_meas_en_m)
        conv = float(grid_convergence_deg(lat[1], lon[1], zone_meridian))
        to_grid = lambda v: grid_to_true_en(v, -conv)[0]  # inverse rotation
        g = to_grid(est_true)
        put("m_water_vx", d.gps_time_s[0] - 1.0, g[0])
        put("m_water_vy", d.gps_time_s[0] - 1.0, g[1])
        put("u_use_current_correction", d.gps_time_s[0] - 1.0, 1.0 if correction_on else 0.0)
        for j in (0, 1):
            put("m_gps_lat", d.gps_time_s[j], to_nmea(lat[j]))
            put("m_gps_lon", d.gps_time_s[j], to_nmea(lon[j]))
            put("m_lat", d.gps_time_s[j], to_nmea(lat[j]))
            put("m_lon", d.gps_time_s[j], to_nmea(lon[j]))
            put("m_depth", d.gps_time_s[j], 0.3)
        under = d.depth_m > UNDERWATER_DEPTH_M
        t_down, t_up = d.sample_time_s[under][0], d.sample_time_s[under][-1]
        elapsed = np.clip(d.sample_time_s, t_down, t_up) - t_down
        used = est_true if correction_on else np.zeros(2)
        dr = d.gps_meas_en_m[1] + np.cumsum(d.step_en_m, axis=0) + elapsed[:, None] * used[None, :]
        dlat, dlon = frame.to_latlon(dr)
        put("m_lat", d.sample_time_s, to_nmea(dlat))
        put("m_lon", d.sample_time_s, to_nmea(dlon))
        put("m_depth", d.sample_time_s, d.depth_m)
        put("m_gps_lat", d.gps_time_s[2], to_nmea(lat[2]))
        put("m_gps_lon", d.gps_time_s[2], to_nmea(lon[2]))
        put("m_depth", d.gps_time_s[2], 0.3)
        T = d.gps_time_s[2] - d.gps_time_s[1]
        rate = (d.gps_meas_en_m[2] - dr[-1]) / T
        used_per_dive.append(est_true.copy())
        est_true = (est_true + rate) if correction_on else rate
        g = to_grid(est_true)
        put("m_water_vx", d.gps_time_s[2] + 1.0, g[0])
        put("m_water_vy", d.gps_time_s[2] + 1.0, g[1])
    if not with_flag:
        del cols["u_use_current_correction"]
    return {k: (np.array(t), np.array(v)) for k, (t, v) in cols.items()}, used_per_dive
