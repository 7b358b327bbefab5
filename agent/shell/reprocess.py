"""`reprocess`: an archive of missions through the replay path in parallel on Dask, into one Dataset.

Each mission (`agent.shell.missions`) is one Dask task that runs `agent.shell.replay.replay` on
it, exactly as `python -m agent replay` does, and returns its surfacings as a
`SurfacingTable` (small: a few numbers a dive). The driver submits every task at once to a
`dask.distributed` client -- a `LocalCluster` of worker processes (one thread each: the
estimator is Python and NumPy, which the GIL would serialise) or an existing cluster's
scheduler -- reports each mission as it finishes, and writes the tables as one xarray Dataset
(`agent.recording.archive`) to Zarr or CF NetCDF. A mission that fails is reported with its
reason and left out; the others go on. Dask, xarray and zarr/netCDF4 are the `archive` extra.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from agent.core.config import AgentConfig
from agent.recording.archive import NUMBERS, PUBLISHER_ATTRS, SurfacingTable, archive_dataset
from agent.recording.channels import model_weights
from agent.recording.skill import dive_forecasts
from agent.recording.sniff import check_recording
from agent.shell.config import ConfigError, check_output_dir, check_output_path
from agent.shell.missions import MissionInput, find_missions
from agent.shell.replay import Replayed, replay

EXIT_OK, EXIT_FAILED = 0, 1
OUTPUT_FORMATS = {".zarr": "zarr", ".nc": "netcdf"}
ZARR_MARKERS = (".zgroup", ".zmetadata", "zarr.json")      # what a Zarr store (format 2 or 3) holds at its top
ARCHIVE_EXTRA = "pip install 'driftnav[archive]'"
SCHEDULER_TIMEOUT_S = 20.0


@dataclass
class MissionResult:
    """What one task returns: the mission's table (None when it failed, and `error` says why),
    the worker's wall time, the replay's warning lines."""

    mission: str
    table: SurfacingTable | None
    seconds: float
    warnings: list[str] = field(default_factory=list)
    error: str = ""


def method_text(estimator) -> str:
    """The estimator in a few words, for the Dataset's `method` attribute."""
    lead = "driftnav GP-EM (Lee et al., ICRA 2019): each dive's drift an integral observation of a divergence-free"
    members = getattr(estimator, "members", None)
    if members is not None:
        return (f"{lead} Gaussian-process current; an ensemble of candidate priors ({', '.join(members)}) combined "
                f"by {'dynamic model averaging' if estimator.combine == 'bma' else 'stacking'} of their calibrated "
                f"one-dive-ahead forecasts")
    cfg = estimator.config
    return f"{lead} Gaussian-process current; one prior (kernel {cfg.kernel}, time model {cfg.prior.time_model})"


def surfacing_table(rep: Replayed, name: str) -> SurfacingTable:
    """Every surfacing a replay saw (accepted by the estimator or refused), in order, as columns
    (`agent.recording.archive.NUMBERS`): times in Unix seconds, drifts and forecasts as currents
    (over the dive's duration), forecasts NaN where there was none (a mission's first accepted
    dive, a refused one). ValueError when the log never gave the vehicle's Unix time."""
    offset = rep.unix_offset_s
    ups = list(rep.updates)
    if ups and offset is None:
        raise ValueError(f"{name}: the recording never gave the vehicle's Unix time, so its surfacings cannot be "
                         f"placed in time")
    dives = {id(d.cycle): d for d in rep.mission.dives} if rep.mission is not None else {}
    records = iter(rep.cycles)                     # one per accepted update, in order
    recs = [next(records) if u.result is not None else None for u in ups]
    kept = [r for r in recs if r is not None]
    scored = iter(dive_forecasts(
        [r["index"] for r in kept], [r["duration_s"] for r in kept],
        [(r["drift_east_m"], r["drift_north_m"]) for r in kept],
        [None if k == 0 else (r["predicted_drift_east_m"], r["predicted_drift_north_m"]) for k, r in enumerate(kept)]))
    nan2 = np.full(2, np.nan)
    cols: dict[str, list] = {n: [] for n in NUMBERS}
    names, weights = [], []
    for up, rec in zip(ups, recs):
        cycle, ev = up.surfaced.cycle, up.surfaced
        dive = dives.get(id(cycle))
        f = next(scored) if rec is not None else None
        drift, T = cycle.drift_en_m, cycle.duration_s
        forecast = nan2 if f is None or f.driftnav_en_m is None else f.driftnav_en_m
        forecast_std = nan2 if f is None or f.driftnav_en_m is None else np.sqrt(
            np.maximum(np.diag(rec["predicted_drift_cov_m2"]), 0.0))
        persistence = nan2 if f is None or f.persistence_en_m is None else f.persistence_en_m
        current = up.current_mean if up.current_mean is not None else nan2
        std = np.sqrt(np.maximum(np.diag(up.current_cov), 0.0)) if up.current_cov is not None else nan2
        own = dive.onboard_dac_en_mps if dive is not None and dive.onboard_dac_en_mps is not None else nan2
        row = {"time": cycle.surface_time_s + offset, "dive_start_time": cycle.dive_time_s + offset,
               "lat": ev.fix_lat_deg, "lon": ev.fix_lon_deg,
               "drift_current_east": drift[0] / T, "drift_current_north": drift[1] / T,
               "vehicle_current_east": own[0], "vehicle_current_north": own[1],
               "current_east": current[0], "current_north": current[1],
               "current_east_std": std[0], "current_north_std": std[1],
               "forecast_current_east": forecast[0] / T, "forecast_current_north": forecast[1] / T,
               "forecast_current_east_std": forecast_std[0] / T, "forecast_current_north_std": forecast_std[1] / T,
               "forecast_error": np.hypot(*(forecast - drift)),
               "persistence_current_east": persistence[0] / T, "persistence_current_north": persistence[1] / T,
               "persistence_error": np.hypot(*(persistence - drift))}
        for k in NUMBERS:
            cols[k].append(float(row[k]))
        names.append(str(dive.dive) if dive is not None else str(up.index))
        weights.append(model_weights(up.hyperparameters) if rec is not None else {})
    members = list(dict.fromkeys(m for w in weights for m in w))
    mission = rep.mission
    return SurfacingTable(
        mission=name, vehicle=(mission.vehicle if mission is not None else _autopilot_name(rep)) or "",
        log_format=mission.format if mission is not None else "mavlink", method=method_text(rep.estimator),
        columns={k: np.array(v, dtype=np.float64) for k, v in cols.items()}, dives=names,
        accepted=np.array([r is not None for r in recs], dtype=bool),
        weights={m: np.array([w.get(m, np.nan) for w in weights], dtype=np.float64) for m in members})


