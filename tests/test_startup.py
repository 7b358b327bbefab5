"""What a process loads before it works: `import agent` nothing, the simulator no estimator, and
every entry point caps BLAS at one thread before numpy loads (BLAS reads the caps only then).

Truth: `sys.modules` and the environment seen by an import hook at numpy's first import, in a
fresh interpreter whose environment sets no cap.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from agent.core.blas import BLAS_THREAD_VARIABLES

ROOT = Path(__file__).parents[1]

# Records the BLAS variables at the moment numpy is first imported, then runs the entry point.
HOOK = """
import importlib.abc, json, os, sys
SEEN = {}
class Watch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "numpy" and not SEEN:
            SEEN.update({v: os.environ.get(v) for v in %r})
        return None
sys.meta_path.insert(0, Watch())
try:
    %s
except SystemExit:
    pass
print(json.dumps(SEEN))
"""

ENTRY_POINTS = {
    "python -m agent": "import runpy; sys.argv = ['agent', 'replay', 'missing.mcap']; "
                       "runpy.run_module('agent', run_name='__main__', alter_sys=True)",
    "driftnav": "from agent.cli_entry import main; main(['replay', 'missing.mcap'])",
    "python -m sim": "import runpy; sys.argv = ['sim', '--help']; "
                     "runpy.run_module('sim', run_name='__main__', alter_sys=True)",
}


def fresh_python(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_entry_points_cap_blas_threads_before_numpy_loads(entry):
    p = fresh_python(HOOK % (BLAS_THREAD_VARIABLES, ENTRY_POINTS[entry]))
    assert p.returncode == 0, p.stderr[-2000:]
    seen = json.loads(p.stdout.strip().splitlines()[-1])
    assert seen, f"{entry} never loaded numpy: nothing was checked"
    assert seen == {v: "1" for v in BLAS_THREAD_VARIABLES}, seen


def test_a_chosen_thread_count_is_kept():
    code = "import os; os.environ['OPENBLAS_NUM_THREADS'] = '2'\n" \
           "from agent.core.blas import one_blas_thread; one_blas_thread(); print(os.environ['OPENBLAS_NUM_THREADS'])"
    assert fresh_python(code).stdout.strip() == "2"


def test_importing_the_package_loads_nothing_until_a_name_is_used():
    code = ("import sys, agent; before = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('agent', 'numpy', 'scipy')); from agent import CurrentEstimator, DacEstimator, Cycle, CycleResult; "
            "print(before, CurrentEstimator.__module__, Cycle.__module__)")
    p = fresh_python(code)
    assert p.stdout.split() == ["['agent']", "agent.estimation.estimator", "agent.core.records"], p.stderr[-2000:]
    p = fresh_python("import agent; agent.NoSuchThing")
    assert p.returncode == 1 and "AttributeError: module 'agent' has no attribute 'NoSuchThing'" in p.stderr


def test_the_simulator_loads_neither_scipy_nor_the_estimator():
    p = fresh_python("import sys, sim.runner, sim.autopilot; "
                     "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy' or m.startswith('agent.estimation')))")
    assert p.stdout.strip() == "[]", p.stdout + p.stderr[-2000:]
