"""The `driftnav` console script: `python -m agent` plus `--version`.

`driftnav --version` (or `-V`) prints the installed distribution's version and exits; every
other argument list goes to `agent.__main__.main` unchanged, so the subcommands are the same.
"""

from __future__ import annotations

import sys

from agent.version import package_version


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if args[:1] in (["--version"], ["-V"]):
        print(f"driftnav {package_version()}")
        return 0
    from agent.__main__ import main as agent_main

    return agent_main(args)


if __name__ == "__main__":
    raise SystemExit(main())
