"""How every bench stamps and writes its results (`bench/results/*.json`)."""

from __future__ import annotations

import datetime
import json
from pathlib import Path


def utc_stamp() -> str:
    """Now, in UTC, to the second: when a result was measured."""
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_json(path: Path | None, doc: dict, indent: int = 1) -> None:
    """Write a bench's result document to `path` (its folder created), nothing when None."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=indent) + "\n", encoding="utf-8")
