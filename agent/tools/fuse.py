"""`driftnav fuse MISSION...`: several vehicles' missions learnt as one field, and what each gained.

Every MISSION -- an MCAP recording (or a folder holding one session), a glider folder (Seaglider
or Slocum files; a mission folder with one such subfolder and a `cac/` sensor-list cache), an
IOOS file -- is read through `agent.recording.reader.open_recording` and the public replay path
(`agent.shell.replay.replay`), with the recording's own detector settings and the fusion's
estimator, so the replay's estimate is that vehicle's estimate alone and its forecasts are the
"alone" ones. Each mission's cycles, in its
own frame and on its own clock, go through lat/lon and Unix time (`agent.core.fleet`) into one
frame (origin: the mean of the missions' origins) on the Unix clock, named by their vehicle, and
`agent.tools.fusion.fuse` learns one field from them all, each vehicle with its own speed scale,
heading bias and noise scales (learnt for every vehicle: `learn_speed_scale` is on).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.core.config import AgentConfig
from agent.core.fleet import FleetDive
from agent.core.geo import LocalFrame
from agent.recording.reader import open_recording
from agent.shell.missions import require_mission
from agent.shell.replay import replay
from agent.tools.fusion import Fusion, fuse

log = logging.getLogger("driftnav.tools.fuse")
FAR_M = 300e3          # a tangent plane is good to ~1e-5 within 50 km (agent.core.geo); beyond this, warn


@dataclass
class Mission:
    """One mission as the fusion reads it: its replay's accepted cycles and their forecasts alone."""

    path: Path
    vehicle: str
    format: str
    frame: LocalFrame
    unix_offset_s: float
    cycles: list              # in the mission's own frame and clock
    alone: list               # each cycle's forecast from the mission's own earlier dives (None first)

    def dives(self) -> list[FleetDive]:
        return [FleetDive.from_cycle(c, self.frame, self.unix_offset_s, self.vehicle) for c in self.cycles]


def _vehicle_name(path: Path, rep, taken: set) -> str:
    """The mission's vehicle (a glider log's own name, else the recording's name), made unique."""
    mission = rep.mission
    base = (mission.vehicle if mission is not None and mission.vehicle else path.stem) or "vehicle"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}-{k}", k + 1
    taken.add(name)
    return name


def read_mission(path, config: AgentConfig, taken: set) -> Mission:
    """Replay one MISSION with the fusion's estimator (`config.estimator`) and its own detector."""
    mission = require_mission(path)
    log_path, cache = mission.log, mission.cache_dir
    recording = open_recording(log_path, cache_dir=cache)
    run_config = dataclasses.replace(recording.config or AgentConfig(), estimator=config.estimator,
                                     learn_every=config.learn_every)
    rep = replay(log_path, config=run_config, progress=False, cache_dir=cache, min_log_level=logging.WARNING)
    accepted = [u for u in rep.updates if u.result is not None]
    if not accepted or rep.frame is None:
        raise ValueError(f"{path}: no dive the estimator could use: nothing to fuse")
    if rep.unix_offset_s is None:
        raise ValueError(f"{path}: the recording never had the autopilot's Unix time (no SYSTEM_TIME): its dives "
                         f"cannot be put on one clock with the other missions'")
    vehicle = _vehicle_name(Path(path), rep, taken)
    alone = [None if k == 0 else np.asarray(u.result.predicted_drift_en_m, float) for k, u in enumerate(accepted)]
    log.info("%s: %s, %d cycles (vehicle %s)", path, recording.format, len(accepted), vehicle)
    return Mission(Path(path), vehicle, recording.format, rep.frame, float(rep.unix_offset_s),
                   [u.surfaced.cycle for u in accepted], alone)


def fusion_config(config: AgentConfig | None) -> AgentConfig:
    """The configuration a fusion runs with: every vehicle's speed scale and heading bias learnt."""
    config = config or AgentConfig()
    return dataclasses.replace(config, estimator=dataclasses.replace(config.estimator, learn_speed_scale=True))


