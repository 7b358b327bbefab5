"""The simulator stands on the agent's foundation only, so the two can disagree when one is wrong."""

from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parents[1] / "sim"
ALLOWED = {"agent.core.records", "agent.core.plans", "agent.core.mavlink", "agent.core.blas"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names if node.module in ("agent", "agent.core")}
    return names


def test_sim_imports_only_the_agents_foundation():
    files = sorted(SIM.glob("*.py"))
    assert len(files) > 10
    bad = {f.name: sorted(n for n in _imports(f) if n.split(".")[0] == "agent" and n not in ALLOWED)
           for f in files}
    assert not {k: v for k, v in bad.items() if v}, bad


def test_sim_modules_stay_small():
    sizes = {f.name: len(f.read_text(encoding="utf-8").splitlines()) for f in SIM.glob("*.py")}
    assert max(sizes.values()) <= 500, sizes
