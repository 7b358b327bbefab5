"""Run `python -m agent` in a subprocess, as a user would."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cli_env(**extra) -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED="1", **extra)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_cli(*args, timeout: float = 120.0, cwd=None, python_code: str | None = None) -> subprocess.CompletedProcess:
    """`python -m agent ARGS` (or `python -c CODE ARGS`), finished; text stdout and stderr."""
    head = ["-c", python_code] if python_code else ["-m", "agent"]
    return subprocess.run([sys.executable, *head, *map(str, args)], cwd=cwd or ROOT, capture_output=True, text=True,
                          timeout=timeout, env=cli_env())


def _interruptible() -> None:
    """In the child: Ctrl-C as a terminal delivers it. A suite started in the background of a
    non-interactive shell inherits SIGINT ignored, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_cli(*args, cwd=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agent", *map(str, args)], cwd=cwd or ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=cli_env(), preexec_fn=_interruptible)


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip()]
