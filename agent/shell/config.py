"""Reading the agent's configuration: a TOML file, then the command line's overrides."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from agent.core.config import AgentConfig


def load_config(path: str | Path | None, **overrides) -> AgentConfig:
    """AgentConfig from a TOML file, then non-None keyword overrides (the command line)."""
    data = tomllib.loads(Path(path).read_text()) if path else {}
    names = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"config {path}: unknown keys {sorted(unknown)}; known: {sorted(names)}")
    data |= {k: v for k, v in overrides.items() if v is not None}
    for key in ("log_dir", "mission_file", "summary_json"):
        if isinstance(data.get(key), str):
            data[key] = Path(data[key])
    return AgentConfig(**data)
