"""What the agent is told, checked before anything runs: `AgentConfig`, `load_config`, and the
validators of every command-line input (connection URLs, missions, grids, output paths).

Every check raises `ConfigError` (a ValueError) with one line naming the input (the file and
its [table] and key, or the command-line option) and what was expected, so the CLI can print it
and exit 2 instead of a traceback.
"""

from __future__ import annotations

import dataclasses
import errno
import ipaddress
import os
import re
import socket
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path

from agent.core.config import AgentConfig
from agent.core.estimator_config import EstimatorConfig
from agent.core.estimator_config import rules as estimator_rules
from agent.core.plans import waypoints
from agent.core.rules import ConfigError, Rule, check_table
from agent.detection import SPEED_SOURCES, DetectorConfig
from agent.detection.config import NED_CONVENTIONS
from agent.shell.files import load_mission

MAX_SPEED_MPS = 10.0          # through-water speed: no AUV or glider is faster (most < 3 m/s)
MAX_RADIUS_M = 100e3          # acceptance radius: beyond 100 km it is no longer a waypoint
MAX_GRID_POINTS = 1_000_000   # --grid: 1e6 points are ~100 MB of output; more is a typo
MAX_SYSTEM_ID = 255           # MAVLink system ids 1..255 (0 is broadcast)
MAX_PORT = 65535


POSITIVE = Rule("number", 0.0, low_open=True)
TOP_LEVEL = {
    "connect": Rule("str", optional=True),
    "log_dir": Rule("path", optional=True),
    "passive": Rule("bool"),
    "mission_file": Rule("path", optional=True),
    "speed_mps": Rule("number", 0.0, MAX_SPEED_MPS, low_open=True, unit="m/s", optional=True),
    "accept_radius_m": Rule("number", 0.0, MAX_RADIUS_M, low_open=True, unit="m"),
    "max_shift_legs": Rule("number", 0.0, 100.0, low_open=True, unit="leg lengths"),
    "target_system": Rule("int", 1, MAX_SYSTEM_ID, optional=True),
    "signing_key_file": Rule("path", optional=True),
    "summary_json": Rule("path", optional=True),
    "rotate_mb": Rule("number", 0.0, low_open=True, unit="MiB"),
    "learn_every": Rule("int", 0, unit="cycles; 0 = never"),
    "link_quiet_s": Rule("number", 0.0, low_open=True, unit="s"),
    "upload_retries": Rule("int", 0),
    "upload_retry_s": Rule("number", 0.0, low_open=True, unit="s"),
    "resume": Rule("bool"),
    "http_port": Rule("int", 1, MAX_PORT, optional=True),
    "foxglove_port": Rule("int", 1, MAX_PORT, optional=True),
    "fleet_dir": Rule("path", optional=True),
    "fleet_poll_s": Rule("number", 0.0, low_open=True, unit="s"),
    "quiet_gcs": Rule("bool"),
    "estimator": Rule("table"),
    "detector": Rule("table"),
}
assert set(TOP_LEVEL) == {f.name for f in dataclasses.fields(AgentConfig)}

# The command-line option that sets each key (for error messages about overrides).
OPTIONS = {"connect": "--connect", "log_dir": "--log-dir", "passive": "--passive", "mission_file": "--mission",
           "speed_mps": "--speed-mps", "accept_radius_m": "--accept-radius-m", "target_system": "--target-system",
           "signing_key_file": "--signing-key", "summary_json": "--summary-json", "resume": "--no-resume",
           "http_port": "--http-port", "foxglove_port": "--foxglove-port", "quiet_gcs": "--quiet-gcs",
           "fleet_dir": "--fleet"}


def _unit_of(name: str) -> str:
    for suffix, unit in (("_mps2", "m²/s²"), ("_mps", "m/s"), ("_m", "m"), ("_s", "s")):
        if name.endswith(suffix):
            return unit
    return ""


