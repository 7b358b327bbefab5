# Set-up is part of every target: a fresh machine needs only `make test` or `make demo`.
# Afterwards the command is .venv/bin/driftnav (the same program as `python -m agent`).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_STAMP := $(VENV)/.installed-demo

.PHONY: test test-slow demo bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# Two install stamps: the demo needs only the package and matplotlib (its map); the tests need
# every extra and the real peers. The test set is a superset, so it also stamps the demo's.
$(DEMO_STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[plot]'
	touch $(DEMO_STAMP)

# The tests' packages are byte-compiled once, on both cores (pip compiles one file at a time),
# leaving out what no test imports: the packages' own test suites and pymavlink's other dialects
# (a quarter and a fifth of the source; imported anyway, Python compiles them then).
NEVER_IMPORTED := '/tests/|/pymavlink/dialects/v[12]0/(?!(ardupilotmega|common|minimal|standard|all)\.py)'
$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --disable-pip-version-check --no-compile -e '.[test,plot,web,live]'
	# MAVProxy as a router only: its full dependency set pulls ~1.3 GB of GUI libraries.
	$(PY) -m pip install --quiet --disable-pip-version-check --no-compile --no-deps mavproxy
	$(PY) -m compileall -q -j 0 -x $(NEVER_IMPORTED) $(VENV)/lib > /dev/null
	touch $(STAMP) $(DEMO_STAMP)

# Two workers, a test module to each at a time (its module fixtures made once). `make test` is
# every test but the slow tier: end-to-end runs of real processes (simulator, agent, browser,
# pip, Dask workers) and the hundreds-of-cycles stress run. CI runs both.
test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadscope -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadscope -m slow

# e.g. make demo DEMO_ARGS="--tide-mps 0.2" (a tidal ocean), DEMO_ARGS="--flow unsteady-double-gyre"
DEMO_ARGS ?=

demo: $(DEMO_STAMP)
	$(VENV)/bin/driftnav demo --log-dir logs $(DEMO_ARGS)

bench: $(STAMP)
	$(PY) -m bench.montecarlo --json bench/results/montecarlo.json --png bench/results/montecarlo.png
	for s in static oscillating tidal inertial drifting-eddy; do \
	  $(PY) -m bench.montecarlo --scenario $$s --json bench/results/montecarlo-$$s.json && \
	  $(PY) -m bench.montecarlo --vehicle glider --scenario $$s --json bench/results/montecarlo-glider-$$s.json || exit 1; \
	done
	$(PY) -m bench.update_latency --json bench/results/update_latency.json
	$(PY) -m bench.replay --json bench/results/replay.json
	$(PY) -m bench.compensation --json bench/results/compensation.json
	$(PY) -m bench.glider_read --json bench/results/glider_read.json
	$(PY) -m bench.realmissions --json bench/results/realmissions.json
	$(PY) -m bench.archive --json bench/results/archive.json

clean:
	rm -rf $(VENV) .pytest_cache
