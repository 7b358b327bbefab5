"""The `driftnav` command: `pip install .` into a fresh virtual environment gives a console
script with `--version` and the same subcommands as `python -m agent`, and ships the page."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from agent.cli_entry import main
from agent.version import package_version

ROOT = Path(__file__).resolve().parents[1]
SUBCOMMANDS = ("run", "demo", "replay", "field", "plot")


def test_version_flag_and_pass_through(capsys):
    assert main(["--version"]) == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert package_version() == version
    assert capsys.readouterr().out.strip() == f"driftnav {version}"
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    usage = capsys.readouterr().out
    assert all(cmd in usage for cmd in SUBCOMMANDS)


def test_entry_point_is_declared():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"]["driftnav"] == "agent.cli_entry:main"
    assert {"web", "live", "plot"} <= set(project["optional-dependencies"])


def _builds_wheels_offline() -> bool:
    import importlib.util

    import setuptools

    major, minor = (int(x) for x in setuptools.__version__.split(".")[:2])
    return (major, minor) >= (70, 1) or importlib.util.find_spec("wheel") is not None


@pytest.mark.slow
def test_pip_install_gives_a_working_command(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    # The new environment sees this interpreter's packages (numpy, pymavlink, setuptools ...)
    # through a .pth line, so the install needs no network: --no-deps --no-build-isolation.
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "outer.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    # Offline when the setuptools at hand builds wheels itself (>= 70.1, or with `wheel`);
    # otherwise pip fetches a build backend from the package index, as `make` does.
    offline = ["--no-build-isolation", "--no-index"] if _builds_wheels_offline() else []
    # from a copy: pip builds a local directory in place, and must not leave build/ in the sources
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__",
                                                             "logs", "bench", "tests", "*.mcap"))
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", *offline, str(src)],
                   check=True, timeout=600, env=env, cwd=tmp_path)
    exe = venv / "bin" / "driftnav"
    assert exe.exists()
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert out.stdout.strip() == f"driftnav {version}"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert out.returncode == 0 and all(cmd in out.stdout for cmd in SUBCOMMANDS), out.stdout + out.stderr
    # the installed copy (not this source tree) answers, and carries the status page's files
    check = ("import agent, importlib.resources as r; print(agent.__file__); "
             "print(all(r.files('agent.shell').joinpath('static', n).is_file() "
             "for n in ('index.html', 'app.js', 'style.css')))")
    out = subprocess.run([str(py), "-c", check], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    where, has_page = out.stdout.split()
    assert Path(where).is_relative_to(venv) and has_page == "True", out.stdout + out.stderr
