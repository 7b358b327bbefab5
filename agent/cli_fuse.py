"""The `fuse` subcommand: several vehicles' missions learnt as one field (agent.tools.fuse).

    python -m agent fuse MISSION... [--json SUMMARY.json] [--config C.toml]
        [--grid LAT0,LAT1,LON0,LON1,NLAT,NLON | --points POINTS.csv] [--field-json F.json] [--field-csv F.csv]
        [--time T]

Kept apart from `agent.__main__` (which only registers it) so that the command is one module.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def add_parser(sub, time_help: str) -> None:
    fu = sub.add_parser("fuse", help="learn one current field from several vehicles' missions and score each "
                                     "vehicle's next-dive forecasts fused, alone and by persistence")
    fu.add_argument("missions", nargs="+", type=Path, metavar="MISSION",
                    help="MCAP recordings, glider folders (Seaglider, Slocum with a cac/ subfolder) or IOOS files")
    fu.add_argument("--json", type=Path, metavar="FILE",
                    help="write the fusion's summary here: per-vehicle forecast RMS, errors (default: none)")
    fu.add_argument("--config", type=Path,
                    help="TOML AgentConfig: its [estimator] is the fusion's estimator (default: the defaults)")
    where = fu.add_mutually_exclusive_group()
    where.add_argument("--points", type=Path, metavar="CSV",
                       help="export the fused field at these points: CSV with a lat,lon header (default: no export)")
    where.add_argument("--grid", metavar="LAT0,LAT1,LON0,LON1,NLAT,NLON",
                       help="export the fused field on a regular grid: bounds in degrees, counts (default: no export)")
    fu.add_argument("--field-json", metavar="FILE",
                    help="the field export's JSON file, - for stdout (default: stdout, without --field-csv)")
    fu.add_argument("--field-csv", metavar="FILE", help="the field export's CSV file, - for stdout (default: none)")
    fu.add_argument("--time", help=time_help)


def run(args, *, field_points, field_time, resolving, optional_config) -> int:
    """The command, with the field export's input checks shared with `field` (passed in)."""
    from agent.shell import config as cfg

    for mission in args.missions:
        if not mission.exists():
            raise cfg.ConfigError(f"{mission}: no such file or directory")
    for option, path in (("--json", args.json), ("--field-json", args.field_json), ("--field-csv", args.field_csv)):
        if path is not None and str(path) != "-":
            cfg.check_output_path(path, option)
    exporting = args.grid or args.points
    if (args.field_json or args.field_csv or args.time) and not exporting:
        raise cfg.ConfigError("--field-json/--field-csv/--time: expected --grid or --points to say where")
    if args.field_json == "-" and args.field_csv == "-":
        raise cfg.ConfigError("--field-json - and --field-csv -: only one of them can go to stdout")
    when = field_time(args.time)
    lat = lon = None
    if exporting:
        lat, lon = field_points(args)
    from agent.shell.missions import require_mission
    from agent.tools.fuse import fuse_missions, table, write_summary

    for mission in args.missions:
        require_mission(mission)    # each one readable, before any is replayed
    estimate = fuse_missions(args.missions, optional_config(args.config))
    print(table(estimate))
    write_summary(estimate, args.json)
    if exporting:
        from agent.tools.fieldmap import write_field

        to_stdout = args.field_json == "-" or args.field_csv == "-" or not (args.field_json or args.field_csv)
        json_path = None if args.field_json in (None, "-") else args.field_json
        csv_path = None if args.field_csv in (None, "-") else args.field_csv
        out = resolving(write_field, estimate, lat, lon, json_path, csv_path, when)
        if to_stdout and args.field_csv == "-":
            w = csv.DictWriter(sys.stdout, fieldnames=list(out["points"][0]))
            w.writeheader()
            w.writerows(out["points"])
        elif to_stdout:
            print(json.dumps(out, indent=1, allow_nan=False))
    return 0
