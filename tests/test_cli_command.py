"""The `driftnav` command: `pip install .` into a fresh virtual environment gives a console
script with `--version` and the same subcommands as `python -m agent`, and ships the page; every
help names the program driftnav, every option has help and a default, `-v` goes anywhere, and
connection strings are spelled one way everywhere."""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from agent.__main__ import _parser
from agent.cli_entry import main
from agent.version import package_version
from tests.support.cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
SUBCOMMANDS = ("run", "demo", "replay", "field", "plot")
ALL_SUBCOMMANDS = (*SUBCOMMANDS, "reprocess", "fuse")


def test_version_flag_and_pass_through(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert package_version() == version
    assert capsys.readouterr().out.strip() == f"driftnav {version}"
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    usage = capsys.readouterr().out
    assert all(cmd in usage for cmd in SUBCOMMANDS)
    assert "--version" in usage


def test_python_m_agent_is_driftnav():
    """The program's name and version, as a process: `python -m agent` says driftnav."""
    out = run_cli("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"driftnav {package_version()}", out.stderr
    out = run_cli("replay", "--help")
    assert out.returncode == 0 and out.stdout.startswith("usage: driftnav replay "), out.stdout


@pytest.mark.parametrize("command", [None, *ALL_SUBCOMMANDS])
def test_every_help_names_driftnav(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"] if command else ["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: driftnav {command or ''}".rstrip()), text[:200]
    assert "python -m agent" not in text
    assert "-v, --verbose" in text


def _options():
    """(subcommand, argparse action) of every option and positional the command line has."""
    parser = _parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    yield from ((None, a) for a in parser._actions if a is not sub)
    for name, command in sub.choices.items():
        yield from ((name, a) for a in command._actions)


def test_every_option_has_help_and_says_its_default():
    """Each option's help says what it is and its default (or that it is required)."""
    missing = []
    for command, action in _options():
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        text = action.help or ""
        positional = not action.option_strings
        if not text.strip() or not (positional or action.required or "default" in text or "required" in text):
            missing.append((command, action.option_strings or action.dest, text))
    assert not missing, missing


@pytest.mark.parametrize("argv", [["-v", "replay", "x.mcap"], ["replay", "-v", "x.mcap"], ["replay", "x.mcap", "-v"],
                                  ["--verbose", "demo"], ["demo", "--verbose"]])
def test_verbose_anywhere(argv):
    args = _parser().parse_args(argv)
    assert args.verbose is True
    assert _parser().parse_args([a for a in argv if a not in ("-v", "--verbose")]).verbose is False


LEVELS = ("from agent.__main__ import _setup_logging; import logging, sys; _setup_logging(sys.argv[1] == 'v'); "
          "print(*(logging.getLogger(n).getEffectiveLevel() for n in ('driftnav.core', 'matplotlib.font_manager')))")


def test_other_libraries_speak_from_warning_unless_verbose():
    """driftnav's own lines from INFO (DEBUG with -v); matplotlib's font-cache INFO and other
    libraries' only with -v. A process's logging, so in a process of its own."""
    quiet, verbose = run_cli("q", python_code=LEVELS), run_cli("v", python_code=LEVELS)
    assert quiet.stdout.split() == [str(logging.INFO), str(logging.WARNING)], quiet.stderr
    assert verbose.stdout.split() == [str(logging.DEBUG), str(logging.INFO)], verbose.stderr


def _connection_strings(text: str) -> list[str]:
    return re.findall(r"--connect[ =]([^\s`'\])]+)", text)


def test_one_spelling_of_connection_strings():
    """The help, the README, the docs and the error messages spell a link as pymavlink does;
    the other tools' spellings are refused with the one to write instead."""
    from agent.shell.config import CONNECT_HELP, URL_FORMS, ConfigError, parse_connect

    forms = [re.escape(f).replace("HOST", "[^:]+").replace("PORT", r"\d+").replace("DEVICE", r"\S+?")
             .replace(r"\[,BAUD\]", r"(,\d+)?") for f in URL_FORMS]
    spelled = lambda url: any(re.fullmatch(f, url) for f in forms)   # noqa: E731
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    found = {str(d.relative_to(ROOT)): _connection_strings(d.read_text()) for d in docs}
    urls = [u for us in found.values() for u in us if "..." not in u and not u.startswith("URL")]
    assert len(urls) >= 3, found
    assert all(spelled(u) for u in urls), found
    examples = re.findall(r"e\.g\. (\S+) or (\S+)\)?$", CONNECT_HELP)[0]
    assert all(spelled(e.rstrip(")")) for e in examples) and all(f in CONNECT_HELP for f in URL_FORMS)
    assert not re.search(r"\b(serial|udp):", CONNECT_HELP + " ".join(URL_FORMS))
    for other, ours in (("udp:0.0.0.0:14550", "udpin:0.0.0.0:14550"), ("serial:/dev/ttyUSB0:57600",
                                                                        "/dev/ttyUSB0,57600")):
        with pytest.raises(ConfigError) as e:
            parse_connect(other)
        assert str(e.value) == f"--connect {other}: write it as pymavlink does, {ours}"
    with pytest.raises(ConfigError) as e:
        parse_connect("bogus:foo")
    assert all(f in str(e.value) for f in URL_FORMS)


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