def _autopilot_name(rep: Replayed) -> str:
    ident = rep.core.identity
    if ident.system_id is None:
        return ""
    return f"system {ident.system_id}" + (f" uid {ident.uid}" if ident.uid else "")


class _Capture(logging.Handler):
    """WARNING and above of driftnav's loggers, from one thread (a task's), as text."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.lines: list[str] = []

    def emit(self, record) -> None:
        if record.thread == self.thread:
            self.lines.append(" ".join(record.getMessage().split()))


def process_mission(mission: MissionInput, config: AgentConfig | None = None) -> MissionResult:
    """One Dask task: the mission replayed as `python -m agent replay` does, as a table. A
    mission that cannot be read or replayed comes back with its `error` (not raised: the
    worker would log it a second time)."""
    t0 = time.perf_counter()
    capture = _Capture()
    logger = logging.getLogger("driftnav")
    logger.addHandler(capture)
    try:
        check_recording(mission.log)
        rep = replay(mission.log, config=config, cache_dir=mission.cache_dir, progress=False)
        table, error = surfacing_table(rep, mission.name), ""
    except Exception as exc:
        table, error = None, failure_reason(exc)
    finally:
        logger.removeHandler(capture)
    return MissionResult(mission.name, table, time.perf_counter() - t0, capture.lines, error)


def failure_reason(exc: BaseException) -> str:
    """One line: the message of an error that names its input (ValueError, OSError,
    ImportError), else its type, message and where it was raised (a bug to report)."""
    text = " ".join(str(exc).split())
    if isinstance(exc, (ValueError, OSError, ImportError)) and text:
        return text
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(exc).__name__}: {text}{where}" if text else f"{type(exc).__name__}{where}"


@contextmanager
def dask_client(workers: int = 2, scheduler: str | None = None):
    """A `dask.distributed` Client: of the cluster at `scheduler`, else of a LocalCluster of
    `workers` single-threaded worker processes (no dashboard), closed afterwards."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ImportError(f"reprocess needs dask.distributed, the archive extra: {ARCHIVE_EXTRA}") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ValueError(f"--scheduler {scheduler}: cannot connect: {failure_reason(exc)}") from None
        with client:
            yield client
        return
    quiet = logging.getLogger("distributed")       # the scheduler runs here: its INFO lines are noise
    level = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        # no dashboard; the scheduler's own HTTP routes on any free port (8787 may be another cluster's)
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, silence_logs=logging.WARNING
                          ) as cluster, Client(cluster) as client:
            yield client
    finally:
        quiet.setLevel(level)


def run_missions(client, missions: list[MissionInput], config: AgentConfig | None = None,
                 on_done: Callable | None = None) -> tuple[list[MissionResult], dict[str, str]]:
    """Every mission as one task on `client`, the largest logs first; `on_done(mission, result)`
    as each ends. Returns the results of the missions that worked, in the order given, and
    {mission: reason} of those that failed."""
    from dask.distributed import as_completed

    token = uuid.uuid4().hex[:8]
    largest_first = sorted(missions, key=_input_bytes, reverse=True)   # a long mission last would run alone
    futures = {client.submit(process_mission, m, config, key=f"reprocess-{token}-{i}-{m.name}",
                             priority=len(missions) - i): m for i, m in enumerate(largest_first)}
    done: dict[str, MissionResult] = {}
    failed: dict[str, str] = {}
    for fut in as_completed(futures):
        m = futures[fut]
        try:
            res = fut.result()
        except Exception as exc:        # the worker died (KilledWorker), or the task could not run
            res = MissionResult(m.name, None, float("nan"), error=failure_reason(exc))
        if res.error:
            failed[m.name] = res.error
        else:
            done[m.name] = res
        fut.release()
        if on_done is not None:
            on_done(m, res)
    return [done[m.name] for m in missions if m.name in done], {m.name: failed[m.name] for m in missions
                                                                if m.name in failed}


