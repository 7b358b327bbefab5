"""What the agent can be told: one dataclass shared by the CLI, the drivers and the core.

A TOML `--config` file sets the same names (top level) plus [estimator] (an EstimatorConfig,
as one flat table) and [detector] (DetectorConfig fields); `agent.shell.config` reads and checks it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from agent.core.estimator_config import EstimatorConfig


@dataclass
class AgentConfig:
    connect: str | None = None
    log_dir: Path | None = Path("logs")
    passive: bool = False
    mission_file: Path | None = None
    speed_mps: float | None = None        # through-water speed for steering; else the detector's/learned one
    accept_radius_m: float = 100.0        # until the autopilot's own (WPNAV_RADIUS, NAV_ACC_RAD) is heard
    max_shift_legs: float = 2.0          # a compensated waypoint moves at most this many leg lengths
    target_system: int | None = None
    signing_key_file: str | None = None
    summary_json: Path | None = None
    rotate_mb: float = 256.0
    learn_every: int = 1
    link_quiet_s: float = 10.0           # reopen the link after this long without a packet (wall s)
    upload_retries: int = 3              # further attempts of a failed compensated upload ...
    upload_retry_s: float = 2.0          # ... the first after this long, each next one twice as late
    resume: bool = True                  # rebuild from earlier recordings in log_dir first
    http_port: int | None = None         # the status page (agent.shell.web)
    foxglove_port: int | None = None     # the live Foxglove view (agent.shell.live_view)
    fleet_dir: Path | None = None        # other vehicles' recordings, read as they grow (agent.shell.fleet)
    fleet_poll_s: float = 60.0           # ... looked at again this often (wall s)
    quiet_gcs: bool = False              # no STATUSTEXT / NAMED_VALUE_FLOAT for the ground station
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    detector: dict = field(default_factory=dict)

    def metadata(self) -> dict:
        """JSON-able copy for a recording's metadata (the signing key's path left out)."""
        out = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}
        out.pop("signing_key_file", None)
        out["estimator"] = self.estimator.to_dict()   # its flat table, as TOML writes it
        return out
