"""The layout's rules, read from the source (ast): who may import whom, and where I/O may live."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PURE = ["agent/core", "agent/estimation", "agent/detection", "agent/navigation", "agent/agentcore",
        "agent/recording/channels.py", "agent/recording/foxglove.py"]
IO_MODULES = {"asyncio", "socket", "threading", "time", "logging.handlers", "io", "mmap", "shutil", "tempfile",
              "subprocess", "selectors", "concurrent", "concurrent.futures", "multiprocessing", "signal"}
IO_CALLS = {"open", "read_text", "read_bytes", "write_text", "write_bytes", "mkdir", "unlink", "glob", "iterdir"}
MAX_LINES = 520


def files(*parts: str) -> list[Path]:
    out = []
    for part in parts:
        p = ROOT / part
        out += sorted(p.rglob("*.py")) if p.is_dir() else [p] if p.exists() else []
    return out


def imports(path: Path) -> set[str]:
    """Every module `path` imports, absolute (relative imports resolved against its package)."""
    tree = ast.parse(path.read_text())
    pkg = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def under(mod: str, *packages: str) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in packages)


@pytest.mark.parametrize("path", files(*PURE), ids=rel)
def test_pure_parts_do_no_io(path):
    bad = sorted(m for m in imports(path) if under(m, *IO_MODULES))
    assert not bad, f"{rel(path)} imports {bad}: the pure core does no I/O and reads no clock"
    calls = sorted({n.func.attr if isinstance(n.func, ast.Attribute) else n.func.id
                    for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Call)
                    and ((isinstance(n.func, ast.Name) and n.func.id in IO_CALLS)
                         or (isinstance(n.func, ast.Attribute) and n.func.attr in IO_CALLS))})
    assert not calls, f"{rel(path)} calls {calls}: file I/O belongs in the shell"


@pytest.mark.parametrize("part", ["estimation", "detection", "navigation"])
def test_estimation_detection_and_navigation_do_not_import_each_other(part):
    others = [f"agent.{p}" for p in ("estimation", "detection", "navigation", "agentcore", "shell", "tools")
              if p != part]
    for path in files(f"agent/{part}"):
        bad = sorted(m for m in imports(path) if under(m, *others))
        assert not bad, f"{rel(path)} imports {bad}: only AgentCore composes the parts"


def test_the_foundation_imports_only_the_foundation():
    for path in files("agent/core"):
        bad = sorted(m for m in imports(path) if under(m, "agent") and not under(m, "agent.core"))
        assert not bad, f"{rel(path)} imports {bad}"


def test_only_the_cli_and_tools_import_the_shell():
    for path in files("agent"):
        r = rel(path)
        if r == "agent/__main__.py" or r.startswith(("agent/shell/", "agent/tools/")) or r.startswith("agent/cli"):
            continue
        bad = sorted(m for m in imports(path) if under(m, "agent.shell", "agent.tools"))
        assert not bad, f"{r} imports {bad}: only the CLI and tools may use the shell"


def test_the_product_never_imports_the_simulator_or_the_benches():
    for path in files("agent"):
        bad = sorted(m for m in imports(path) if under(m, "sim", "bench", "tests"))
        assert not bad, f"{rel(path)} imports {bad}"


def test_the_simulator_uses_only_the_foundation():
    for path in files("sim"):
        bad = sorted(m for m in imports(path) if under(m, "agent") and not under(m, "agent.core")
                     and m != "agent")
        assert not bad, f"{rel(path)} imports {bad}: the simulator must stay independent of the agent's logic"


def test_tests_import_neither_benches_nor_other_tests():
    for path in files("tests"):
        if "support" in path.parts:
            continue
        bad = sorted(m for m in imports(path) if under(m, "bench")
                     or (under(m, "tests") and not under(m, "tests.support")))
        assert not bad, f"{rel(path)} imports {bad}: shared helpers go to tests/support/"


@pytest.mark.parametrize("path", files("agent", "sim"), ids=rel)
def test_no_module_is_a_novel(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{rel(path)} has {n} lines: split it by job"


def test_mavlink2_is_chosen_in_one_place():
    setters = [rel(p) for p in files("agent", "sim") if 'setdefault("MAVLINK20"' in p.read_text()]
    assert setters == ["agent/core/mavlink.py"], setters