def _rule_from_default(name: str, default) -> Rule:
    """The rule of a keyword parameter from its default: its type, >= 0 (lengths, times, speeds
    and variances > 0), None allowed when that is the default."""
    unit = _unit_of(name)
    if isinstance(default, bool):
        return Rule("bool")
    if isinstance(default, int):
        return Rule("int", 0, unit=unit)
    if isinstance(default, float):
        return Rule("number", 0.0, low_open=bool(unit), unit=unit)
    if isinstance(default, str):
        return Rule("str")
    return Rule("int", 0, unit=unit, optional=True)     # None default: an optional count (store_nodes)


def _detector_rules() -> dict[str, Rule]:
    rules = {f.name: _rule_from_default(f.name, f.default) for f in dataclasses.fields(DetectorConfig)}
    rules["speed_source"] = Rule("str", choices=tuple(SPEED_SOURCES))
    rules["ned_convention"] = Rule("str", choices=tuple(NED_CONVENTIONS))
    rules["speed_mps"] = Rule("number", 0.0, MAX_SPEED_MPS, low_open=True, unit="m/s", optional=True)
    rules["throttle_speed_map"] = Rule("pairs", optional=True)
    for name in ("min_dive_s", "surface_depth_m"):        # 0 is meaningful for these
        rules[name] = dataclasses.replace(rules[name], low_open=False)
    return rules


def validate_config(data: dict, source: str) -> dict:
    """`data` (AgentConfig keys) checked against TOP_LEVEL, [detector] and [estimator]; values
    converted (paths, floats). `source` names where it came from in errors."""
    out = check_table(data, TOP_LEVEL, source)
    if "detector" in out:
        out["detector"] = check_table(out["detector"], _detector_rules(), f"{source} [detector]")
        try:
            DetectorConfig(**out["detector"])
        except ValueError as exc:
            raise ConfigError(f"{source} [detector]: {exc}") from None
    if "estimator" in out:
        table = check_table(out["estimator"], estimator_rules(), f"{source} [estimator]")
        try:
            out["estimator"] = EstimatorConfig.from_options(table)
            from agent.estimation.ensemble import make_estimator
            make_estimator(out["estimator"])
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{source} [estimator]: {exc}") from None
    return out


