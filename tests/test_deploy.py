"""Deployment files: the Dockerfile's BlueOS labels parse and say what BlueOS reads (BlueOS docs,
"Extensions" > "Metadata (Dockerfile)"), and the systemd unit verifies and restarts on failure."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLUEOS_TYPES = {"device-integration", "other", "tool", "example"}
BLUEOS_MAX_TAGS = 10
SEMVER = re.compile(r"\d+\.\d+\.\d+(-[0-9A-Za-z.-]+)?")
BLUEOS_ROUTER_INTERNAL_LINK = "tcp:127.0.0.1:5777"   # BlueOS's always-on "Internal Link" endpoint


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile: comments dropped, `\\` line continuations joined
    (Docker joins them before parsing, inside quotes too)."""
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", "", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def labels(text: str) -> dict[str, str]:
    out = {}
    for word, rest in dockerfile_instructions(text):
        if word == "LABEL":
            for pair in shlex.split(rest):
                key, _, value = pair.partition("=")
                out[key] = value
    return out


@pytest.fixture(scope="module")
def dockerfile() -> str:
    return (ROOT / "Dockerfile").read_text()


def test_blueos_labels(dockerfile):
    lab = labels(dockerfile)
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert lab["version"] == version and SEMVER.fullmatch(lab["version"])
    assert lab["type"] in BLUEOS_TYPES
    tags = json.loads(lab["tags"])
    assert 0 < len(tags) <= BLUEOS_MAX_TAGS and all(re.fullmatch(r"[a-z0-9-]+", t) for t in tags)
    authors = json.loads(lab["authors"])
    assert authors and all({"name", "email"} <= set(a) for a in authors)
    for key in ("company", "maintainer"):
        assert {"about", "name", "email"} <= set(json.loads(lab[key]))
    assert lab["readme"].startswith("https://") and "{tag}" in lab["readme"]
    links = json.loads(lab["links"])
    assert links and all(v.startswith(("https://", "mailto:", "tel:")) for v in links.values())
    assert lab["requirements"]


def test_permissions_are_docker_create_json(dockerfile):
    perms = json.loads(labels(dockerfile)["permissions"])
    host = perms["HostConfig"]
    # Docker Engine API ContainerCreate: HostConfig.Binds are "host:container[:mode]"
    binds = [b.split(":") for b in host["Binds"]]
    assert ["/usr/blueos/extensions/driftnav", "/data", "rw"] in binds
    assert host["NetworkMode"] == "host"        # reaches the router's 127.0.0.1 endpoint
    assert host["Memory"] > 0 and 0 < host["CpuQuota"] <= host["CpuPeriod"]
    env = dict(pair.split("=", 1) for word, rest in dockerfile_instructions(dockerfile)
               if word == "ENV" for pair in shlex.split(rest))
    assert env["DRIFTNAV_CONNECT"] == BLUEOS_ROUTER_INTERNAL_LINK
    assert {f"{env['DRIFTNAV_HTTP_PORT']}/tcp", f"{env['DRIFTNAV_FOXGLOVE_PORT']}/tcp"} == set(perms["ExposedPorts"])
    assert "/data" in dict(dockerfile_instructions(dockerfile))["VOLUME"]


def test_image_base_and_command(dockerfile):
    ins = dockerfile_instructions(dockerfile)
    args = {rest.split("=", 1)[0]: rest.split("=", 1)[1] for word, rest in ins if word == "ARG" and "=" in rest}
    assert re.fullmatch(r"python:3\.1[1-9]-slim-\w+", args["PYTHON_IMAGE"])   # multi-arch official image
    cmd = json.loads(dict(ins)["CMD"])
    line = cmd[-1]
    for flag in ("--connect \"$DRIFTNAV_CONNECT\"", "--log-dir \"$DRIFTNAV_DATA/logs\"", "--http-port",
                 "--foxglove-port"):
        assert flag in line
    assert "pip install \".[web,live]\"" in dict(ins)["RUN"]


@pytest.mark.slow
def test_docker_build():
    docker = shutil.which("docker")
    if docker is None or subprocess.run([docker, "info"], capture_output=True, timeout=60).returncode != 0:
        pytest.skip("no Docker daemon on this machine: the image build cannot be tested here")
    subprocess.run([docker, "build", "-t", "driftnav-test", str(ROOT)], check=True, timeout=3600)
    out = subprocess.run([docker, "run", "--rm", "driftnav-test", "driftnav", "--version"],
                         capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.startswith("driftnav ")


def unit_sections(text: str) -> dict[str, dict[str, list[str]]]:
    """A systemd unit file as {section: {key: [values]}} (keys may repeat)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
        else:
            key, _, value = line.partition("=")
            section.setdefault(key.strip(), []).append(value.strip())
    return out


def test_systemd_unit_contents():
    unit = unit_sections((ROOT / "deploy" / "driftnav.service").read_text())
    svc = unit["Service"]
    assert svc["Restart"] == ["on-failure"]
    exec_start = shlex.split(svc["ExecStart"][0])
    assert exec_start[:2] == ["/opt/driftnav/bin/driftnav", "run"]
    opts = dict(zip(exec_start[2::2], exec_start[3::2]))
    assert opts["--config"] == "/etc/driftnav/driftnav.toml"
    assert opts["--log-dir"] == "/var/log/" + svc["LogsDirectory"][0]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_systemd_analyze_verify(tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed; the unit's contents are checked by the test above")
    # verify also checks that ExecStart's program exists: point it at this machine's `true`
    text = (ROOT / "deploy" / "driftnav.service").read_text()
    text = text.replace("/opt/driftnav/bin/driftnav", shutil.which("true"))
    unit = tmp_path / "driftnav.service"
    unit.write_text(text)
    out = subprocess.run([analyze, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=120)
    # systemd ignores (exit 0) what it cannot parse but says so, naming the file
    problems = [ln for ln in (out.stdout + out.stderr).splitlines() if unit.name in ln]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr
