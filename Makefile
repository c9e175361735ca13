# mm_estimator: `make demo`, `make test`, `make bench`. Each installs what it needs into .venv first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# DDS stays on this machine; a domain of our own so parallel runs do not hear each other.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42
export PYTHONDONTWRITEBYTECODE := 1
# The estimator's matrices are tiny: threaded BLAS only adds overhead on them.
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: venv test test-fast lint typecheck demo demo-replay bench bags clean

venv: $(VENV)/.installed

$(VENV)/.installed: requirements.txt setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -m mm_estimator.core.kernel  # compile the numba kernels once (cache=True keeps them)
	$(PY) -m mm_estimator.io.cdr
	$(PY) -m mm_estimator.io.raw_step
	touch $@

test: venv
	$(PY) -m pytest -q test

# The tests that start no DDS participant and no ROS 2 subprocess.
test-fast: venv
	$(PY) -m pytest -q -m "not ros" test

# ruff (lint + format check) and the layer contract (import-linter, contracts in pyproject.toml).
lint: venv
	$(VENV)/bin/ruff check mm_estimator test bench launch
	$(VENV)/bin/ruff format --check mm_estimator test bench launch
	$(VENV)/bin/lint-imports

typecheck: venv
	$(VENV)/bin/mypy

# The live node on the maneuver parameters, the bag played into it, the probabilities as they arrive.
demo: venv
	$(PY) -m mm_estimator.demo.live

demo-replay: venv
	$(PY) -m mm_estimator.demo.replay_demo

bench: venv
	$(PY) bench/bench_replay.py
	$(PY) bench/bench_node.py
	$(PY) bench/bench_batch.py
	$(PY) bench/bench_memory.py
	$(PY) bench/bench_members.py
	$(PY) bench/bench_rollback.py
	$(PY) bench/bench_smooth.py

# Re-record the bundled bags from the simulator (seed 1).
bags: venv
	for s in damper damper_drift maneuver complexity two_sensors ugv; do \
	  rm -rf bags/$$s; $(VENV)/bin/mm-estimator simulate $$s --seed 1 --output bags/$$s || exit 1; done

clean:
	rm -rf $(VENV) build install log out .pytest_cache