@dataclass
class FusedEstimate:
    """What the field export reads: the fused estimate in its frame, on the Unix clock."""

    fusion: Fusion
    frame: LocalFrame
    missions: list
    unix_offset_s: float = 0.0

    @property
    def estimator(self):
        return self.fusion.estimator

    @property
    def cycles(self) -> list:
        return self.fusion.cycles

    @property
    def learned_cycles(self) -> list:
        """Every vehicle's cycles the fused estimate took in, in the fused frame."""
        return self.fusion.cycles

    def summary(self) -> dict:
        t = [c.surface_time_s for c in self.cycles]
        return {"frame": {"lat0_deg": self.frame.lat0_deg, "lon0_deg": self.frame.lon0_deg},
                "clock": "unix_s", "first_surface_unix_s": min(t), "last_surface_unix_s": max(t),
                "missions": [{"path": str(m.path), "vehicle": m.vehicle, "format": m.format, "cycles": len(m.cycles),
                              "origin_lat_deg": m.frame.lat0_deg, "origin_lon_deg": m.frame.lon0_deg}
                             for m in self.missions]} | self.fusion.to_dict()


def fuse_missions(paths, config: AgentConfig | None = None) -> FusedEstimate:
    """Read every mission (`read_mission`), put their dives in one frame on the Unix clock and fuse."""
    config = fusion_config(config)
    taken: set = set()
    missions = [read_mission(p, config, taken) for p in paths]
    frame = LocalFrame(float(np.mean([m.frame.lat0_deg for m in missions])),
                       float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians([m.frame.lon0_deg for m in missions])))))))
    far = max(float(np.hypot(*frame.to_en_m(m.frame.lat0_deg, m.frame.lon0_deg)[0])) for m in missions)
    if far > FAR_M:
        log.warning("the missions' origins are up to %.0f km from the fused frame's: one local frame (and one field) "
                    "over such distances is only an approximation", far / 1e3)
    estimator = config.estimator
    if estimator.latitude_deg is None:   # the inertial term's latitude: the fused frame's origin, as the agent does
        estimator = dataclasses.replace(estimator, latitude_deg=frame.lat0_deg)
    estimator = dataclasses.replace(estimator, learn_every=config.learn_every)
    dives = {m.vehicle: [d.to_cycle(frame) for d in m.dives()] for m in missions}
    fusion = fuse(dives, estimator, alone={m.vehicle: m.alone for m in missions})
    return FusedEstimate(fusion, frame, missions)


def write_summary(estimate: FusedEstimate, path) -> dict:
    doc = estimate.summary()
    if path:
        Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False))
    return doc


def table(estimate: FusedEstimate) -> str:
    """The per-vehicle forecast table the command prints."""
    rows = [f"{'vehicle':<16} {'dives':>5} {'scored':>6} {'fused m':>8} {'alone m':>8} {'persist m':>9} "
            f"{'fused/alone':>11} {'fused/persist':>13}"]

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)
    for name, s in estimate.fusion.skills.items():
        d = s.to_dict()
        r = d["rms_m"]
        rows.append(f"{name:<16} {d['dives']:>5} {d['scored_dives']:>6} {fmt(r['fused'], '8.0f')} "
                    f"{fmt(r['alone'], '8.0f')} {fmt(r['persistence'], '9.0f')} {fmt(d['fused_over_alone'], '11.2f')} "
                    f"{fmt(d['fused_over_persistence'], '13.2f')}")
    pooled = estimate.fusion.pooled_rms_m
    rows.append(f"{'all':<16} {len(estimate.cycles):>5} {'':>6} {fmt(pooled['fused'], '8.0f')} "
                f"{fmt(pooled['alone'], '8.0f')} {fmt(pooled['persistence'], '9.0f')}")
    return "\n".join(rows)
