"""`python -m sim`: the bundled simulator, an underwater vehicle that speaks MAVLink like ArduSub.

Example: `python -m sim --speedup 1000 --cycles 8 --truth logs/truth.json` feeds
udpout:127.0.0.1:14550 (where a ground station or `python -m agent run --connect
udpin:0.0.0.0:14550` listens). See README "Simulator" for the wire behaviour.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

from agent.core.blas import one_blas_thread

one_blas_thread()   # before the simulator's modules load numpy

from agent.core.mavlink import signing_key  # noqa: E402
from sim.autopilot import Autopilot  # noqa: E402
from sim.config import DEFAULT_ORIGIN, SimConfig, load_config_mission  # noqa: E402
from sim.flow_catalog import flow_names  # noqa: E402
from sim.navframe import AUTOPILOTS  # noqa: E402
from sim.unsteady import TIDAL_PERIODS_S  # noqa: E402
from sim.wire import Faults, Transport  # noqa: E402



def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers 'A,B', got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return a, b


def _names(text: str) -> tuple[str, ...]:
    names = tuple(x.strip().upper() for x in text.split(",") if x.strip())
    unknown = [n for n in names if n not in TIDAL_PERIODS_S]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"expected constituents from {','.join(TIDAL_PERIODS_S)}, "
                                         f"got {text!r}")
    return names


def _prob(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"a probability must be in [0, 1], got {text!r}")
    return p


def build_parser() -> argparse.ArgumentParser:
    d = SimConfig()
    p = argparse.ArgumentParser(
        prog="python -m sim",
        description="Simulated ArduSub-like underwater vehicle speaking MAVLink 2 "
                    "(system 1, component 1).")
    g = p.add_argument_group("links")
    g.add_argument("--connect", default="udpout:127.0.0.1:14550",
                   help="pymavlink connection string (default %(default)s, the port ArduPilot "
                        "SITL feeds a ground station)")
    g.add_argument("--out", action="append", default=[], metavar="URL",
                   help="extra endpoint, repeatable (every endpoint gets everything)")
    g.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex chars, mode 600): sign "
                        "everything, accept only correctly signed messages")
    g = p.add_argument_group("ocean")
    g.add_argument("--flow", choices=flow_names(), default=d.flow,
                   help="current field (default %(default)s); time-varying: unsteady-double-gyre "
                        "(Shadden et al. 2005), inertial (turns at 2 Omega sin(lat)), "
                        "drifting-eddy, tide (a tidal ellipse alone)")
    g.add_argument("--flow-speed-mps", type=float,
                   help="peak speed of the gyre or eddy, speed of the inertial current, tidal "
                        "semi-major axis of --flow tide (double-gyre default 0.3; negative "
                        "reverses the rotation)")
    g.add_argument("--flow-epsilon", type=float, help="unsteady-double-gyre sway (default 0.25)")
    g.add_argument("--flow-period-h", type=float,
                   help="unsteady-double-gyre period in hours (default 48)")
    g.add_argument("--eddy-drift-mps", type=_pair, metavar="E,N",
                   help="drifting-eddy centre velocity (default -0.05,0)")
    g.add_argument("--tide-mps", type=float, default=d.tide_mps,
                   help="add a uniform tidal ellipse of this M2 semi-major axis to the flow "
                        "(default 0: none)")
    g.add_argument("--tide-constituents", type=_names, default=d.tide_constituents,
                   metavar="M2,S2,...", help="tidal constituents, each at its equilibrium "
                   f"amplitude relative to M2 (of {','.join(TIDAL_PERIODS_S)}; default M2)")
    g.add_argument("--tide-minor-ratio", type=float, default=d.tide_minor_ratio,
                   help="tidal ellipse minor/major axis ratio (default %(default)s)")
    g.add_argument("--tide-direction-deg", type=float, default=d.tide_direction_deg,
                   help="tidal major axis, degrees clockwise from north (default %(default)s)")
    g.add_argument("--flow-length-m", type=float, help="gyre cell size L (default 100000)")
    g.add_argument("--flow-rotation-deg", type=float, help="gyre frame rotation (default 0)")
    g.add_argument("--flow-offset-m", type=_pair, metavar="E,N",
                   help="gyre frame offset (default -35000,-40000)")
    g.add_argument("--flow-east-mps", type=float, help="uniform current east (default 0.2)")
    g.add_argument("--flow-north-mps", type=float, help="uniform current north (default 0.1)")
    g.add_argument("--eddy-center-m", type=_pair, metavar="E,N", help="eddy centre (default 5000,5000)")
    g.add_argument("--eddy-radius-m", type=float, help="eddy radius (default 20000)")
    g.add_argument("--flow-seed", type=int, help="seed of --flow random (default --seed)")
    g = p.add_argument_group("vehicle and mission")
    g.add_argument("--seed", type=int, default=d.seed, help="simulation seed (default %(default)s)")
    g.add_argument("--speedup", type=float, default=d.speedup,
                   help="sim seconds per wall second (1 = real time; default %(default)s)")
    g.add_argument("--origin", type=_pair, metavar="LAT,LON",
                   help=f"EKF origin and home (default {DEFAULT_ORIGIN[0]},{DEFAULT_ORIGIN[1]}, "
                        "or the --mission file's home)")
    g.add_argument("--mission", metavar="FILE", help="QGC WPL 110 or QGC .plan mission "
                   "(default: a square of --square-km about the origin, looped)")
    g.add_argument("--square-km", type=float, default=d.square_m / 1e3,
                   help="side of the default square route (default %(default)s)")
    g.add_argument("--loop", action=argparse.BooleanOptionalAction, default=d.loop,
                   help="start the mission again after its last item (default on)")
    g.add_argument("--speed-mps", type=float, default=d.speed_mps, help="through-water speed")
    g.add_argument("--accept-radius-m", type=float, default=d.accept_radius_m,
                   help="surface when dead reckoning is this close to the waypoint")
    g.add_argument("--surface-s", type=float, default=d.surface_s,
                   help="time at the surface after the first fix (default %(default)s)")
    g.add_argument("--depth-m", type=float, default=d.depth_m, help="dive depth")
    g.add_argument("--descent-mps", type=float, default=d.descent_mps)
    g.add_argument("--ascent-mps", type=float, default=d.ascent_mps)
    g.add_argument("--gps-std-m", type=float, default=d.gps_std_m, help="fix noise sigma per axis")
    g.add_argument("--first-fix-delay-s", type=float, default=d.first_fix_delay_s,
                   help="surface to first fix")
    g.add_argument("--bad-fix-prob", type=_prob, default=d.bad_fix_prob,
                   help="probability that the first fix after surfacing is 30-300 m off with a "
                        "high HDOP (default %(default)s)")
    g.add_argument("--origin-delay-s", type=float, default=d.origin_delay_s,
                   help="boot to EKF origin; no LOCAL_POSITION_NED before it (default %(default)s)")
    g.add_argument("--nav", choices=["dr", "ardusub"], default=d.nav,
                   help="dr: dead-reckons with water-relative velocity, VFR_HUD.airspeed is the "
                        "speed through the water; ardusub: as a real ArduSub without velocity "
                        "aiding - flags degrade ~5 s and aiding stops ~15 s after losing GPS, "
                        "VFR_HUD.airspeed is the last GPS-aided ground speed")
    g.add_argument("--autopilot", choices=list(AUTOPILOTS), default=d.autopilot,
                   help="whose local-frame convention LOCAL_POSITION_NED and GLOBAL_POSITION_INT "
                        "follow (ArduPilot's Location offsets or PX4's projection) and "
                        "HEARTBEAT.autopilot (default %(default)s)")
    g.add_argument("--dvl", action="store_true",
                   help="a DVL water track on the link: VISION_POSITION_DELTA at 5 Hz underwater "
                        "from the vehicle's peripheral component")
    g.add_argument("--autostart", choices=["boot", "heartbeat", "off"], default=d.autostart,
                   help="arm and enter AUTO when the origin is set (boot), also wait for a peer's "
                        "HEARTBEAT (heartbeat), or wait for commands (off)")
    g.add_argument("--dt-s", type=float, help="physics step (default: from --speedup, "
                   "0.002 x speedup within [0.05, 10] s)")
    g.add_argument("--max-wall-hz", type=float, default=d.max_wall_hz,
                   help="wall-rate cap of position/GPS/attitude streams (others: half)")
    g = p.add_argument_group("stopping and truth")
    g.add_argument("--cycles", type=int, help="stop after N surfacings (plus up to 60 s at the surface)")
    g.add_argument("--duration-s", type=float, help="stop after this much simulated time")
    g.add_argument("--truth", metavar="PATH", help="write ground truth JSON here (at every cycle)")
    g = p.add_argument_group("fault injection (all off by default)")
    g.add_argument("--loss", type=_prob, default=0.0, help="drop packets, both directions")
    g.add_argument("--duplicate", type=_prob, default=0.0, help="send packets twice")
    g.add_argument("--corrupt", type=_prob, default=0.0, help="flip a byte of outgoing packets")
    g.add_argument("--reorder", type=_prob, default=0.0,
                   help="hold an outgoing packet back until 1-3 later ones have gone out")
    g.add_argument("--gps-glitch", type=_prob, default=0.0,
                   help="probability of a 50-500 m jump in a later surface fix")
    g.add_argument("--reboot-at", type=float, action="append", default=[], metavar="S",
                   help="reboot the autopilot at this sim time (repeatable): time_boot restarts")
    g.add_argument("--silence-at", type=float, action="append", default=[], metavar="S",
                   help="the link goes down at this sim time (repeatable), both directions")
    g.add_argument("--silence-s", type=float, default=d.silence_s,
                   help="how long each --silence-at lasts, sim seconds (default %(default)s)")
    g.add_argument("--mission-nack", type=_prob, default=0.0,
                   help="probability that an upload is refused (MISSION_ACK MAV_MISSION_ERROR at a "
                        "random item)")
    g.add_argument("--mission-wrong-seq", type=_prob, default=0.0,
                   help="probability that a MISSION_REQUEST asks for (or a download answer carries) "
                        "the wrong item")
    g.add_argument("--mission-ignore", type=_prob, default=0.0,
                   help="probability that a mission-protocol message goes unanswered (1: never answers)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every event (default: warnings "
                   "and a summary)")
    return p


def config_from_args(args) -> SimConfig:
    flow_params: dict = {}
    if args.flow == "double-gyre":
        keys = {"peak_speed_mps": args.flow_speed_mps, "length_m": args.flow_length_m,
                "rotation_rad": None if args.flow_rotation_deg is None
                else math.radians(args.flow_rotation_deg),
                "offset_en_m": args.flow_offset_m}
    elif args.flow == "uniform":
        keys = {"east_mps": args.flow_east_mps, "north_mps": args.flow_north_mps}
    elif args.flow == "eddy":
        keys = {"center_en_m": args.eddy_center_m, "radius_m": args.eddy_radius_m,
                "peak_speed_mps": args.flow_speed_mps}
    elif args.flow == "unsteady-double-gyre":
        keys = {"peak_speed_mps": args.flow_speed_mps, "length_m": args.flow_length_m,
                "epsilon": args.flow_epsilon, "offset_en_m": args.flow_offset_m,
                "rotation_rad": None if args.flow_rotation_deg is None else math.radians(args.flow_rotation_deg),
                "period_s": None if args.flow_period_h is None else args.flow_period_h * 3600.0}
    elif args.flow == "inertial":
        keys = {"speed_mps": args.flow_speed_mps}
    elif args.flow == "drifting-eddy":
        keys = {"center_en_m": args.eddy_center_m, "radius_m": args.eddy_radius_m,
                "peak_speed_mps": args.flow_speed_mps, "drift_en_mps": args.eddy_drift_mps}
    elif args.flow == "tide":
        keys = {"major_mps": args.flow_speed_mps}
    else:
        keys = {"seed": args.flow_seed, "length_m": args.flow_length_m}
    flow_params = {k: v for k, v in keys.items() if v is not None}
    origin = args.origin if args.origin is not None else DEFAULT_ORIGIN
    cfg = SimConfig(
        origin_lat_deg=origin[0], origin_lon_deg=origin[1], flow=args.flow,
        flow_params=flow_params, seed=args.seed, speedup=args.speedup, dt_s=args.dt_s,
        speed_mps=args.speed_mps, accept_radius_m=args.accept_radius_m,
        gps_std_m=args.gps_std_m, surface_s=args.surface_s, depth_m=args.depth_m,
        descent_mps=args.descent_mps, ascent_mps=args.ascent_mps,
        first_fix_delay_s=args.first_fix_delay_s, bad_fix_prob=args.bad_fix_prob,
        autopilot=args.autopilot, dvl=args.dvl, tide_mps=args.tide_mps,
        tide_constituents=tuple(args.tide_constituents), tide_minor_ratio=args.tide_minor_ratio,
        tide_direction_deg=args.tide_direction_deg,
        gps_glitch_prob=args.gps_glitch, origin_delay_s=args.origin_delay_s, nav=args.nav,
        loop=args.loop, square_m=args.square_km * 1e3, autostart=args.autostart,
        cycles=args.cycles, duration_s=args.duration_s, reboot_at_s=tuple(args.reboot_at),
        silence_at_s=tuple(args.silence_at), silence_s=args.silence_s,
        mission_nack_prob=args.mission_nack, mission_wrong_seq_prob=args.mission_wrong_seq,
        mission_ignore_prob=args.mission_ignore, max_wall_hz=args.max_wall_hz)
    if args.mission:
        cfg = load_config_mission(args.mission, cfg, origin_given=args.origin is not None)
    return cfg


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="sim: %(message)s", stream=sys.stderr)
    try:
        cfg = config_from_args(args)
        key = (signing_key(Path(args.signing_key).read_bytes(), os.stat(args.signing_key).st_mode, args.signing_key)
               if args.signing_key else None)
        faults = Faults(args.loss, args.duplicate, args.corrupt, args.reorder)
        autopilot = Autopilot(cfg)
        transport = Transport([args.connect, *args.out], faults=faults, seed=cfg.seed,
                              signing_key=key)
    except (ValueError, OSError, TypeError) as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    wall0 = time.monotonic()
    print(f"sim: serving {', '.join(transport.urls)} at {cfg.speedup:g}x "
          f"(dt {autopilot.runner.dt_s:g} s, nav {cfg.nav}, autopilot {cfg.autopilot}, "
          f"flow {cfg.flow}{f' + tide {cfg.tide_mps:g} m/s' if cfg.tide_mps else ''})",
          file=sys.stderr, flush=True)
    try:
        reason = autopilot.run(transport, truth_path=args.truth, should_stop=lambda: stop["flag"])
    finally:
        transport.close()
    print(f"sim: {reason}: {autopilot.runner.cycles_done} cycles, "
          f"{autopilot.time_s:.0f} s simulated in {time.monotonic() - wall0:.1f} s wall",
          file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
