"""driftnav command line: run | demo | replay | field | plot."""

from __future__ import annotations

import argparse
import asyncio
import logging
import re
import sys
from pathlib import Path


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")


def _join_negative_values(argv: list[str]) -> list[str]:
    """`--grid -33.9,-33.7,...` -> `--grid=-33.9,...`: argparse would take the value for an option."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--grid" and i + 1 < len(argv) and re.match(r"-[\d.]", argv[i + 1]):
            out.append(f"--grid={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agent", description=__doc__)
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)

    run = sub.add_parser("run", help="run the agent on a live MAVLink link")
    run.add_argument("--connect", required=True, help="pymavlink connection string, e.g. udpin:0.0.0.0:14550")
    run.add_argument("--log-dir", type=Path, help="where MCAP recordings go (default logs/)")
    run.add_argument("--config", type=Path, help="TOML file with AgentConfig keys, [estimator], [detector]")
    run.add_argument("--passive", action="store_true", default=None, help="estimate and record, never upload")
    run.add_argument("--mission", type=Path, dest="mission_file", help="intended plan (QGC WPL 110 or .plan)")
    run.add_argument("--speed-mps", type=float, help="vehicle through-water speed (default: from its DR velocity)")
    run.add_argument("--accept-radius-m", type=float)
    run.add_argument("--target-system", type=int, help="autopilot system id (default: latched from its heartbeat)")
    run.add_argument("--signing-key", dest="signing_key_file", help="MAVLink 2 signing key file (32 bytes or 64 hex)")
    run.add_argument("--summary-json", type=Path)
    run.add_argument("--no-resume", dest="resume", action="store_false", default=None,
                     help="start fresh: do not rebuild the estimate from earlier recordings in --log-dir")

    demo = sub.add_parser("demo", help="the simulator and the agent over UDP loopback, scored against truth")
    demo.add_argument("--cycles", type=int, default=8)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--speedup", type=float, default=1000.0)
    demo.add_argument("--log-dir", type=Path, default=Path("logs"))
    demo.add_argument("--summary-json", type=Path)
    demo.add_argument("--nav", choices=["dr", "ardusub"], default="dr")
    demo.add_argument("--png", type=Path, help="Fig. 3 map of the run (default: next to the MCAP)")
    demo.add_argument("--timeout-s", type=float, default=170.0)

    log_help = ("an MCAP recording (with the later parts of its session), a directory holding one "
                "session, or a MAVLink .tlog")
    rp = sub.add_parser("replay", help="re-run the core on a recording (.mcap or .tlog); sends nothing")
    rp.add_argument("log", type=Path, help=log_help)
    rp.add_argument("--out", type=Path, help="write the replay's own MCAP here")
    rp.add_argument("--summary-json", type=Path)
    rp.add_argument("--config", type=Path, help="TOML AgentConfig (default: the one the recording names)")
    rp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress line on stderr (default: when stderr is a terminal)")

    fd = sub.add_parser("field", help="export the final current estimate of a log at points or on a grid")
    fd.add_argument("log", type=Path, help=log_help)
    where = fd.add_mutually_exclusive_group(required=True)
    where.add_argument("--points", type=Path, help="CSV with a lat,lon header")
    where.add_argument("--grid", help="LAT0,LAT1,LON0,LON1,NLAT,NLON")
    fd.add_argument("--json", type=Path)
    fd.add_argument("--csv", type=Path)
    fd.add_argument("--config", type=Path, help="TOML AgentConfig (default: the one the recording names)")

    pl = sub.add_parser("plot", help="the paper's Fig. 3 for a log")
    pl.add_argument("log", type=Path, help=log_help)
    pl.add_argument("--png", type=Path, required=True)
    pl.add_argument("--config", type=Path, help="TOML AgentConfig (default: the one the recording names)")

    args = ap.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    _setup_logging(args.verbose)
    log = logging.getLogger("driftnav")
    try:
        if args.cmd == "run":
            from agent.shell.runtime import load_config, run_live

            config = load_config(args.config, connect=args.connect, log_dir=args.log_dir, passive=args.passive,
                                 mission_file=args.mission_file, speed_mps=args.speed_mps,
                                 accept_radius_m=args.accept_radius_m, target_system=args.target_system,
                                 signing_key_file=args.signing_key_file, summary_json=args.summary_json,
                                 resume=args.resume)
            asyncio.run(run_live(config))
        elif args.cmd == "demo":
            from agent.tools.demo import run_demo

            return run_demo(args)
        elif args.cmd == "replay":
            from agent.shell.replay import replay
            from agent.shell.runtime import load_config

            agent = replay(args.log, out_path=args.out, summary_json=args.summary_json,
                           config=load_config(args.config) if args.config else None, progress=args.progress)
            print(f"{len(agent.cycles)} cycles replayed from {args.log}" + (f" -> {args.out}" if args.out else ""))
        elif args.cmd == "field":
            from agent.tools.fieldmap import export_field, parse_grid, parse_points_csv

            lat, lon = parse_grid(args.grid) if args.grid else parse_points_csv(args.points.read_text())
            from agent.shell.runtime import load_config

            points = export_field(args.log, lat, lon, args.json, args.csv,
                                  config=load_config(args.config) if args.config else None)
            if not (args.json or args.csv):
                import json

                print(json.dumps({"points": points}, indent=1))
        elif args.cmd == "plot":
            from agent.tools.fieldmap import plot_log
            from agent.shell.runtime import load_config

            print(f"wrote {plot_log(args.log, args.png, config=load_config(args.config) if args.config else None)}")
    except (ValueError, OSError, PermissionError) as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