def _input_bytes(mission: MissionInput) -> int:
    """The size of a mission's log (its files), a guess at how long it takes."""
    log = mission.log
    return log.stat().st_size if log.is_file() else sum(f.stat().st_size for f in log.iterdir() if f.is_file())


def check_output(out) -> tuple[Path, str]:
    """(path, "zarr" | "netcdf") for `--out`, by its suffix, in a writable place; ValueError for
    anything else, and for an existing folder that is not a Zarr store (writing would replace
    its contents)."""
    path = Path(out)
    kind = OUTPUT_FORMATS.get(path.suffix.lower())
    if kind is None:
        raise ConfigError(f"--out {path}: expected a name ending .zarr (Zarr store) or .nc (CF NetCDF)")
    if kind == "netcdf":
        return check_output_path(path, "--out"), kind
    check_output_dir(path, "--out")
    if path.exists() and not (path.is_dir() and any((path / m).exists() for m in ZARR_MARKERS)):
        raise ConfigError(f"--out {path}: exists and is not a Zarr store; refusing to replace it")
    return path, kind


def write_dataset(ds, path: Path, kind: str) -> None:
    """The Dataset to a Zarr store (format 2, consolidated metadata: readable by zarr-python 2
    and 3) or a NetCDF-4 file (netCDF4)."""
    if kind == "zarr":
        ds.to_zarr(path, mode="w", zarr_format=2, consolidated=True)
    else:
        ds.to_netcdf(path, engine="netcdf4", format="NETCDF4")


def reprocess(paths, out, *, workers: int = 2, scheduler: str | None = None, config: AgentConfig | None = None,
              attrs: dict | None = None, history: str = "", verbose: bool = False, echo: Callable = print) -> int:
    """The `reprocess` command: find the missions, run them on Dask with one line per mission as
    it finishes, write the Dataset. EXIT_OK when every mission was processed, EXIT_FAILED when
    any failed (each named with its reason; the Dataset holds the others, and is not written
    when no mission gave a surfacing). Bad input raises ValueError/OSError naming it."""
    path, kind = check_output(out)
    missions, skipped = find_missions(paths)
    if skipped:
        echo(f"not missions, skipped: {', '.join(str(s) for s in skipped)}")
    try:
        import xarray  # noqa: F401
        __import__("zarr" if kind == "zarr" else "netCDF4")
    except ImportError as exc:
        raise ImportError(f"reprocess --out {path}: {exc.name} is not installed: {ARCHIVE_EXTRA}") from None
    count = [0]

    def report(m: MissionInput, res: MissionResult) -> None:
        count[0] += 1
        head = f"[{count[0]}/{len(missions)}] {m.name}:"
        if res.error:
            echo(f"{head} FAILED: {res.error}")
            return
        n, ok = len(res.table), int(res.table.accepted.sum())
        refused = f" ({n - ok} refused)" if ok < n else ""
        extra = f", {len(res.warnings)} warnings" if res.warnings else ""
        echo(f"{head} {ok} cycles{refused} in {res.seconds:.1f} s{extra}")
        for line in res.warnings if verbose else ():
            echo(f"    {line}")

    unsaid = [k for k in PUBLISHER_ATTRS if k not in (attrs or {})]
    if unsaid:
        echo(f"ACDD attributes only the publisher can give, not given (--attr KEY=VALUE): {', '.join(unsaid)}")
    where = f"the cluster at {scheduler}" if scheduler else f"{workers} local worker process(es)"
    echo(f"reprocessing {_count(len(missions), 'mission')} on {where}")
    t0 = time.perf_counter()
    with dask_client(workers, scheduler) as client:
        results, failed = run_missions(client, missions, config, on_done=report)
    created = time.time()
    tables = [r.table for r in results]
    rows = sum(len(t) for t in tables)
    if rows:
        ds = archive_dataset(tables, created_unix_s=created, history=history, failed=failed, attrs=attrs)
        write_dataset(ds, path, kind)
        echo(f"wrote {path}: {_count(rows, 'surfacing')} of {_count(sum(1 for t in tables if len(t)), 'mission')} "
             f"in {time.perf_counter() - t0:.1f} s")
    else:
        echo(f"no surfacing in any mission: {path} not written")
    if failed:
        echo(f"{len(failed)} of {_count(len(missions), 'mission')} failed: {', '.join(failed)}")
        return EXIT_FAILED
    return EXIT_OK if rows else EXIT_FAILED


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"
