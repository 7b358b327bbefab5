"""The few file operations the drivers share."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_json_atomic(path, obj) -> Path:
    """Write `obj` as JSON to `path` so that a reader (or a crash) never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, default=float))
    os.replace(tmp, path)
    return path
