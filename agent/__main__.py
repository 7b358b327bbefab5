"""driftnav command line: run | demo | replay | field | plot | reprocess.

Every input is checked before anything runs; a bad one ends the command with one line on
stderr naming the input and what was expected, and exit code 2 (never a traceback).
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import logging
import re
import signal
import sys
import time
from pathlib import Path

from agent import cli_fuse
from agent.core.blas import one_blas_thread
from agent.version import package_version

one_blas_thread()   # before any subcommand loads numpy

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130        # 128 + SIGINT, as shells report it
MAX_DEMO_CYCLES = 1000
MAX_SPEEDUP = 10_000.0        # the simulator's physics step grows with it; beyond this it is meaningless


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (no usage block), exit 2."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message} (see --help)\n")


def _setup_logging(verbose: bool) -> None:
    """driftnav's own lines from INFO (DEBUG with -v); other libraries' (matplotlib's font cache,
    Dask, aiohttp) only from WARNING (INFO with -v)."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("driftnav").setLevel(logging.DEBUG if verbose else logging.INFO)


NEGATIVE_VALUED = ("--grid", "--time")   # options whose value may start with '-'


def _join_negative_values(argv: list[str]) -> list[str]:
    """`--grid -33.9,-33.7,...` -> `--grid=-33.9,...` (and `--time -30m`): argparse would take
    the value for an option."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] in NEGATIVE_VALUED and i + 1 < len(argv) and re.match(r"-[\d.]", argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


TIME_HELP = ("when: a UTC time like 2026-12-16T12:00:00Z, 'now', or an offset from the latest surfacing like "
             "+3h, -30m, +2d (default: the latest surfacing)")
LOG_HELP = ("an MCAP recording (with the later parts of its session), a directory holding one session, or a "
            "MAVLink .tlog; glider logs: see --format")
CONFIG_HELP = "TOML AgentConfig (default: the one the recording names, else the built-in defaults)"
VERBOSE_HELP = "log debug lines too (default: info and above); accepted before or after the subcommand"


def _parser() -> _Parser:
    from agent.shell.config import CONNECT_HELP

    ap = _Parser(prog="driftnav", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-V", "--version", action="version", version=f"%(prog)s {package_version()}",
                    help="print the installed driftnav version and exit")
    ap.add_argument("-v", "--verbose", action="store_true", help=VERBOSE_HELP)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run the agent on a live MAVLink link")
    run.add_argument("--connect", required=True, metavar="URL", help=f"the autopilot's link (required): {CONNECT_HELP}")
    run.add_argument("--log-dir", type=Path, help="where MCAP recordings and the resume state go (default logs/)")
    run.add_argument("--config", type=Path, help="TOML file with AgentConfig keys, [estimator], [detector] "
                                                 "(default: none, the built-in defaults)")
    run.add_argument("--passive", action="store_true", default=None,
                     help="estimate and record, never upload (default: steer)")
    run.add_argument("--mission", type=Path, dest="mission_file", metavar="FILE",
                     help="intended plan, QGC WPL 110 or .plan (default: the plan read from the autopilot)")
    run.add_argument("--speed-mps", type=float,
                     help="the vehicle's through-water speed in m/s (default: a DVL water track, a "
                          "throttle_speed_map, else a nominal speed whose scale is learned)")
    run.add_argument("--accept-radius-m", type=float,
                     help="distance at which a waypoint counts as reached, for planning (default 100)")
    run.add_argument("--target-system", type=int, help="autopilot system id (default: latched from its heartbeat)")
    run.add_argument("--signing-key", dest="signing_key_file", metavar="FILE",
                     help="MAVLink 2 signing key file, 32 bytes or 64 hex (default: unsigned)")
    run.add_argument("--summary-json", type=Path, metavar="FILE",
                     help="rewrite the summary JSON here at every surfacing (default: none)")
    run.add_argument("--http-port", type=int, help="serve the status page on this TCP port (default: no page; "
                                                   "needs the web extra)")
    run.add_argument("--foxglove-port", type=int, help="live Foxglove view on this TCP port (default: none; "
                                                       "needs the live extra)")
    run.add_argument("--quiet-gcs", action="store_true", default=None,
                     help="send the ground station no STATUSTEXT / NAMED_VALUE_FLOAT report of the estimate "
                          "(default: a report after every surfacing)")
    run.add_argument("--no-resume", dest="resume", action="store_false", default=None,
                     help="start fresh: do not rebuild the estimate from earlier recordings in --log-dir "
                          "(default: resume)")
    run.add_argument("--fleet", type=Path, dest="fleet_dir",
                     help="folder of other vehicles' recordings (one entry each), read again as they grow "
                          "(default: none)")

    demo = sub.add_parser("demo", help="the simulator and the agent over UDP loopback, scored against truth")
    demo.add_argument("--cycles", type=int, default=8, help="surfacings to fly (default %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="the simulator's random seed (default %(default)s)")
    demo.add_argument("--speedup", type=float,
                      help="simulated seconds per wall second (default: chosen from how far the agent lags, "
                           "at most 1000; the demo says which)")
    demo.add_argument("--log-dir", type=Path, default=Path("logs"),
                      help="each run gets a demo-TIME folder here (default %(default)s)")
    demo.add_argument("--summary-json", type=Path, metavar="FILE",
                      help="copy the agent's summary JSON here (default: only in the run's folder)")
    demo.add_argument("--nav", choices=["dr", "ardusub"], default="dr",
                      help="the simulated autopilot's navigation: dr dead-reckons through the water, ardusub "
                           "as a real ArduSub without a DVL (default %(default)s)")
    demo.add_argument("--png", type=Path, metavar="FILE",
                      help="Fig. 3 map of the run (default: map.png in the run's folder)")
    demo.add_argument("--timeout-s", type=float,
                      help="give up when the simulator has not finished after this many wall seconds "
                           "(default: three times the run's nominal duration, at least 170)")
    demo.add_argument("--flow", help="the simulator's current (python -m sim --help lists them; default "
                                     "double-gyre); with --flow or --tide-mps the agent runs the space-time model")
    demo.add_argument("--tide-mps", type=float,
                      help="add a tidal ellipse of this M2 semi-major axis in m/s (default: none)")

    rp = sub.add_parser("replay", help="re-run the core on a recording (.mcap or .tlog) or glider logs; sends nothing")
    rp.add_argument("log", type=Path, help=LOG_HELP)
    rp.add_argument("--out", type=Path, metavar="FILE", help="write the replay's own MCAP here (default: none)")
    rp.add_argument("--format", choices=["mavlink", "seaglider", "slocum", "ioos"],
                    help="the log's format (default: recognised from its content)")
    rp.add_argument("--current-correction", choices=["on", "off", "auto"], default="auto",
                    help="Slocum: did the glider's dead reckoning include its current estimate (default %(default)s: "
                         "inferred)")
    rp.add_argument("--cache-dir", type=Path, help="Slocum: folder of the .cac sensor-list caches (default: the logs' "
                                                   "own folder if it holds any, else dbdreader's)")
    rp.add_argument("--summary-json", type=Path, metavar="FILE", help="write the summary JSON here (default: none)")
    rp.add_argument("--config", type=Path, help=CONFIG_HELP)
    rp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress line on stderr (default: when stderr is a terminal)")

    fd = sub.add_parser("field", help="export the final current estimate of a log at points or on a grid")
    fd.add_argument("log", type=Path, help=LOG_HELP)
    where = fd.add_mutually_exclusive_group(required=True)
    where.add_argument("--points", type=Path, metavar="CSV",
                       help="CSV with a lat,lon header (this or --grid is required)")
    where.add_argument("--grid", metavar="LAT0,LAT1,LON0,LON1,NLAT,NLON",
                       help="a regular grid: bounds in degrees, counts (this or --points is required)")
    fd.add_argument("--json", metavar="FILE", help="JSON output file, - for stdout (default: stdout, without --csv)")
    fd.add_argument("--csv", metavar="FILE", help="CSV output file, - for stdout (default: none)")
    fd.add_argument("--config", type=Path, help=CONFIG_HELP)
    fd.add_argument("--time", help=TIME_HELP)

    pl = sub.add_parser("plot", help="the paper's Fig. 3 for a log")
    pl.add_argument("log", type=Path, help=LOG_HELP)
    pl.add_argument("--png", type=Path, required=True, metavar="FILE",
                    help="the image to write (required): .png, or another format matplotlib writes (.pdf, .svg, ...)")
    pl.add_argument("--config", type=Path, help=CONFIG_HELP)
    pl.add_argument("--time", help=TIME_HELP)

    rc = sub.add_parser("reprocess", help="replay an archive of missions in parallel on Dask into one xarray "
                                          "Dataset (Zarr or CF NetCDF); exit 1 if any mission failed")
    rc.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                    help="a mission (recording, glider log folder) or a folder of missions")
    rc.add_argument("--out", type=Path, required=True, help="OUT.zarr (Zarr store) or OUT.nc (CF NetCDF) (required)")
    rc.add_argument("--workers", type=int, default=2, help="local worker processes (default %(default)s)")
    rc.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://host:8786 (default: a "
                                        "local cluster of --workers)")
    rc.add_argument("--config", type=Path, help="TOML AgentConfig for every mission (default: each one's own)")
    rc.add_argument("--attr", action="append", default=[], metavar="KEY=VALUE",
                    help="a global attribute of the Dataset, repeatable (ACDD: creator_name, institution, license, "
                         "...; default: none)")
    cli_fuse.add_parser(sub, TIME_HELP)
    for command in sub.choices.values():     # -v after the subcommand too; SUPPRESS keeps one given before it
        command.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help=VERBOSE_HELP)
    return ap


def _check_number(value, option: str, low: float, high: float, *, integer: bool = False) -> None:
    from agent.shell.config import ConfigError

    if not (low <= value <= high):
        raise ConfigError(f"{option} {value:g}: expected {'an integer' if integer else 'a number'} in "
                          f"[{low:g}, {high:g}]")


def _check_points(lat, lon, path) -> None:
    import numpy as np

    from agent.shell.config import ConfigError

    if lat.size == 0:
        raise ConfigError(f"--points {path}: no points; expected rows of lat,lon in degrees")
    for name, v, limit in (("lat", lat, 90.0), ("lon", lon, 180.0)):
        bad = np.flatnonzero(~(np.abs(v) <= limit))
        if bad.size:
            raise ConfigError(f"--points {path}: row {bad[0] + 2} {name} {v[bad[0]]:g}: expected degrees in "
                              f"[{-limit:g}, {limit:g}]")


def _field_time(spec):
    """`--time` parsed (None without one), or a ConfigError naming it."""
    from agent.shell.config import ConfigError
    from agent.tools.fieldmap import FieldTimeError, parse_time

    if spec is None:
        return None
    try:
        return parse_time(spec)
    except FieldTimeError as exc:
        raise ConfigError(f"--time {exc}") from None


def _resolving(call, *args, **kwargs):
    """`call` with the wall clock for `--time now`; a time the recording cannot place names --time."""
    from agent.shell.config import ConfigError
    from agent.tools.fieldmap import FieldTimeError

    try:
        return call(*args, now_unix_s=time.time(), **kwargs)
    except FieldTimeError as exc:
        raise ConfigError(f"--time {exc}") from None


def _optional_config(path):
    from agent.shell.config import load_config

    return load_config(path) if path else None


def _run(args) -> int:
    from agent.shell import config as cfg

    ep = cfg.parse_connect(args.connect)
    config = cfg.load_config(args.config, connect=args.connect, log_dir=args.log_dir, passive=args.passive,
                             mission_file=args.mission_file, speed_mps=args.speed_mps,
                             accept_radius_m=args.accept_radius_m, target_system=args.target_system,
                             signing_key_file=args.signing_key_file, summary_json=args.summary_json,
                             resume=args.resume, http_port=args.http_port, foxglove_port=args.foxglove_port,
                             fleet_dir=args.fleet_dir, quiet_gcs=args.quiet_gcs)
    for extra, module, key, option in (("web", "aiohttp", "http_port", "--http-port"),
                                       ("live", "foxglove", "foxglove_port", "--foxglove-port")):
        port = getattr(config, key)
        if port is None:
            continue
        named = option if getattr(args, key) is not None else f"{key} in {args.config}"
        try:
            __import__(module)
        except ImportError:
            raise cfg.ConfigError(f"{named} {port}: the {extra} extra is not installed: pip install "
                                  f"'driftnav[{extra}]'") from None
        cfg.check_tcp_port_free(port, named)
    if config.mission_file is not None:
        cfg.check_mission(config.mission_file)
    if config.signing_key_file is not None:
        from agent.shell.link import load_signing_key

        cfg.check_readable_file(config.signing_key_file, "--signing-key")
        load_signing_key(config.signing_key_file)       # ValueError/PermissionError naming the file
    if config.log_dir is not None:
        cfg.check_output_dir(config.log_dir, "--log-dir")
    if config.fleet_dir is not None and not Path(config.fleet_dir).is_dir():
        raise cfg.ConfigError(f"--fleet {config.fleet_dir}: expected a folder of other vehicles' recordings")
    if config.summary_json is not None and cfg.check_output_path(config.summary_json, "--summary-json") is None:
        raise cfg.ConfigError("--summary-json -: expected a file name (the summary is rewritten during the run)")
    cfg.check_endpoint_usable(ep, args.connect)
    from agent.shell.runtime import run_live

    try:
        run = asyncio.run(run_live(config))
    except ConnectionError as exc:          # a tcp: peer that refused or dropped the connection
        raise cfg.ConfigError(f"--connect {args.connect}: {exc.strerror or exc} (is the autopilot or its router "
                              f"listening there?)") from None
    if run.signal == signal.SIGINT:
        logging.getLogger("driftnav.cli").info("run stopped by Ctrl-C (SIGINT)")
        return EXIT_INTERRUPTED
    return 0


def _check_image_name(path) -> None:
    from agent.shell.config import ConfigError
    from agent.tools.fieldmap import check_image_name

    try:
        check_image_name(path)
    except ValueError as exc:
        raise ConfigError(f"--png {exc}") from None


def _demo(args) -> int:
    from agent.shell import config as cfg

    _check_number(args.cycles, "--cycles", 1, MAX_DEMO_CYCLES, integer=True)
    if args.speedup is not None:
        _check_number(args.speedup, "--speedup", 1.0, MAX_SPEEDUP)
    if args.timeout_s is not None:
        _check_number(args.timeout_s, "--timeout-s", 1.0, 7 * 24 * 3600.0)
    cfg.check_output_dir(args.log_dir, "--log-dir")
    for option, path in (("--png", args.png), ("--summary-json", args.summary_json)):
        if path is not None:
            cfg.check_output_path(path, option)
    if args.png is not None:
        _check_image_name(args.png)
    from agent.tools.demo_live import run_demo

    return run_demo(args)


def _replay(args) -> int:
    from agent.recording.sniff import check_recording
    from agent.shell import config as cfg

    check_recording(args.log, format=args.format)
    for option, path in (("--out", args.out), ("--summary-json", args.summary_json)):
        if path is not None and cfg.check_output_path(path, option) is None:
            raise cfg.ConfigError(f"{option} -: expected a file name")
    config = _optional_config(args.config)
    from agent.shell.replay import replay

    if args.cache_dir is not None and not args.cache_dir.is_dir():
        raise cfg.ConfigError(f"--cache-dir {args.cache_dir}: expected a folder of .cac files")
    rep = replay(args.log, out_path=args.out, summary_json=args.summary_json, config=config, progress=args.progress,
                 format=args.format, current_correction=args.current_correction, cache_dir=args.cache_dir)
    print(f"{len(rep.cycles)} cycles replayed from {args.log}" + (f" -> {args.out}" if args.out else "")
          + (" (interrupted: the summary is marked partial)" if rep.interrupted else ""))
    if rep.cycles:
        print(rep.core.forecast_skill().line())
    return EXIT_INTERRUPTED if rep.interrupted else 0


def _field(args) -> int:
    from agent.recording.sniff import check_recording
    from agent.shell import config as cfg

    check_recording(args.log)
    when = _field_time(args.time)
    if args.json == "-" and args.csv == "-":
        raise cfg.ConfigError("--json - and --csv -: only one of them can go to stdout")
    json_path = cfg.check_output_path(args.json, "--json") if args.json else None
    csv_path = cfg.check_output_path(args.csv, "--csv") if args.csv else None
    to_stdout = "json" if args.json == "-" or not (args.json or args.csv) else "csv" if args.csv == "-" else None
    from agent.tools.fieldmap import export_field

    lat, lon = _field_points(args)
    out = _resolving(export_field, args.log, lat, lon, json_path, csv_path, config=_optional_config(args.config),
                     when=when)
    points = out["points"]
    if to_stdout == "json":
        print(json.dumps(out, indent=1, allow_nan=False))
    elif to_stdout == "csv":
        w = csv.DictWriter(sys.stdout, fieldnames=list(points[0]))
        w.writeheader()
        w.writerows(points)
    return 0


def _field_points(args):
    """(lat, lon) of `--grid` or `--points`, each checked (ConfigError naming the option)."""
    from agent.shell import config as cfg
    from agent.tools.fieldmap import parse_grid, parse_points_csv

    if args.grid:
        cfg.parse_grid_spec(args.grid)
        return parse_grid(args.grid)
    cfg.check_readable_file(args.points, "--points")
    try:
        lat, lon = parse_points_csv(args.points.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise cfg.ConfigError(f"--points {args.points}: {exc}") from None
    _check_points(lat, lon, args.points)
    return lat, lon


def _fuse(args) -> int:
    return cli_fuse.run(args, field_points=_field_points, field_time=_field_time, resolving=_resolving,
               optional_config=_optional_config)


def _plot(args) -> int:
    from agent.recording.sniff import check_recording
    from agent.shell import config as cfg

    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise cfg.ConfigError("plot needs matplotlib, which is not installed: pip install 'driftnav[plot]' "
                              "(the plot extra)") from None
    check_recording(args.log)
    when = _field_time(args.time)
    if cfg.check_output_path(args.png, "--png") is None:
        raise cfg.ConfigError("--png -: expected a file name")
    _check_image_name(args.png)
    from agent.tools.fieldmap import plot_log

    print(f"wrote {_resolving(plot_log, args.log, args.png, config=_optional_config(args.config), when=when)}")
    return 0


def _reprocess(args) -> int:
    from agent.shell.config import ConfigError

    _check_number(args.workers, "--workers", 1, 1024, integer=True)
    attrs = {}
    for item in args.attr:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--attr {item}: expected KEY=VALUE")
        attrs[key.strip()] = value
    from agent.shell.reprocess import reprocess

    return reprocess(args.paths, args.out, workers=args.workers, scheduler=args.scheduler,
                     config=_optional_config(args.config), attrs=attrs, verbose=args.verbose,
                     history=f"driftnav reprocess {' '.join(map(str, args.paths))} --out {args.out}")


COMMANDS = {"run": _run, "demo": _demo, "replay": _replay, "field": _field, "plot": _plot, "reprocess": _reprocess,
            "fuse": _fuse}


def main(argv=None) -> int:
    """The command line; its exit code: 0, 1 (a demo or reprocess that failed), 2 (bad input),
    130 (interrupted by Ctrl-C)."""
    log = logging.getLogger("driftnav.cli")
    try:
        args = _parser().parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
        _setup_logging(args.verbose)
        return COMMANDS[args.cmd](args)
    except KeyboardInterrupt:
        log.error("interrupted (Ctrl-C)")
        return EXIT_INTERRUPTED
    except (ValueError, OSError, ImportError) as exc:   # ConfigError, NotARecording, a missing extra ... name their input
        text = str(exc) if not isinstance(exc, OSError) or not exc.filename else \
            f"{exc.filename}: {exc.strerror or exc}"
        log.error("%s", " ".join(text.split()) or type(exc).__name__)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    raise SystemExit(main())
