"""The layout's rules, read from the source (ast): who may import whom, and where I/O may live."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PURE = ["agent/core", "agent/estimation", "agent/detection", "agent/navigation", "agent/agentcore",
        "agent/recording/channels.py", "agent/recording/foxglove.py", "agent/recording/presenter.py"]
IO_MODULES = {"asyncio", "socket", "threading", "time", "logging.handlers", "io", "mmap", "shutil", "tempfile",
              "subprocess", "selectors", "concurrent", "concurrent.futures", "multiprocessing", "signal"}
IO_CALLS = {"open", "read_text", "read_bytes", "write_text", "write_bytes", "mkdir", "unlink", "glob", "iterdir"}
MAX_LINES = 520
# The composer is held tighter: what it composes lives in its parts (the presenter, the scheduler ...)
MAX_LINES_OF = {"agent/agentcore/core.py": 470}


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


def test_the_core_builds_no_record_itself():
    """AgentCore and its parts hand what they decided to `agent.recording.presenter`, which builds
    the records and map layers; none of them uses the builders or Foxglove's schemas directly
    (the grid a field is estimated on, `field_grid_en_m`, is no record)."""
    for path in files("agent/agentcore"):
        bad = [(m, names) for m, names, _ in import_statements(path)
               if m == "agent.recording.foxglove" or (m == "agent.recording" and {"channels", "foxglove"} & set(names))
               or (m == "agent.recording.channels" and set(names) - {"field_grid_en_m"})]
        assert not bad, f"{rel(path)} imports {bad}: records are built by agent.recording.presenter"


@pytest.mark.parametrize("path", files("agent", "sim"), ids=rel)
def test_no_module_is_a_novel(path):
    n = len(path.read_text().splitlines())
    limit = MAX_LINES_OF.get(rel(path), MAX_LINES)
    assert n <= limit, f"{rel(path)} has {n} lines (at most {limit}): split it by job"


def test_mavlink2_is_chosen_in_one_place():
    setters = [rel(p) for p in files("agent", "sim") if 'setdefault("MAVLINK20"' in p.read_text()]
    assert setters == ["agent/core/mavlink.py"], setters


# ---------------------------------------------------------------------------------- import cycles
PROJECT = ("agent", "sim", "bench", "tests")
# Imports inside functions in the product and the simulator, and why each waits: an optional
# extra (not installed everywhere) or start-up cost (a command checks its arguments before it
# loads numpy, scipy and the modules of the other commands). Matched by module prefix. The
# benches and tests import inside their runs on purpose and are not held to this.
LAZY_IMPORTS = {
    "agent/__main__.py": ({"agent.shell", "agent.tools", "agent.recording.sniff", "numpy", "matplotlib"},
                          "start-up: each command loads what it needs after checking its arguments "
                          "(`plot` checks matplotlib before it replays anything)"),
    "agent/cli_fuse.py": ({"agent.shell", "agent.tools"}, "start-up: `fuse` checks its arguments before it "
                          "loads the replay"),
    "agent/recording/archive.py": ({"xarray"}, "the archive extra"),
    "agent/recording/gliders/netcdf.py": ({"h5py", "scipy.io"}, "h5py: the netcdf4 extra; scipy.io: start-up"),
    "agent/recording/gliders/slocum.py": ({"dbdreader"}, "the slocum extra"),
    "agent/recording/gliders/units.py": ({"cftime"}, "start-up: only NetCDF times need it"),
    "agent/shell/config.py": ({"agent.estimation"}, "start-up: only an [estimator] table needs the estimator "
                              "(scipy) to check it; every command reads the configuration first"),
    "agent/shell/live_view.py": ({"foxglove"}, "the live extra"),
    "agent/shell/reprocess.py": ({"dask", "xarray"}, "the archive extra"),
    "agent/shell/web.py": ({"aiohttp"}, "the web extra"),
    "agent/tools/fieldmap.py": ({"matplotlib", "mpl_toolkits"}, "the plot extra"),
    "sim/gliderlogs.py": ({"h5netcdf", "scipy.io"}, "h5netcdf: a test extra; scipy.io: start-up"),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_statements(path: Path) -> list[tuple[str, tuple[str, ...], bool]]:
    """(module, names, lazy) of every import statement in `path`, relative ones resolved:
    module-level ones run when the module loads (`lazy` False; an `if TYPE_CHECKING:` block never
    runs), those inside a function when it is called (`lazy` True). `names`: what a `from`
    import takes from the module (its submodules among them)."""
    name = module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out: list[tuple[str, tuple[str, ...], bool]] = []

    def visit(node, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.Import):
                out.extend((a.name, (), lazy) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = ".".join(package[:len(package) - child.level + 1] + [child.module or ""]).strip(".") \
                    if child.level else child.module
                out.append((base, tuple(a.name for a in child.names), lazy))
            visit(child, lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(path.read_text()), False)
    return out


def import_graph() -> dict[str, set[tuple[str, bool]]]:
    """Each project module -> (project module it imports, lazily), a submodule named by a `from`
    import counted as itself."""
    paths = {module_name(p): p for p in files(*PROJECT)}
    graph = {}
    for name, p in paths.items():
        edges = set()
        for module, names, lazy in import_statements(p):
            subs = {f"{module}.{n}" for n in names} & paths.keys()
            edges |= {(m, lazy) for m in subs or {module} & paths.keys() if m != name}
        graph[name] = edges
    return graph


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_among_module_level_imports():
    graph = import_graph()
    loops = cycles({m: {t for t, lazy in targets if not lazy} for m, targets in graph.items()})
    assert not loops, f"module-level imports run in circles: {loops}"


def test_lazy_imports_close_no_cycle_either():
    graph = import_graph()
    loops = cycles({m: {t for t, _ in targets} for m, targets in graph.items()})
    assert not loops, f"imports (function-level ones counted) run in circles: {loops}"


def test_lazy_imports_are_counted_and_each_has_its_reason():
    lazy = {rel(p): [m for m, _, is_lazy in import_statements(p) if is_lazy] for p in files("agent", "sim")}
    lazy = {path: mods for path, mods in lazy.items() if mods}
    unexplained = {path: sorted({m for m in mods if not any(under(m, w) for w in LAZY_IMPORTS.get(path, ((), ""))[0])})
                   for path, mods in lazy.items()}
    unexplained = {path: mods for path, mods in unexplained.items() if mods}
    print(f"\nfunction-level imports: {sum(map(len, lazy.values()))} in {len(lazy)} modules")
    for path, mods in sorted(lazy.items()):
        print(f"  {path}: {len(mods)} ({', '.join(sorted(set(mods)))}): {LAZY_IMPORTS.get(path, ((), '?'))[1]}")
    assert not unexplained, (f"imports inside functions without a reason (an optional extra or start-up cost) in "
                             f"LAZY_IMPORTS: {unexplained}; import them at the top of the module")
    stale = sorted(set(LAZY_IMPORTS) - set(lazy))
    assert not stale, f"LAZY_IMPORTS lists modules without imports inside functions: {stale}"


def test_the_version_is_written_once():
    """pyproject.toml holds it; the code reads it from the package metadata (agent.version)."""
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    copies = [rel(p) for p in files("agent", "sim", "bench") if f'"{version}"' in p.read_text()
              or f"driftnav {version}" in p.read_text()]
    assert not copies, f"version {version} written again in {copies}"


# The parts of the product, lowest first (docs/architecture.md draws them): a module imports
# modules of its own part or of a part on a lower line, never one beside or above it.
LAYERS = (("agent.core", "agent.version"),
          ("agent.detection", "agent.estimation", "agent.navigation", "agent.recording", "sim"),
          ("agent.agentcore",),
          ("agent.shell",),
          ("agent.tools",),
          ("agent.__main__",),
          ("agent.cli_entry",))


def test_each_part_imports_only_its_own_and_the_parts_below():
    def part(module: str) -> tuple[int, str] | None:
        return next(((k, p) for k, parts in enumerate(LAYERS) for p in parts if under(module, p)), None)

    bad = []
    for module, targets in import_graph().items():
        here = part(module)
        if here is None:
            continue
        for target, _ in targets:
            there = part(target)
            if there is not None and there[1] != here[1] and there[0] >= here[0]:
                bad.append(f"{module} -> {target}")
    assert not bad, f"imports beside or above their part: {sorted(bad)}"
