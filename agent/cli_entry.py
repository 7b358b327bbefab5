"""The `driftnav` console script (pyproject's [project.scripts]): `python -m agent` by another
name, and the one place the version comes from: the installed distribution's metadata."""

from __future__ import annotations

import importlib.metadata

DISTRIBUTION = "driftnav"


def package_version() -> str:
    """The installed driftnav version (`pip install -e .` installs it too); a source tree that
    was never installed has none to tell."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return "(not installed: pip install -e . gives it a version)"


def main(argv: list[str] | None = None) -> int:
    from agent.__main__ import main as agent_main

    return agent_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
