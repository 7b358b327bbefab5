"""Every option of the simulator (`SimConfig`), the ArduSub facts it imitates, and the flow it builds.

`python -m sim` (sim/__main__.py) turns its command line into a `SimConfig`; tests build one
directly. Validation happens here, so a bad option fails before any socket opens, with a
message that names it.
"""

from __future__ import annotations

import math
from pathlib import Path
from dataclasses import dataclass, field, replace

from agent.core.plans import parse_mission
from sim.flow_catalog import flow_from_name
from sim.unsteady import TIDAL_PERIODS_S, with_tide
from sim.navframe import AUTOPILOTS

# ArduSub custom modes (ArduSub/mode.h).
SUB_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
             "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19}
MODE_AUTO, MODE_GUIDED, MODE_SURFACE, MODE_MANUAL = 3, 4, 9, 19
GUIDED_LIKE_MODES = (MODE_AUTO, MODE_GUIDED, 7, 16)

FORCE_ARM_MAGIC = 21196
MAX_SPEED_MPS = 10.0
FIRMWARE_VERSION = (4, 7, 0)
NAV_MODES = ("dr", "ardusub")

DEFAULT_ORIGIN = (-33.80, 151.40)   # off Sydney, in the East Australian Current
DEFAULT_EPOCH_UNIX_S = 1767225600.0  # 2026-01-01T00:00:00Z: fixed so runs are reproducible
MIN_DT_S, MAX_DT_S, DT_PER_SPEEDUP_S = 0.05, 10.0, 0.002


def auto_dt_s(speedup: float) -> float:
    """Physics step for a speedup: fine in real time, coarse (cheap) when accelerated."""
    return float(min(MAX_DT_S, max(MIN_DT_S, DT_PER_SPEEDUP_S * float(speedup))))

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
    autopilot: str = "ardupilot"         # whose local-frame convention: "ardupilot" or "px4"
    dvl: bool = False                    # a DVL water track on the link (VISION_POSITION_DELTA)
    tide_mps: float = 0.0                # semi-major axis of a uniform tidal ellipse added to the flow
    tide_constituents: tuple = ("M2",)   # names from sim.flows.TIDAL_PERIODS_S
    tide_minor_ratio: float = 0.5        # minor / major axis of the tidal ellipse
    tide_direction_deg: float = 0.0      # major axis direction, degrees clockwise from north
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
        if self.nav not in NAV_MODES:
            raise ValueError(f"nav must be one of {NAV_MODES}, got {self.nav!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        if not (math.isfinite(self.tide_mps) and self.tide_mps >= 0):
            raise ValueError(f"tide_mps must be >= 0, got {self.tide_mps!r}")
        unknown = [c for c in self.tide_constituents if c not in TIDAL_PERIODS_S]
        if unknown or not self.tide_constituents:
            raise ValueError(f"tide_constituents must be names from {sorted(TIDAL_PERIODS_S)}, "
                             f"got {list(self.tide_constituents)!r}")
        if not (math.isfinite(self.tide_minor_ratio) and 0 <= self.tide_minor_ratio <= 1):
            raise ValueError(f"tide_minor_ratio must be in [0, 1], got {self.tide_minor_ratio!r}")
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
    """The configured current field plus its tide (`random` draws its gyre from the seed;
    `inertial` turns at the origin's latitude)."""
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
    elif config.flow == "unsteady-double-gyre":
        params.setdefault("peak_speed_mps", 0.3)
        params.setdefault("length_m", 100e3)
        params.setdefault("offset_en_m", (-35e3, -40e3))
    elif config.flow == "inertial":
        params.setdefault("latitude_deg", config.origin_lat_deg)
    flow = flow_from_name(config.flow, **params)
    return with_tide(flow, config.tide_mps, config.tide_constituents, config.tide_minor_ratio,
                     config.tide_direction_deg)


def load_config_mission(path, config: SimConfig, origin_given: bool) -> SimConfig:
    """Config with the mission file's items; its home becomes the origin unless one was given."""
    items = parse_mission(Path(path).read_text(encoding="utf-8"))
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