def read_toml(path) -> dict:
    """A TOML file's tables; ConfigError naming the file (and the line, for bad syntax)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config {path}: cannot read it: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where = f" (line {len(text.splitlines())}, the last)" if "end of document" in str(exc) else ""
        raise ConfigError(f"{path}: invalid TOML: {exc}{where}") from None


def load_config(path: str | Path | None, **overrides) -> AgentConfig:
    """AgentConfig from a TOML file, then non-None keyword overrides (the command line), each
    checked (ConfigError naming the file and key, or the option)."""
    data = validate_config(read_toml(path), str(path)) if path else {}
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in TOP_LEVEL:
            raise ConfigError(f"load_config: unknown setting {key!r}")
        data[key] = TOP_LEVEL[key].check(value, OPTIONS.get(key, key))
    return AgentConfig(**data)


# ----------------------------------------------------------------------------- connections
# pymavlink's spelling (mavutil.mavlink_connection; a serial port is its device path, with the
# baud after a comma as pymavlink's mavserial takes it), the one every help text and error uses.
URL_FORMS = ("udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "tcpin:HOST:PORT", "/dev/DEVICE[,BAUD]")
CONNECT_HELP = ("a pymavlink connection string: udpin:HOST:PORT (listen), udpout:HOST:PORT (send to), "
                "tcp:HOST:PORT (connect to), tcpin:HOST:PORT (listen) or a serial port /dev/DEVICE[,BAUD] "
                "(baud default 115200), e.g. udpin:0.0.0.0:14550 or /dev/ttyACM0,115200")
DEFAULT_BAUD = 115200
# Spellings other tools use, refused with the one to write instead (pymavlink's udp: listens).
RESPELLED = {"udp": lambda rest: f"udpin:{rest}", "serial": lambda rest: ",".join(rest.rsplit(":", 1))}
_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")
BAUDS = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
         1500000, 2000000, 3000000)


@dataclass(frozen=True)
class Endpoint:
    """A parsed --connect URL. `device` is what pymavlink opens; `baud` for serial ports."""

    kind: str            # udpin, udpout, tcp, tcpin or serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def listens(self) -> bool:
        return self.kind in ("udpin", "tcpin")


def _check_host(host: str, url: str) -> None:
    if re.fullmatch(r"[\d.]+", host):                        # all digits and dots: it must be IPv4
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ConfigError(f"--connect {url}: host {host!r} is not an IPv4 address "
                              f"(four numbers 0..255)") from None
        return
    if len(host) > 253 or not all(_HOST_LABEL.match(label) for label in host.split(".")):
        raise ConfigError(f"--connect {url}: host {host!r} is not an IPv4 address or host name")


def parse_connect(url: str) -> Endpoint:
    """Endpoint of a --connect URL (forms in URL_FORMS), or ConfigError naming what is wrong."""
    if not isinstance(url, str) or not url:
        raise ConfigError(f"--connect {url!r}: expected one of {', '.join(URL_FORMS)}")
    if url.startswith("/dev/"):
        device, sep, baud = url.partition(",")
        if sep and not baud.isdigit():
            raise ConfigError(f"--connect {url}: baud {baud!r}: expected one of {', '.join(map(str, BAUDS))}")
        rate = int(baud) if sep else DEFAULT_BAUD
        if rate not in BAUDS:
            raise ConfigError(f"--connect {url}: baud {rate}: expected one of {', '.join(map(str, BAUDS))}")
        try:
            mode = os.stat(device).st_mode
        except OSError:
            raise ConfigError(f"--connect {url}: serial device {device} does not exist") from None
        if not stat.S_ISCHR(mode):
            raise ConfigError(f"--connect {url}: {device} is not a serial device (a recording? use "
                              f"`driftnav replay {device}`)")
        return Endpoint("serial", device=device, baud=rate)
    kind, sep, rest = url.partition(":")
    if kind in RESPELLED:
        raise ConfigError(f"--connect {url}: write it as pymavlink does, {RESPELLED[kind](rest)}")
    if not sep or kind not in ("udpin", "udpout", "tcp", "tcpin"):
        if Path(url).is_file() or url.startswith("file:"):
            raise ConfigError(f"--connect {url}: a file is not a live link; replay a recording with "
                              f"`driftnav replay FILE`")
        raise ConfigError(f"--connect {url}: expected one of {', '.join(URL_FORMS)}")
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--connect {url}: expected {kind}:HOST:PORT")
    if not re.fullmatch(r"\d{1,5}", port) or not 1 <= int(port) <= MAX_PORT:
        raise ConfigError(f"--connect {url}: port {port!r}: expected an integer in [1, {MAX_PORT}]")
    _check_host(host, url)
    return Endpoint(kind, host, int(port), device=f"{kind}:{host}:{port}")


def check_endpoint_usable(ep: Endpoint, url: str) -> None:
    """Resolve a host name; for a listening URL, check the port is free on that address."""
    if ep.kind == "serial":
        return
    try:
        addr = socket.getaddrinfo(ep.host, ep.port, socket.AF_INET)[0][4][0]
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(f"--connect {url}: cannot resolve host {ep.host!r}: {exc.strerror or exc}") from None
    if ep.listens:
        _check_can_listen(socket.SOCK_DGRAM if ep.kind == "udpin" else socket.SOCK_STREAM, addr, ep.host, ep.port,
                          f"--connect {url}", "another agent or router listening?")


def check_tcp_port_free(port: int, option: str, host: str = "0.0.0.0") -> None:
    """A TCP port the status page or the live view can listen on (all interfaces, as they do)."""
    _check_can_listen(socket.SOCK_STREAM, host, host, port, f"{option} {port}", "another agent or server on it?")


def _check_can_listen(kind: int, addr: str, host: str, port: int, what: str, hint: str) -> None:
    """A probe bind without SO_REUSEADDR for UDP, so it also sees another listener that uses it;
    TCP with it, so a socket in TIME_WAIT is not "in use"."""
    with socket.socket(socket.AF_INET, kind) as probe:
        if kind == socket.SOCK_STREAM:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((addr, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(f"{what}: port {port} is already in use on {host} ({hint})") from None
            if exc.errno == errno.EACCES:
                raise ConfigError(f"{what}: port {port} needs privileges; use a port >= 1024") from None
            raise ConfigError(f"{what}: cannot listen on {host}:{port}: {exc.strerror}") from None


# ----------------------------------------------------------------------------- files and grids
MAX_LAT_DEG, MAX_LON_DEG = 90.0, 180.0


def check_mission(path, option: str = "--mission") -> None:
    """A mission file that exists, parses, has at least one waypoint, and only lat/lon in range."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{option} {path}: no such file")
    try:
        items = load_mission(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{option} {exc}" if str(exc).startswith(str(path)) else f"{option} {path}: {exc}") from None
    wps = waypoints(items)
    if not wps:
        raise ConfigError(f"{option} {path}: no waypoints (NAV_WAYPOINT items after home); expected at least one")
    for it in [items[0]] + wps:
        if not -MAX_LAT_DEG <= it.lat_deg <= MAX_LAT_DEG:
            raise ConfigError(f"{option} {path}: item seq {it.seq} latitude {it.lat_deg:g}: expected degrees "
                              f"in [-90, 90]")
        if not -MAX_LON_DEG <= it.lon_deg <= MAX_LON_DEG:
            raise ConfigError(f"{option} {path}: item seq {it.seq} longitude {it.lon_deg:g}: expected degrees "
                              f"in [-180, 180]")


def check_readable_file(path, option: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{option} {path}: no such file")
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory, expected a file")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"{option} {path}: not readable")
    return path


def check_output_path(path, option: str) -> Path | None:
    """An output file: "-" is stdout (None); else its directory must exist and be writable."""
    if str(path) == "-":
        return None
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory, expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"{option} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"{option} {path}: directory {parent} is not writable")
    return path


def check_output_dir(path, option: str) -> Path:
    """A directory the agent may create: an existing directory, or one whose parent exists."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {path}: exists and is not a directory")
    anchor = path if path.exists() else next((p for p in path.parents if p.exists()), Path("."))
    if not os.access(anchor, os.W_OK):
        raise ConfigError(f"{option} {path}: {anchor} is not writable")
    return path


def parse_grid_spec(spec: str) -> tuple[float, float, float, float, int, int]:
    """"LAT0,LAT1,LON0,LON1,NLAT,NLON" checked: latitudes in [-90, 90], longitudes in
    [-180, 180], counts >= 1 and NLAT x NLON <= MAX_GRID_POINTS."""
    form = "LAT0,LAT1,LON0,LON1,NLAT,NLON"
    parts = [p.strip() for p in str(spec).split(",")]
    if len(parts) != 6:
        raise ConfigError(f"--grid {spec}: expected {form} (6 comma-separated values), got {len(parts)}")
    names = form.split(",")
    vals: list[float] = []
    for name, p in zip(names[:4], parts[:4]):
        try:
            v = float(p)
        except ValueError:
            raise ConfigError(f"--grid {spec}: {name} {p!r} is not a number (degrees)") from None
        limit = MAX_LAT_DEG if name.startswith("LAT") else MAX_LON_DEG
        if not -limit <= v <= limit:
            raise ConfigError(f"--grid {spec}: {name} {p}: expected degrees in [{-limit:g}, {limit:g}]")
        vals.append(v)
    counts = []
    for name, p in zip(names[4:], parts[4:]):
        if not re.fullmatch(r"\d+", p) or int(p) < 1:
            raise ConfigError(f"--grid {spec}: {name} {p!r}: expected an integer >= 1")
        counts.append(int(p))
    if counts[0] * counts[1] > MAX_GRID_POINTS:
        raise ConfigError(f"--grid {spec}: {counts[0]} x {counts[1]} = {counts[0] * counts[1]} points; "
                          f"expected at most {MAX_GRID_POINTS}")
    return (*vals, *counts)
