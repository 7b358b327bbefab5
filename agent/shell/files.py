"""The few file operations the drivers share."""

from __future__ import annotations

import json
import os
from pathlib import Path

from agent.core.plans import MissionItem, format_plan, format_wpl, parse_mission


def write_json_atomic(path, obj) -> Path:
    """Write `obj` as JSON to `path` so that a reader (or a crash) never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, default=float))
    os.replace(tmp, path)
    return path


def load_mission(path) -> list[MissionItem]:
    """Items of the WPL or .plan file at `path` (format picked by content, not name)."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        return parse_mission(text)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def save_mission(path, items: list[MissionItem]) -> None:
    """Write `items` as .plan if `path` ends in .plan, else as QGC WPL 110."""
    path = Path(path)
    text = format_plan(items) if path.suffix == ".plan" else format_wpl(items)
    path.write_text(text, encoding="utf-8")
