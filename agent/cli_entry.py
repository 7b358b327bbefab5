"""The `driftnav` console script (pyproject's [project.scripts]): `python -m agent` by another
name; `--version` is one of its options (the version itself: agent.version)."""

from __future__ import annotations

from agent.__main__ import main

if __name__ == "__main__":
    raise SystemExit(main())
